"""The MI Browser's 3-D viewer (three.js, vendored) in a real browser: a stereo pair's mesh is
drawn textured on the canvas."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from browser.app import create_app
from mitk_ops import mesh as meshing
from mitk_ops.camera import CAHV
from schemas.provenance import Provenance
from store.atomic import encode_json
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import store_product

CHROMIUM = Path("/usr/bin/chromium")
# WebGL without a GPU: Chromium's software renderer
LAUNCH_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--ignore-gpu-blocklist", "--disable-background-networking", "--no-first-run"]
STACK = ("opportunity", 5104, "opportunity-sol5104-mi-p2950-1")

pytestmark = [
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason="Debian chromium is not installed at /usr/bin/chromium (apt-get install chromium)",
    ),
    pytest.mark.slow,
]


def _mesh_store(root: Path) -> Path:
    """A store with one stereo pair whose mesh is a bumpy 20 x 15 mm patch with a checkerboard
    texture (black and white squares), as the mesh step writes it."""
    camera = CAHV.from_pinhole([0, 0, 0], np.eye(3), 400.0, 400.0, 159.5, 119.5)
    ys, xs = np.mgrid[0:240, 0:320].astype(float)
    origins, rays = camera.backproject(np.column_stack([xs.ravel(), ys.ravel()]))
    depth = 0.07 - 0.002 * np.sin(xs / 40.0).ravel() * np.cos(ys / 30.0).ravel()
    xyz = (origins + rays * (depth / rays[:, 2])[:, None]).reshape(240, 320, 3)
    texture = np.where(((xs // 40) + (ys // 40)) % 2 == 0, 230, 25).astype(np.uint8)
    mesh = meshing.mesh_from_xyz(xyz.astype(np.float32), texture, camera, target_triangles=4000)
    rover, sol, stack_id = STACK
    catalog = Catalog(root)
    catalog.upsert_stack(stack_id, rover=rover, sol=sol, n_images=2, members=["l.IMG", "r.IMG"],
                         kind="stereo")
    paths = StackPaths(root, rover, sol, stack_id)
    provenance = Provenance(algorithm_version=meshing.ALGORITHM_VERSION)
    for name, data in meshing.export_files(mesh).items():
        store_product(paths, f"stereo/{name}", data, kind="mesh", provenance=provenance,
                      step="mesh", catalog=catalog)
    record = {"left_model": camera.to_record().model_dump(exclude_none=True)}
    store_product(paths, "stereo/stereo.json", encode_json(record), kind="stereo_record",
                  provenance=provenance, step="stereo", catalog=catalog)
    for step in ("ingest", "stereo", "mesh"):
        catalog.set_step(stack_id, step, "done")
    return root


@pytest.fixture(scope="module")
def base_url(tmp_path_factory):
    import uvicorn

    root = _mesh_store(tmp_path_factory.mktemp("mesh-store"))
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(root), log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)


def test_mesh_viewer_draws_the_textured_mesh(base_url, tmp_path):
    import cv2
    from playwright.sync_api import sync_playwright

    rover, sol, stack_id = STACK
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        page = browser.new_page(viewport={"width": 1200, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
        page.goto(f"{base_url}/rovers/{rover}/sols/{sol}/stacks/{stack_id}")
        page.wait_for_selector("#mesh-viewer[data-loaded]", timeout=30_000)
        assert page.get_attribute("#mesh-viewer", "data-loaded") == "true", errors
        shot = page.locator("#mesh-canvas").screenshot(path=str(tmp_path / "mesh.png"))
        # orbit: drag across the canvas, the picture changes
        box = page.locator("#mesh-canvas").bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        page.mouse.move(box["x"] + box["width"] / 2 + 150, box["y"] + box["height"] / 2 + 60,
                        steps=8)
        page.mouse.up()
        turned = page.locator("#mesh-canvas").screenshot()
        browser.close()
    assert not errors, errors
    pixels = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    background = np.abs(pixels - 0x20) <= 3
    drawn = ~background
    print(f"\nmesh viewer: {drawn.mean():.1%} of the canvas drawn; "
          f"{(pixels[drawn] > 150).mean():.1%} bright, {(pixels[drawn] < 60).mean():.1%} dark")
    assert drawn.mean() > 0.3  # the mesh fills the view it was framed in
    # textured: both checkerboard colours show, not one flat shade
    assert (pixels[drawn] > 150).mean() > 0.2 and (pixels[drawn] < 60).mean() > 0.2
    after = cv2.imdecode(np.frombuffer(turned, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    assert np.mean(np.abs(after - pixels)) > 5

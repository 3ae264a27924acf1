"""The MI Browser's mosaic and terrain pages: the 3-D viewer gets the mosaic's GLB (or the
draped terrain's), and every mesh's confidence and flags are listed, a flagged one as LOW
CONFIDENCE (a store written as the mosaic and drape steps write it)."""

from __future__ import annotations

import html
import json
import re
import struct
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

ROVER, SOL = "opportunity", 5104
PAIRS = ["opportunity-sol5104-mi-p2952-1", "opportunity-sol5104-mi-p2952-2"]
MOSAIC = "opportunity-sol5104-mi-p2952-1-mosaic"
TERRAIN = "opportunity-sol5104-terrain-site"



def _triangle_glb() -> bytes:
    """The smallest valid GLB: one triangle 70 mm in front of the camera (no trimesh import)."""
    points = np.array([[0, 0, 0.07], [0.01, 0, 0.07], [0, 0.01, 0.07]], np.float32)
    document = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
                "nodes": [{"mesh": 0}], "meshes": [{"primitives": [{"attributes":
                                                                    {"POSITION": 0}}]}],
                "buffers": [{"byteLength": 36}],
                "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}],
                "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3,
                               "type": "VEC3", "min": points.min(axis=0).tolist(),
                               "max": points.max(axis=0).tolist()}]}
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    chunks = (struct.pack("<II", len(text), 0x4E4F534A) + text
              + struct.pack("<II", 36, 0x004E4942) + points.tobytes())
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def _store(root, real_meshes: bool = False):
    """A store as the mosaic and drape steps leave it; `real_meshes`: a 62 x 62 px patch of
    relief for each pair (trimesh), else one triangle."""
    camera = CAHV.from_pinhole([0, 0, 0], np.eye(3), 400.0, 400.0, 31.5, 31.5)
    if real_meshes:
        import trimesh

        ys, xs = np.mgrid[0:32, 0:32].astype(float)
        origins, rays = camera.backproject(np.column_stack([xs.ravel(), ys.ravel()]) * 2)
        xyz = (origins + rays * (0.07 / rays[:, 2])[:, None]).reshape(32, 32, 3)
        vertices, faces, _ = meshing.grid_triangles(xyz)
        glb = trimesh.Trimesh(vertices, faces, process=False).export(file_type="glb")
    else:
        glb = _triangle_glb()
    catalog = Catalog(root)
    provenance = Provenance(algorithm_version="test")
    poses = []
    for k, pair in enumerate(PAIRS):
        catalog.upsert_stack(pair, rover=ROVER, sol=SOL, n_images=2, members=["l", "r"],
                             kind="stereo")
        paths = StackPaths(root, ROVER, SOL, pair)
        ref, _ = store_product(paths, "stereo/mesh.glb", glb, kind="mesh_glb",
                               provenance=provenance, step="mesh", catalog=catalog)
        store_product(paths, "stereo/stereo.json", encode_json(
            {"left_model": camera.to_record().model_dump(exclude_none=True)}),
            kind="stereo_record", provenance=provenance, step="stereo", catalog=catalog)
        poses.append({"path": ref.path, "stack_id": pair, "transform": np.eye(4).tolist(),
                      "confidence": 1.0 if k == 0 else 0.31,
                      "uncertainty_um": 0.0 if k == 0 else 4.2, "reliable": k == 0,
                      "flags": [] if k == 0 else ["predicted vertex error 4.2 um > 1.5 um"],
                      "source": "fixed" if k == 0 else "registered"})
    catalog.upsert_stack(MOSAIC, rover=ROVER, sol=SOL, n_images=2, members=PAIRS,
                         kind="mosaic")
    paths = StackPaths(root, ROVER, SOL, MOSAIC)
    store_product(paths, "mosaic/poses.json", encode_json({"fixed": 0, "meshes": poses,
                                                           "pairs": [], "missing": {}}),
                  kind="mosaic_poses", provenance=provenance, step="mosaic", catalog=catalog)
    if real_meshes:
        from mitk_ops import mosaic as mo

        mosaic = mo.mosaic_glb([meshing.load_glb(glb)] * 2, [np.eye(4)] * 2, PAIRS)
    else:
        mosaic = glb
    store_product(paths, "mosaic/mosaic.glb", mosaic, kind="mosaic_glb",
                  provenance=provenance, step="mosaic", catalog=catalog)
    catalog.set_step(MOSAIC, "mosaic", "done")
    catalog.upsert_stack(TERRAIN, rover=ROVER, sol=SOL, n_images=1, members=["a.IMG"],
                         kind="terrain")
    paths = StackPaths(root, ROVER, SOL, TERRAIN)
    store_product(paths, "drape/draped.glb", glb, kind="draped_glb", provenance=provenance,
                  step="drape", catalog=catalog)
    record = {"frame": "ROVER_FRAME(12,35)",
              "terrain": {"vertices": 900, "vertices_textured": 640},
              "images": [{"path": f"{paths.relative(paths.dir)}/raw/00_a.IMG",
                          "vertices_textured": 640, "vertices_blended": 700,
                          "vertices_occluded": 12,
                          "ground_resolution_m": {"median": 3.1e-5}}]}
    store_product(paths, "drape/drape.json", encode_json(record), kind="drape_record",
                  provenance=provenance, step="drape", catalog=catalog)
    catalog.set_step(TERRAIN, "drape", "done")
    return root


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from fastapi.testclient import TestClient

    root = _store(tmp_path_factory.mktemp("mosaic-store"))
    with TestClient(create_app(root)) as c:
        yield c


def _rows(text: str, table: str) -> list[str]:
    body = text.split(f'id="{table}"', 1)[1].split("</table>", 1)[0]
    return re.findall(r"<tr[^>]*>.*?</tr>", body.split("<tbody>", 1)[1], re.S)


def _attribute(text: str, name: str) -> str:
    tag = re.search(r'<section[^>]*id="mesh-viewer"[^>]*>', text).group(0)
    return html.unescape(re.search(rf"{name}=(['\"])(.*?)\1", tag).group(2))


def test_mosaic_page_shows_the_mosaic_glb_and_each_mesh_confidence(client):
    page = client.get(f"/rovers/{ROVER}/sols/{SOL}/stacks/{MOSAIC}")
    assert page.status_code == 200
    text = page.text
    assert _attribute(text, "data-kind") == "mosaic"
    src = _attribute(text, "data-src")
    assert src.endswith("mosaic/mosaic.glb") and client.get(src).content[:4] == b"glTF"
    assert '"axis"' in _attribute(text, "data-camera")  # starts at the first pair's camera
    assert '<script type="module" src="/static/mesh.js">' in text
    rows = _rows(text, "mosaic-meshes")
    assert [re.search(r'data-stack="([^"]+)"', r).group(1) for r in rows] == PAIRS
    assert 'class="trusted"' in rows[0] and "1.00" in rows[0] and "LOW" not in rows[0]
    assert 'class="flagged"' in rows[1] and "LOW CONFIDENCE" in rows[1]
    assert "4.2 um &gt; 1.5 um" in rows[1] and "0.31" in rows[1]
    assert f'href="/rovers/{ROVER}/sols/{SOL}/stacks/{PAIRS[1]}"' in rows[1]


def test_terrain_page_shows_the_draped_terrain_and_each_image(client):
    page = client.get(f"/rovers/{ROVER}/sols/{SOL}/stacks/{TERRAIN}")
    assert page.status_code == 200
    assert _attribute(page.text, "data-kind") == "terrain"
    assert _attribute(page.text, "data-src").endswith("drape/draped.glb")
    (row,) = _rows(page.text, "drape-images")
    cells = re.findall(r"<td>(.*?)</td>", row)
    assert cells == ["00_a.IMG", "640", "700", "12", "31.0"]
    assert "ROVER_FRAME(12,35)" in page.text and "640 of 900 vertices" in page.text


def test_sol_page_lists_the_mosaic_and_terrain(client):
    page = client.get(f"/rovers/{ROVER}/sols/{SOL}")
    assert page.status_code == 200
    assert MOSAIC in page.text and TERRAIN in page.text


@pytest.mark.slow
@pytest.mark.skipif(not Path("/usr/bin/chromium").exists(),
                    reason="Debian chromium is not installed at /usr/bin/chromium")
def test_mosaic_viewer_draws_both_meshes(tmp_path):
    """In a real browser (three.js, vendored): the mosaic's GLB loads and fills the canvas."""
    import socket
    import threading
    import time

    import cv2
    import uvicorn
    from playwright.sync_api import sync_playwright

    root = _store(tmp_path / "store", real_meshes=True)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(create_app(root), log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    url = f"http://127.0.0.1:{sock.getsockname()[1]}/rovers/{ROVER}/sols/{SOL}/stacks/{MOSAIC}"
    args = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist", "--disable-background-networking", "--no-first-run"]
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=args)
            page = browser.new_page(viewport={"width": 1200, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(url)
            page.wait_for_selector("#mesh-viewer[data-loaded]", timeout=30_000)
            assert page.get_attribute("#mesh-viewer", "data-loaded") == "true", errors
            shot = page.locator("#mesh-canvas").screenshot()
            flagged = page.locator("#mosaic-meshes tr.flagged").inner_text()
            browser.close()
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    assert not errors, errors
    assert "LOW CONFIDENCE" in flagged
    pixels = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    drawn = np.abs(pixels - 0x20) > 3  # the viewer's background is 0x202020
    print(f"\nmosaic viewer: {drawn.mean():.1%} of the canvas drawn")
    assert drawn.mean() > 0.2

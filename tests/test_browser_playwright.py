"""The MI Browser in a real browser (Debian's chromium through Playwright).

Walks rover -> sol -> stack like a scientist, hovers over every frame icon and checks, in the
DOM and in the pixels the page displays, that each view shows that frame; flips with the wheel
and the keys; zooms to 1:1 and pans with the views locked; saves a screenshot; and measures the
frame switch time after preload (printed).

The test finds its stack through the catalog and compares against the store's own preview
files, so it runs on any store: by default a fixture store, or set ``MITK_BROWSER_TEST_STORE``
to a store made by the demo flow.
"""

from __future__ import annotations

import os
import socket
import statistics
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from browser_fixtures import build_fixture_store

from browser.app import create_app
from schemas.store import StackSummary
from store.catalog import Catalog
from store.layout import StackPaths
from store.previews import read_previews

CHROMIUM = Path("/usr/bin/chromium")
STORE_ENV = "MITK_BROWSER_TEST_STORE"
LAUNCH_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
FRAME_VIEWS = ("original", "registered", "parallax")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason="Debian chromium is not installed at /usr/bin/chromium (apt-get install "
        "chromium; .ci/run installs it)",
    ),
]

# Reads a displayed <img> back through a canvas: what the page shows, not what it was told.
SAMPLE_JS = """([selector, step]) => {
  const img = document.querySelector(selector);
  const w = img.naturalWidth, h = img.naturalHeight;
  const canvas = document.createElement("canvas");
  canvas.width = w; canvas.height = h;
  const ctx = canvas.getContext("2d", {willReadFrequently: true});
  ctx.drawImage(img, 0, 0);
  const data = ctx.getImageData(0, 0, w, h).data;
  const values = [];
  for (let y = 0; y < h; y += step) {
    for (let x = 0; x < w; x += step) values.push(data[4 * (y * w + x)]);
  }
  return {w: w, h: h, values: values};
}"""

# Time one frame switch: the swap itself, and until the browser has produced the next frame
# (a task queued from the next animation frame runs after that frame's paint).
SWITCH_JS = """async (k) => {
  const t0 = performance.now();
  window.mitk.showFrame(k);
  const t1 = performance.now();
  const img = document.getElementById("img-registered");
  const complete = img.complete && img.naturalWidth > 0;
  await new Promise((resolve) => requestAnimationFrame(() => setTimeout(resolve, 0)));
  return {swap: t1 - t0, painted: performance.now() - t0, complete: complete};
}"""

# Image coordinate at each viewport's centre, and each image's on-screen scale.
VIEW_GEOMETRY_JS = """() => Array.from(document.querySelectorAll(".viewport")).map((vp) => {
  const img = vp.querySelector("img");
  const v = vp.getBoundingClientRect(), r = img.getBoundingClientRect();
  const scale = r.width / img.naturalWidth;
  return {view: vp.parentElement.dataset.view, scale: scale, width: v.width, height: v.height,
          cx: (v.left + v.width / 2 - r.left) / scale, cy: (v.top + v.height / 2 - r.top) / scale,
          pixelated: img.classList.contains("pixelated")};
})"""


def _demo_flow_store(folder: Path) -> Path:
    """A store made by the real downlink flow (``mitk downlink``, its own process) on a
    simulated downlink of three stacks, one of which fails: an image whose pixels are all
    0 DN (a dropped readout), so the store also holds a real failed stack."""
    import subprocess
    import sys

    from mitk_ops.simulate_downlink import write_demo_downlink

    demo = write_demo_downlink(folder / "inbox", n_rovers=1, n_sols=1, n_stacks=3, n_images=4,
                               binning=4, shadow_stacks=0, seed=11)
    victim = demo.folder / demo.stacks[2].members[1]
    blob = bytearray(victim.read_bytes())
    pixels = 256 * 256 * 2  # the image data closes the file (attached label first)
    blob[-pixels:] = bytes(pixels)
    victim.write_bytes(bytes(blob))
    store = folder / "store"
    env = dict(
        os.environ, PREFECT_HOME=str(folder / "prefect"), PREFECT_SERVER_ANALYTICS_ENABLED="false"
    )
    env.pop("PREFECT_API_URL", None)
    argv = [sys.executable, "-m", "flows.cli", "downlink", str(demo.folder), "--store", str(store)]
    result = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 1, result.stderr[-2000:]  # one stack failed
    assert "2 stack(s) done, 1 failed" in result.stdout, result.stdout
    return store


@pytest.fixture(scope="module", params=["fixture-store", "demo-flow-store"])
def store_root(request, tmp_path_factory) -> Path:
    """The fixture store (every state: done, failed, processing) and a store made by the demo
    flow (real products); or the store named by MITK_BROWSER_TEST_STORE."""
    if os.environ.get(STORE_ENV):
        if request.param != "fixture-store":
            pytest.skip(f"{STORE_ENV} given: one store only")
        return Path(os.environ[STORE_ENV])
    folder = tmp_path_factory.mktemp(request.param)
    if request.param == "demo-flow-store":
        return _demo_flow_store(folder)
    return build_fixture_store(folder).root


@pytest.fixture(scope="module")
def base_url(store_root):
    import uvicorn

    # Bind first and hand uvicorn the socket: a free port with no race.
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(store_root), log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)
    sock.close()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1400, "height": 1000}, device_scale_factor=1)
    page = context.new_page()
    page.errors = []
    page.on("pageerror", lambda exc: page.errors.append(str(exc)))
    page.on("console", lambda m: m.type == "error" and page.errors.append(m.text))
    yield page
    context.close()


def _find_stack(store_root: Path, status: str, min_images: int = 1) -> StackSummary | None:
    """The stack with `status` and the most frames (done ones must have previews)."""
    found = []
    with Catalog(store_root, create=False) as catalog:
        for rover in catalog.rovers():
            for sol in catalog.sols(rover):
                for stack in catalog.stacks(rover, sol.sol):
                    if stack.status != status or stack.n_images < min_images:
                        continue
                    paths = StackPaths(store_root, rover, sol.sol, stack.stack_id)
                    if status != "done" or read_previews(paths) is not None:
                        found.append(stack)
    return max(found, key=lambda s: s.n_images, default=None)


def _expected_frames(store_root: Path, stack: StackSummary) -> dict[str, list[np.ndarray]]:
    index = read_previews(StackPaths(store_root, stack.rover, stack.sol, stack.stack_id))
    return {
        view: [
            cv2.imread(str(store_root / index.files[f"{view}_{k}"].path), cv2.IMREAD_GRAYSCALE)
            for k in range(index.n_images)
        ]
        for view in FRAME_VIEWS
    }


def _displayed(page, selector: str, step: int) -> np.ndarray:
    sample = page.evaluate(SAMPLE_JS, [selector, step])
    h, w = sample["h"], sample["w"]
    return np.array(sample["values"], np.int16).reshape(
        len(range(0, h, step)), len(range(0, w, step))
    )


def test_walk_flip_zoom_and_pan_in_chromium(page, base_url, store_root, tmp_path, capsys):
    stack = _find_stack(store_root, "done", min_images=2)
    assert stack is not None, "the store has no published stack with two or more frames"
    expected = _expected_frames(store_root, stack)
    n = stack.n_images
    h, w = expected["registered"][0].shape
    step = max(1, max(h, w) // 64)  # ~64x64 samples per frame: exact on small, quick on 1024^2

    # rover -> sol -> stack, by clicking links like a user.
    page.goto(base_url + "/")
    page.click(f'a[href="/rovers/{stack.rover}"]')
    page.wait_for_url(f"**/rovers/{stack.rover}")
    assert page.locator(f'tr[data-sol="{stack.sol}"]').is_visible()
    page.click(f'a[href="/rovers/{stack.rover}/sols/{stack.sol}"]')
    card = page.locator(f'li.card[data-stack="{stack.stack_id}"]')
    assert card.get_attribute("data-status") == "done"
    page.wait_for_function(
        "() => Array.from(document.querySelectorAll('img.thumb'))"
        ".every((i) => i.complete && i.naturalWidth > 0)"
    )
    card.locator("a").click()
    page.wait_for_url(f"**/stacks/{stack.stack_id}")
    assert page.locator("#stack-title").get_attribute("data-stack") == stack.stack_id
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30_000)

    # Hover over every icon: each view must display frame k, in the DOM and in its pixels.
    order = list(range(1, n)) + [0]  # start away from the initial frame so every hover changes it
    for k in order:
        page.hover(f'.frame-icon[data-frame="{k}"]')
        assert page.locator("#viewer").get_attribute("data-frame") == str(k)
        assert "active" in page.locator(f'.frame-icon[data-frame="{k}"]').get_attribute("class")
        assert stack.members[k] in page.locator("#frame-label").inner_text()
        for view in FRAME_VIEWS:
            img = page.locator(f"#img-{view}")
            assert f"/{view}_{k}.png?" in img.get_attribute("src")
            assert img.get_attribute("data-frame") == str(k)
            shown = _displayed(page, f"#img-{view}", step)
            wanted = expected[view][k][::step, ::step].astype(np.int16)
            assert np.abs(shown - wanted).max() <= 2, f"{view} does not display frame {k}"
            # ... and it is not some other frame that happens to look alike.
            for j in range(n):
                other = expected[view][j][::step, ::step].astype(np.int16)
                if j != k and not np.array_equal(other, wanted):
                    assert np.abs(shown - other).mean() > np.abs(shown - wanted).mean()

    # The wheel over the images and the arrow keys flip too.
    page.hover('.frame-icon[data-frame="0"]')
    box = page.locator("#img-registered").locator("xpath=..").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.wheel(0, 120)
    page.wait_for_function("document.getElementById('viewer').dataset.frame === '1'")
    page.keyboard.press("ArrowDown")
    assert page.locator("#viewer").get_attribute("data-frame") == str(min(2, n - 1))
    page.keyboard.press("ArrowUp")
    page.keyboard.press("Home")
    assert page.locator("#viewer").get_attribute("data-frame") == "0"

    # Frame switch time after preload.
    timings = [page.evaluate(SWITCH_JS, k % n) for k in range(1, 4 * n + 1)]
    swaps = [t["swap"] for t in timings]
    painted = [t["painted"] for t in timings]
    assert all(t["complete"] for t in timings), "a frame was not decoded when shown"
    with capsys.disabled():
        print(
            f"\n[browser] frame switch after preload ({len(timings)} switches, {n} frames, "
            f"{w}x{h} px): swap median {statistics.median(swaps):.2f} ms, max {max(swaps):.2f} ms; "
            f"to next paint median {statistics.median(painted):.1f} ms, max {max(painted):.1f} ms"
        )
    assert max(swaps) <= 50
    assert statistics.median(painted) <= 50

    # Zoom to 1:1: one image pixel per screen pixel in every view, all at the same place.
    page.click('[data-zoom="1"]')
    assert page.locator("#viewer").get_attribute("data-zoom") == "1:1"
    geometry = page.evaluate(VIEW_GEOMETRY_JS)
    assert {g["view"] for g in geometry} >= {*FRAME_VIEWS, "merged", "depth_index"}
    for g in geometry:
        assert g["scale"] == pytest.approx(1, abs=1e-3)
        assert (g["cx"], g["cy"]) == (pytest.approx(w / 2, abs=0.5), pytest.approx(h / 2, abs=0.5))

    # Pan by dragging one view: every view follows.
    page.click('[data-zoom="4"]')
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 40, box["y"] + box["height"] / 2 + 24, steps=4)
    page.mouse.up()
    geometry = page.evaluate(VIEW_GEOMETRY_JS)
    for g in geometry:
        assert g["scale"] == pytest.approx(4, abs=1e-3) and g["pixelated"]
        # Dragging right/down by (40, 24) screen px moves the view 10, 6 image px left/up.
        assert g["cx"] == pytest.approx(w / 2 - 10, abs=0.5)
        assert g["cy"] == pytest.approx(h / 2 - 6, abs=0.5)

    shot = tmp_path / "stack_view_4x.png"
    page.screenshot(path=str(shot), full_page=True)
    image = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert image is not None and image.shape[1] == 1400 and image.std() > 10
    with capsys.disabled():
        print(f"[browser] screenshot: {shot}")

    page.click('[data-zoom="fit"]')  # back to the whole frame, centred
    for g in page.evaluate(VIEW_GEOMETRY_JS):
        assert g["scale"] * w <= g["width"] + 0.5 and g["scale"] * h <= g["height"] + 0.5
        assert (g["cx"], g["cy"]) == (pytest.approx(w / 2, abs=0.5), pytest.approx(h / 2, abs=0.5))
    assert page.errors == []


def test_failed_stack_page_shows_the_failure(page, base_url, store_root):
    stack = _find_stack(store_root, "failed")
    assert stack is not None, "both test stores hold a failed stack"
    page.goto(f"{base_url}/rovers/{stack.rover}/sols/{stack.sol}/stacks/{stack.stack_id}")
    failure = page.locator("#failure")
    assert failure.is_visible()
    assert failure.locator(".failed-step").inner_text() == stack.failed_step
    assert failure.locator(".error-text").inner_text().strip() == (stack.error or "").strip()
    assert page.locator("#viewer").count() == 0
    assert page.errors == []


NARROW_JS = """() => ({scroll: document.documentElement.scrollWidth,
  view: window.innerWidth,
  widest: Math.max(...Array.from(document.querySelectorAll(".viewport, .colorbar, table"))
    .map((e) => e.getBoundingClientRect().right))})"""


def test_pages_fit_a_420_px_wide_screen(browser, base_url, store_root):
    """A phone in the ops room: nothing wider than the screen, the views one above another."""
    stack = _find_stack(store_root, "done", min_images=2)
    context = browser.new_context(viewport={"width": 420, "height": 860})
    page = context.new_page()
    try:
        pages = ["/", f"/rovers/{stack.rover}", f"/rovers/{stack.rover}/sols/{stack.sol}",
                 f"/rovers/{stack.rover}/sols/{stack.sol}/stacks/{stack.stack_id}"]
        for url in pages:
            page.goto(base_url + url)
            fit = page.evaluate(NARROW_JS)
            assert fit["scroll"] <= fit["view"], (url, fit)
            assert fit["widest"] <= fit["view"] + 0.5, (url, fit)
        views = page.evaluate(
            "() => Array.from(document.querySelectorAll('.view')).map("
            "(v) => v.getBoundingClientRect().width)")
        assert views and min(views) > 0.8 * (420 - 2 * 8 - 60)  # one column, near full width
        assert page.locator(".colorbar").count() >= 2
    finally:
        context.close()

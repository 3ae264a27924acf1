"""The MI Browser's server: every route, the 404s, caching, and what it refuses to serve."""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import warnings
from pathlib import Path

import pytest
from browser_fixtures import FAILED_ERROR, build_fixture_store

from browser.app import create_app, resolve_store_file
from mitk_ops.errors import BadInputError
from store.catalog import CATALOG_URL_ENV, Catalog
from store.layout import StackPaths
from store.manifest import read_manifest
from store.previews import read_previews

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's note about httpx versions
    from fastapi.testclient import TestClient

DONE = "/rovers/sim/sols/1/stacks/sim-0001-a"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build_fixture_store(tmp_path_factory.mktemp("store"))


@pytest.fixture(scope="module")
def client(store):
    with TestClient(create_app(store.root)) as c:
        yield c


def _links(html: str) -> list[str]:
    return re.findall(r'href="([^"]+)"', html)


# -- pages -------------------------------------------------------------------------------
def test_rovers_page_lists_the_catalog_rovers(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "/rovers/sim" in _links(r.text) and "/rovers/opportunity" in _links(r.text)
    assert "/rovers/spirit" not in _links(r.text)  # nothing processed for spirit


def test_rover_page_lists_sols_with_status_counts(client):
    html = client.get("/rovers/sim").text
    sol1 = re.search(r'<tr data-sol="1" data-status="(\w+)">(.*?)</tr>', html, re.S)
    assert sol1.group(1) == "failed"  # one stack failed, one done
    assert re.search(r'class="n-done">1<', sol1.group(2))
    assert re.search(r'class="n-failed">1<', sol1.group(2))
    assert re.search(r'<tr data-sol="2" data-status="running">', html)
    assert "/rovers/sim/sols/1" in _links(html) and "/rovers/sim/sols/2" in _links(html)
    opp = client.get("/rovers/opportunity").text
    assert re.search(r'<tr data-sol="1234" data-status="stale">', opp)


def test_sol_page_shows_stacks_with_thumbnail_count_and_status(client, store):
    html = client.get("/rovers/sim/sols/1").text
    done = re.search(
        r'<li class="card" data-stack="sim-0001-a" data-status="done">(.*?)</li>', html, re.S
    )
    failed = re.search(
        r'<li class="card" data-stack="sim-0001-b" data-status="failed">(.*?)</li>', html, re.S
    )
    assert done and failed
    thumb = re.search(r'<img class="thumb" src="([^"]+)"', done.group(1)).group(1)
    assert thumb.startswith("/previews/sim/1/sim-0001-a/thumbnail.png?v=")
    assert client.get(thumb).content[:8] == b"\x89PNG\r\n\x1a\n"
    assert "5 images" in done.group(1)
    assert "no merge yet" in failed.group(1) and "register:" in failed.group(1)
    # The error is shown as text, not markup.
    assert "&lt;b&gt;no overlap&lt;/b&gt;" in failed.group(1) and "<b>no overlap" not in html


def test_stack_page_has_the_four_views_and_the_maps(client, store):
    html = client.get(DONE).text
    index = read_previews(store.first("done").paths(store.root))
    for view in ("original", "registered", "parallax"):
        src = re.search(rf'<img class="frame" id="img-{view}" src="([^"]+)"', html).group(1)
        assert (
            src
            == f"/previews/sim/1/sim-0001-a/{view}_0.png?v={index.files[f'{view}_0'].sha256[:16]}"
        )
    for name in ("merged", "parallax_magnitude", "depth_index", "depth_mm", "shadow_mask"):
        assert re.search(rf'id="img-{name}" src="/previews/sim/1/sim-0001-a/{name}.png\?v=', html)
    assert len(re.findall(r'class="frame-icon[^"]*" data-frame="\d"', html)) == 5
    viewer = json.loads(
        re.search(
            r'<script type="application/json" id="viewer-data">(.*?)</script>', html, re.S
        ).group(1)
    )
    assert viewer["n"] == 5 and viewer["reference"] == 0
    assert sorted(viewer["frames"]) == ["original", "parallax", "registered"]
    assert [u.split("?")[0].rsplit("/", 1)[1] for u in viewer["frames"]["registered"]] == [
        f"registered_{i}.png" for i in range(5)
    ]
    assert "(reference)" in viewer["labels"][0]
    # The stretch is stated on the page.
    frames = index.stretch["frames"]
    assert f"{frames['low']:.1f}" in html and f"{frames['high']:.1f}" in html


def test_every_map_has_a_colour_bar_with_its_values_and_units(client, store):
    html = client.get(DONE).text
    stretch = read_previews(store.first("done").paths(store.root)).stretch

    def bar(name):
        block = re.search(rf'<div class="colorbar" data-map="{name}".*?</div>', html, re.S)
        ticks = re.findall(r'<span class="tick">([^<]*)</span>', block.group(0))
        units = re.search(r'<span class="units">([^<]*)</span>', block.group(0))
        return ticks, units.group(1) if units else ""

    ticks, units = bar("parallax_magnitude")
    assert units == "px" and len(ticks) == 5
    low, high = stretch["parallax_magnitude"]["low"], stretch["parallax_magnitude"]["high"]
    assert float(ticks[0]) == pytest.approx(low, abs=0.01)
    assert float(ticks[-1]) == pytest.approx(high, abs=0.01)
    assert bar("depth_index") == (["0", "1", "2", "3", "4"], "image index")
    ticks, units = bar("depth_mm")
    assert units == "mm" and float(ticks[-1]) == pytest.approx(stretch["depth_mm"]["high"],
                                                               abs=0.01)
    assert bar("shadow_mask") == (["lit", "shadow"], "")


def test_optional_maps_are_left_out_when_absent(client):
    html = client.get("/rovers/opportunity/sols/1234/stacks/opp-1234-a").text
    assert 'id="img-parallax_magnitude"' in html and 'id="img-depth_index"' in html
    assert 'id="img-shadow_mask"' not in html and 'id="img-depth_mm"' not in html


def test_every_product_has_a_tiff_and_a_provenance_link(client, store):
    paths = store.first("done").paths(store.root)
    manifest = read_manifest(paths)
    html = client.get(DONE).text
    downloads = [h for h in _links(html) if h.startswith("/files/")]
    expected = {f"/files/{p}" for p in manifest.products} | {
        f"/files/{paths.relative(paths.manifest)}"
    }
    assert set(downloads) == expected
    assert {"/files/sim/sol0001/sim-0001-a/merge/merged.tif",
            "/files/sim/sol0001/sim-0001-a/registered/registered_4.tif",
            "/files/sim/sol0001/sim-0001-a/parallax/deparallaxed_0.tif",
            "/files/sim/sol0001/sim-0001-a/parallax/parallax_magnitude.tif",
            "/files/sim/sol0001/sim-0001-a/merge/depth_index.tif",
            "/files/sim/sol0001/sim-0001-a/merge/depth_mm.tif"} <= set(downloads)  # fmt: skip
    for path, entry in manifest.products.items():
        r = client.get(f"/files/{path}")
        assert r.status_code == 200
        assert hashlib.sha256(r.content).hexdigest() == entry.product.sha256
        assert "attachment" in r.headers["content-disposition"]
    assert (
        client.get("/files/sim/sol0001/sim-0001-a/merge/merged.tif").headers["content-type"]
        == "image/tiff"
    )

    provenance_links = [h for h in _links(html) if "provenance.json?product=" in h]
    assert len(provenance_links) == len(manifest.products)
    one = client.get(provenance_links[0].replace("&amp;", "&")).json()
    assert set(one) == {"product", "provenance", "history"}
    assert one["provenance"]["algorithm_version"] == "fixture-1"
    everything = client.get(f"{DONE}/provenance.json").json()
    assert set(everything["products"]) == set(manifest.products)


def test_failed_stack_shows_the_step_and_the_error(client):
    html = client.get("/rovers/sim/sols/1/stacks/sim-0001-b").text
    failure = re.search(
        r'<div class="alert status-failed" id="failure".*?</div>', html, re.S
    ).group(0)
    assert '<span class="failed-step">register</span>' in failure
    assert FAILED_ERROR.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;") in failure
    assert 'id="viewer"' not in html and "No previews yet" in html


def test_processing_and_stale_stacks_say_so(client):
    running = client.get("/rovers/sim/sols/2/stacks/sim-0002-a").text
    assert re.search(r'id="status-note">processing: step register is running<', running)
    assert "still being processed" in running
    stale = client.get("/rovers/opportunity/sols/1234/stacks/opp-1234-b").text
    assert re.search(r'id="status-note">stale: merge made by an older algorithm version', stale)


def test_a_step_running_for_hours_is_shown_stalled_with_what_to_do(store):
    """A run killed mid-step leaves the step `running` in the catalog: after half an hour
    the page stops saying "processing" and says how to finish the stack."""
    from browser.app import STALLED_AFTER, status_note

    with Catalog(store.root) as catalog:
        stack = catalog.stack("sim-0002-a")
    started = stack.steps["register"].updated_at
    assert status_note(stack, now=started + STALLED_AFTER / 2) == (
        "processing: step register is running")
    note = status_note(stack, now=started + 4 * STALLED_AFTER)
    assert note.startswith(f"stalled: step register started {started:%Y-%m-%d %H:%M} UTC")
    assert "mitk reprocess sim-0002-a" in note


@pytest.mark.parametrize(
    "url",
    [
        "/rovers/curiosity",
        "/rovers/spirit",  # a valid rover with nothing processed
        "/rovers/sim/sols/99",
        "/rovers/sim/sols/abc",
        "/rovers/sim/sols/-1",
        "/rovers/sim/sols/1e3",
        "/rovers/spirit/sols/1",
        "/rovers/sim/sols/1/stacks/nope",
        "/rovers/sim/sols/2/stacks/sim-0001-a",  # exists, but in sol 1
        "/rovers/opportunity/sols/1/stacks/sim-0001-a",  # exists, but for sim
        "/rovers/sim/sols/1/stacks/%2e%2e",
        "/previews/sim/1/sim-0001-a/nope.png",
        "/previews/sim/1/sim-0001-b/merged.png",  # failed: no previews
        "/previews/sim/2/sim-0001-a/merged.png",
        f"{DONE}/provenance.json?product=sim/sol0001/sim-0001-a/nope.tif",
        "/rovers/sim/sols/1/stacks/sim-0001-b/provenance.json",  # no manifest yet
        "/docs",  # no Swagger page (it would load assets from a CDN)
        "/openapi.json",
    ],
)
def test_unknown_things_are_404(client, url):
    assert client.get(url).status_code == 404


def test_browsers_get_an_html_404_page(client):
    r = client.get("/rovers/sim/sols/99", headers={"Accept": "text/html"})
    assert r.status_code == 404 and "<h1>Not found</h1>" in r.text and "unknown sol 99" in r.text


# -- previews: caching -------------------------------------------------------------------
def test_previews_have_etags_and_answer_304(client, store):
    entry = read_previews(store.first("done").paths(store.root)).files["registered_2"]
    url = "/previews/sim/1/sim-0001-a/registered_2.png"

    r = client.get(url, params={"v": entry.sha256[:16]})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.headers["etag"] == f'"{entry.sha256}"'
    assert hashlib.sha256(r.content).hexdigest() == entry.sha256
    assert r.headers["cache-control"] == "public, max-age=31536000, immutable"
    assert client.get(url).headers["cache-control"] == "no-cache"  # unversioned: revalidate
    assert client.get(url, params={"v": "0" * 16}).headers["cache-control"] == "no-cache"

    again = client.get(url, headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200


# -- safety ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def outside_secret(store, tmp_path_factory):
    """A file outside the store and a symlink inside the store pointing at it."""
    secret = tmp_path_factory.mktemp("outside") / "secret.txt"
    secret.write_text("not for the browser")
    raw = store.first("done").paths(store.root).raw
    (raw / "escape.txt").symlink_to(secret)
    (raw / "escape_dir").symlink_to(secret.parent, target_is_directory=True)
    return secret


@pytest.mark.parametrize(
    "url",
    [
        "/files/..%2f..%2fetc%2fpasswd",
        "/files/sim/..%2f..%2f..%2fetc%2fpasswd",
        "/files/sim/sol0001/sim-0001-a/..%2f..%2f..%2fcatalog.sqlite",
        "/files/%2e%2e/%2e%2e/etc/passwd",
        "/files/sim/sol0001/sim-0001-a/%2e%2e/sim-0001-a/manifest.json",
        "/files//etc/passwd",
        "/files/%2fetc%2fpasswd",
        "/files/..%5c..%5cetc%5cpasswd",
        "/files/sim/sol0001/sim-0001-a/raw/escape.txt",  # symlink out of the store
        "/files/sim/sol0001/sim-0001-a/raw/escape_dir/secret.txt",
        "/files/catalog.sqlite",  # in the store, but not a product
        "/files/sim/sol0001/sim-0001-a/.manifest.lock",
        "/files/sim/sol0001/sim-0001-a/merge",  # a folder
        "/files/sim/sol0001/sim-0001-a/merge/merged.tif%00.png",
        "/files/curiosity/sol0001/x/y.tif",
        "/previews/sim/1/sim-0001-a/..%2f..%2f..%2fcatalog.sqlite.png",
    ],
)
def test_traversal_and_escapes_are_refused(client, outside_secret, url):
    r = client.get(url)
    assert r.status_code == 404
    assert b"not for the browser" not in r.content and b"SQLite" not in r.content


def test_resolve_store_file_accepts_only_stack_files(store, outside_secret):
    root = store.root.resolve()
    good = "sim/sol0001/sim-0001-a/merge/merged.tif"
    assert resolve_store_file(root, good) == root / good
    stack = "sim/sol0001/sim-0001-a"
    for bad in ("../x", "/etc/passwd", f"{stack}/../sim-0001-a/manifest.json",
                f"{stack}/raw/escape.txt", "catalog.sqlite", "sim/sol1/s/x.tif",
                stack.replace("/", "\\") + "\\manifest.json", f"{stack}//merge/merged.tif",
                "", f"{stack}/merge/merged.tif\x00", f"{stack}/.manifest.lock"):  # fmt: skip
        assert resolve_store_file(root, bad) is None, bad


def test_the_browser_is_read_only(client, store):
    def snapshot():
        return {
            p: p.read_bytes()
            for p in sorted(store.root.rglob("*"))
            if p.is_file() and not p.name.startswith("catalog.sqlite")
        }

    before = snapshot()
    for method in ("post", "put", "delete", "patch"):
        for url in ("/", DONE, "/files/sim/sol0001/sim-0001-a/merge/merged.tif",
                    "/previews/sim/1/sim-0001-a/merged.png"):  # fmt: skip
            assert getattr(client, method)(url).status_code == 405
    for url in ("/", "/rovers/sim", "/rovers/sim/sols/1", DONE, f"{DONE}/provenance.json"):
        client.get(url)
    assert snapshot() == before


def test_pages_are_self_contained_and_locked_down(client):
    for url in ("/", "/rovers/sim", "/rovers/sim/sols/1", DONE):
        r = client.get(url)
        assert "default-src 'self'" in r.headers["content-security-policy"]
        assert r.headers["x-content-type-options"] == "nosniff"
        # No CDN: every script, stylesheet and image comes from this server.
        assert not re.search(r'(src|href)="(https?:)?//', r.text)
    assert client.get("/static/stack.js").status_code == 200
    assert client.get("/static/browser.css").status_code == 200


# -- construction and the command --------------------------------------------------------
def test_create_app_needs_an_existing_store_and_catalog(tmp_path, monkeypatch):
    monkeypatch.delenv(CATALOG_URL_ENV, raising=False)
    with pytest.raises(BadInputError, match="store folder not found"):
        create_app(tmp_path / "missing")
    with pytest.raises(BadInputError, match="no catalog"):
        create_app(tmp_path)
    assert not (tmp_path / "catalog.sqlite").exists()


def test_empty_store_says_nothing_was_processed(tmp_path):
    from store.catalog import Catalog

    Catalog(tmp_path).close()
    with TestClient(create_app(tmp_path)) as c:
        assert "No sols have been processed" in c.get("/").text


def _browse_parser():
    from flows.commands import browse

    parser = argparse.ArgumentParser(prog="mitk")
    browse.register(parser.add_subparsers(dest="command"))
    return parser


def test_browse_command_binds_localhost_by_default(store, monkeypatch):
    import uvicorn

    served = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.update(app=app, **kw))
    args = _browse_parser().parse_args(["browse", "--store", str(store.root)])
    assert (args.host, args.port) == ("127.0.0.1", 8000)

    assert args.func(args) == 0

    assert (served["host"], served["port"]) == ("127.0.0.1", 8000)
    assert Path(served["app"].state.store_root) == store.root.resolve()
    args = _browse_parser().parse_args(["browse", "--store", str(store.root), "--port", "8123"])
    args.func(args)
    assert served["port"] == 8123


def test_browse_command_rejects_a_missing_store(tmp_path):
    args = _browse_parser().parse_args(["browse", "--store", str(tmp_path / "nope")])
    with pytest.raises(BadInputError, match="store folder not found"):
        args.func(args)


def test_browse_is_a_mitk_command():
    from flows import cli

    assert "browse" in cli.COMMANDS


def test_stack_paths_of_fixture_match_the_urls(store):
    # The URL scheme mirrors the store layout: rover, sol number, stack id.
    s = store.first("done")
    assert s.paths(store.root) == StackPaths(store.root, "sim", 1, "sim-0001-a")


def test_images_left_out_of_the_products_are_listed_with_their_reasons(client, store):
    stack = next(s for s in store.stacks if s.stack_id == "opp-1234-a")
    registered = stack.paths(store.root).registered
    registered.mkdir(parents=True, exist_ok=True)
    reason = "confidence 0.12 below 0.5 (ncc 0.21, start margin 0.01, inliers 40%)"
    document = {
        "reference": 0,
        "images": [
            {"path": "a.img", "confidence": 1.0, "trusted": True, "flags": []},
            {"path": "b.img", "confidence": 0.12, "trusted": False, "flags": [reason]},
            {"path": "c.img", "confidence": 0.97, "trusted": True, "flags": []},
        ],
    }
    (registered / "registration.json").write_text(json.dumps(document))
    html = client.get("/rovers/opportunity/sols/1234/stacks/opp-1234-a").text
    block = re.search(r'<div class="alert[^"]*" id="flagged-images".*?</div>', html, re.S)
    assert block is not None
    items = re.findall(r'<li class="flagged-image" data-index="(\d+)">(.*?)</li>', block.group(0))
    assert [i for i, _ in items] == ["1"]
    assert "b.img" in items[0][1] and "0.12" in items[0][1] and "ncc 0.21" in items[0][1]
    # a stack whose images were all used shows no such block
    assert 'id="flagged-images"' not in client.get(DONE).text


def test_images_merged_with_a_caution_are_listed_with_it(client, store):
    stack = next(s for s in store.stacks if s.stack_id == "opp-1234-a")
    registered = stack.paths(store.root).registered
    registered.mkdir(parents=True, exist_ok=True)
    seam = ("the corrected shadow boundary still shows: its profile residual is 12.3x the "
            "texture's own (band matte; caution above 10x)")
    document = {
        "reference": 0,
        "images": [
            {"path": "a.img", "confidence": 1.0, "trusted": True, "flags": []},
            {"path": "b.img", "confidence": 0.93, "trusted": True, "flags": [],
             "shadow_caution": seam},
            {"path": "c.img", "confidence": 0.12, "trusted": False, "flags": ["doubtful"]},
        ],
    }
    (registered / "registration.json").write_text(json.dumps(document))
    html = client.get("/rovers/opportunity/sols/1234/stacks/opp-1234-a").text
    block = re.search(r'<div class="alert[^"]*" id="cautioned-images".*?</div>', html, re.S)
    assert block is not None
    items = re.findall(r'<li class="cautioned-image" data-index="(\d+)">(.*?)</li>',
                       block.group(0))
    assert [i for i, _ in items] == ["1"]
    assert "b.img" in items[0][1] and "12.3x" in items[0][1]
    assert 'id="cautioned-images"' not in client.get(DONE).text


# -- late images, held images, quarantine --------------------------------------------------
@pytest.mark.slow
def test_a_grown_stack_lists_its_versions_and_a_sol_its_held_images(tmp_path):
    from store.layout import held_dir
    from store.versions import supersede_current_version

    store = build_fixture_store(tmp_path / "store")
    paths = StackPaths(store.root, "sim", 1, "sim-0001-a")
    record = supersede_current_version(paths, members=["a.IMG", "b.IMG"],
                                       new_members=["a.IMG", "b.IMG", "c.IMG"],
                                       reason="1 late image(s) joined")
    assert record.version == 1 and (paths.versions / "v1" / "manifest.json").is_file()
    assert not paths.manifest.exists()  # the new version's products are made afresh
    held = held_dir(store.root, "sim", 1)
    held.mkdir()
    (held / "1M000000001EFF0000P2999M2M1.IMG").write_bytes(b"x")
    with TestClient(create_app(store.root)) as c:
        html = c.get(DONE).text
        versions = re.search(r'<p class="meta" id="versions">.*?</p>', html, re.S).group(0)
        assert re.search(r"<strong>v2, \d+ images</strong> \(current\)", versions)
        link = re.search(r'data-version="1" href="([^"]+)"[^>]*>v1, 2 images<', versions)
        assert c.get(link.group(1)).status_code == 200  # v1's manifest is served
        sol = c.get("/rovers/sim/sols/1").text
        assert re.search(r'id="held-images">1 image\(s\) held.*1M000000001EFF0000P2999M2M1', sol)


@pytest.mark.slow
def test_quarantined_files_have_a_page_linked_from_the_sols(tmp_path):
    store = build_fixture_store(tmp_path / "store")
    with TestClient(create_app(store.root)) as c:
        assert "quarantine-link" not in c.get("/rovers/sim/sols/1").text
        assert "Nothing has been quarantined" in c.get("/quarantine").text
    folder = store.root / "quarantine"
    folder.mkdir()
    (folder / "0123456789ab-bad.IMG").write_bytes(b"\x00" * 10)
    note = {"source": "/inbox/bad.IMG", "reason": "label corrupt: binary byte 0x82 at offset 601",
            "sha256": "0123456789ab" + "0" * 52, "copy": "quarantine/0123456789ab-bad.IMG"}
    (folder / "0123456789ab-bad.IMG.json").write_text(json.dumps(note))
    with TestClient(create_app(store.root)) as c:
        sol = c.get("/rovers/sim/sols/1").text
        assert re.search(r'<a id="quarantine-link" href="/quarantine">1 file\(s\) quarantined', sol)
        page = c.get("/quarantine").text
        row = re.search(r'<tr class="quarantined">.*?</tr>', page, re.S).group(0)
        assert "/inbox/bad.IMG" in row and "label corrupt: binary byte 0x82" in row
        copy = re.search(r'href="([^"]+)">download', row).group(1)
        assert c.get(copy).content == b"\x00" * 10

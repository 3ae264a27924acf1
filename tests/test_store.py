"""The product store: layout, atomic content-checked writes, manifests and previews."""

from __future__ import annotations

import json
import os
import stat

import cv2
import numpy as np
import pytest
import tifffile

from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from schemas.provenance import InputRef, ProductRef, Provenance
from store.atomic import (
    ProductConflictError,
    sha256_bytes,
    write_bytes_atomic,
    write_json_atomic,
    write_png_atomic,
    write_tiff_atomic,
)
from store.catalog import Catalog
from store.layout import StackPaths, parse_sol_dirname, sol_dirname
from store.manifest import read_manifest, store_product
from store.previews import apply_stretch, make_preview, publish_previews, read_previews


def _prov(version: str = "1", **params) -> Provenance:
    return Provenance(
        inputs=[InputRef(path="raw/a.img", sha256="0" * 64)],
        parameters=params,
        algorithm_version=version,
    )


# -- layout ------------------------------------------------------------------------------
def test_stack_paths_follow_the_design_layout(tmp_path):
    p = StackPaths(tmp_path, "opportunity", 42, "1M1895_stack-a")
    base = tmp_path / "opportunity" / "sol0042" / "1M1895_stack-a"
    assert p.dir == base
    assert p.manifest == base / "manifest.json"
    for name in ("raw", "registered", "parallax", "merge", "shadow", "stereo", "previews"):
        assert getattr(p, name) == base / name
    assert (
        p.relative(base / "merge" / "merged.tif")
        == "opportunity/sol0042/1M1895_stack-a/merge/merged.tif"
    )


@pytest.mark.parametrize(
    "rover, sol, stack_id",
    [
        ("curiosity", 1, "s"),  # not a MER rover
        ("Spirit", 1, "s"),  # names are lower case
        ("sim", -1, "s"),
        ("sim", 1.5, "s"),
        ("sim", True, "s"),
        ("sim", 1, ".."),
        ("sim", 1, "../escape"),
        ("sim", 1, "a/b"),
        ("sim", 1, "/abs"),
        ("sim", 1, ".hidden"),
        ("sim", 1, "-rf"),
        ("sim", 1, "a..b"),
        ("sim", 1, ""),
        ("sim", 1, "x" * 129),
        ("sim", 1, "caf\u00e9"),
    ],
)
def test_stack_paths_refuse_unsafe_components(tmp_path, rover, sol, stack_id):
    with pytest.raises(BadInputError):
        StackPaths(tmp_path, rover, sol, stack_id)


def test_sol_dirnames_round_trip():
    assert sol_dirname(7) == "sol0007"
    assert sol_dirname(12345) == "sol12345"
    assert parse_sol_dirname("sol0007") == 7
    assert parse_sol_dirname("sol7") is None
    assert parse_sol_dirname("catalog.sqlite") is None


def test_relative_refuses_paths_outside_the_store(tmp_path):
    p = StackPaths(tmp_path / "store", "sim", 1, "s")
    with pytest.raises(BadInputError, match="not inside the store"):
        p.relative(tmp_path / "elsewhere.tif")


# -- atomic writes -----------------------------------------------------------------------
def test_write_bytes_creates_then_leaves_identical_content_untouched(tmp_path):
    target = tmp_path / "sub" / "a.bin"
    first = write_bytes_atomic(target, b"hello")
    assert first.status == "written" and target.read_bytes() == b"hello"
    assert first.sha256 == sha256_bytes(b"hello") == sha256_file(target)
    os.utime(target, (1_000_000, 1_000_000))  # a known old mtime to prove no rewrite

    again = write_bytes_atomic(target, b"hello")

    assert again.status == "unchanged"
    assert target.stat().st_mtime == 1_000_000
    assert [p.name for p in target.parent.iterdir()] == ["a.bin"]  # no temp files left


def test_different_content_needs_a_provenance_record(tmp_path):
    target = tmp_path / "a.bin"
    write_bytes_atomic(target, b"old")
    with pytest.raises(ProductConflictError, match="provenance"):
        write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"old"

    result = write_bytes_atomic(target, b"new", provenance=_prov("2"))

    assert result.status == "replaced" and target.read_bytes() == b"new"


def test_bookkeeping_files_may_be_replaced_without_provenance(tmp_path):
    write_json_atomic(tmp_path / "m.json", {"a": 1})
    result = write_json_atomic(tmp_path / "m.json", {"a": 2}, allow_replace=True)
    assert result.status == "replaced"
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": 2}


def test_json_is_canonical_so_equal_records_hash_equal(tmp_path):
    a = write_json_atomic(tmp_path / "a.json", {"b": 1, "a": np.float32(0.5)})
    b = write_json_atomic(tmp_path / "b.json", {"a": 0.5, "b": 1})
    assert a.sha256 == b.sha256


def test_tiff_keeps_dtype_and_values_and_is_deterministic(tmp_path):
    dn = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) % 4096).astype(np.uint16)
    parallax = np.full((48, 64), np.nan, np.float32)
    parallax[10:20, 5:9] = 1.25
    write_tiff_atomic(tmp_path / "dn.tif", dn)
    write_tiff_atomic(tmp_path / "px.tif", parallax)

    back = tifffile.imread(tmp_path / "dn.tif")
    assert back.dtype == np.uint16 and np.array_equal(back, dn)
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "px.tif"), parallax)
    assert write_tiff_atomic(tmp_path / "dn.tif", dn.copy()).status == "unchanged"
    with pytest.raises(TypeError):
        write_tiff_atomic(tmp_path / "f64.tif", dn.astype(np.float64))


def test_png_round_trips_8_bit(tmp_path):
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)
    write_png_atomic(tmp_path / "p.png", img)
    assert np.array_equal(cv2.imread(str(tmp_path / "p.png"), cv2.IMREAD_UNCHANGED), img)


# -- manifest ----------------------------------------------------------------------------
def test_store_product_records_file_manifest_and_catalog(tmp_path):
    paths = StackPaths(tmp_path, "sim", 3, "stackA")
    catalog = Catalog(tmp_path)
    catalog.upsert_stack("stackA", rover="sim", sol=3, n_images=1, members=["a.img"])
    merged = np.full((20, 30), 1234.5, np.float32)

    product, result = store_product(
        paths,
        "merge/merged.tif",
        merged,
        kind="merged",
        provenance=_prov(),
        units="DN",
        step="merge",
        catalog=catalog,
    )

    assert result.status == "written"
    assert product == ProductRef(
        path="sim/sol0003/stackA/merge/merged.tif",
        sha256=sha256_file(paths.merge / "merged.tif"),
        kind="merged",
        shape=(20, 30),
        dtype="float32",
        units="DN",
    )
    entry = read_manifest(paths).products[product.path]
    assert entry.product == product and entry.provenance.algorithm_version == "1"
    [row] = catalog.products("stackA")
    assert (row.path, row.sha256, row.step) == (product.path, product.sha256, "merge")
    assert row.provenance.inputs[0].path == "raw/a.img"


def test_rewriting_a_product_keeps_history_and_refuses_reused_provenance(tmp_path):
    paths = StackPaths(tmp_path, "sim", 3, "stackA")
    v1 = _prov("1")
    store_product(
        paths, "merge/merged.tif", np.zeros((4, 4), np.uint16), kind="merged", provenance=v1
    )
    manifest_mtime = paths.manifest.stat().st_mtime_ns

    # The same content again: nothing is rewritten, not even the manifest.
    _, same = store_product(
        paths, "merge/merged.tif", np.zeros((4, 4), np.uint16), kind="merged", provenance=v1
    )
    assert same.status == "unchanged" and paths.manifest.stat().st_mtime_ns == manifest_mtime

    # Other content under the old record is refused; the old file survives.
    with pytest.raises(ProductConflictError):
        store_product(
            paths, "merge/merged.tif", np.ones((4, 4), np.uint16), kind="merged", provenance=v1
        )
    assert tifffile.imread(paths.merge / "merged.tif").max() == 0

    # A new record replaces it and the old version stays in the manifest's history.
    _, replaced = store_product(
        paths, "merge/merged.tif", np.ones((4, 4), np.uint16), kind="merged", provenance=_prov("2")
    )
    assert replaced.status == "replaced"
    entry = read_manifest(paths).products["sim/sol0003/stackA/merge/merged.tif"]
    assert entry.provenance.algorithm_version == "2"
    assert [h["provenance"]["algorithm_version"] for h in entry.history] == ["1"]


def test_store_product_refuses_paths_leaving_the_stack(tmp_path):
    paths = StackPaths(tmp_path, "sim", 3, "stackA")
    for bad in ("../other/x.tif", "/etc/x.tif", "merge/../../x.tif"):
        with pytest.raises(ValueError):
            store_product(paths, bad, b"x", kind="raw", provenance=_prov())


def test_provenance_input_hash_ignores_time_and_host():
    a, b = _prov("1", sigma=2.0), _prov("1", sigma=2.0)
    b = b.model_copy(update={"host": "elsewhere"})
    assert a.input_hash() == b.input_hash()
    assert a.input_hash() != _prov("2", sigma=2.0).input_hash()
    assert a.input_hash() != _prov("1", sigma=3.0).input_hash()


# -- previews ----------------------------------------------------------------------------
def test_make_preview_is_a_percentile_stretch_with_nan_black():
    img = np.linspace(0, 1000, 10_000, dtype=np.float32).reshape(100, 100)
    img[0, 0] = np.nan
    preview, stretch = make_preview(img, 1, 99)

    assert preview.dtype == np.uint8 and preview[0, 0] == 0
    assert stretch["method"] == "percentile" and stretch["nan_value"] == 0
    assert stretch["low"] == pytest.approx(10, abs=0.2)
    assert stretch["high"] == pytest.approx(990, abs=0.2)
    # About 1 % of the pixels clip at each end; the middle maps linearly.
    assert np.mean(preview[np.isfinite(img)] == 255) == pytest.approx(0.01, abs=0.003)
    assert preview[50, 0] == round(
        255 * (img[50, 0] - stretch["low"]) / (stretch["high"] - stretch["low"])
    )


def test_flat_or_empty_images_do_not_divide_by_zero():
    flat, stretch = make_preview(np.full((8, 8), 7.0))
    assert stretch["high"] > stretch["low"] and flat.max() == 0
    empty, _ = make_preview(np.full((8, 8), np.nan))
    assert empty.max() == 0


def _frames(n=3, shape=(40, 50)):
    rng = np.random.default_rng(0)
    registered = [rng.normal(1000 + 500 * i, 20, shape).astype(np.float32) for i in range(n)]
    originals = [np.roll(r, i, axis=1) for i, r in enumerate(registered)]
    deparallaxed = [r + 1 for r in registered]
    return originals, registered, deparallaxed


def test_publish_previews_writes_every_file_with_one_common_stretch(tmp_path):
    paths = StackPaths(tmp_path, "sim", 1, "s1")
    originals, registered, deparallaxed = _frames()
    merged = np.mean(registered, axis=0)
    depth_index = np.tile(np.arange(50) % 3, (40, 1)).astype(np.uint8)

    index = publish_previews(
        paths,
        originals,
        registered,
        deparallaxed,
        merged,
        parallax_magnitude=np.full((40, 50), 0.5, np.float32),
        depth_index=depth_index,
        shadow_mask=np.eye(40, 50, dtype=np.uint8),
    )

    expected = {f"{kind}_{i}" for kind in ("original", "registered", "parallax") for i in range(3)}
    expected |= {"merged", "thumbnail", "parallax_magnitude", "depth_index", "shadow_mask"}
    assert set(index.files) == expected
    assert "depth_mm" not in index.files and "depth_mm" not in index.stretch
    on_disk = json.loads((paths.previews / "previews.json").read_text())
    assert on_disk["n_images"] == 3 and set(on_disk["files"]) == expected
    assert read_previews(paths) == index
    for name, entry in index.files.items():
        assert entry.path == f"sim/sol0001/s1/previews/{name}.png"
        assert sha256_file(tmp_path / entry.path) == entry.sha256

    # Frames share the merge's stretch: frame i's preview is apply_stretch of frame i.
    frames = index.stretch["frames"]
    assert frames["source"] == "merged"
    for i in range(3):
        png = cv2.imread(str(paths.previews / f"registered_{i}.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(png, apply_stretch(registered[i], frames))
    means = [cv2.imread(str(paths.previews / f"registered_{i}.png"), 0).mean() for i in range(3)]
    assert means[0] < means[1] < means[2]  # brighter data stays brighter

    depth = cv2.imread(str(paths.previews / "depth_index.png"), 0)
    assert set(np.unique(depth)) == {0, 128, 255}  # index 0, 1, 2 of 3 images
    mask = cv2.imread(str(paths.previews / "shadow_mask.png"), 0)
    assert set(np.unique(mask)) == {0, 255}


def test_publish_previews_is_idempotent_and_checks_frame_counts(tmp_path):
    paths = StackPaths(tmp_path, "sim", 1, "s1")
    originals, registered, deparallaxed = _frames(n=2)
    args = (
        originals,
        registered,
        deparallaxed,
        registered[0],
        registered[0] * 0,
        registered[0] * 0,
    )
    publish_previews(paths, *args)
    mtimes = {p.name: p.stat().st_mtime_ns for p in paths.previews.iterdir()}
    publish_previews(paths, *args)
    assert {p.name: p.stat().st_mtime_ns for p in paths.previews.iterdir()} == mtimes

    with pytest.raises(BadInputError, match="frames"):
        publish_previews(paths, originals[:1], registered, deparallaxed, *args[3:])


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_products_get_the_mode_the_process_umask_gives(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        result = write_bytes_atomic(tmp_path / "a" / "product.bin", b"data")
        replaced = write_bytes_atomic(result.path, b"other", allow_replace=True)
    finally:
        os.umask(previous)
    assert stat.S_IMODE(result.path.stat().st_mode) == mode
    assert replaced.status == "replaced" and stat.S_IMODE(replaced.path.stat().st_mode) == mode
    assert not list((tmp_path / "a").glob(".*.tmp"))

"""Products at mission scale: a stack's folder at most 3x its raw images, with nothing lost.

A small simulated downlink (2 stacks of 5 256x256 frames, one with a cast shadow) goes through
every step twice, into two stores. Checked against what is computed directly in memory from
the same inputs: the stored maps (within their stated precision of the float32 estimate), the
merge, the on-demand registered and de-parallaxed images (``mitk export``), the browser's
previews, and byte-identical products across the two runs.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tifffile
from fastapi.testclient import TestClient

from browser.app import create_app
from flows.cli import main
from flows.downlink import store_settings
from mitk_ops.imageio import (
    MAP_PRECISION_PX,
    decode_correspondence_map,
    encode_correspondence_map,
    encode_tiff,
    read_correspondence_map,
    snap_correspondence_map,
    to_uint16_dn,
)
from mitk_ops.parallax import estimate_stack_parallax
from mitk_ops.process import (
    homography_maps,
    merge_trusted,
    parallax_of_trusted,
    registered_images,
    weights_in_reference,
)
from mitk_ops.pyramid import homography_grid
from mitk_ops.simulate_downlink import write_demo_downlink
from store.layout import StackPaths, stored_bytes
from store.manifest import read_manifest
from store.previews import apply_stretch, read_previews
from tasks.ingest import ingest_stack, scan_inbox
from tasks.merge import merge_stack
from tasks.parallax import estimate_parallax
from tasks.publish import publish_stack
from tasks.register import register_images, registrations_of
from tasks.shadow import detect_shadows, shadow_weights, stack_images

N_IMAGES = 5


def _run(inbox, store, stack_ids=None):
    out = []
    for job in scan_inbox.fn(str(inbox)).jobs:
        if stack_ids is not None and job.stack_id not in stack_ids:
            continue
        ingested = ingest_stack.fn(job, store)
        shadow = detect_shadows.fn(ingested, store)
        registration = register_images.fn(ingested, shadow, store)
        parallax = estimate_parallax.fn(ingested, shadow, registration, store)
        merge = merge_stack.fn(ingested, shadow, registration, parallax, store)
        publish_stack.fn(ingested, shadow, registration, parallax, merge, store)
        out.append(dict(ingested=ingested, shadow=shadow, registration=registration,
                        parallax=parallax, merge=merge,
                        paths=StackPaths(store.root_path, job.rover, job.sol, job.stack_id)))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The downlink processed (store a) and its shadowed stack again (store b), and per stack
    what memory computes."""
    root = tmp_path_factory.mktemp("storesize")
    demo = write_demo_downlink(root / "inbox", n_rovers=1, n_sols=1, n_stacks=2,
                               n_images=N_IMAGES, binning=4, shadow_stacks=1, seed=33)
    store_a, store_b = store_settings(root / "a"), store_settings(root / "b")
    first = _run(demo.folder, store_a)
    shadowed = [stack["ingested"].stack_id for stack in first if stack["shadow"].any_shadow]
    assert len(shadowed) == 1
    second = _run(demo.folder, store_b, stack_ids=shadowed)
    for stack in first:
        # the direct, in-memory computation the stored products must match
        ingested, shadow, registration = stack["ingested"], stack["shadow"], stack["registration"]
        images = stack_images(ingested, shadow, store_a)
        registrations = registrations_of(registration)
        ref = ingested.reference_index
        weights = shadow_weights(shadow, store_a, len(images))
        stack["images"], stack["registrations"] = images, registrations
        stack["results"] = parallax_of_trusted(images, registrations, ref, registration.used,
                                               weights_ref=weights[ref])
        stack["weights"] = weights
    return {"a": first, "b": second, "store_a": store_a, "store_b": store_b}


def test_a_stack_folder_is_at_most_three_times_its_raw_images(runs):
    for stack in runs["a"]:
        paths = stack["paths"]
        raw, total = stored_bytes(paths.raw), stored_bytes(paths.dir)
        ratio = total / raw
        print(f"{paths.stack_id}: {total / 1e6:.2f} MB, raw {raw / 1e6:.2f} MB, {ratio:.2f}x")
        assert ratio <= 3.0, f"{paths.stack_id}: store {ratio:.2f}x its raw images"
        # the derived images are not stored; the maps are compact TIFFs, no float32 .npy
        assert not list(paths.registered.glob("*.tif"))
        assert not list(paths.parallax.glob("deparallaxed_*")) and not list(
            paths.parallax.glob("*.npy"))
        for i in range(N_IMAGES):
            size = (paths.parallax / f"map_{i}.tif").stat().st_size
            assert size < 0.25 * 256 * 256 * 2 * 4  # under a quarter of the float32 map


def test_tiff_products_are_compressed_losslessly_and_keep_their_dtype(runs):
    paths = runs["a"][0]["paths"]
    with tifffile.TiffFile(paths.merge / "merged.tif") as tif:
        page = tif.pages[0]
        assert page.compression.name in ("ADOBE_DEFLATE", "DEFLATE") and page.predictor == 2
        merged = page.asarray()
    assert merged.dtype == np.uint16
    with tifffile.TiffFile(paths.merge / "depth_mm.tif") as tif:
        assert tif.pages[0].predictor == 3 and tif.pages[0].dtype == np.float32


def test_stored_maps_are_within_the_stated_precision_of_the_float32_maps(runs):
    for stack in runs["a"]:
        paths, registration = stack["paths"], stack["registration"]
        ref = stack["ingested"].reference_index
        used = registration.used
        # the float32 estimate before any snapping to the storage grid
        raw_results = estimate_stack_parallax(
            [stack["images"][i] for i in used], [stack["registrations"][i] for i in used],
            used.index(ref), weights_ref=stack["weights"][ref])
        manifest = read_manifest(paths)
        for k, i in enumerate(used):
            estimate = raw_results[k].correspondence_map
            stored = read_correspondence_map(paths.parallax / f"map_{i}.tif")
            assert stored.dtype == np.float32 and stored.shape == estimate.shape
            np.testing.assert_array_equal(np.isnan(stored), np.isnan(estimate))
            error = float(np.nanmax(np.abs(stored - estimate)))
            print(f"{paths.stack_id} map {i}: stored within {error:.5f} px of the float32 map")
            assert error <= MAP_PRECISION_PX <= 0.005, f"map {i}: {error:.5f} px"
            entry = manifest.products[f"{paths.relative(paths.parallax)}/map_{i}.tif"]
            encoding = entry.provenance.parameters["map_encoding"]
            assert encoding["encoding"] == "int16-parallax"
            assert encoding["step_px"] == 1 / 256 and encoding["precision_px"] == MAP_PRECISION_PX


def test_the_map_codec_keeps_nan_large_fields_and_its_own_snap():
    rng = np.random.default_rng(5)
    homography = np.array([[1.01, 0.002, 3.5], [-0.003, 0.99, -2.25], [1e-6, -2e-6, 1.0]])
    grid = homography_grid(homography, (64, 80))
    cmap = grid + rng.normal(0, 20, grid.shape).astype(np.float32)
    cmap[:5] = np.nan
    cmap[10, 10, 0] = np.nan  # one coordinate unseen: the pixel is unseen
    data, record = encode_correspondence_map(cmap, homography)
    back = decode_correspondence_map(data)
    assert record["encoding"] == "int16-parallax"
    assert np.isnan(back[:5]).all() and np.isnan(back[10, 10]).all()
    assert np.isfinite(back[5:]).sum() == np.isfinite(cmap[5:]).all(axis=-1).sum() * 2
    assert float(np.nanmax(np.abs(back - cmap))) <= MAP_PRECISION_PX
    np.testing.assert_array_equal(back, snap_correspondence_map(cmap, homography))
    # beyond the int16 range (+-128 px of parallax) the map is stored exactly
    cmap[20, 20] += 300
    data, record = encode_correspondence_map(cmap, homography)
    assert record["encoding"] == "float32-map"
    np.testing.assert_array_equal(decode_correspondence_map(data), cmap)
    with pytest.raises(ValueError, match="not a correspondence map"):
        decode_correspondence_map(encode_tiff(np.zeros((16, 16), np.uint16)))


def test_merges_from_stored_maps_equal_merges_from_the_in_memory_maps(runs):
    for stack in runs["a"]:
        paths, registration, parallax = stack["paths"], stack["registration"], stack["parallax"]
        ingested = stack["ingested"]
        results = stack["results"]
        maps = [np.full((*stack["images"][0].shape, 2), np.nan, np.float32) if r is None
                else r.correspondence_map for r in results]
        used = [i for i in registration.used if parallax.images[i].trusted]
        merge = merge_trusted(
            stack["images"], maps, stack["registrations"], ingested.reference_index, used,
            camera_distances_mm=ingested.camera_distances_mm,
            focus_distance_mm=ingested.focus_distance_mm,
            weights_ref=[weights_in_reference(w, m)
                         for w, m in zip(stack["weights"], maps, strict=True)])
        np.testing.assert_array_equal(tifffile.imread(paths.merge / "merged.tif"),
                                      to_uint16_dn(merge.merged))
        np.testing.assert_array_equal(tifffile.imread(paths.merge / "depth_index.tif"),
                                      merge.index.astype(np.uint8))
        if merge.depth_mm is not None:
            np.testing.assert_array_equal(tifffile.imread(paths.merge / "depth_mm.tif"),
                                          merge.depth_mm.astype(np.float32))


def test_products_regenerated_from_the_same_inputs_are_byte_identical(runs):
    [second] = runs["b"]  # the shadowed stack, redone from the same inputs in another store
    [first] = [st for st in runs["a"] if st["paths"].stack_id == second["paths"].stack_id]
    a, b = read_manifest(first["paths"]).products, read_manifest(second["paths"]).products
    assert sorted(a) == sorted(b) and len(a) > 10
    assert any("/shadow/corrected_" in path for path in a)
    for path, entry in a.items():
        assert b[path].product.sha256 == entry.product.sha256, path
        file_a = runs["store_a"].root_path / path
        assert file_a.read_bytes() == (runs["store_b"].root_path / path).read_bytes(), path
    previews_a, previews_b = first["paths"].previews, second["paths"].previews
    for png in previews_a.iterdir():
        assert png.read_bytes() == (previews_b / png.name).read_bytes(), png.name


def _direct_images(stack):
    """Registered and de-parallaxed images and the parallax magnitude, computed in memory."""
    images, registrations = stack["images"], stack["registrations"]
    ref = stack["ingested"].reference_index
    shape = images[ref].shape
    registered = registered_images(
        images, registrations, homography_maps(registrations, shape, stack["registration"].used))
    maps = [np.full((*shape, 2), np.nan, np.float32) if r is None else r.correspondence_map
            for r in stack["results"]]
    deparallaxed = registered_images(images, registrations, maps)
    largest = np.full(shape, np.nan, np.float32)
    for i, (r, cmap) in enumerate(zip(stack["results"], maps, strict=True)):
        if i != ref and r is not None:
            largest = np.fmax(largest, np.where(np.isfinite(cmap[..., 0]), r.magnitude, np.nan))
    return registered, deparallaxed, largest


def test_mitk_export_writes_the_directly_computed_images(runs, tmp_path, capsys):
    stack = runs["a"][1]
    paths, store = stack["paths"], runs["store_a"].root
    registered, deparallaxed, magnitude = _direct_images(stack)
    out = tmp_path / "reg"
    assert main(["export", paths.stack_id, "--store", store, "--what", "registered",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    assert [p.rsplit("/", 1)[1] for p in printed] == [
        *(f"registered_{i}.tif" for i in range(N_IMAGES)), "registration.json"]
    for i in range(N_IMAGES):
        got = tifffile.imread(out / f"registered_{i}.tif")
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, registered[i])
    assert json.loads((out / "registration.json").read_text())["reference"] == 0
    out = tmp_path / "par"
    assert main(["export", paths.stack_id, "--store", store, "--what", "parallax",
                 "--out", str(out)]) == 0
    for i in range(N_IMAGES):
        np.testing.assert_array_equal(tifffile.imread(out / f"deparallaxed_{i}.tif"),
                                      deparallaxed[i])
    np.testing.assert_array_equal(tifffile.imread(out / "parallax_magnitude.tif"), magnitude)
    assert np.nanmax(magnitude) > 0.2  # the stack has parallax to show
    out = tmp_path / "merged"
    assert main(["export", paths.stack_id, "--store", store, "--what", "merged",
                 "--out", str(out)]) == 0
    assert (out / "merged.tif").read_bytes() == (paths.merge / "merged.tif").read_bytes()


def test_mitk_export_caches_in_the_store_only_when_asked_and_refuses_bad_input(
        runs, tmp_path, capsys):
    stack = runs["b"][0]
    paths, store = stack["paths"], runs["store_b"].root
    assert main(["export", paths.stack_id, "--store", store, "--what", "registered"]) == 0
    manifest = read_manifest(paths)
    entries = [manifest.products[f"{paths.relative(paths.registered)}/registered_{i}.tif"]
               for i in range(N_IMAGES)]
    assert {e.product.kind for e in entries} == {"registered"}
    record = f"{paths.relative(paths.registered)}/registration.json"
    assert record in {ref.path for ref in entries[0].provenance.inputs}
    before = [(paths.registered / f"registered_{i}.tif").stat().st_mtime_ns
              for i in range(N_IMAGES)]
    assert main(["export", paths.stack_id, "--store", store, "--what", "registered"]) == 0
    assert before == [(paths.registered / f"registered_{i}.tif").stat().st_mtime_ns
                      for i in range(N_IMAGES)]  # same bytes: nothing rewritten
    capsys.readouterr()
    assert main(["export", paths.stack_id, "--store", store, "--what", "mosaic"]) == 2
    assert "--what must be one of registered, parallax, merged" in capsys.readouterr().err
    assert main(["export", "no-such-stack", "--store", store, "--what", "registered"]) == 2
    assert "unknown stack" in capsys.readouterr().err
    # an input changed since the maps were made is refused, naming the file
    victim = paths.parallax / "map_1.tif"
    victim.write_bytes(victim.read_bytes()[:-1] + b"\x00")
    assert main(["export", paths.stack_id, "--store", store, "--what", "parallax",
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "map_1.tif" in err and "sha256 differs" in err


def test_browser_stack_pages_show_the_directly_computed_images(runs):
    stack = runs["a"][1]
    paths = stack["paths"]
    registered, deparallaxed, magnitude = _direct_images(stack)
    index = read_previews(paths)
    frames = index.stretch["frames"]
    client = TestClient(create_app(runs["store_a"].root))
    page = client.get(f"/rovers/{paths.rover}/sols/{paths.sol}/stacks/{paths.stack_id}")
    assert page.status_code == 200
    expected = {**{f"registered_{i}": apply_stretch(registered[i], frames)
                   for i in range(N_IMAGES)},
                **{f"parallax_{i}": apply_stretch(deparallaxed[i], frames)
                   for i in range(N_IMAGES)},
                "parallax_magnitude": apply_stretch(magnitude,
                                                    index.stretch["parallax_magnitude"])}
    for name, pixels in expected.items():
        url = f"/previews/{paths.rover}/{paths.sol}/{paths.stack_id}/{name}.png"
        assert url in page.text
        response = client.get(url)
        assert response.status_code == 200
        shown = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(shown, pixels, err_msg=name)

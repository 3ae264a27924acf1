"""Each step task, called directly (``task.fn``, no Prefect engine), on a simulated downlink.

The steps must write the products the browser and docs/design.md expect (names, dtypes, units),
record them in the manifest and catalog with provenance, return descriptors (paths and
hashes, no arrays), and leave a failed step ``failed`` with its error in the catalog.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile

from flows.downlink import store_settings
from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from mitk_ops.imageio import read_correspondence_map
from mitk_ops.simulate import MICamera
from mitk_ops.simulate_downlink import write_demo_downlink, write_synthetic_downlink
from mitk_ops.stacks import scan_downlink
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import read_manifest
from tasks.cache import step_digest
from tasks.derived import (
    deparallaxed_images_of,
    parallax_magnitude_of,
    registered_images_of,
    sources_in_store,
)
from tasks.ingest import ingest_stack, job_from_store, jobs_from_stacks, scan_inbox
from tasks.merge import merge_stack
from tasks.parallax import estimate_parallax
from tasks.publish import publish_stack
from tasks.register import register_images
from tasks.shadow import detect_shadows


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """A 2-stack downlink (256x256, stack 1 with a cast shadow on image 1), every step run."""
    root = tmp_path_factory.mktemp("steps")
    demo = write_demo_downlink(root / "inbox", n_rovers=1, n_sols=1, n_stacks=2, n_images=4,
                               binning=4, shadow_stacks=1, seed=21, keep_truth=True)
    store = store_settings(root / "store")
    downlink = scan_inbox.fn(str(demo.folder))
    out = []
    for job in downlink.jobs:
        ingested = ingest_stack.fn(job, store)
        shadow = detect_shadows.fn(ingested, store)
        registration = register_images.fn(ingested, shadow, store)
        parallax = estimate_parallax.fn(ingested, shadow, registration, store)
        merge = merge_stack.fn(ingested, shadow, registration, parallax, store)
        publish = publish_stack.fn(ingested, shadow, registration, parallax, merge, store)
        out.append(dict(job=job, ingested=ingested, shadow=shadow, registration=registration,
                        parallax=parallax, merge=merge, publish=publish))
    return demo, store, downlink, out


def test_scan_sorts_the_demo_into_focus_stacks_and_quarantines_the_corrupt_file(processed):
    demo, _store, downlink, _ = processed
    assert len(downlink.jobs) == 2
    for job, truth in zip(downlink.jobs, sorted(demo.stacks, key=lambda s: s.members[-1]),
                          strict=True):
        assert job.kind == "focus" and job.reference == 0
        assert [m.name for m in job.members] == [Path(p).name for p in truth.members]
        step = truth.truth.camera_distances_mm[0] - truth.truth.camera_distances_mm[1]
        np.testing.assert_allclose(job.axis_distance_mm, [0, step, 2 * step, 3 * step],
                                   atol=0.05)
    assert [Path(q.path).name for q in downlink.quarantine] == [Path(demo.corrupt[0]).name]
    assert "label" in downlink.quarantine[0].reason
    assert downlink.sols == [("opportunity", 5104)]


def test_products_have_the_names_dtypes_and_units_the_browser_expects(processed):
    _demo, store, _downlink, out = processed
    for stack in out:
        paths = StackPaths(store.root_path, "opportunity", 5104, stack["job"].stack_id)
        n = 4
        assert sorted(p.name for p in paths.raw.iterdir()) == sorted(
            m.name for m in stack["job"].members)
        # registered and de-parallaxed images are made on demand (tasks.derived), not stored
        assert not list(paths.registered.glob("registered_*.tif"))
        assert not list(paths.parallax.glob("deparallaxed_*.tif"))
        sources = sources_in_store(paths)
        registered = registered_images_of(sources)
        deparallaxed = deparallaxed_images_of(sources)
        for i in range(n):
            assert registered[i].dtype == np.float32 and registered[i].shape == (256, 256)
            cmap = read_correspondence_map(paths.parallax / f"map_{i}.tif")
            assert cmap.dtype == np.float32 and cmap.shape == (256, 256, 2)
            assert deparallaxed[i].dtype == np.float32 and deparallaxed[i].shape == (256, 256)
        merged = tifffile.imread(paths.merge / "merged.tif")
        assert merged.dtype == np.uint16 and 100 < merged.mean() < 4095 and merged.max() <= 4095
        assert tifffile.imread(paths.merge / "depth_index.tif").dtype == np.uint8
        depth = tifffile.imread(paths.merge / "depth_mm.tif")
        assert depth.dtype == np.float32
        # depth from focus lies between the reference's and the nearest camera's focus planes
        focus = MICamera().focus_distance_mm
        assert focus - 0.5 <= np.nanmedian(depth) <= focus + stack["job"].axis_distance_mm[-1]
        magnitude = parallax_magnitude_of(sources)
        assert magnitude.dtype == np.float32 and np.nanmax(magnitude) > 0.5
        registration = json.loads((paths.registered / "registration.json").read_text())
        assert registration["reference"] == 0
        assert [set(im) >= {"path", "homography_ref_to_img", "gain", "offset", "rms_dn"}
                for im in registration["images"]] == [True] * n
        assert registration["images"][0]["homography_ref_to_img"] == np.eye(3).tolist()
        previews = json.loads((paths.previews / "previews.json").read_text())
        assert {f"{kind}_{i}" for kind in ("original", "registered", "parallax")
                for i in range(n)} <= set(previews["files"])
        assert {"merged", "thumbnail", "parallax_magnitude", "depth_index",
                "depth_mm"} <= set(previews["files"])


def test_descriptors_carry_hashes_of_the_files_they_name(processed):
    _demo, store, _downlink, out = processed
    for stack in out:
        for step in ("ingested", "shadow", "registration", "parallax", "merge", "publish"):
            descriptor = stack[step]
            assert descriptor.products(), step
            for product in descriptor.products():
                assert sha256_file(store.root_path / product.path) == product.sha256
            # small records only: no arrays travel between tasks
            assert len(descriptor.model_dump_json()) < 20_000


def test_every_product_is_in_the_manifest_and_the_catalog_with_provenance(processed):
    _demo, store, _downlink, out = processed
    with Catalog(store.root) as catalog:
        for stack in out:
            stack_id = stack["job"].stack_id
            paths = StackPaths(store.root_path, "opportunity", 5104, stack_id)
            manifest = read_manifest(paths)
            rows = {p.path: p for p in catalog.products(stack_id)}
            for step in ("ingested", "shadow", "registration", "parallax", "merge"):
                for product in stack[step].products():
                    entry = manifest.products[product.path]
                    assert entry.product.sha256 == product.sha256
                    assert entry.provenance.inputs, product.path
                    assert rows[product.path].sha256 == product.sha256
            merged = manifest.products[stack["merge"].merged.path]
            assert merged.provenance.algorithm_version.startswith("merge-")
            raw_hashes = {m.sha256 for m in stack["job"].members}
            assert raw_hashes <= {ref.sha256 for ref in merged.provenance.inputs}
            summary = catalog.stack(stack_id)
            assert summary.status == "done"
            assert summary.steps["merge"].input_hash == step_digest("merge", {
                "stack": stack["ingested"], "shadow": stack["shadow"],
                "registration": stack["registration"], "parallax": stack["parallax"]})


def test_shadow_step_corrects_only_the_shadowed_image(processed):
    demo, store, _downlink, out = processed
    shadowed = [s for s in out if s["shadow"].any_shadow]
    assert len(shadowed) == 1
    stack = shadowed[0]
    assert [im.index for im in stack["shadow"].images if im.has_shadow] == [1]
    record = stack["shadow"].image(1)
    truth = next(s for s in demo.stacks if s.shadow_images).truth.shadow_mattes[1] > 0.5
    import cv2

    mask = cv2.imread(str(store.root_path / record.mask.path), cv2.IMREAD_UNCHANGED) > 0
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.9
    paths = StackPaths(store.root_path, "opportunity", 5104, stack["job"].stack_id)
    assert {"corrected_1.tif", "shadow_matte_1.tif", "shadow_mask_1.png", "shadow_weights_1.tif",
            "shadow_1.json", "shadow.json"} == {p.name for p in paths.shadow.iterdir()}
    weights = tifffile.imread(paths.shadow / "shadow_weights_1.tif")
    assert weights.min() == 0.0 and weights.max() == 1.0  # zero on the edge, full trust lit
    assert "shadow_mask" in json.loads((paths.previews / "previews.json").read_text())["files"]


def test_no_image_carries_a_shadow_caution_when_the_shadow_step_found_the_shadow(processed):
    _demo, _store, _downlink, out = processed
    assert [im.shadow_caution for s in out for im in s["registration"].images] == [None] * 8


def test_a_shadow_the_shadow_step_misses_is_a_caution_of_the_register_step(
    processed, tmp_path, monkeypatch
):
    # the per-image check blinded: the register step still sees image 1 dimmed against the
    # stack's other registered frames, and says so in the record and registration.json
    import mitk_ops.shadow
    from tests.conftest import blinded_shadow_result

    def blind(image, **_):
        return blinded_shadow_result(image)

    monkeypatch.setattr(mitk_ops.shadow, "remove_shadow", blind)
    _demo, _store, _downlink, out = processed
    (stack,) = [s for s in out if s["shadow"].any_shadow]
    store = store_settings(tmp_path / "store")
    ingested = ingest_stack.fn(stack["job"], store)
    shadow = detect_shadows.fn(ingested, store)
    assert not shadow.any_shadow
    registration = register_images.fn(ingested, shadow, store)
    assert [im.index for im in registration.cautioned] == [1]
    assert "possible cast shadow left uncorrected" in registration.images[1].shadow_caution
    document = json.loads((store.root_path / registration.record.path).read_text())
    assert "shadow_caution" in document["images"][1] and "shadow_caution" not in document[
        "images"][0]


def test_a_corrected_boundary_that_still_shows_is_a_caution_of_the_stack(
    processed, tmp_path, monkeypatch
):
    # every corrected boundary cautioned (the caution's threshold lowered to nothing): the
    # shadow step records it with the seam's figure, the register step carries it on
    import mitk_ops.shadow.removal

    monkeypatch.setattr(mitk_ops.shadow.removal, "SEAM_CAUTION", 0.0)
    _demo, _store, _downlink, out = processed
    (stack,) = [s for s in out if s["shadow"].any_shadow]
    store = store_settings(tmp_path / "store")
    ingested = ingest_stack.fn(stack["job"], store)
    shadow = detect_shadows.fn(ingested, store)
    (record,) = [im for im in shadow.images if im.has_shadow]
    assert record.seam_visibility > 0 and "still shows" in record.caution
    summary = json.loads((store.root_path / shadow.summary.path).read_text())
    assert summary["images"][record.index]["caution"] == record.caution
    registration = register_images.fn(ingested, shadow, store)
    assert record.caution in registration.images[record.index].shadow_caution
    assert [im.index for im in registration.cautioned] == [record.index]


def test_a_failing_step_is_failed_in_the_catalog_with_its_error(processed, tmp_path):
    _demo, _store, _downlink, out = processed
    store = store_settings(tmp_path / "store")
    stack = out[0]
    ingested = ingest_stack.fn(stack["job"], store)
    flat = tmp_path / "flat"
    # Replace image 2's raw copy by a flat frame: registration cannot work on it.
    raw = store.root_path / ingested.raw[2].data.path
    from mitk_ops.pds import read_product
    from mitk_ops.pds_write import write_product

    _pixels, record = read_product(raw)
    write_product(flat / raw.name, np.full((256, 256), 900, np.uint16), rover="opportunity",
                  sol=5104, sclk=record.sclk, camera_model=record.camera_model,
                  sequence_id=record.sequence_id)
    raw.write_bytes((flat / raw.name).read_bytes())
    with pytest.raises(BadInputError, match="flat"):
        register_images.fn(ingested, detect_shadows.fn(ingested, store), store)
    with Catalog(store.root) as catalog:
        summary = catalog.stack(ingested.stack_id)
    assert summary.status == "failed" and summary.failed_step == "register"
    assert "flat" in summary.error and summary.error.startswith("BadInputError")


def test_job_from_store_rebuilds_the_same_work(processed):
    _demo, store, _downlink, out = processed
    job = out[0]["job"]
    again = job_from_store(store, job.rover, job.sol, job.stack_id)
    assert again.source == "store"
    assert all(Path(m.path).parent.name == "raw" for m in again.members)
    assert step_digest("ingest", {"job": again}) == step_digest("ingest", {"job": job})


@pytest.mark.slow
def test_only_focus_stacks_and_stereo_pairs_with_rover_and_sol_become_jobs(tmp_path):
    truth = write_synthetic_downlink(tmp_path / "downlink", seed=3, size=64)
    stacks, _quarantine = scan_downlink(truth.folder)
    jobs, skipped = jobs_from_stacks(stacks, str(truth.folder))
    assert sorted((j.kind, len(j.members)) for j in jobs) == [
        ("focus", 3), ("focus", 3), ("focus", 4), ("focus", 5), ("stereo", 2)]
    reasons = {s.kind: s.reason for s in skipped}
    assert set(reasons) == {"single", "mosaic", "focus"}
    assert "not processed" in reasons["mosaic"] and "rover and sol" in reasons["focus"]
    # without the 3-D branch the pair is reported, not processed
    jobs, skipped = jobs_from_stacks(stacks, str(truth.folder), three_d=False)
    assert all(j.kind == "focus" for j in jobs)
    assert "--no-3d" in next(s.reason for s in skipped if s.kind == "stereo")
    detached = next(j for j in jobs if len(j.members) == 4)
    assert all(m.label_path and m.label_path.endswith(".LBL") for m in detached.members)

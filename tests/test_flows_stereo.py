"""The 3-D branch of the downlink flow: a stereo pair from the sorter to meshes in the store."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tifffile

from flows.downlink import downlink_flow
from mitk_ops.simulate_downlink import write_stereo_pair, write_stereo_stack
from schemas.pipeline import RunReport
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import read_manifest

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("prefect_api")]


def run(**parameters) -> tuple[object, RunReport]:
    state = downlink_flow(**parameters, return_state=True)
    report = state.result(raise_on_failure=False)
    assert isinstance(report, RunReport), report
    return state, report


@pytest.fixture(scope="module")
def stereo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("stereo-downlink")
    members, pair = write_stereo_pair(root / "inbox", seed=11, binning=2)
    store = root / "store"
    first = run(inbox=str(root / "inbox"), store=str(store))
    second = run(inbox=str(root / "inbox"), store=str(store))
    return dict(root=root, store=store, pair=pair, first=first, second=second)


def test_pair_goes_through_stereo_and_mesh(stereo_run):
    state, report = stereo_run["first"]
    assert state.is_completed(), report.summary_line()
    (outcome,) = report.stacks
    assert outcome.status == "done" and not report.skipped
    assert outcome.steps == {"ingest": "computed", "stereo": "computed", "mesh": "computed"}
    stack_dir = next(stereo_run["store"].glob(f"opportunity/sol*/{outcome.stack_id}"))
    stereo = stack_dir / "stereo"
    assert {p.name for p in stereo.iterdir()} >= {
        "disparity.tif", "xyz.tif", "stereo.json", "mesh.glb", "mesh.ply", "mesh.obj",
        "mesh.mtl", "mesh.png"}
    pair = stereo_run["pair"]
    xyz = tifffile.imread(stereo / "xyz.tif")
    assert xyz.shape == pair.left.shape + (3,)
    # the store's points are in the rover frame (the pair's spot added), metres
    z = xyz[..., 2].astype(np.float64) - 0.2
    ok = pair.overlap & np.isfinite(z)
    assert ok.sum() > 0.9 * pair.overlap.sum()
    design = np.column_stack([z[ok], np.ones(int(ok.sum()))])
    coef, *_ = np.linalg.lstsq(design, pair.xyz[..., 2][ok].astype(np.float64), rcond=None)
    shape_um = np.sqrt(np.mean((design @ coef - pair.xyz[..., 2][ok]) ** 2)) * 1e6
    assert shape_um < 30  # binned 2x2 pair with the arm's 1 mm error
    record = json.loads((stereo / "stereo.json").read_text())
    assert record["reliable"] and record["pose"]["baseline_length_source"].startswith("arm")


def test_products_have_provenance_and_catalog_status(stereo_run):
    _state, report = stereo_run["first"]
    outcome = report.stacks[0]
    stack_id = outcome.stack_id
    paths = StackPaths(stereo_run["store"], outcome.rover, outcome.sol, stack_id)
    entries = {path.split("/", 3)[-1]: e for path, e in read_manifest(paths).products.items()}
    glb = entries["stereo/mesh.glb"]
    assert glb.provenance.algorithm_version.startswith("mesh-")
    assert any(i.path.endswith("xyz.tif") for i in glb.provenance.inputs)
    xyz = entries["stereo/xyz.tif"]
    assert xyz.provenance.algorithm_version.startswith("stereo-")
    assert len(xyz.provenance.inputs) == 2 and all(len(i.sha256) == 64
                                                   for i in xyz.provenance.inputs)
    catalog = Catalog(stereo_run["store"])
    summary = catalog.stack(stack_id)
    assert summary.kind == "stereo"
    assert {name: rec.status for name, rec in summary.steps.items()} == {
        "ingest": "done", "stereo": "done", "mesh": "done"}
    assert summary.status == "done"


def test_second_run_is_all_cached(stereo_run):
    state, report = stereo_run["second"]
    assert state.is_completed()
    assert set(report.stacks[0].steps.values()) == {"cached"}


def test_no_3d_skips_the_pair(stereo_run, tmp_path):
    state, report = run(inbox=str(stereo_run["root"] / "inbox"), store=str(tmp_path / "s"),
                        three_d=False)
    assert state.is_completed() and not report.stacks
    (skipped,) = report.skipped
    assert skipped.kind == "stereo" and "--no-3d" in skipped.reason
    assert not list((tmp_path / "s").glob("*/sol*/*/stereo/*"))


@pytest.fixture(scope="module")
def stack_pair_run(tmp_path_factory):
    """A focus stack over 14 mm of relief and a stereo partner of its middle image, one
    sequence, full frames (validation seed)."""
    root = tmp_path_factory.mktemp("stereo-stack-downlink")
    members, sim = write_stereo_stack(root / "inbox", seed=101, binning=1)
    store = root / "store"
    return dict(root=root, store=store, sim=sim, members=members,
                first=run(inbox=str(root / "inbox"), store=str(store)))


def test_pair_beside_a_focus_stack_is_textured_with_its_merge(stack_pair_run):
    """The sorter pairs the lone image with the stack's member at its range; the flow runs
    the stack first and the pair's mesh is textured with the stack's merge on the left
    image's grid: against the all-in-focus truth it beats the left image, most where the
    left image is out of focus."""
    from mitk_ops.sharpness import local_variation
    from mitk_ops.simulate import MICamera
    from mitk_ops.stereo import stretch_to_uint8

    state, report = stack_pair_run["first"]
    assert state.is_completed(), report.summary_line()
    kinds = {o.stack_id: report_kind for o, report_kind in zip(
        report.stacks, [Catalog(stack_pair_run["store"]).stack(o.stack_id).kind
                        for o in report.stacks], strict=True)}
    assert sorted(kinds.values()) == ["focus", "stereo"]
    pair = next(o for o in report.stacks if kinds[o.stack_id] == "stereo")
    focus = next(o for o in report.stacks if kinds[o.stack_id] == "focus")
    assert pair.status == focus.status == "done"
    paths = StackPaths(stack_pair_run["store"], pair.rover, pair.sol, pair.stack_id)
    entries = {path.split("/", 3)[-1]: e for path, e in read_manifest(paths).products.items()}
    provenance = entries["stereo/mesh.png"].provenance
    assert provenance.parameters["texture"].startswith(f"merge of focus stack {focus.stack_id}")
    assert any(i.path.endswith("merge/merged.tif") for i in provenance.inputs)

    sim = stack_pair_run["sim"]
    texture = cv2.imread(str(paths.dir / "stereo" / "mesh.png"), cv2.IMREAD_GRAYSCALE)
    left = stretch_to_uint8(sim.pair.left)
    truth = sim.all_in_focus
    blur = MICamera().blur_sigma_px(sim.pair.xyz[..., 2] * 1e3)
    inner = np.zeros(truth.shape, bool)
    inner[32:-32, 32:-32] = True

    def rms_error(image, mask):  # DN of the truth, after a linear fit (the 8-bit stretch)
        image = image.astype(np.float64)
        design = np.column_stack([image[inner], np.ones(int(inner.sum()))])
        coef, *_ = np.linalg.lstsq(design, truth[inner], rcond=None)
        return float(np.sqrt(np.mean((image[mask] * coef[0] + coef[1] - truth[mask]) ** 2)))

    defocused = inner & (blur > 0.6)
    ours, own = rms_error(texture, defocused), rms_error(left, defocused)
    sharp = [float(local_variation(x.astype(np.float32))[defocused].mean())
             for x in (texture, left)]
    print(f"\nmesh texture vs all-in-focus where the left image is defocused: merge "
          f"{ours:.1f} DN RMS, left image {own:.1f} DN; all: {rms_error(texture, inner):.1f}, "
          f"{rms_error(left, inner):.1f}; 8-bit sharpness {sharp[0]:.0f} vs {sharp[1]:.0f}")
    assert ours < 0.75 * own
    assert rms_error(texture, inner) < rms_error(left, inner)

"""The 3-D branch of the downlink flow: a stereo pair from the sorter to meshes in the store."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from flows.demo import write_stereo_pair
from flows.downlink import downlink_flow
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

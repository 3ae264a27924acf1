"""The 3-D branch of the downlink flow, part 2: a mosaic of MI stereo pairs registered into one
mesh mosaic, a pair arriving late joining it, and MI images draped on a terrain mesh.

One simulated scene (`mitk_ops.simulate_downlink`, validation seed 7: the mosaic
module was tuned on seeds 1-2): three pairs of a 2 x 2 mosaic in a first downlink, the fourth
with a terrain (the real MI model of tests/data/mer/, seed 3) in a second, the second again.
Three flow runs through embedded Prefect, ~2.5 minutes: slow.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flows.downlink import downlink_flow
from mitk_ops.simulate_downlink import (
    PAIRS_SPOT_M,
    write_stereo_mosaic,
    write_terrain_scene,
)
from schemas.pipeline import RunReport
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import read_manifest

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("prefect_api")]

MI = Path(__file__).parent / "data" / "mer" / "1m581290805ilfd2fcp2907m2m1.img"
SEED = 7


def run(**parameters) -> tuple[object, RunReport]:
    state = downlink_flow(**parameters, return_state=True)
    report = state.result(raise_on_failure=False)
    assert isinstance(report, RunReport), report
    return state, report


@pytest.fixture(scope="module")
def mosaic_runs(tmp_path_factory):
    from mitk_ops.camera import from_record
    from mitk_ops.pds import read_product

    root = tmp_path_factory.mktemp("mosaic-downlink")
    store = root / "store"
    _members, sim = write_stereo_mosaic(root / "inbox1", seed=SEED, stations=[0, 1, 2])
    first = run(inbox=str(root / "inbox1"), store=str(store))
    # the first run's poses, before the late pair's run replaces them
    first_poses = {p.name: json.loads(p.read_text())
                   for p in store.glob("*/sol*/*/mosaic/poses.json")}
    write_stereo_mosaic(root / "inbox2", sim, stations=[3])
    _, record = read_product(MI)
    _files, terrain = write_terrain_scene(root / "inbox2", from_record(record.camera_model),
                                          seed=3)
    second = run(inbox=str(root / "inbox2"), store=str(store))
    third = run(inbox=str(root / "inbox2"), store=str(store))
    return dict(store=store, sim=sim, terrain=terrain, first=first, second=second,
                third=third, first_poses=first_poses["poses.json"])


def _kinds(store, report):
    catalog = Catalog(store)
    return {o.stack_id: catalog.stack(o.stack_id).kind for o in report.stacks}


def _mosaic(report, kinds):
    return next(o for o in report.stacks if kinds[o.stack_id] == "mosaic")


def _store_coords(transform):
    """A 4x4 of the simulator's world made one of the store's (the rover frame)."""
    shift = np.eye(4)
    shift[:3, 3] = PAIRS_SPOT_M
    return shift @ transform @ np.linalg.inv(shift)


def _pose_errors_um(store, poses, sim, stations):
    """RMS vertex error of each mesh's pose vs the simulator's truth, relative to mesh 0."""
    from mitk_ops.mesh import read_mesh_file
    from mitk_ops.simulate_mosaic import vertex_rms_error

    gauge = _store_coords(sim.arm_transforms[stations[0]])
    errors = []
    for entry, station in zip(poses["meshes"], stations, strict=True):
        vertices = np.asarray(read_mesh_file(store / entry["path"]).vertices, np.float64)
        truth = _store_coords(np.linalg.inv(sim.arm_transforms[station]))
        errors.append(vertex_rms_error(np.asarray(entry["transform"]), truth, vertices,
                                       gauge=gauge) * 1e6)
    return errors


def test_three_pairs_make_a_mosaic_with_poses_near_the_truth(mosaic_runs):
    state, report = mosaic_runs["first"]
    assert state.is_completed(), report.summary_line()
    kinds = _kinds(mosaic_runs["store"], report)
    assert sorted(kinds.values()) == ["mosaic", "stereo", "stereo", "stereo"]
    mosaic = _mosaic(report, kinds)
    assert mosaic.steps == {"mosaic": "computed"}
    paths = StackPaths(mosaic_runs["store"], mosaic.rover, mosaic.sol, mosaic.stack_id)
    poses = mosaic_runs["first_poses"]
    assert (paths.dir / "mosaic" / "mosaic.glb").stat().st_size > 10_000
    errors = _pose_errors_um(mosaic_runs["store"], poses, mosaic_runs["sim"], [0, 1, 2])
    arm = _pose_errors_um(mosaic_runs["store"], {"meshes": [
        dict(m, transform=np.eye(4).tolist()) for m in poses["meshes"]]}, mosaic_runs["sim"],
        [0, 1, 2])
    print(f"\nmosaic of 3 pairs: vertex RMS vs truth {[round(e, 1) for e in errors]} um "
          f"(arm poses: {[round(e) for e in arm]} um); predicted "
          f"{[round(m['uncertainty_um'], 1) for m in poses['meshes']]} um, flags "
          f"{[m['flags'] for m in poses['meshes']]}")
    assert errors[0] < 1e-6 and poses["meshes"][0]["source"] == "fixed"
    for error, start, entry in zip(errors[1:], arm[1:], poses["meshes"][1:], strict=True):
        assert error < 0.1 * start, "the registration removes most of the arm's error"
        # a confident pose is right to its own prediction; else it is flagged
        assert not entry["reliable"] or error < 5 * entry["uncertainty_um"] + 3
        assert entry["reliable"] == (not entry["flags"])
    # a flagged mesh is in the report, never silent
    from flows.downlink import summary_markdown

    summary = summary_markdown(report, "test")
    for index, entry in enumerate(poses["meshes"]):
        if not entry["reliable"]:
            assert index in mosaic.flagged_meshes
            assert any(entry["stack_id"] in note and "LOW CONFIDENCE" in note
                       for note in report.notes)
            assert f"`{mosaic.stack_id}` mesh {index}: mesh of pair {entry['stack_id']}" in summary
    assert not mosaic.flagged_images  # no image is left out of a mosaic


def test_the_mosaic_step_undoes_each_pairs_texture_stretch(mosaic_runs):
    """The mosaic step registers the meshes with their textures' grey levels: each pair's
    photometric fit is the two textures' 8-bit stretches (recorded with the meshes; the
    simulated images share one photometry, so the stretches alone part them)."""
    store, poses = mosaic_runs["store"], mosaic_runs["first_poses"]
    stretch = []
    for entry in poses["meshes"]:
        mesh_dir = store / Path(entry["path"]).parent.parent
        manifest = read_manifest(StackPaths(store, *_rover_sol(mesh_dir), mesh_dir.name))
        record = next(e for p, e in manifest.products.items() if p.endswith("stereo/mesh.glb"))
        stretch.append(record.provenance.parameters["texture_stretch_dn"])
    assert poses["pairs"]
    for pair in poses["pairs"]:
        (lo_s, hi_s), (lo_t, hi_t) = stretch[pair["source"]], stretch[pair["target"]]
        gain, offset = (hi_s - lo_s) / (hi_t - lo_t), 255 * (lo_s - lo_t) / (hi_t - lo_t)
        print(f"pair {pair['source']}-{pair['target']}: gain {pair['color_gain']:.4f} "
              f"(truth {gain:.4f}), offset {pair['color_offset']:.2f} (truth {offset:.2f})")
        assert pair["color_gain"] == pytest.approx(gain, rel=0.05)
        assert pair["color_offset"] == pytest.approx(offset, abs=5.0)


def _rover_sol(stack_dir: Path) -> tuple[str, int]:
    return stack_dir.parent.parent.name, int(stack_dir.parent.name.removeprefix("sol"))


def test_products_have_provenance_and_catalog_status(mosaic_runs):
    _state, report = mosaic_runs["first"]
    kinds = _kinds(mosaic_runs["store"], report)
    mosaic = _mosaic(report, kinds)
    paths = StackPaths(mosaic_runs["store"], mosaic.rover, mosaic.sol, mosaic.stack_id)
    entries = {p.split("/", 3)[-1]: e for p, e in read_manifest(paths).products.items()}
    provenance = entries["mosaic/poses.json"].provenance
    assert provenance.algorithm_version.startswith("mosaic-")
    # (after the late pair's run: its four meshes, by content)
    meshes = [i for i in provenance.inputs if i.path.endswith("stereo/mesh.glb")]
    assert len(meshes) == 4 and all(len(i.sha256) == 64 for i in meshes)
    summary = Catalog(mosaic_runs["store"]).stack(mosaic.stack_id)
    assert summary.kind == "mosaic" and summary.status == "done"
    assert summary.members[:3] == [k for k, v in kinds.items() if v == "stereo"]


def test_a_late_pair_joins_the_mosaic_and_only_the_mosaic_step_reruns(mosaic_runs):
    state, report = mosaic_runs["second"]
    assert state.is_completed(), report.summary_line()
    first_kinds = _kinds(mosaic_runs["store"], mosaic_runs["first"][1])
    kinds = _kinds(mosaic_runs["store"], report)
    mosaic = _mosaic(report, kinds)
    assert mosaic.stack_id == _mosaic(mosaic_runs["first"][1], first_kinds).stack_id
    assert mosaic.steps == {"mosaic": "computed"}
    pairs = [o for o in report.stacks if kinds[o.stack_id] == "stereo"]
    assert len(pairs) == 1 and set(pairs[0].steps.values()) == {"computed"}
    paths = StackPaths(mosaic_runs["store"], mosaic.rover, mosaic.sol, mosaic.stack_id)
    poses = json.loads((paths.dir / "mosaic" / "poses.json").read_text())
    assert len(poses["meshes"]) == 4 and poses["meshes"][3]["stack_id"] == pairs[0].stack_id
    errors = _pose_errors_um(mosaic_runs["store"], poses, mosaic_runs["sim"], [0, 1, 2, 3])
    print(f"\nmosaic of 4 pairs: vertex RMS vs truth {[round(e, 1) for e in errors]} um; "
          f"predicted {[round(m['uncertainty_um'], 1) for m in poses['meshes']]} um, "
          f"reliable {[m['reliable'] for m in poses['meshes']]}")
    for error, entry in zip(errors[1:], poses["meshes"][1:], strict=True):
        assert not entry["reliable"] or error < 5 * entry["uncertainty_um"] + 3


@pytest.mark.xfail(strict=True, reason="binned 4x4 stereo meshes (120 um pixels) disagree "
                   "with each other by 50-160 um where they overlap, placed by the truth: "
                   "poses 139, 178, 292 um off (mosaic-1.4: each pair's texture disagrees with "
                   "its geometry, the geometric pose kept; 124, 63, 95 um with the textures' "
                   "joint poses, mosaic-1.3), all flagged; 2x2-binned pairs 29-45 "
                   "um by the geometry alone (all flagged); "
                   "the mosaic module's own figure on simulated 8 um-noise meshes is 6-24 um")
def test_late_mosaic_poses_within_the_mosaic_modules_figure(mosaic_runs):
    _state, report = mosaic_runs["second"]
    mosaic = _mosaic(report, _kinds(mosaic_runs["store"], report))
    paths = StackPaths(mosaic_runs["store"], mosaic.rover, mosaic.sol, mosaic.stack_id)
    poses = json.loads((paths.dir / "mosaic" / "poses.json").read_text())
    errors = _pose_errors_um(mosaic_runs["store"], poses, mosaic_runs["sim"], [0, 1, 2, 3])
    assert max(errors) <= 24.0


def test_rerun_is_all_cached(mosaic_runs):
    state, report = mosaic_runs["third"]
    assert state.is_completed()
    assert {mode for o in report.stacks for mode in o.steps.values()} == {"cached"}


@pytest.fixture(scope="module")
def draped(mosaic_runs):
    """The draped terrain's texture at every GLB vertex vs the simulator's true DN, over the
    vertices the truth says their chart's view sees (in the frame, clear of the boulder)."""
    from scipy.spatial import cKDTree

    from mitk_ops.mesh import load_glb

    _state, report = mosaic_runs["second"]
    kinds = _kinds(mosaic_runs["store"], report)
    (terrain,) = [o for o in report.stacks if kinds[o.stack_id] == "terrain"]
    paths = StackPaths(mosaic_runs["store"], terrain.rover, terrain.sol, terrain.stack_id)
    record = json.loads((paths.dir / "drape" / "drape.json").read_text())
    sim = mosaic_runs["terrain"]
    mesh = load_glb((paths.dir / "drape" / "draped.glb").read_bytes())
    texture = np.asarray(mesh.visual.material.baseColorTexture.convert("L"), np.float64)
    rows, cols = texture.shape
    ax = mesh.visual.uv[:, 0] * cols - 0.5
    ay = (1 - mesh.visual.uv[:, 1]) * rows - 0.5
    x0, y0 = np.floor(ax).astype(int), np.floor(ay).astype(int)
    fx, fy = ax - x0, ay - y0
    x0, y0 = np.clip(x0, 0, cols - 2), np.clip(y0, 0, rows - 2)
    value = ((1 - fy) * ((1 - fx) * texture[y0, x0] + fx * texture[y0, x0 + 1])
             + fy * ((1 - fx) * texture[y0 + 1, x0] + fx * texture[y0 + 1, x0 + 1]))
    low, high = record["atlas"]["texture_stretch_dn"]
    dn = low + value / 255.0 * (high - low)
    distance, nearest = cKDTree(sim.vertices).query(np.asarray(mesh.vertices, np.float64))
    seen = np.zeros(len(ax), bool)
    for chart in record["atlas"]["charts"]:  # the blank chart of unseen faces is none of them
        (ox, oy), (w, h) = chart["offset"], chart["size"]
        camera = sim.cameras[chart["view"]]
        pix = camera.project(sim.vertices[nearest])
        seen |= ((ax >= ox) & (ax <= ox + w - 1) & (ay >= oy) & (ay <= oy + h - 1)
                 & (pix > 3).all(axis=1) & (pix < 1020).all(axis=1)
                 & sim.clear_of_boulder(camera, 0.3e-3)[nearest])
    error = np.abs(dn - sim.true_dn[nearest])[seen] / sim.dn_range
    print(f"\ndraped terrain: {seen.sum()} of {len(seen)} GLB vertices seen by their chart's "
          f"view, texture error median {np.median(error):.2%}, p95 "
          f"{np.percentile(error, 95):.2%}, RMS {np.sqrt(np.mean(error ** 2)):.2%}, max "
          f"{error.max():.2%} of the DN range")
    return dict(terrain=terrain, record=record, distance=distance, seen=seen, error=error)


def test_mi_images_are_draped_on_the_terrain_against_truth(draped):
    terrain, record = draped["terrain"], draped["record"]
    assert terrain.status == "done" and terrain.steps == {"drape": "computed"}
    assert len(record["images"]) == 4  # only the images of the terrain's frame
    assert all(im["vertices_textured"] > 0 for im in record["images"])
    assert draped["distance"].max() < 1e-6  # the GLB holds the terrain's own vertices
    assert draped["seen"].mean() > 0.3
    error = draped["error"]
    assert np.median(error) <= 0.01 and np.percentile(error, 95) <= 0.02
    assert np.sqrt(np.mean(error ** 2)) <= 0.02


def test_draped_glb_texture_within_2_percent_everywhere(draped):
    assert draped["error"].max() <= 0.02

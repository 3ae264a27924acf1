"""The sorter's mosaics of stereo pairs: consecutive sideways pairs of one overlapping cluster
are stereo stacks, and a mosaic stack names them; a late pair joins the stored ones."""

from __future__ import annotations

import pytest

from mitk_ops.pds import read_product
from mitk_ops.simulate_downlink import write_stereo_mosaic
from mitk_ops.stacks import MOSAIC_SUFFIX, join_stored_stacks, scan_downlink


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    root = tmp_path_factory.mktemp("mosaic-sort")
    members, sim = write_stereo_mosaic(root / "all", seed=5, binning=8)
    write_stereo_mosaic(root / "first", sim, stations=[0, 1, 2])
    write_stereo_mosaic(root / "late", sim, stations=[3])
    return root, members


def test_a_2x2_mosaic_of_pairs_is_four_pairs_and_a_mosaic(mosaic):
    root, members = mosaic
    stacks, quarantine = scan_downlink(root / "all")
    assert not quarantine
    pairs = [s for s in stacks if s.kind == "stereo"]
    (whole,) = [s for s in stacks if s.kind == "mosaic"]
    assert len(stacks) == 5
    # each pair is one station's left and right image, in clock order
    assert [[m.split("/")[-1] for m in p.members] for p in pairs] == [
        [m.split("/")[-1] for m in members[k:k + 2]] for k in range(0, 8, 2)]
    assert all(abs(p.baseline_mm - 15.0) < 0.1 for p in pairs)
    assert whole.pairs == [p.stack_id for p in pairs]
    assert whole.stack_id == pairs[0].stack_id + MOSAIC_SUFFIX and len(whole.members) == 8


def test_a_late_pair_joins_the_stored_pairs_mosaic(mosaic):
    root, _members = mosaic
    first, _ = scan_downlink(root / "first")
    stored = [s for s in first if s.kind == "stereo"]
    stored = [s.model_copy(update={"stack_id": f"stored-{k}"}) for k, s in enumerate(stored)]
    late, _ = scan_downlink(root / "late")
    assert [s.kind for s in late] == ["stereo"]  # alone, the late pair is just a pair
    joined = join_stored_stacks(late, stored)
    kinds = sorted(s.kind for s in joined.stacks)
    assert kinds == ["mosaic", "stereo"]  # the stored pairs are not redone
    (whole,) = [s for s in joined.stacks if s.kind == "mosaic"]
    (pair,) = [s for s in joined.stacks if s.kind == "stereo"]
    assert whole.pairs == ["stored-0", "stored-1", "stored-2", pair.stack_id]
    assert not joined.grown


@pytest.mark.slow
def test_images_at_other_standoffs_are_not_paired(tmp_path):
    """Four lone images of one target at different standoffs (the drape simulator's arm
    positions) overlap but are no stereo pairs: they stay one mosaic of singles."""
    from pathlib import Path

    from mitk_ops.camera import from_record
    from mitk_ops.simulate_downlink import write_terrain_scene

    mi = Path(__file__).parent / "data" / "mer" / "1m581290805ilfd2fcp2907m2m1.img"
    _, record = read_product(mi)
    pytest.importorskip("trimesh")
    write_terrain_scene(tmp_path, from_record(record.camera_model), seed=1, spacing_mm=4.0)
    stacks, quarantine = scan_downlink(tmp_path)
    assert not quarantine  # the terrain's mesh and JSON are not stray files
    assert [s.kind for s in stacks] in (["mosaic"], ["single"] * 4)
    assert all(s.pairs is None for s in stacks)

"""Sorting a downlink into stacks, against synthetic downlinks whose grouping is known."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mitk_ops.imageio import write_png
from mitk_ops.pds import read_product
from mitk_ops.pds_write import mi_like_camera_model, write_product
from mitk_ops.simulate_downlink import write_synthetic_downlink
from mitk_ops.stacks import group_plain_images, scan_downlink, sort_downlink

DATA = Path(__file__).parent / "data" / "mer"


@pytest.fixture(scope="module")
def downlink(tmp_path_factory):
    truth = write_synthetic_downlink(tmp_path_factory.mktemp("downlink"), seed=3)
    stacks, quarantine = scan_downlink(truth.folder)
    return truth, stacks, quarantine


def _relative(folder: Path, paths) -> tuple[str, ...]:
    return tuple(str(Path(p).relative_to(folder)) for p in paths)


def test_sorting_reproduces_the_true_grouping_exactly(downlink):
    truth, stacks, _quarantine = downlink
    found = {(s.kind, _relative(truth.folder, s.members)) for s in stacks}
    expected = {(kind, tuple(members)) for kind, members in truth.stacks}
    assert found == expected
    assert len(stacks) == len(truth.stacks) == 9


def test_every_bad_file_is_quarantined_with_its_reason(downlink):
    truth, stacks, quarantine = downlink
    reasons = {str(Path(q.path).relative_to(truth.folder)): q.reason for q in quarantine}
    assert set(reasons) == set(truth.quarantined)
    for path, word in truth.quarantined.items():
        assert word in reasons[path], (path, reasons[path])
    in_stacks = {m for s in stacks for m in s.members}
    assert not in_stacks & {q.path for q in quarantine}


def test_focus_stack_runs_far_to_near_with_the_farthest_as_reference(downlink):
    _truth, stacks, _quarantine = downlink
    focus = next(s for s in stacks if s.kind == "focus" and s.sequence_id == "p2907")
    assert focus.reference == 0
    assert focus.axis_distance_mm == pytest.approx([0, 3, 6, 9, 12], abs=1e-6)
    # taken near to far: the clock runs against the stack order
    sclks = [r.sclk for r in focus.records]
    assert sclks == sorted(sclks, reverse=True)
    assert (focus.rover, focus.sol, focus.camera, focus.filter) == (
        "opportunity", 5104, "MI", "MI_OPEN")


def test_stereo_pair_and_mosaic_baselines(downlink):
    _truth, stacks, _quarantine = downlink
    stereo = next(s for s in stacks if s.kind == "stereo")
    mosaic = next(s for s in stacks if s.kind == "mosaic")
    assert stereo.baseline_mm == pytest.approx(10.0, abs=1e-6)
    assert mosaic.baseline_mm == pytest.approx(44.0, abs=1e-6)
    assert mosaic.sol == 5105 and stereo.axis_distance_mm is None


def test_two_targets_in_one_sequence_are_two_stacks(downlink):
    _truth, stacks, _quarantine = downlink
    spirit = [s for s in stacks if s.rover == "spirit" and s.sol == 711]
    assert [s.kind for s in spirit] == ["focus", "focus"]
    assert len({s.stack_id for s in spirit}) == 2


@pytest.mark.slow
def test_stack_ids_are_stable_wherever_the_downlink_lies(downlink, tmp_path):
    truth, stacks, _quarantine = downlink
    moved = tmp_path / "elsewhere"
    shutil.copytree(truth.folder, moved)
    again, _q = scan_downlink(moved)
    assert [s.stack_id for s in again] == [s.stack_id for s in stacks]
    focus = next(s for s in stacks if s.sequence_id == "p2907" and s.kind == "focus")
    assert focus.stack_id == f"opportunity-sol5104-mi-p2907-{int(focus.records[-1].sclk)}"


def test_plain_images_go_by_folder_in_natural_order(downlink):
    truth, stacks, _quarantine = downlink
    plain = [s for s in stacks if s.source == "folder"]
    assert len(plain) == 1
    assert _relative(truth.folder, plain[0].members) == (
        "plain/target_a/img_1.png", "plain/target_a/img_2.png", "plain/target_a/img_10.png")
    assert plain[0].reference == 0 and plain[0].rover is None


def test_manifest_sets_the_order_of_plain_images(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png", "c.png", "d.png"):
        write_png(tmp_path / "imgs" / name, rng.integers(0, 255, (32, 32)).astype(np.uint8))
    (tmp_path / "stacks.json").write_text(json.dumps({"stacks": [
        {"members": ["imgs/c.png", "imgs/a.png"], "stack_id": "rock-1", "rover": "sim",
         "sol": 3},
        {"members": ["imgs/missing.png"]},
    ]}))
    stacks, quarantine = scan_downlink(tmp_path)
    assert [(s.stack_id, s.source) for s in stacks][0] == ("rock-1", "manifest")
    assert _relative(tmp_path, stacks[0].members) == ("imgs/c.png", "imgs/a.png")
    assert (stacks[0].rover, stacks[0].sol, stacks[0].kind) == ("sim", 3, "focus")
    # the files the manifest does not list still go by folder
    assert _relative(tmp_path, stacks[1].members) == ("imgs/b.png", "imgs/d.png")
    assert [Path(q.path).name for q in quarantine] == ["missing.png"]
    assert "listed in" in quarantine[0].reason


def test_a_broken_manifest_is_reported_and_folders_still_sorted(tmp_path):
    write_png(tmp_path / "x" / "a.png", np.zeros((32, 32), np.uint8))
    (tmp_path / "stacks.json").write_text("{not json")
    stacks, quarantine = scan_downlink(tmp_path)
    assert len(stacks) == 1 and stacks[0].source == "folder"
    assert quarantine[0].path.endswith("stacks.json")
    assert "cannot read the stacks manifest" in quarantine[0].reason


def test_a_misnamed_plain_image_is_quarantined(tmp_path):
    (tmp_path / "fake.png").write_bytes(b"GIF89a" + bytes(100))
    stacks, quarantine = group_plain_images([tmp_path / "fake.png"])
    assert stacks == [] and "bad signature" in quarantine[0].reason


def test_real_products_sort_into_singles_and_cropped_ones_are_quarantined():
    records = [read_product(p, labels_only=True)[1]
               for p in sorted(DATA.glob("*.img")) + sorted(DATA.glob("*.IMG"))]
    stacks, quarantine = sort_downlink(records)
    assert sorted(s.camera for s in stacks) == [
        "FRONT_HAZCAM_RIGHT", "MI", "NAVCAM_LEFT", "PANCAM_LEFT"]
    assert all(s.kind == "single" for s in stacks)
    assert sorted(Path(q.path).name for q in quarantine) == [
        "1M189529263EFF64KCP2977M2F1_cropped.IMG", "2M189392700EFFAL00P2977M2F1_cropped.IMG"]
    assert all("inside the label" in q.reason for q in quarantine)


def _mi(path: Path, sclk: float, center, **kw) -> Path:
    model = mi_like_camera_model(center, size=32, reference_index=[1, 2, 0, 0, 0])
    pixels = kw.pop("pixels", np.full((32, 32), 100, np.uint16))
    return write_product(path, pixels, rover="opportunity", sclk=sclk, sequence_id="p2907",
                         site=1, position=2, camera_model=model, **kw)


def test_same_product_id_with_different_content_is_a_duplicate(tmp_path):
    sclk = 581290805.0
    _mi(tmp_path / "a" / "X.IMG", sclk, [0, 0, 0])
    _mi(tmp_path / "b" / "X.IMG", sclk, [0, 0, 0.001])
    stacks, quarantine = scan_downlink(tmp_path)
    assert [len(s.members) for s in stacks] == [1]
    assert "duplicate PRODUCT_ID" in quarantine[0].reason and "different content" in (
        quarantine[0].reason)


def test_different_rover_frames_are_never_one_stack(tmp_path):
    base = 581290805.0
    _mi(tmp_path / "a.IMG", base, [0, 0, 0])
    model = mi_like_camera_model([0, 0, 0.003], size=32, reference_index=[1, 3, 0, 0, 0])
    write_product(tmp_path / "b.IMG", np.zeros((32, 32), np.uint16), rover="opportunity",
                  sclk=base + 60, sequence_id="p2907", site=1, position=3, camera_model=model)
    stacks, _q = scan_downlink(tmp_path)
    assert [s.kind for s in stacks] == ["single", "single"]


def test_check_pixels_finds_corruption_a_label_cannot_show(tmp_path):
    pixels = np.full((32, 32), 100, np.uint16)
    pixels[0, 0] = 60000
    _mi(tmp_path / "bad.IMG", 581290805.0, [0, 0, 0], pixels=pixels)
    _mi(tmp_path / "good.IMG", 581290865.0, [0, 0, 0.003])
    stacks, quarantine = scan_downlink(tmp_path)
    assert [len(s.members) for s in stacks] == [2] and quarantine == []
    stacks, quarantine = scan_downlink(tmp_path, check_pixels=True)
    assert [s.kind for s in stacks] == ["single"]
    assert "outside 0..4095" in quarantine[0].reason


def test_a_label_without_its_data_file_is_reported(tmp_path):
    _mi(tmp_path / "D.IMG", 581290805.0, [0, 0, 0], detached=True)
    (tmp_path / "D.IMG").unlink()
    stacks, quarantine = scan_downlink(tmp_path)
    assert stacks == [] and quarantine[0].path.endswith("D.LBL")
    assert "not found" in quarantine[0].reason


@pytest.mark.slow
def test_lone_image_beside_a_focus_stack_pairs_with_the_member_at_its_range(tmp_path):
    """A focus stack and one image 15 mm to its side (one sequence): the stack, and a stereo
    pair of that image with the stack member at its range, under the lone image's own id;
    the image arriving after the stack was stored gives the same pair, the stack untouched."""
    from mitk_ops.simulate_downlink import write_stereo_stack
    from mitk_ops.stacks import join_stored_stacks

    members, sim = write_stereo_stack(tmp_path / "all", seed=3, binning=4)
    stacks, quarantine = scan_downlink(tmp_path / "all")
    assert not quarantine
    focus = next(s for s in stacks if s.kind == "focus")
    pair = next(s for s in stacks if s.kind == "stereo")
    assert len(stacks) == 2 and len(focus.members) == len(sim.stack)
    names = [Path(m).name for m in members]
    assert [Path(m).name for m in pair.members] == [names[sim.left_index], names[-1]]
    assert pair.stack_id != focus.stack_id
    assert pair.baseline_mm == pytest.approx(15.0, abs=1.5)  # the arm's 1 mm error

    stored, _ = scan_downlink(_copy(tmp_path / "all", tmp_path / "first", members[:-1]))
    late, _ = scan_downlink(_copy(tmp_path / "all", tmp_path / "late", members[-1:]))
    assert [s.kind for s in stored] == ["focus"] and [s.kind for s in late] == ["single"]
    joined = join_stored_stacks(late, stored)
    assert [(s.kind, s.stack_id) for s in joined.stacks] == [("stereo", pair.stack_id)]
    assert not joined.grown


def _copy(source: Path, target: Path, members) -> Path:
    for member in members:
        for path in (source / member).parent.glob(Path(member).stem + ".*"):
            (target / Path(member).parent).mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target / Path(member).parent / path.name)
    return target

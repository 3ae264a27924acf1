"""``mitk inspect``: the records users check a downlink with, as text and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile

from flows import cli
from mitk_ops.simulate_downlink import write_synthetic_downlink

DATA = Path(__file__).parent / "data" / "mer"
MI = DATA / "1m581290805ilfd2fcp2907m2m1.img"
NAVCAM = DATA / "1n579700548ffld2fcp1981l0m1.img"
CROPPED = DATA / "1M189529263EFF64KCP2977M2F1_cropped.IMG"


@pytest.fixture
def mitk(capsys):
    """Run ``mitk ARGS`` through the real entry point; returns (status, stdout, stderr).

    The CLI imports only the chosen command's module: the others' need not be importable.
    """

    def run(*args: str):
        status = cli.main([str(a) for a in args])
        out = capsys.readouterr()
        return status, out.out, out.err

    return run


def test_text_record_of_the_real_mi_frame(mitk):
    status, out, err = mitk("inspect", MI)
    assert status == 0 and err == ""
    assert "opportunity sol 5104 (PLANET_DAY_NUMBER)  SCLK 581290805.246  MI" in out
    assert "sequence p2907  filter MI_OPEN (dust cover open)  exposure 163.84 ms" in out
    assert "camera model CAHVOR in ROVER_FRAME" in out and "f = 2368.5 px" in out


def test_json_has_the_documented_keys(mitk):
    status, out, _err = mitk("inspect", MI, NAVCAM, "--json")
    assert status == 0
    records = json.loads(out)
    assert [r["camera"] for r in records] == ["MI", "NAVCAM_LEFT"]
    mi = records[0]
    assert list(mi)[:9] == ["path", "rover", "sol", "sclk", "camera", "product_type",
                            "sequence_id", "filter", "camera_model"]
    assert (mi["rover"], mi["sol"], mi["sequence_id"], mi["product_type"]) == (
        "opportunity", 5104, "p2907", "ILF")
    assert mi["camera_model"]["type"] == "CAHVOR"
    assert mi["camera_model"]["C"] == [0.877059, -0.0972851, 0.222004]
    assert set("CAHVOR") <= set(mi["camera_model"])
    assert records[1]["camera_model"]["O"] is None  # CAHV


def test_pixels_option_reports_the_dn_range(mitk):
    status, out, _err = mitk("inspect", MI, "--json", "--pixels")
    assert status == 0
    record = json.loads(out)[0]
    assert (record["dn_min"], record["dn_max"]) == (0.0, 4094.0)


def test_bad_products_are_reported_and_the_rest_still_shown(mitk, tmp_path):
    missing = tmp_path / "gone.IMG"
    status, out, err = mitk("inspect", MI, missing, CROPPED, "--json")
    assert status == 2
    records = json.loads(out)
    assert [Path(r["path"]).name for r in records] == [MI.name, CROPPED.name]
    assert f"mitk inspect: error: {missing}: no such file" in err
    assert f"{CROPPED}: image pointer (byte 18432) lies inside the label" in err


@pytest.mark.slow
def test_stacks_of_a_synthetic_downlink(mitk, tmp_path):
    truth = write_synthetic_downlink(tmp_path / "inbox", seed=1, size=32)
    status, out, err = mitk("inspect", truth.folder, "--stacks", "--json")
    assert status == 2  # the downlink holds bad files on purpose
    payload = json.loads(out)
    assert len(payload["stacks"]) == len(truth.stacks)
    kinds = sorted(s["kind"] for s in payload["stacks"])
    assert kinds == sorted(kind for kind, _members in truth.stacks)
    quarantined = {str(Path(q["path"]).relative_to(truth.folder)) for q in payload["quarantine"]}
    # unreadable files are errors on stderr; readable-but-unusable ones are quarantined
    assert "bad/README.txt" in err and "resent/" in " ".join(quarantined)
    reported = quarantined | {p for p in truth.quarantined if str(truth.folder / p) in err}
    assert reported == set(truth.quarantined)


@pytest.mark.slow
def test_text_stacks_mark_the_reference(mitk, tmp_path):
    truth = write_synthetic_downlink(tmp_path / "inbox", seed=2, size=32)
    _status, out, _err = mitk("inspect", truth.folder, "--stacks")
    assert "9 stack(s)" in out
    assert "+0.00 mm along the axis" in out and "+12.00 mm along the axis" in out
    assert "quarantined " in out


def test_nothing_to_inspect_is_bad_usage(mitk, tmp_path):
    status, _out, err = mitk("inspect", tmp_path)
    assert status == 2 and "no products found" in err


def test_a_file_that_is_not_a_product_exits_2_naming_it(mitk, tmp_path):
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(bytes(range(256)) * 4)
    status, out, err = mitk("inspect", garbage)
    assert status == 2 and out == ""
    assert f"mitk inspect: error: {garbage}: no PDS3 label" in err
    status, out, err = mitk("inspect", garbage, "--json")
    assert status == 2 and json.loads(out) == []  # still a JSON document for scripts
    assert f"{garbage}: no PDS3 label" in err


def test_a_simulated_folder_is_one_stack_and_its_ground_truth_is_ignored(mitk, tmp_path):
    from mitk_ops.simulate import simulate_stack

    stack = simulate_stack(binning=8, n_images=3, seed=1)
    for k, image in enumerate(stack.images):
        tifffile.imwrite(tmp_path / f"image_{k}.tif", image)
    truth = tmp_path / "truth"
    truth.mkdir()
    (truth / "truth.json").write_text("{}")
    tifffile.imwrite(truth / "depth_mm.tif", stack.depth_mm.astype(np.float32))
    tifffile.imwrite(truth / "sharp_reference.tif", stack.images[0])
    (tmp_path / "notes.txt").write_text("operator notes\n")
    status, out, err = mitk("inspect", tmp_path, "--stacks", "--json")
    assert status == 0
    payload = json.loads(out)
    assert [len(s["members"]) for s in payload["stacks"]] == [3]
    assert payload["quarantine"] == []
    assert f"ignored {truth}: a simulator's ground truth" in err
    assert f"ignored {tmp_path / 'notes.txt'}: not an image or product" in err

"""``mitk stereo``: outputs on a simulated pair, ``--rectified``, and bad input (exit 2, nothing
written)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tifffile

from flows.cli import main
from mitk_ops.imageio import write_png, write_tiff
from mitk_ops.simulate_stereo import simulate_stereo_pair


def _model(model) -> dict:
    return {k: getattr(model, k).tolist() for k in "CAHV"}


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    pair = simulate_stereo_pair(seed=9, binning=2)
    write_tiff(folder / "left.tif", pair.left)
    write_tiff(folder / "right.tif", pair.right)
    cams = {"left.tif": _model(pair.left_model), "right": _model(pair.right_model_arm),
            "note": "extra keys are ignored"}
    (folder / "cams.json").write_text(json.dumps(cams))
    return folder, pair


def run_cli(*argv) -> int:
    return main(["stereo", *map(str, argv), "--quiet"])


@pytest.mark.slow
def test_writes_every_product(pair_files, tmp_path, capsys):
    folder, pair = pair_files
    out = tmp_path / "out"
    assert run_cli(folder / "left.tif", folder / "right.tif", "--cameras",
                   folder / "cams.json", "--out", out) == 0
    names = {p.name for p in out.iterdir()}
    assert names == {"disparity.tif", "xyz.tif", "mesh.glb", "mesh.ply", "mesh.obj", "mesh.mtl",
                     "mesh.png", "stereo.json"}
    xyz = tifffile.imread(out / "xyz.tif")
    assert xyz.shape == pair.left.shape + (3,) and xyz.dtype == np.float32
    ok = pair.overlap & np.isfinite(xyz[..., 2])
    assert ok.sum() > 0.9 * pair.overlap.sum()
    document = json.loads((out / "stereo.json").read_text())
    assert document["pose"]["baseline_length_source"].startswith("arm")
    assert len(document["inputs"]) == 3 and all(len(i["sha256"]) == 64 for i in document["inputs"])
    assert 0.9 <= document["coverage"] <= 1.0 and document["reliable"]
    disparity = tifffile.imread(out / "disparity.tif")
    assert disparity.dtype == np.float32 and np.nanmin(disparity) > 0
    assert "reconstructed" in capsys.readouterr().out
    assert not list(tmp_path.glob(".out.*"))  # no staging folder left behind


@pytest.mark.slow
def test_rectified_writes_disparity_only(tmp_path):
    from skimage import data

    left, right, truth = data.stereo_motorcycle()
    for name, image in (("l.png", left), ("r.png", right)):
        write_png(tmp_path / name, cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    out = tmp_path / "out"
    assert run_cli(tmp_path / "l.png", tmp_path / "r.png", "--rectified", "--min-disparity", 0,
                   "--max-disparity", 64, "--out", out) == 0
    assert [p.name for p in out.iterdir()] == ["disparity.tif"]
    disparity = tifffile.imread(out / "disparity.tif")
    known = np.isfinite(truth) & np.isfinite(disparity)
    assert np.median(np.abs(disparity[known] - truth[known])) < 0.5


def _assert_bad(capsys, out, *words):
    err = capsys.readouterr().err.strip()
    assert err.startswith("mitk stereo: error:") and len(err.splitlines()) == 1
    for word in words:
        assert word in err
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))


def test_no_camera_models(pair_files, tmp_path, capsys):
    folder, _ = pair_files
    out = tmp_path / "out"
    assert run_cli(folder / "left.tif", folder / "right.tif", "--out", out) == 2
    _assert_bad(capsys, out, "no camera model", "--rectified")


def test_identical_images(pair_files, tmp_path, capsys):
    folder, _ = pair_files
    out = tmp_path / "out"
    assert run_cli(folder / "left.tif", folder / "left.tif", "--cameras", folder / "cams.json",
                   "--out", out) == 2
    _assert_bad(capsys, out, "identical")


def test_nan_image(pair_files, tmp_path, capsys):
    folder, pair = pair_files
    bad = pair.right.astype(np.float32)
    bad[5:9, 5:9] = np.nan
    write_tiff(tmp_path / "right.tif", bad)
    out = tmp_path / "out"
    assert run_cli(folder / "left.tif", tmp_path / "right.tif", "--cameras",
                   folder / "cams.json", "--out", out) == 2
    _assert_bad(capsys, out, "right.tif", "NaN")


@pytest.mark.slow
def test_non_overlapping_pair(pair_files, tmp_path, capsys):
    folder, _ = pair_files
    other = simulate_stereo_pair(seed=10, binning=2)
    write_tiff(tmp_path / "right.tif", other.right)
    out = tmp_path / "out"
    assert run_cli(folder / "left.tif", tmp_path / "right.tif", "--cameras",
                   folder / "cams.json", "--out", out) == 2
    _assert_bad(capsys, out, "overlap")


def test_bad_camera_json(pair_files, tmp_path, capsys):
    folder, _ = pair_files
    (tmp_path / "cams.json").write_text(json.dumps({"left": {"C": [0, 0, 0]}}))
    out = tmp_path / "out"
    assert run_cli(folder / "left.tif", folder / "right.tif", "--cameras",
                   tmp_path / "cams.json", "--out", out) == 2
    _assert_bad(capsys, out, "cams.json")


@pytest.mark.slow
def test_models_from_pds3_labels(tmp_path):
    from mitk_ops.simulate_downlink import write_stereo_pair

    members, pair = write_stereo_pair(tmp_path / "inbox", seed=12, binning=2)
    out = tmp_path / "out"
    left, right = (tmp_path / "inbox" / m for m in members)
    assert run_cli(left, right, "--out", out) == 0
    document = json.loads((out / "stereo.json").read_text())
    # the labels' models are in the rover frame: the pair's spot is added to the simulator's
    assert document["left_model"]["C"] == pytest.approx([0.9, 0.4, 0.2], abs=1e-9)
    assert document["pose"]["n_inliers"] > 100 and document["reliable"]
    assert tifffile.imread(out / "xyz.tif").shape == pair.left.shape + (3,)

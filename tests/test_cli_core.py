"""`mitk simulate`, `mitk register` and `mitk merge` as docs/design.md specifies them."""

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
import tifffile

from flows.cli import main
from mitk_ops.metrics import homography_error_rms, psnr
from mitk_ops.simulate import simulate_stack
from tests.conftest import MI_FRAME


@pytest.fixture(scope="module")
def simulated_dir(tmp_path_factory):
    """A rough rock at 512x512 (binning 2): enough defocus for the merge to matter."""
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(out), "--binning", "2", "--seed", "3", "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def flat_dir(tmp_path_factory):
    """A flat target at 256x256, whose true homographies are exact."""
    out = tmp_path_factory.mktemp("flat")
    argv = ["simulate", "--out", str(out), "--binning", "4", "--relief-mm", "0", "--quiet"]
    assert main(argv) == 0
    return out


def images_of(folder):
    return sorted(str(p) for p in folder.glob("image_*.tif"))


def test_simulate_writes_a_stack_and_its_ground_truth(simulated_dir):
    assert len(images_of(simulated_dir)) == 5
    truth = json.loads((simulated_dir / "truth" / "truth.json").read_text())
    assert truth["reference"] == 0 and len(truth["images"]) == 5
    image = tifffile.imread(simulated_dir / "image_0.tif")
    assert image.dtype == np.uint16 and image.shape == (512, 512) and image.max() <= 4095
    assert np.load(simulated_dir / "truth" / "map_1.npy").shape == (512, 512, 2)


@pytest.mark.slow
def test_register_writes_registration_json_in_input_order(flat_dir, tmp_path):
    out = tmp_path / "reg"
    assert main(["register", *images_of(flat_dir), "--out", str(out), "--quiet"]) == 0
    document = json.loads((out / "registration.json").read_text())
    truth = json.loads((flat_dir / "truth" / "truth.json").read_text())
    assert document["reference"] == 0
    assert [e["path"] for e in document["images"]] == images_of(flat_dir)
    for entry, true in zip(document["images"], truth["images"], strict=True):
        assert set(entry) >= {"path", "homography_ref_to_img", "gain", "offset", "rms_dn"}
        error = homography_error_rms(
            np.array(entry["homography_ref_to_img"]),
            np.array(true["homography_ref_to_img"]),
            (256, 256),
        )
        assert error < 0.02
    registered = tifffile.imread(out / "registered_3.tif")
    assert registered.dtype == np.float32 and registered.shape == (256, 256)


@pytest.mark.slow
def test_merge_writes_merge_maps_and_depth_index(simulated_dir, tmp_path):
    merged_path = tmp_path / "merged.tif"
    index_path = tmp_path / "index.tif"
    maps = tmp_path / "maps"
    argv = [
        "merge",
        *images_of(simulated_dir),
        "--out",
        str(merged_path),
        "--maps",
        str(maps),
        "--depth-index",
        str(index_path),
        "--quiet",
    ]
    assert main(argv) == 0
    merged = tifffile.imread(merged_path)
    assert merged.dtype == np.uint16 and merged.shape == (512, 512)
    sharp = tifffile.imread(simulated_dir / "truth" / "sharp_reference.tif")
    reference = tifffile.imread(simulated_dir / "image_0.tif")
    inner = np.zeros(sharp.shape, bool)
    inner[16:-16, 16:-16] = True
    assert psnr(merged, sharp, inner) > psnr(reference, sharp, inner) + 3.0
    index = tifffile.imread(index_path)
    assert index.dtype == np.uint8 and index.max() <= 4 and len(np.unique(index)) >= 2
    assert sorted(p.name for p in maps.iterdir()) == [
        "map_0.npy",
        "map_1.npy",
        "map_2.npy",
        "map_3.npy",
        "map_4.npy",
        "registration.json",
    ]


@pytest.mark.slow
def test_merge_outputs_are_readable_by_others_under_umask_022(flat_dir, tmp_path):
    previous = os.umask(0o022)
    try:
        argv = ["merge", *images_of(flat_dir), "--out", str(tmp_path / "merged.tif")]
        argv += ["--maps", str(tmp_path / "maps"), "--quiet"]
        assert main(argv) == 0
    finally:
        os.umask(previous)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(files) == 1 + 5 + 1  # merged, five maps, registration.json
    assert {oct(stat.S_IMODE(p.stat().st_mode)) for p in files} == {oct(0o644)}
    assert stat.S_IMODE((tmp_path / "maps").stat().st_mode) == 0o755


def run_cli(*argv, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "flows.cli", *argv, "--quiet"],
        capture_output=True,
        text=True,
        cwd=cwd,
    )


def write(path, array):
    tifffile.imwrite(path, array)
    return str(path)


@pytest.fixture(scope="module")
def small_images():
    return simulate_stack(n_images=2, binning=4, seed=21).images


def assert_bad_input(result, name, out_dir):
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr  # one line, no traceback
    assert name in lines[0]
    assert not out_dir.exists() or not any(out_dir.iterdir())  # nothing written half-way


def test_images_of_different_sizes_exit_2_naming_the_file(small_images, tmp_path):
    a = write(tmp_path / "a.tif", small_images[0])
    b = write(tmp_path / "small.tif", small_images[1][:128, :128])
    out = tmp_path / "out"
    assert_bad_input(run_cli("register", a, b, "--out", str(out)), "small.tif", out)


def test_a_single_image_exits_2(small_images, tmp_path):
    a = write(tmp_path / "only.tif", small_images[0])
    out = tmp_path / "out"
    assert_bad_input(run_cli("merge", a, "--out", str(out / "m.tif")), "only.tif", out)


def test_a_flat_image_exits_2_naming_it(small_images, tmp_path):
    a = write(tmp_path / "a.tif", small_images[0])
    b = write(tmp_path / "black.tif", np.zeros_like(small_images[1]))
    out = tmp_path / "out"
    assert_bad_input(run_cli("merge", a, b, "--out", str(out / "m.tif")), "black.tif", out)


@pytest.mark.slow
def test_non_overlapping_images_exit_2(small_images, tmp_path):
    other = simulate_stack(n_images=1, binning=4, seed=77).images[0]
    a = write(tmp_path / "a.tif", small_images[0])
    b = write(tmp_path / "elsewhere.tif", other)
    out = tmp_path / "out"
    assert_bad_input(run_cli("register", a, b, "--out", str(out)), "elsewhere.tif", out)


def test_a_nan_filled_float_tiff_exits_2(small_images, tmp_path):
    a = write(tmp_path / "a.tif", small_images[0])
    bad = small_images[1].astype(np.float32)
    bad[:] = np.nan
    b = write(tmp_path / "nan.tif", bad)
    out = tmp_path / "out"
    assert_bad_input(run_cli("merge", a, b, "--out", str(out / "m.tif")), "nan.tif", out)


def test_a_missing_file_exits_2(tmp_path):
    out = tmp_path / "out"
    result = run_cli(
        "register", str(tmp_path / "a.tif"), str(tmp_path / "nope.tif"), "--out", str(out)
    )
    assert_bad_input(result, "a.tif", out)


@pytest.mark.slow
def test_pds3_products_are_accepted_directly(tmp_path):
    """The real MI frame and a moved copy of it register through the PDS3 reader."""
    from mitk_ops.imageio import read_image

    frame = read_image(MI_FRAME)
    # an exact subpixel shift (Fourier phase ramp): moved(x) = frame(x + d), so the reference
    # pixel x is at x - d in the moved image
    ky = np.fft.fftfreq(1024)[:, None]
    kx = np.fft.fftfreq(1024)[None, :]
    ramp = np.exp(2j * np.pi * (kx * 3.25 + ky * -2.5))
    moved = np.clip(np.real(np.fft.ifft2(np.fft.fft2(frame) * ramp)), 0, 4095)
    moved_path = write(tmp_path / "moved.tif", moved.astype(np.uint16))
    out = tmp_path / "reg"
    assert main(["register", str(MI_FRAME), moved_path, "--out", str(out), "--quiet"]) == 0
    h = np.array(
        json.loads((out / "registration.json").read_text())["images"][1]["homography_ref_to_img"]
    )
    truth = np.array([[1, 0, -3.25], [0, 1, 2.5], [0, 0, 1.0]])
    assert homography_error_rms(h, truth, (1024, 1024)) <= 0.02


def test_help_lists_the_commands():
    result = subprocess.run(
        [sys.executable, "-m", "flows.cli", "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0
    for command in ("simulate", "register", "merge", "inspect", "browse"):
        assert command in result.stdout


def test_simulate_refuses_a_shadow_on_an_image_that_does_not_exist(tmp_path):
    out = tmp_path / "sim"
    result = run_cli("simulate", "--out", str(out), "--n-images", "2", "--shadow", "7")
    assert result.returncode == 2 and "--shadow" in result.stderr
    assert not out.exists()


def test_depth_mm_without_camera_models_exits_2_before_any_work(small_images, tmp_path):
    a = write(tmp_path / "a.tif", small_images[0])
    b = write(tmp_path / "b.tif", small_images[1])
    out = tmp_path / "out"
    result = run_cli("merge", a, b, "--out", str(out / "m.tif"), "--depth-mm", str(out / "d.tif"))
    assert_bad_input(result, "a.tif", out)


@pytest.mark.slow
def test_an_unmatched_pattern_or_a_folder_is_named_not_counted(tmp_path):
    missing = run_cli("merge", str(tmp_path / "image_*.tif"), "--out", str(tmp_path / "m.tif"))
    assert missing.returncode == 2
    assert f"{tmp_path / 'image_*.tif'}: no such file" in missing.stderr
    folder = run_cli("merge", str(tmp_path), "--out", str(tmp_path / "m.tif"))
    assert folder.returncode == 2 and f"{tmp_path}: is a folder" in folder.stderr

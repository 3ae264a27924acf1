"""``mitk shadow IMG --out DIR``: the products docs/design.md promises, and exit 2 on bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tifffile

from flows.cli import main
from mitk_ops.imageio import write_tiff
from mitk_ops.simulate_sensor import add_sensor_noise
from mitk_ops.simulate_shadow import apply_shadow, cast_shadow_matte, textured_scene
from tests.conftest import MI_FRAME

SHAPE = (384, 384)


@pytest.fixture(scope="module")
def shadowed_tiff(tmp_path_factory):
    """A 16-bit TIFF of a textured scene with a soft cast shadow, and its true matte."""
    matte = cast_shadow_matte(SHAPE, coverage=0.3, penumbra_px=6.0, seed=2)
    lit = textured_scene(SHAPE, 2000.0, 300.0, seed=3)
    image = add_sensor_noise(apply_shadow(lit, matte, 0.35, 40.0), np.random.default_rng(2))
    path = tmp_path_factory.mktemp("in") / "shadowed.tif"
    write_tiff(path, image)
    return path, matte


def read_products(out):
    mask = cv2.imread(str(out / "shadow_mask.png"), cv2.IMREAD_UNCHANGED)
    matte = tifffile.imread(out / "shadow_matte.tif")
    corrected = tifffile.imread(out / "corrected.tif")
    document = json.loads((out / "shadow.json").read_text())
    return mask, matte, corrected, document


def test_shadow_writes_mask_matte_corrected_and_parameters(shadowed_tiff, tmp_path, capsys):
    path, true_matte = shadowed_tiff
    out = tmp_path / "out"
    assert main(["shadow", str(path), "--out", str(out)]) == 0
    assert "shadow over" in capsys.readouterr().out
    mask, matte, corrected, document = read_products(out)
    assert mask.dtype == np.uint8 and mask.shape == SHAPE
    assert set(np.unique(mask)) == {0, 255}
    truth = true_matte >= 0.5
    shadow = mask == 255
    assert (shadow & truth).sum() / (shadow | truth).sum() > 0.95
    assert matte.dtype == np.float32 and 0 <= matte.min() and matte.max() <= 1
    np.testing.assert_array_equal(matte >= 0.5, shadow)
    assert corrected.dtype == np.float32 and corrected.shape == SHAPE
    # DN units kept: the shadowed part is brought up to the lit level
    assert corrected[truth].mean() == pytest.approx(corrected[~truth].mean(), rel=0.1)
    assert document["has_shadow"] is True
    assert document["input"]["path"] == str(path)
    assert len(document["input"]["sha256"]) == 64
    assert {"weights", "means_dn", "sigmas_dn", "is_bimodal"} <= set(document["mixture"])
    assert {"gain", "offset_dn", "band_px", "matte"} <= set(document["correction"])
    assert not list(out.glob("*.tmp"))  # atomic writes leave nothing behind


def test_shadow_on_the_real_pds_frame(tmp_path):
    out = tmp_path / "real"
    assert main(["shadow", str(MI_FRAME), "--out", str(out)]) == 0
    mask, matte, corrected, document = read_products(out)
    assert mask.shape == (1024, 1024)
    assert 0.73 < (mask == 255).mean() < 0.83  # all but the lit upper right
    assert document["has_shadow"] and document["pixels"]["missing"] > 0


def test_image_without_shadow_is_reported_not_invented(tmp_path, capsys):
    lit = textured_scene(SHAPE, 2000.0, 300.0, seed=9)
    path = tmp_path / "lit.tif"
    write_tiff(path, lit)
    out = tmp_path / "out"
    assert main(["shadow", str(path), "--out", str(out)]) == 0
    assert "no shadow" in capsys.readouterr().out
    mask, matte, corrected, document = read_products(out)
    assert not mask.any() and not matte.any()
    np.testing.assert_array_equal(corrected, lit)
    assert document["has_shadow"] is False and document["reason"].startswith("no shadow")


def test_missing_file_exits_2_naming_it(tmp_path, capsys):
    missing = tmp_path / "nope.tif"
    assert main(["shadow", str(missing), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file" in err
    assert not (tmp_path / "out").exists()


def test_corrupt_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"not a tiff at all")
    assert main(["shadow", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert str(bad) in capsys.readouterr().err


def test_out_that_is_a_file_exits_2(shadowed_tiff, tmp_path, capsys):
    path, _ = shadowed_tiff
    target = tmp_path / "taken"
    target.write_text("x")
    assert main(["shadow", str(path), "--out", str(target)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_mitk_merge_names_each_image_whose_shadow_it_corrected(tmp_path, capsys):
    from mitk_ops.simulate import simulate_stack

    stack = simulate_stack(n_images=3, relief_mm=0.0, binning=4, seed=31, shadow_images=(1,),
                           shadow_coverage=0.25)
    paths = []
    for i, image in enumerate(stack.images):
        paths.append(str(tmp_path / f"image_{i}.tif"))
        tifffile.imwrite(paths[-1], np.asarray(image, np.float32))
    assert main(["merge", *paths, "--out", str(tmp_path / "merged.tif")]) == 0
    err = capsys.readouterr().err
    assert err.count("cast shadow corrected") == 1
    line = next(x for x in err.splitlines() if "cast shadow corrected" in x)
    assert "image_1.tif" in line
    fraction = float(line.split("(")[1].split("%")[0]) / 100
    assert abs(fraction - 0.25) < 0.08  # the simulated shadow's share of the frame


def test_a_boundary_that_still_shows_is_a_caution_on_stderr_and_in_the_record(
    shadowed_tiff, tmp_path, capsys, monkeypatch
):
    import mitk_ops.shadow.removal

    monkeypatch.setattr(mitk_ops.shadow.removal, "SEAM_CAUTION", 0.0)  # every boundary
    path, _ = shadowed_tiff
    out = tmp_path / "out"
    assert main(["shadow", str(path), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "shadow over" in captured.out and "matte)" in captured.out
    assert captured.err.startswith(f"CAUTION: {path}: the corrected shadow boundary")
    document = json.loads((out / "shadow.json").read_text())
    assert document["seam"]["caution"] in captured.err


@pytest.mark.slow
def test_a_faint_texture_is_corrected_with_the_band_matte_and_says_how_well(tmp_path, capsys):
    from mitk_ops.metrics import boundary_error_ratio
    from mitk_ops.simulate_shadow import zoo_shadow_scene

    scene = zoo_shadow_scene(6)  # 1/f^2 rock, smooth outline (tuning zoo)
    path = tmp_path / "faint.tif"
    write_tiff(path, scene.observed)
    out = tmp_path / "out"
    assert main(["shadow", str(path), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "(band matte)" in captured.out and "CAUTION" not in captured.err
    _mask, _matte, corrected, document = read_products(out)
    assert document["seam"]["matte"] == "band"
    assert document["seam"]["visibility"] < 3.0
    width = scene.description["width_px"][1]
    assert boundary_error_ratio(scene.matte, scene.lit, corrected, width) <= 1.3


@pytest.mark.slow
def test_a_forced_outline_fit_on_a_faint_texture_is_cautioned(tmp_path, capsys):
    from mitk_ops.simulate_shadow import zoo_shadow_scene

    scene = zoo_shadow_scene(16)  # 1/f^2 rock (tuning zoo): the outline fit's seam shows
    path = tmp_path / "faint.tif"
    write_tiff(path, scene.observed)
    out = tmp_path / "out"
    assert main(["shadow", str(path), "--matte", "outline", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "(outline matte)" in captured.out
    assert captured.err.startswith(f"CAUTION: {path}: the corrected shadow boundary still shows")
    document = json.loads((out / "shadow.json").read_text())
    assert document["parameters"]["matte_method"] == "outline"
    assert document["seam"]["visibility"] > 10


def test_an_unknown_matte_is_refused_by_the_parser(shadowed_tiff, tmp_path):
    path, _ = shadowed_tiff
    with pytest.raises(SystemExit) as exit_info:
        main(["shadow", str(path), "--matte", "closed-form", "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2

"""The compression study on simulated stacks: codecs hit their rates, the curves are monotone,
the lossless limit changes nothing, the recommendation is reproducible across seeds.

Tuning seeds (looked at while building): 1, 2. Validation seeds: 101-103. Small frames
(binning 4, 256 x 256) for speed: per-pixel texture is coarser there than on full MI frames,
so their recommended rate is a test figure, not the MI's (bench/bench_plan.py has 1024^2).
"""

import json

import cv2
import numpy as np
import pytest
import tifffile

from flows.cli import main
from mitk_ops.compression import (
    RateResult,
    compare_runs,
    compress_jpeg,
    compress_jpeg2000,
    compression_study,
    high_frequency_loss,
    near_miss,
    recommend,
)
from mitk_ops.errors import BadInputError
from mitk_ops.metrics import psnr
from mitk_ops.process import process_stack
from mitk_ops.simulate import simulate_stack

RATES = (0.5, 1.0, 2.0, 4.0, 8.0)
VALIDATION_SEEDS = (101, 102, 103)


@pytest.fixture(scope="module")
def small_stack():
    return simulate_stack(n_images=3, relief_mm=8.0, binning=4, seed=101)


def test_codecs_hit_the_target_rate_and_keep_12_bits(small_stack):
    image = small_stack.images[1]
    for rate in (0.5, 1.0, 2.0, 4.0):
        j2k = compress_jpeg2000(image, rate)
        assert rate - 0.05 <= j2k.bits_per_pixel <= rate
        jpeg = compress_jpeg(image, rate)
        assert jpeg.bits_per_pixel <= rate
        assert jpeg.bits_per_pixel >= 0.7 * rate  # the quality bisection does not undershoot
    # 16-bit container: 12-bit values survive, and more bits give a closer copy
    assert compress_jpeg2000(image, 4.0).decoded.max() > 1000
    errors = [np.abs(compress_jpeg2000(image, r).decoded - image).mean() for r in RATES[:4]]
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False))
    lossless = compress_jpeg2000(image, 12.0)
    assert lossless.lossless and np.array_equal(lossless.decoded, image)
    # the square-root table costs JPEG about the shot noise at best (~45-55 dB)
    assert 45 < psnr(compress_jpeg(image, 12.0).decoded, image) < 60


def test_codecs_refuse_images_that_are_not_raw_dn():
    with pytest.raises(BadInputError, match="not integers"):
        compress_jpeg2000(np.full((32, 32), 10.5, np.float32), 2.0)
    with pytest.raises(BadInputError, match="0..65535"):
        compress_jpeg(np.full((32, 32), -1.0), 2.0)


def test_high_frequency_loss_counts_lost_detail_not_added_noise():
    rng = np.random.default_rng(5)
    detail = rng.normal(2000, 100, (128, 128)).astype(np.float32)
    noisy = detail + rng.normal(0, 100, detail.shape).astype(np.float32)
    assert abs(high_frequency_loss(noisy, detail)) < 0.05  # noise is not lost detail
    assert high_frequency_loss(cv2.GaussianBlur(detail, (0, 0), 1.0), detail) > 0.5


@pytest.mark.slow
def test_lossless_limit_gives_zero_difference(small_stack):
    """The uncompressed limit: a decompressed-identical stack processed again is identical."""
    baseline = process_stack(small_stack.images)
    decoded = [compress_jpeg2000(im, 12.0) for im in small_stack.images]
    assert all(d.lossless for d in decoded)
    again = process_stack([d.decoded for d in decoded])
    measures = compare_runs(baseline, again, 0)
    assert measures["registration_diff_px"] == 0.0
    assert measures["map_epe_diff_px"] == 0.0
    assert measures["merge_psnr_db"] > 190  # the 1e-12 MSE floor: identical merges
    assert measures["high_frequency_loss"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.slow
def test_rates_that_decode_to_the_same_stack_share_one_run(small_stack):
    """JPEG at its top quality for both targets, JPEG 2000 lossless at 12 bpp: the path runs
    once per distinct decoded stack, and rates sharing a stack report the same figures."""
    study = compression_study(small_stack.images, rates=[8.0, 12.0])
    stacks = {tuple(np.asarray(compress(im, rate).decoded, np.float32).tobytes()
                    for im in small_stack.images)
              for compress in (compress_jpeg2000, compress_jpeg) for rate in (8.0, 12.0)}
    stacks.add(tuple(np.asarray(im, np.float32).tobytes() for im in small_stack.images))
    assert study.n_runs == len(stacks) < 1 + 4
    top_8, top_12 = study.jpeg
    assert top_8.bits_per_pixel == top_12.bits_per_pixel
    assert top_8.registration_diff_px == top_12.registration_diff_px
    assert top_8.merge_psnr_db == top_12.merge_psnr_db
    lossless = study.rates[-1]
    assert lossless.lossless and lossless.registration_diff_px == 0.0


@pytest.mark.slow
def test_curves_are_monotone_in_rate_and_the_recommendation_is_reproducible():
    recommended, report = [], []
    for seed in VALIDATION_SEEDS:
        stack = simulate_stack(n_images=3, relief_mm=8.0, binning=4, seed=seed)
        study = compression_study(stack.images, rates=RATES, codecs=["jpeg2000"])
        curves = {
            name: np.array([getattr(r, name) for r in study.rates])
            for name in ("registration_diff_px", "map_epe_diff_px", "merge_psnr_db")
        }
        report.append(
            f"seed {seed}: "
            + ", ".join(
                f"{r.target_bits_per_pixel:g} bpp {r.registration_diff_px:.4f} px "
                f"{r.merge_psnr_db:.1f} dB"
                for r in study.rates
            )
            + f" -> {study.recommended_bits_per_pixel}"
        )
        assert np.all(np.diff(curves["registration_diff_px"]) < 0), report[-1]
        assert np.all(np.diff(curves["map_epe_diff_px"]) < 0), report[-1]
        assert np.all(np.diff(curves["merge_psnr_db"]) > 0), report[-1]
        hf = np.array([r.high_frequency_loss for r in study.rates])
        assert np.all(np.diff(hf) < 0.01), report[-1]  # down to zero, then noise about it
        assert study.baseline_converged
        recommended.append(study.recommended_bits_per_pixel)
    print("\n".join(report))
    assert len(set(recommended)) == 1, report  # the same rate on every seed


@pytest.mark.slow
def test_plan_compression_cli_writes_the_study(tmp_path, capsys, small_stack):
    paths = []
    for i, image in enumerate(small_stack.images):
        paths.append(str(tmp_path / f"image_{i}.tif"))
        tifffile.imwrite(paths[-1], image)
    out = tmp_path / "study"
    argv = ["plan", "compression", *paths, "--rates", "1,4", "--codecs", "jpeg2000,jpeg"]
    assert main([*argv, "--out", str(out), "--no-shadow", "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "recommended:" in table and "jpeg2000" in table
    document = json.loads((out / "plan.json").read_text())
    assert [r["bits_per_pixel"] < 1.01 for r in document["rates"]] == [True, False]
    assert {"bits_per_pixel", "registration_diff_px", "merge_psnr_db"} <= set(document["rates"][0])
    assert document["recommended_bits_per_pixel"] in (1.0, 4.0, None)
    assert len(document["jpeg"]) == 2 and len(document["inputs"][0]["sha256"]) == 64
    assert cv2.imread(str(out / "plan_compression.png")).shape[:2] == (420, 1120)


def test_plan_compression_cli_names_bad_files(tmp_path, capsys):
    good = np.random.default_rng(0).integers(0, 4096, (64, 64)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "a.tif", good)
    tifffile.imwrite(tmp_path / "b.tif", good.astype(np.float32) + 0.25)
    assert main(["plan", "compression", str(tmp_path / "a.tif"), str(tmp_path / "b.tif")]) == 2
    assert "b.tif" in capsys.readouterr().err
    argv = ["plan", "compression", str(tmp_path / "a.tif"), str(tmp_path / "a.tif")]
    assert main([*argv, "--codecs", "ecw"]) == 2
    assert "ecw" in capsys.readouterr().err


def _rate(bpp, registration_px, psnr_db):
    within = registration_px <= 0.05 and psnr_db >= 40
    return RateResult("jpeg2000", bpp, bpp, False, psnr_db, registration_px, 0.0, psnr_db, 0.0,
                      within)  # fmt: skip


def test_recommendation_is_the_lowest_rate_from_which_every_higher_one_passes():
    results = [_rate(0.5, 0.04, 39.8), _rate(1, 0.06, 41), _rate(2, 0.02, 44), _rate(4, 0.01, 50)]
    assert recommend(results) == 2  # 1 bpp passes PSNR but not registration
    assert recommend([_rate(1, 0.2, 30)]) is None
    assert near_miss(results[0], 0.05, 40.0)  # 0.2 dB short
    assert not near_miss(_rate(0.5, 0.04, 38.0), 0.05, 40.0)
    assert not near_miss(results[2], 0.05, 40.0)  # passing is no miss

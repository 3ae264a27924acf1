"""Shadow detection and correction: what it must show, against ground truth.

Simulated scenes are textured like the lit part of the real MI frame (equal contrast per
octave, ~300 DN at 2000 DN), shadowed by an arm-like occluder with a soft edge, with the MI's
shot, read and quantisation noise (`mitk_ops.simulate.add_sensor_noise`).
"""

from __future__ import annotations

import json
from functools import cache

import cv2
import numpy as np
import pytest

from mitk_ops.errors import BadInputError
from mitk_ops.imageio import read_image
from mitk_ops.metrics import boundary_bands, boundary_error_ratio
from mitk_ops.shadow import (
    absorb_small_regions,
    apply_correction,
    boundary_weights,
    correct_shadow,
    count_isolated,
    fit_histogram_mixture,
    label_shadow,
    label_shadow_ml,
    remove_shadow,
    signed_distance,
)
from mitk_ops.shadow.matte import estimate_outline
from mitk_ops.shadow.outline import refine_outline
from mitk_ops.simulate_sensor import add_sensor_noise
from mitk_ops.simulate_shadow import (
    apply_shadow,
    cast_shadow_matte,
    penumbra_sigma,
    shadowed_scene,
    textured_scene,
)
from tests.conftest import MI_FRAME

SHAPE = (512, 512)
TRANSMISSION = 0.35  # skylight left in the shadow
SHADOW_OFFSET_DN = 40.0  # scattered light in the shadow
TRUE_GAIN = 1.0 / TRANSMISSION
TRUE_OFFSET = -SHADOW_OFFSET_DN / TRANSMISSION


@cache
def scene(penumbra_px: float, seed: int = 0, transmission: float = TRANSMISSION,
          texture_dn: float = 300.0):
    """(true matte, lit radiance, observed image) of a simulated cast shadow."""
    simulated = shadowed_scene(SHAPE, penumbra_px, seed, transmission=transmission,
                               offset_dn=SHADOW_OFFSET_DN, texture_dn=texture_dn)
    return simulated.matte, simulated.lit, simulated.observed


@cache
def result(penumbra_px: float, seed: int = 0):
    return remove_shadow(scene(penumbra_px, seed)[2])


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@cache
def real_frame() -> np.ndarray:
    return read_image(MI_FRAME)


@cache
def real_result():
    return remove_shadow(real_frame())


# --------------------------------------------------------------------------- mixture


def test_histogram_em_recovers_the_two_populations():
    rng = np.random.default_rng(0)
    shadow = rng.normal(700.0, 100.0, 300_000)
    lit = rng.normal(2000.0, 300.0, 700_000)
    fit = fit_histogram_mixture(np.concatenate([shadow, lit]).reshape(1000, 1000))
    assert fit.is_bimodal
    np.testing.assert_allclose(fit.weights, [0.3, 0.7], atol=0.005)
    np.testing.assert_allclose(fit.means, [700.0, 2000.0], rtol=0.005)
    np.testing.assert_allclose(fit.sigmas, [100.0, 300.0], rtol=0.02)
    assert 900 < fit.threshold < 1200


@pytest.mark.slow
def test_histogram_em_gives_the_pixel_em_fit():
    """EM on 256 bin centres weighted by counts = EM on every pixel (here 200k of them)."""
    image = scene(8.0)[2]
    fit = fit_histogram_mixture(image)
    x = image.ravel().astype(np.float64)[::1]
    w, mu, s = fit.weights.copy(), fit.means * [0.9, 1.1], fit.sigmas * 1.3  # start elsewhere
    for _ in range(300):
        logp = np.log(w)[:, None] - np.log(s)[:, None] - 0.5 * ((x - mu[:, None]) / s[:, None]) ** 2
        r = np.exp(logp - np.logaddexp(logp[0], logp[1]))
        nk = r.sum(axis=1)
        w, mu = nk / x.size, (r * x).sum(axis=1) / nk
        s = np.sqrt((r * (x - mu[:, None]) ** 2).sum(axis=1) / nk)
    np.testing.assert_allclose(fit.weights, w, atol=0.002)
    np.testing.assert_allclose(fit.means, mu, rtol=0.003)
    np.testing.assert_allclose(fit.sigmas, s, rtol=0.01)


@pytest.mark.parametrize(
    "name",
    ["constant", "flat_with_noise", "lit_texture", "skewed_texture", "fully_shadowed"],
)
def test_histogram_without_a_shadow_is_not_bimodal(name):
    rng = np.random.default_rng(1)
    lit = textured_scene(SHAPE, 2000.0, 300.0, seed=3)
    image = {
        "constant": np.full(SHAPE, 1234.0, np.float32),
        "flat_with_noise": rng.normal(1500.0, 10.0, SHAPE),
        "lit_texture": lit,
        "skewed_texture": 1500.0 * np.exp(0.5 * (lit - 2000.0) / 300.0),
        "fully_shadowed": apply_shadow(lit, np.ones(SHAPE, np.float32), 0.35, 40.0),
    }[name]
    fit = fit_histogram_mixture(image)
    assert not fit.is_bimodal
    assert fit.reason


# --------------------------------------------------------------------------- labelling


@pytest.mark.parametrize("penumbra_px", [3.0, 8.0, 15.0])
def test_mask_matches_the_true_shadow(penumbra_px):
    matte, _, _ = scene(penumbra_px)
    res = result(penumbra_px)
    assert res.has_shadow
    assert iou(res.mask, matte >= 0.5) >= 0.95


def test_map_removes_the_isolated_mislabelled_pixels_of_ml():
    """The paper's comparison: pixel-wise ML leaves isolated errors, the graph cut none."""
    # a weak shadow (transmission 0.5) on a strong texture: the populations overlap
    matte, _, image = scene(8.0, seed=1, transmission=0.5, texture_dn=400.0)
    truth = matte >= 0.5
    fit = fit_histogram_mixture(image)
    assert fit.is_bimodal

    def isolated_wrong(mask):
        isolated = np.zeros_like(mask)
        core = mask[1:-1, 1:-1]
        agrees = np.zeros(core.shape, bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy or dx:
                    agrees |= mask[1 + dy:mask.shape[0] - 1 + dy,
                                   1 + dx:mask.shape[1] - 1 + dx] == core
        isolated[1:-1, 1:-1] = ~agrees
        return int((isolated & (mask != truth)).sum())

    ml = label_shadow_ml(image, fit)
    mapped = label_shadow(image, fit)
    print(f"isolated mislabelled pixels: ML {isolated_wrong(ml)}, MAP {isolated_wrong(mapped)}")
    assert isolated_wrong(ml) >= 100
    assert isolated_wrong(mapped) == 0
    assert iou(mapped, truth) > iou(ml, truth)


def test_map_removes_isolated_pixels_on_the_real_frame():
    image = real_frame()
    valid = image > 0
    valid[:4], valid[-4:], valid[:, :4], valid[:, -4:] = False, False, False, False
    fit = fit_histogram_mixture(image, valid)
    ml, mapped = label_shadow_ml(image, fit, valid), label_shadow(image, fit, valid=valid)
    print(f"real frame isolated pixels: ML {count_isolated(ml)}, MAP {count_isolated(mapped)}")
    assert count_isolated(ml) >= 500
    assert count_isolated(mapped) == 0


def test_binned_cut_agrees_with_the_full_resolution_cut():
    image = real_frame()
    fit = fit_histogram_mixture(image, image > 0)
    full = label_shadow(image, fit)
    binned = label_shadow(image, fit, binning=2)
    assert binned.shape == full.shape
    assert iou(binned, full) > 0.97


# --------------------------------------------------------------------------- correction


@pytest.mark.parametrize("penumbra_px", [3.0, 8.0, 15.0])
def test_penumbra_and_linear_correction_are_fitted(penumbra_px):
    correction = result(penumbra_px).params["correction"]
    # the profile's width includes each pixel's own 1 px footprint
    true_width = np.hypot(penumbra_sigma(penumbra_px), np.sqrt(1 / 12)) * 2.563
    assert correction["matte"]["penumbra_10_90_px"] == pytest.approx(true_width, rel=0.15)
    assert correction["gain"] == pytest.approx(TRUE_GAIN, rel=0.05)
    # the shadow's additive light, relative to its mean level (~740 DN)
    assert abs(correction["shadow_offset_dn"] - SHADOW_OFFSET_DN) < 0.1 * 740


def cut(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(usable pixels, graph-cut labelling) of `image`, as `remove_shadow` starts its
    correction from them (4 px frame border unused, regions under 1 % absorbed)."""
    valid = np.zeros(image.shape, bool)
    valid[4:-4, 4:-4] = True
    mask = absorb_small_regions(
        label_shadow(image, fit_histogram_mixture(image, valid), 16.0, valid=valid),
        int(0.01 * image.size))
    return valid, mask


@pytest.mark.parametrize("penumbra_px", [3.0, 8.0, 15.0])
def test_soft_matte_beats_the_binary_correction_at_the_boundary(penumbra_px):
    """Same fitted gain and offset; only the matte differs. The binary mask (the original
    toolkit) over-corrects the inner and under-corrects the outer half of the penumbra: a
    bright and a dark fringe all along the edge. The soft matte removes most of the error
    and nearly all of the fringe (the error averaged along the boundary)."""
    matte_true, lit, image = scene(penumbra_px)
    res = result(penumbra_px)
    correction = res.params["correction"]
    band, _ = boundary_bands(matte_true, penumbra_px)
    distance = np.rint(signed_distance(matte_true >= 0.5)).astype(int)

    def errors(matte):
        err = apply_correction(image, matte, correction["gain"], correction["offset_dn"]) - lit
        fringe = max(abs(err[distance == d].mean()) for d in range(-int(penumbra_px),
                                                                  int(penumbra_px) + 1))
        return float(np.sqrt(np.mean(err[band] ** 2))), fringe

    rms_soft, fringe_soft = errors(res.matte)
    rms_binary, fringe_binary = errors(res.mask.astype(np.float32))
    print(f"penumbra {penumbra_px} px: band RMS {rms_soft:.0f} vs binary {rms_binary:.0f} DN; "
          f"fringe {fringe_soft:.0f} vs {fringe_binary:.0f} DN")
    assert rms_soft < rms_binary / 2.0
    assert fringe_soft < fringe_binary / 3.0


@pytest.mark.parametrize("penumbra_px", [3.0, 8.0, 15.0])
@pytest.mark.slow
def test_the_true_matte_would_leave_no_boundary_artifact(penumbra_px):
    """The yardstick of the next test: with the true matte and the correction as fitted, the
    band's error is close to the far field's (what remains is the fitted gain and offset's
    misfit, which weighs differently at partial shadow)."""
    matte_true, lit, image = scene(penumbra_px)
    res = remove_shadow(image)
    corrected = apply_correction(image, matte_true, res.params["correction"]["gain"],
                                 res.params["correction"]["offset_dn"])
    ratio = boundary_error_ratio(matte_true, lit, corrected, penumbra_px)
    print(f"penumbra {penumbra_px} px, true matte: band/far error {ratio:.2f}")
    assert ratio < 2.0


_BAND_NOT_YET = pytest.mark.xfail(strict=True, reason=(
    "the target is band error <= 1.5x far error; on a 512 px frame the arm's edges are "
    "150-300 px long, and on this texture an unbiased estimate of an edge that long is off "
    "by enough (Cramer-Rao bound, bench/bench_shadow_bound.py) to give 1.6-2.1 at 8 and "
    "15 px penumbrae: comparable to the 1.68 and 2.02 measured here (medians over 16 seeds "
    "2.18 and 2.66). On the MI's 1024 px frames it is met (medians over 16 scenes, "
    "test_band_error_on_mi_sized_frames); see docs/shadow.md"))


@pytest.mark.parametrize("penumbra_px", [
    3.0, pytest.param(8.0, marks=_BAND_NOT_YET), pytest.param(15.0, marks=_BAND_NOT_YET)])
def test_band_error_within_one_and_a_half_far_error(penumbra_px):
    matte_true, lit, _ = scene(penumbra_px)
    ratio = boundary_error_ratio(matte_true, lit, result(penumbra_px).corrected, penumbra_px)
    print(f"penumbra {penumbra_px} px: band/far error {ratio:.2f}")
    assert ratio <= 1.5


MI_SHAPE = (1024, 1024)
MI_SEEDS = range(16)


@cache
def mi_sized_ratio(penumbra_px: float, seed: int) -> float:
    simulated = shadowed_scene(MI_SHAPE, penumbra_px, seed)
    corrected = remove_shadow(simulated.observed).corrected
    return boundary_error_ratio(simulated.matte, simulated.lit, corrected, penumbra_px)


@pytest.mark.slow
@pytest.mark.parametrize("penumbra_px", [3.0, 8.0, 15.0])
def test_band_error_on_mi_sized_frames(penumbra_px):
    """On full 1024 x 1024 MI frames (edges twice as long as on the 512 px test scene, so
    the texture averages out along them) the corrected image's band error is within 1.5x
    of the far error: the median over 16 arm shadows. No scene is far off (before the
    whole-outline fit's corners were made consistent with its lines: up to 4-17x)."""
    ratios = np.array([mi_sized_ratio(penumbra_px, seed) for seed in MI_SEEDS])
    print(f"penumbra {penumbra_px} px, 1024 px frames: band/far "
          + " ".join(f"{r:.2f}" for r in ratios)
          + f"; median {np.median(ratios):.2f}, {int((ratios <= 1.5).sum())} of "
          f"{len(ratios)} within 1.5x")
    assert np.median(ratios) <= 1.5
    assert ratios.max() < 3.5


@pytest.mark.parametrize("penumbra_px", [8.0, 15.0])
@pytest.mark.slow
def test_the_whole_outline_fit_recovers_the_geometry_without_texture(penumbra_px):
    """Without texture (the scene known) the joint fit finds the occluder's outline: the
    edge-by-edge outline is off at the junctions and corners (matte RMS ~0.06 in the band),
    the refined one within 0.005."""
    matte_true, _lit, observed = scene(penumbra_px)
    labels = label_shadow(observed, fit_histogram_mixture(observed), 16.0)
    lit = np.full(SHAPE, 1000.0, np.float32)
    depth = np.full(SHAPE, 650.0, np.float32)
    image = lit - depth * matte_true
    band, _ = boundary_bands(matte_true, penumbra_px)
    start, fit, polygons = estimate_outline(image, labels, None, 32.0)
    refined = refine_outline(image, polygons, fit.sigma_px, lit, depth)
    rms_start = float(np.sqrt(np.mean((start - matte_true)[band] ** 2)))
    rms = float(np.sqrt(np.mean((refined.matte - matte_true)[band] ** 2)))
    print(f"penumbra {penumbra_px} px: matte RMS {rms_start:.4f} -> {rms:.4f}")
    assert rms_start > 0.03
    assert rms < 0.005
    assert refined.sigma_px == pytest.approx(np.hypot(penumbra_sigma(penumbra_px),
                                                      np.sqrt(1 / 12)), rel=0.02)


@pytest.mark.parametrize("penumbra_px", [3.0, 8.0, 15.0])
@pytest.mark.slow
def test_the_whole_outline_fit_improves_on_the_edge_by_edge_one(penumbra_px):
    """The joint fit of all lines (`refine_outline`) against the edge-by-edge outline it
    starts from: the matte's error in the band at least a third lower, and the boundary
    ratio down with it."""
    matte_true, lit, image = scene(penumbra_px)
    band, _ = boundary_bands(matte_true, penumbra_px)
    valid, mask = cut(image)
    before = correct_shadow(image, mask, valid=valid, refine_outline_fit=False)
    after = correct_shadow(image, mask, valid=valid)
    assert after.matte_fit.outline_iterations > 0

    def matte_rms(c):
        return float(np.sqrt(np.mean((c.matte - matte_true)[band] ** 2)))

    def ratio(c):
        return boundary_error_ratio(matte_true, lit, c.corrected, penumbra_px)

    print(f"penumbra {penumbra_px} px: matte RMS {matte_rms(before):.4f} -> "
          f"{matte_rms(after):.4f}, band/far {ratio(before):.2f} -> {ratio(after):.2f}")
    assert matte_rms(after) < 0.67 * matte_rms(before)
    assert ratio(after) < ratio(before)


def test_correction_far_from_the_edge_recovers_the_lit_scene():
    matte_true, lit, image = scene(8.0)
    res = result(8.0)
    _, far = boundary_bands(matte_true, 8.0)
    shadowed = far & (matte_true >= 0.5)
    err = res.corrected - lit
    # before: the shadow takes out ~1300 DN; after: noise amplified by the gain (~14 DN) and
    # the misfit of gain and offset (rings on either side see different coarse albedo)
    assert abs((image - lit)[shadowed].mean()) > 1000
    assert abs(err[shadowed].mean()) < 100
    assert np.sqrt(np.mean(err[shadowed] ** 2)) < 120
    # lit pixels are left alone
    lit_far = far & (matte_true < 0.5)
    np.testing.assert_array_equal(res.corrected[lit_far], image[lit_far])


# --------------------------------------------------------------------------- the real frame


@pytest.mark.slow
def test_real_frame_mask_separates_the_lit_upper_right():
    """1M581290805 (Opportunity, sol 5104): the arm's shadow covers all but the upper right.
    Reference positions read off the image: the lit region's lower edge runs at rows ~285-295
    between columns 250 and 600; its left edge at columns ~365-385 in rows 0-180."""
    res = real_result()
    assert res.has_shadow
    lit = ~res.mask
    assert 0.17 < lit.mean() < 0.27
    assert lit[10:180, 450:1000].mean() > 0.95  # upper right: lit
    assert lit[10:180, 20:320].mean() < 0.02  # upper left: shadow
    assert lit[600:1010, 10:1010].mean() < 0.002  # lower part: shadow
    for x in (300, 400, 500):
        lower_edge = np.flatnonzero(lit[:500, x]).max()
        assert 275 <= lower_edge <= 305, (x, lower_edge)
    for y in (50, 100, 150):
        left_edge = 250 + np.flatnonzero(lit[y, 250:700]).min()
        assert 340 <= left_edge <= 395, (y, left_edge)


def _mean_and_contrast(image, rows, cols):
    window = image[rows[0]:rows[1], cols[0]:cols[1]].astype(np.float64)
    # contrast of the texture: the detail below 4 px, which the shadow scales (large-scale
    # shading differs from place to place on this rock, lit or not)
    detail = window - cv2.GaussianBlur(window, (0, 0), 4.0)
    return window.mean(), detail.std()


# (lit window, shadowed window) pairs on either side of the boundary, 25-90 px from it
REAL_WINDOW_PAIRS = [
    (((200, 265), (250, 450)), ((315, 380), (250, 450))),  # below the lower edge
    (((200, 265), (450, 650)), ((315, 380), (450, 650))),
    (((20, 180), (410, 480)), ((20, 180), (270, 340))),  # left of the left edge
]


@pytest.mark.parametrize("pair", REAL_WINDOW_PAIRS)
def test_real_frame_corrected_halves_match(pair):
    (lit_rows, lit_cols), (sh_rows, sh_cols) = pair
    raw, corrected = real_frame(), real_result().corrected
    lit_mean, lit_contrast = _mean_and_contrast(corrected, lit_rows, lit_cols)
    sh_mean, sh_contrast = _mean_and_contrast(corrected, sh_rows, sh_cols)
    raw_lit_mean, _ = _mean_and_contrast(raw, lit_rows, lit_cols)
    raw_sh_mean, _ = _mean_and_contrast(raw, sh_rows, sh_cols)
    assert raw_sh_mean / raw_lit_mean < 0.65  # the raw halves do not match at all
    assert sh_mean / lit_mean == pytest.approx(1.0, abs=0.10)
    assert sh_contrast / lit_contrast == pytest.approx(1.0, abs=0.10)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "the goal is the corrected halves' mean and texture contrast within 5 %; measured (outline "
    "matte, which the default keeps there: seam 0.80) mean -3.4 / -6.3 / -3.6 % and "
    "contrast +3.9 / -9.7 / -6.6 % for the "
    "three window pairs (band matte: -4.1 / -4.0 / -6.7 % and +12.9 / +2.1 / +3.4 %); the "
    "rock's own variation between windows 115 px apart is not known (docs/shadow.md)"))
def test_real_frame_corrected_halves_within_five_percent():
    corrected = real_result().corrected
    for (lit_rows, lit_cols), (sh_rows, sh_cols) in REAL_WINDOW_PAIRS:
        lit_mean, lit_contrast = _mean_and_contrast(corrected, lit_rows, lit_cols)
        sh_mean, sh_contrast = _mean_and_contrast(corrected, sh_rows, sh_cols)
        assert sh_mean / lit_mean == pytest.approx(1.0, abs=0.05)
        assert sh_contrast / lit_contrast == pytest.approx(1.0, abs=0.05)


def test_real_frame_missing_pixels_stay_missing():
    image, res = real_frame(), real_result()
    missing = image == 0
    assert missing.sum() > 100
    np.testing.assert_array_equal(res.corrected[missing], 0.0)


# --------------------------------------------------------------------------- bad input


def test_flat_image_has_no_shadow():
    image = np.full(SHAPE, 1500.0, np.float32)
    res = remove_shadow(image)
    assert not res.has_shadow
    assert "flat" in res.params["reason"]
    assert not res.mask.any() and not res.matte.any()
    np.testing.assert_array_equal(res.corrected, image)


def test_fully_shadowed_image_has_no_shadow():
    lit = textured_scene(SHAPE, 2000.0, 300.0, seed=5)
    image = add_sensor_noise(apply_shadow(lit, np.ones(SHAPE, np.float32), 0.35, 40.0),
                             np.random.default_rng(5)).astype(np.float32)
    res = remove_shadow(image)
    assert not res.has_shadow
    assert res.params["reason"].startswith("no shadow")
    np.testing.assert_array_equal(res.corrected, image)


def test_saturated_image_is_labelled_and_corrected():
    matte, lit, _ = scene(8.0)
    # brighter exposure: the lit texture's top ~10 % clips at the 12-bit ceiling
    bright = apply_shadow(lit * 1.8, matte, TRANSMISSION, SHADOW_OFFSET_DN)
    image = add_sensor_noise(bright, np.random.default_rng(7)).astype(np.float32)
    saturated = image >= 4095
    assert 0.05 < saturated.mean() < 0.2
    res = remove_shadow(image)
    assert res.has_shadow
    assert res.params["pixels"]["saturated"] == int(saturated.sum())
    assert iou(res.mask, matte >= 0.5) >= 0.95
    assert np.isfinite(res.corrected).all()
    assert not res.mask[saturated].any()  # clipped pixels are lit
    far_lit = saturated & (res.matte == 0)
    np.testing.assert_array_equal(res.corrected[far_lit], image[far_lit])
    # clipping flattens the brightest lit texture, so the contrast ratio reads a bit low
    assert res.params["correction"]["gain"] == pytest.approx(TRUE_GAIN, rel=0.15)


def test_non_finite_pixels_are_bad_input():
    image = scene(8.0)[2].copy()
    image[10, 10] = np.nan
    with pytest.raises(BadInputError, match="NaN"):
        remove_shadow(image)


def test_params_are_json_serialisable():
    for res in (result(8.0), remove_shadow(np.full(SHAPE, 7.0, np.float32))):
        text = json.dumps(res.params)
        back = json.loads(text)
        assert set(back) >= {"has_shadow", "reason", "mixture", "correction", "timings_s"}


# --------------------------------------------------------------------------- weights, simulator


def test_boundary_weights_are_zero_on_the_edge_band_only():
    matte_true = scene(8.0)[0]
    res = result(8.0)
    weights = boundary_weights(res.matte)
    assert weights.dtype == np.float32 and weights.shape == SHAPE
    distance = np.abs(signed_distance(matte_true >= 0.5))
    assert (weights[distance <= 4] == 0).all()  # the penumbra's core
    assert (weights[(res.matte > 0.01) & (res.matte < 0.99)] == 0).all()
    assert (weights[distance > 20] == 1).all()
    mask_weights = boundary_weights(res.mask, band_px=5)
    assert (mask_weights[np.abs(signed_distance(res.mask)) <= 5] == 0).all()
    assert boundary_weights(np.zeros(SHAPE, bool)).min() == 1.0
    ramped = boundary_weights(res.matte, ramp_px=4.0)
    partial = (ramped > 0) & (ramped < 1)
    assert partial.any() and (weights[partial] == 1).all()  # the ramp lies beyond the band
    assert (ramped <= weights).all()


@pytest.mark.parametrize("penumbra_px", [0.0, 3.0, 15.0])
def test_simulated_matte_has_the_stated_coverage_and_penumbra(penumbra_px):
    matte = cast_shadow_matte(SHAPE, coverage=0.2, penumbra_px=penumbra_px, seed=4)
    assert matte.dtype == np.float32 and matte.min() >= 0 and matte.max() <= 1
    assert (matte >= 0.5).mean() == pytest.approx(0.2, abs=0.01)
    if penumbra_px:
        # mean matte against distance to the 0.5 level: 10 % to 90 % over penumbra_px
        distance = signed_distance(matte >= 0.5).ravel()
        values = matte.ravel()
        levels = [values[np.abs(distance - d) < 0.25].mean()
                  for d in (-penumbra_px / 2, penumbra_px / 2)]
        assert levels[0] == pytest.approx(0.9, abs=0.04)
        assert levels[1] == pytest.approx(0.1, abs=0.04)


def test_apply_correction_inverts_apply_shadow():
    lit = textured_scene((64, 64), seed=2)
    matte = cast_shadow_matte((64, 64), coverage=0.3, penumbra_px=6.0, seed=2)
    shadowed = apply_shadow(lit, matte, 0.4, 25.0)
    np.testing.assert_allclose(apply_correction(shadowed, matte, 1 / 0.4, -25.0 / 0.4), lit,
                               rtol=1e-5)
    np.testing.assert_allclose(shadowed[matte == 1], 0.4 * lit[matte == 1] + 25.0, rtol=1e-5)


@pytest.mark.parametrize("shape, coverage, penumbra_px, transmission, seed", [
    ((256, 640), 0.33, 8.0, 0.29, 1),
    ((512, 256), 0.23, 8.0, 0.42, 2),
    ((384, 256), 0.45, 1.0, 0.59, 3),
    ((256, 256), 0.58, 0.0, 0.47, 4),
    ((512, 256), 0.12, 15.0, 0.32, 5),
    ((384, 512), 0.06, 1.0, 0.46, 6),
])
@pytest.mark.slow
def test_the_whole_outline_fit_never_makes_the_matte_worse(shape, coverage, penumbra_px,
                                                           transmission, seed):
    """Odd frames, small and large shadows, hard and wide edges: the joint fit keeps or
    improves the edge-by-edge matte (it is kept only when the image prefers it)."""
    simulated = shadowed_scene(shape, penumbra_px, seed, coverage=coverage,
                               transmission=transmission)
    image = simulated.observed
    valid, mask = cut(image)
    band, _ = boundary_bands(simulated.matte, max(penumbra_px, 1.0))

    def matte_rms(refine):
        matte = correct_shadow(image, mask, valid=valid, refine_outline_fit=refine).matte
        return float(np.sqrt(np.mean((matte - simulated.matte)[band] ** 2)))

    edge_by_edge, whole = matte_rms(False), matte_rms(True)
    print(f"{shape} coverage {coverage} penumbra {penumbra_px}: matte RMS {edge_by_edge:.3f} "
          f"-> {whole:.3f}")
    assert whole <= 1.02 * edge_by_edge

"""Shadows the correction was not designed on, and bimodal textures that are not shadows.

Scenes from `mitk_ops.simulate_shadow`'s zoo: tuning seeds 0-99, validation seeds 100 and up
(never tuned on). The targets: no false shadow on any bimodal texture, real shadows still
found, the verdict with its reason.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from mitk_ops.imageio import read_image
from mitk_ops.metrics import boundary_error_ratio
from mitk_ops.shadow import remove_shadow
from mitk_ops.shadow.detection import detect_shadow
from mitk_ops.simulate import simulate_stack
from mitk_ops.simulate_shadow import (
    BIMODAL_KINDS,
    OUTLINE_KINDS,
    PROFILE_KINDS,
    bimodal_scene,
    penumbra_profile,
    shadowed_scene,
    zoo_matte,
    zoo_shadow_scene,
)
from tests.conftest import MI_FRAME

VALIDATION_BIMODAL = range(100, 128)  # 4 of each of the 7 kinds
VALIDATION_SHADOWS = range(100, 140)


@pytest.mark.parametrize("kind", PROFILE_KINDS)
def test_profiles_rise_from_lit_to_shadow_with_unit_width(kind):
    t = np.linspace(-3, 3, 6001)
    m = penumbra_profile(t, kind)
    assert m[0] < 1e-3 and m[-1] > 1 - 1e-3 and np.all(np.diff(m) >= 0)
    width = np.interp(0.9, m, t) - np.interp(0.1, m, t)
    assert width == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("outline", OUTLINE_KINDS)
def test_zoo_mattes_vary_in_width_along_the_edge(outline):
    rng = np.random.default_rng(3)
    matte = zoo_matte((256, 256), rng, outline=outline, profile="gaussian", width_px=(2, 20))
    assert 0.08 <= (matte >= 0.5).mean() <= 0.6
    assert matte.min() == 0.0 and matte.max() == 1.0
    # soft pixels (0.1 < m < 0.9) per boundary pixel: wider than a 2 px and narrower than a
    # 20 px edge everywhere would give
    soft = ((matte > 0.1) & (matte < 0.9)).sum()
    edge = np.count_nonzero(np.diff(matte >= 0.5, axis=0)) + np.count_nonzero(
        np.diff(matte >= 0.5, axis=1))
    assert 2.0 < soft / edge * 1.3 < 20.0


@pytest.mark.parametrize("seed", range(len(BIMODAL_KINDS)))
def test_bimodal_textures_are_not_shadows(seed):
    scene = bimodal_scene(seed, (512, 512))
    result = remove_shadow(scene.observed)
    assert not result.has_shadow, scene.description
    assert result.params["reason"].startswith("no shadow: ")
    np.testing.assert_array_equal(result.corrected, scene.observed)


@pytest.mark.slow
def test_no_false_shadow_on_the_bimodal_validation_set():
    """28 MI-sized (1024 px) shadow-free scenes of the 7 bimodal kinds: none is a shadow."""
    false = [s for s in VALIDATION_BIMODAL if detect_shadow(bimodal_scene(s).observed).has_shadow]
    assert false == []


@pytest.mark.slow
def test_real_and_simulated_arm_shadows_are_still_detected():
    detection = detect_shadow(read_image(MI_FRAME))
    assert detection.has_shadow, detection.reason
    for seed in range(3):
        assert detect_shadow(shadowed_scene((512, 512), 8.0, seed).observed).has_shadow


@pytest.mark.slow
def test_zoo_shadows_on_rock_are_detected():
    """Validation shadows (512 px) on rock backgrounds: 30 of the 33 found when measured (29
    before the looks at texture scale; at 1024 px 32 of 33, `bench/bench_shadow_zoo.py`);
    the misses are weak (transmission ~0.45) or small shadows whose histogram has no second
    mode even smoothed. Bricks and grains
    backgrounds, where the histogram's modes are the texture's: tests/test_shadow_stack.py."""
    found = {}
    for seed in VALIDATION_SHADOWS:
        scene = zoo_shadow_scene(seed, (512, 512))
        if scene.description["background"].startswith("rock"):
            found[seed] = detect_shadow(scene.observed).has_shadow
    assert len(found) == 33 and sum(found.values()) >= 30


@pytest.mark.slow
def test_a_flat_brick_stack_has_no_shadow():
    stack = simulate_stack(n_images=2, relief_mm=0.0, seed=1, texture="bricks", binning=2,
                           texture_options={"period_px": 40.0})
    for image in stack.images:
        result = remove_shadow(image)
        assert not result.has_shadow, result.params["reason"]
        assert "texture" in result.params["reason"] or "region" in result.params["reason"]


def test_band_matte_recovers_a_soft_edge_without_an_outline_model():
    """The band matte (no outline or profile model; `remove_shadow(matte_method="band")`)
    on an arm shadow without texture: the matte within 0.006 on average, the 8 px
    penumbra's width read within 20 %."""
    from mitk_ops.shadow.band_matte import estimate_band_matte
    from mitk_ops.simulate_shadow import apply_shadow, cast_shadow_matte, textured_scene

    truth = cast_shadow_matte((512, 512), 0.3, 8.0, seed=1)
    image = apply_shadow(textured_scene((512, 512), 2000.0, 1.0, seed=2), truth, 0.3)
    estimate = estimate_band_matte(image, truth >= 0.5, 1 / 0.3, 0.0)
    assert np.abs(estimate.matte - truth).mean() < 0.006
    assert estimate.width_px[1] == pytest.approx(8.0, rel=0.2)


def test_band_matte_edge_goes_straight_on_out_of_the_frame():
    """A straight 8 px penumbra leaving the frame at a slant, no evidence in the 4 px border:
    by the border (within 8 px of it) the matte is as good as elsewhere (0.006 on average
    when measured; 0.037 before the contour was cut at the border and its distance
    extrapolated there)."""
    from scipy.special import ndtr

    from mitk_ops.shadow.band_matte import estimate_band_matte
    from mitk_ops.simulate_shadow import apply_shadow, textured_scene

    n = 512
    yy, xx = np.mgrid[:n, :n].astype(np.float32)
    across = (yy - 200) * np.cos(0.4) - (xx - 256) * np.sin(0.4)
    truth = ndtr(across / 8.0 * 2.563).astype(np.float32)  # 10-90 % width 8 px
    image = apply_shadow(textured_scene((n, n), 2000.0, 1.0, seed=2), truth, 0.3)
    to_border = np.minimum(np.minimum(yy, xx), np.minimum(n - 1 - yy, n - 1 - xx))
    estimate = estimate_band_matte(image, truth >= 0.5, 1 / 0.3, 0.0, valid=to_border >= 4)
    error = np.abs(estimate.matte - truth)
    soft = (truth > 0.01) & (truth < 0.99)
    by_border = error[soft & (to_border < 8)].mean()
    elsewhere = error[soft & (to_border >= 8)].mean()
    assert by_border < 0.01 and by_border < 1.5 * elsewhere


def test_remove_shadow_with_the_band_matte():
    """The same scene through `remove_shadow`: the correction fitted, then the band matte
    with it; the matte within 0.006 on average (away from the frame's border, where the
    simulator's blur fades the arm's shadow out), the corrected scene within 2 % there."""
    from mitk_ops.simulate_shadow import apply_shadow, cast_shadow_matte, textured_scene

    truth = cast_shadow_matte((512, 512), 0.3, 8.0, seed=1)
    lit = textured_scene((512, 512), 2000.0, 1.0, seed=2)
    result = remove_shadow(apply_shadow(lit, truth, 0.3), matte_method="band")
    assert result.has_shadow
    assert result.params["correction"]["matte"]["method"] == "band profile"
    inner = (slice(16, -16), slice(16, -16))
    assert np.abs(result.matte - truth)[inner].mean() < 0.006
    assert np.median(np.abs(result.corrected - lit)[inner] / lit[inner]) < 0.02


def test_an_unknown_matte_method_is_rejected():
    scene = shadowed_scene((256, 256), 8.0, 0)
    with pytest.raises(ValueError, match="matte method"):
        remove_shadow(scene.observed, matte_method="closed-form")


ZOO_CORRECTION_SEEDS = range(100, 112)


@cache
def _zoo_ratios(seed: int):
    """(outline, band) band/far error ratios of `remove_shadow` on validation scene `seed`,
    or None when no shadow is detected."""
    scene = zoo_shadow_scene(seed)
    width = scene.description["width_px"][1]
    ratios = []
    for method in ("outline", "band"):
        result = remove_shadow(scene.observed, matte_method=method)
        if not result.has_shadow:
            return None
        ratios.append(boundary_error_ratio(scene.matte, scene.lit, result.corrected, width))
    return tuple(ratios)


@pytest.mark.slow
def test_the_band_matte_beats_the_outline_fit_on_the_zoo():
    """Validation scenes 100-111 (10 detected and corrected): band/far median 3.12 with the
    band matte, 5.34 with the polygonal outline fit when measured (shadow-1.5); on all 40
    validation scenes (36 corrected) 2.87 and 5.47 with shadow-1.6 (2.71 and 5.47 with
    shadow-1.5; bench/bench_shadow_zoo.py --correct)."""
    pairs = [r for r in map(_zoo_ratios, ZOO_CORRECTION_SEEDS) if r is not None]
    outline, band = (np.array(x) for x in zip(*pairs, strict=True))
    print(f"outline median {np.median(outline):.2f}, band median {np.median(band):.2f}")
    assert len(pairs) >= 6
    assert np.median(band) < 0.8 * np.median(outline)


@pytest.mark.slow
@pytest.mark.parametrize("seed, cautioned", [(104, False), (120, True), (138, False)])
def test_on_faint_validation_textures_the_default_leaves_less_seam_or_says_so(seed, cautioned):
    """Validation scenes on the faint 1/f^2 rock (shadow-1.7, measured once on all 40: the
    default took the band matte on 18 of 36 corrected, every one of them better than the
    outline fit by band/far; 4 cautioned, 7.70, 8.24, 3.94 and 3.17, four of the five worst
    of the 18: 120 is the worst, 104 and 138 within 1.3)."""
    scene = zoo_shadow_scene(seed)
    width = scene.description["width_px"][1]
    auto = remove_shadow(scene.observed)
    ours = boundary_error_ratio(scene.matte, scene.lit, auto.corrected, width)
    theirs = _zoo_ratios(seed)[0]
    print(f"seed {seed}: default {ours:.2f} ({auto.params['seam']}), outline {theirs:.2f}")
    assert auto.params["seam"]["matte"] == "band"
    assert ours < 0.7 * theirs
    assert (auto.caution is not None) == cautioned
    assert ours > 2.0 if cautioned else ours <= 1.3


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "target band/far <= 1.3 on every validation scene; measured with the band matte "
    "(shadow-1.6, refined by matting where the texture is faint) on seeds 100-139 (36 "
    "corrected): median 2.87, worst 9.06, 6 of 36 within 1.3 (shadow-1.5: 2.71, 9.06, 0 of "
    "36; outline fit: 5.47, 12.1; the default, shadow-1.7's choice of the two by the seam: "
    "3.23, 11.4, 7 of 36; the true matte with the band run's correction 1.19, worst 5.92). "
    "The matte is what is missing: on the rock and grains backgrounds, where matting "
    "is not made, most of its error is pixels off by more than 0.2 (the edge wobbling 2-5 "
    "px, the cut's bays and lobes, cut corners); on the faint 1/f^2 rock matting fixes most "
    "scenes but moves wide asymmetric penumbrae (seeds 130, 131: 3.17, 3.94); see "
    "docs/shadow.md"))
def test_band_error_within_1_3_far_error_on_every_zoo_scene():
    ratios = [r[1] for r in map(_zoo_ratios, ZOO_CORRECTION_SEEDS) if r is not None]
    assert max(ratios) <= 1.3

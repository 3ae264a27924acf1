"""A corrected shadow says how much its boundary still shows, and the matte is chosen by it.

`seam_visibility` needs no truth: it compares the corrected image's profile across the
boundary, averaged along it, with the same profile far inside the light and the shadow.
`remove_shadow` (default ``matte_method="auto"``) keeps the outline fit unless its seam
shows, then takes the band matte if that shows less; a boundary that still shows is
cautioned. Scenes from the tuning zoo (seeds below 100).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from mitk_ops.metrics import boundary_error_ratio
from mitk_ops.shadow import (
    SEAM_CAUTION,
    SEAM_VISIBLE,
    apply_correction,
    remove_shadow,
    seam_visibility,
)
from mitk_ops.simulate_shadow import apply_shadow, shadowed_scene, zoo_shadow_scene

FAINT_SEED = 6  # 1/f^2 rock, a smooth outline with a linear penumbra


@cache
def faint_scene():
    scene = zoo_shadow_scene(FAINT_SEED)
    assert scene.description["background"].startswith("rock_1/f")
    return scene


def test_a_truly_lit_image_shows_no_seam_along_the_shadows_outline():
    scene = faint_scene()
    assert seam_visibility(scene.lit, scene.matte >= 0.5) < 1.6


@pytest.mark.parametrize("shift_px, shows", [(0, False), (1, True), (2, True)])
def test_a_correction_with_its_edge_a_pixel_off_shows(shift_px, shows):
    # the zoo's lit texture and matte, shadowed with a known transmission and skylight and
    # corrected exactly but through the matte moved `shift_px` across the edge
    scene = faint_scene()
    observed = apply_shadow(scene.lit, scene.matte, 0.3, 40.0)
    moved = np.roll(scene.matte, shift_px, axis=1)
    corrected = apply_correction(observed, moved, 1 / 0.3, -40.0 / 0.3)
    visibility = seam_visibility(corrected, scene.matte >= 0.5)
    assert (visibility > SEAM_VISIBLE) == shows, visibility


def test_no_boundary_or_a_frame_without_light_gives_no_figure():
    image = np.random.default_rng(0).normal(1000, 30, (128, 128))
    assert np.isnan(seam_visibility(image, np.zeros((128, 128), bool)))
    assert np.isnan(seam_visibility(image, np.ones((128, 128), bool)))


@pytest.mark.slow
def test_on_a_faint_texture_the_band_matte_replaces_an_outline_fit_whose_seam_shows():
    scene = faint_scene()
    width = scene.description["width_px"][1]
    auto = remove_shadow(scene.observed)
    outline = remove_shadow(scene.observed, matte_method="outline")
    seam = auto.params["seam"]
    assert seam["outline_visibility"] > SEAM_VISIBLE and seam["matte"] == "band"
    assert seam["visibility"] < seam["outline_visibility"] / 3
    ours = boundary_error_ratio(scene.matte, scene.lit, auto.corrected, width)
    theirs = boundary_error_ratio(scene.matte, scene.lit, outline.corrected, width)
    print(f"\nseed {FAINT_SEED}: band/far auto {ours:.2f}, outline {theirs:.2f}; "
          f"visibility {seam['visibility']} vs {seam['outline_visibility']}")
    assert ours < 0.5 * theirs and ours <= 1.3
    assert auto.caution is None


@pytest.mark.slow
def test_on_the_arms_straight_edges_the_outline_fit_is_kept():
    scene = shadowed_scene((1024, 1024), penumbra_px=8.0, seed=0)
    auto = remove_shadow(scene.observed)
    outline = remove_shadow(scene.observed, matte_method="outline")
    assert auto.params["seam"]["matte"] == "outline"
    assert auto.params["seam"]["visibility"] < SEAM_VISIBLE
    assert np.array_equal(auto.corrected, outline.corrected)
    assert auto.caution is None


@pytest.mark.slow
def test_a_boundary_that_still_shows_is_cautioned():
    # forced onto the faint texture, the outline fit leaves a seam it cannot hide
    scene = zoo_shadow_scene(16)
    result = remove_shadow(scene.observed, matte_method="outline")
    assert result.has_shadow
    assert result.params["seam"]["visibility"] > SEAM_CAUTION
    assert result.caution is not None and "still shows" in result.caution
    assert result.params["seam"]["caution"] == result.caution

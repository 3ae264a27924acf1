"""A corrected shadow says how much its boundary still shows, and the matte is chosen by it.

`seam_visibility` needs no truth: it compares the corrected image's profile across the
boundary, averaged along it, with the same profile far inside the light and the shadow.
`remove_shadow` (default ``matte_method="auto"``) takes the band matte on a faint texture
(where the outline fit's seam shows), else the outline fit unless its seam shows, then the
band matte if that shows less; a boundary that still shows is cautioned. Scenes from the
tuning zoo (seeds below 100).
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
from mitk_ops.shadow.matting import FAINT_TEXTURE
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
def test_a_correction_with_its_matte_a_pixel_off_shows(shift_px, shows):
    # the zoo's lit texture and matte, shadowed with a known transmission and skylight and
    # corrected exactly but through the matte moved `shift_px` sideways (the frame's first
    # columns repeated): every edge not parallel to the rows is off by up to `shift_px`
    scene = faint_scene()
    observed = apply_shadow(scene.lit, scene.matte, 0.3, 40.0)
    moved = np.pad(scene.matte, ((0, 0), (shift_px, 0)), mode="edge")[:, :scene.matte.shape[1]]
    corrected = apply_correction(observed, moved, 1 / 0.3, -40.0 / 0.3)
    visibility = seam_visibility(corrected, scene.matte >= 0.5)
    assert (visibility > SEAM_VISIBLE) == shows, visibility


def test_profile_bins_must_tile_the_reach():
    image = np.zeros((64, 64))
    with pytest.raises(ValueError, match="whole number"):
        seam_visibility(image, image > 0, half_width_px=5.0, bin_px=4.0)


def test_no_boundary_or_a_frame_without_light_gives_no_figure():
    image = np.random.default_rng(0).normal(1000, 30, (128, 128))
    assert np.isnan(seam_visibility(image, np.zeros((128, 128), bool)))
    assert np.isnan(seam_visibility(image, np.ones((128, 128), bool)))


@pytest.mark.slow
def test_on_a_faint_texture_the_band_matte_is_taken_where_the_outline_fits_seam_shows():
    scene = faint_scene()
    width = scene.description["width_px"][1]
    auto = remove_shadow(scene.observed)
    outline = remove_shadow(scene.observed, matte_method="outline")
    seam = auto.params["seam"]
    assert seam["texture"] < FAINT_TEXTURE and seam["matte"] == "band"
    # why the outline fit is not tried there: its seam shows, the band matte's much less
    assert outline.params["seam"]["visibility"] > SEAM_VISIBLE
    assert seam["visibility"] < outline.params["seam"]["visibility"] / 3
    ours = boundary_error_ratio(scene.matte, scene.lit, auto.corrected, width)
    theirs = boundary_error_ratio(scene.matte, scene.lit, outline.corrected, width)
    print(f"\nseed {FAINT_SEED}: band/far auto {ours:.2f}, outline {theirs:.2f}; "
          f"visibility {seam['visibility']} vs {outline.params['seam']['visibility']}")
    assert ours < 0.5 * theirs and ours <= 1.3
    assert auto.caution is None


@pytest.mark.slow
def test_where_the_outline_fits_seam_shows_the_matte_that_shows_less_is_kept(monkeypatch):
    # no textured zoo scene's outline fit shows (0.8-1.9): with the bar lowered to nothing,
    # the band matte is tried on one, and the boundary that shows less kept
    import mitk_ops.shadow.removal

    monkeypatch.setattr(mitk_ops.shadow.removal, "SEAM_VISIBLE", 0.0)
    scene = zoo_shadow_scene(0)  # rock, a smooth outline
    seam = remove_shadow(scene.observed).params["seam"]
    assert seam["texture"] >= FAINT_TEXTURE
    assert seam["visibility"] == min(seam["outline_visibility"], seam["band_visibility"])
    assert seam["matte"] == ("band" if seam["band_visibility"] < seam["outline_visibility"]
                             else "outline")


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

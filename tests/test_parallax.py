"""Parallax removal finds the true dense correspondence on a rough rock to a tenth of a pixel."""

import cv2
import numpy as np
import pytest

from mitk_ops.parallax import (
    correlate_3x3,
    estimate_parallax,
    smooth_by_confidence,
    smooth_by_confidence_polynomial,
)
from mitk_ops.pyramid import homography_grid
from mitk_ops.textures import make_named_texture
from tests.conftest import seen_by_all


def end_point_errors(estimated, truth, mask):
    return np.linalg.norm(estimated - truth, axis=-1)[mask]


def test_rough_target_correspondence_within_a_tenth_of_a_pixel(rough_stack, rough_processed):
    _, parallax = rough_processed
    mask = seen_by_all(rough_stack)
    for i in range(1, len(rough_stack.images)):
        epe = end_point_errors(
            parallax[i].correspondence_map, rough_stack.correspondence_maps[i], mask
        )
        # a few pixels at the edge of image i's view may be estimated just outside it
        assert np.mean(np.isnan(epe)) < 1e-3
        epe = epe[np.isfinite(epe)]
        assert np.median(epe) <= 0.1, (i, np.median(epe))
        assert np.sqrt(np.mean(epe**2)) <= 0.3, (i, np.sqrt(np.mean(epe**2)))


def test_parallax_removal_beats_the_homography_alone(rough_stack, rough_processed):
    registrations, parallax = rough_processed
    mask = seen_by_all(rough_stack)
    last = len(rough_stack.images) - 1
    homography_only = homography_grid(
        registrations[last].homography_ref_to_img, rough_stack.images[0].shape
    )
    before = end_point_errors(homography_only, rough_stack.correspondence_maps[last], mask)
    after = end_point_errors(
        parallax[last].correspondence_map, rough_stack.correspondence_maps[last], mask
    )
    assert np.percentile(before, 99) > 2.0  # the homography leaves pixels of parallax ...
    assert np.nanpercentile(after, 99) < 0.5  # ... that the dense correspondence removes
    # the reported parallax is the map minus the homography's prediction, in px
    np.testing.assert_allclose(
        parallax[last].parallax, parallax[last].correspondence_map - homography_only, atol=1e-4
    )
    assert parallax[last].magnitude.shape == rough_stack.images[0].shape


def test_window_correlation_measures_subpixel_shifts():
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(
        make_named_texture("rock", (300, 300), rng, texel_mm=0.02, pixel_mm=0.02) * 3000,
        (0, 0),
        0.8,
    )
    reference = texture[20:276, 20:276]
    for true_shift in (0.0, 0.25, -0.6):
        # image(y) = texture(y + 20 - s), so reference(x) = image(x + s)
        m = np.float32([[1, 0, 20 - true_shift], [0, 1, 20]])
        image = cv2.warpAffine(texture, m, (256, 256), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
        shift, curvature = correlate_3x3(reference, image, np.ones((256, 256), bool), 15)
        inner = np.s_[16:-16, 16:-16]
        # one measurement, before any iteration: the quadratic's bias is at most a few 0.01 px
        assert np.median(shift[inner][..., 0]) == pytest.approx(true_shift, abs=0.05)
        assert np.median(shift[inner][..., 1]) == pytest.approx(0.0, abs=0.03)
        assert np.median(curvature[inner]) > 0


def test_window_correlation_is_unbiased_at_exact_alignment_on_sharp_tiles():
    # the iteration stops where the measured shift is zero, so a shift measured between two
    # identical images is a bias it can never remove; a window fixed on the reference's
    # pixels measured up to ~0.04 px here from the grout lines at its edges
    rng = np.random.default_rng(3)
    tiles = make_named_texture(
        "tiles", (256, 256), rng, texel_mm=0.02, pixel_mm=0.02, options={"period_px": 30}
    )
    image = cv2.GaussianBlur(tiles * 3000, (0, 0), 0.6)
    shift, curvature = correlate_3x3(image, image, np.ones(image.shape, bool), 11)
    inner = np.s_[16:-16, 16:-16]
    magnitude = np.hypot(shift[inner][..., 0], shift[inner][..., 1])[curvature[inner] > 0]
    assert np.percentile(magnitude, 90) < 1e-4


def test_polynomial_smoothing_keeps_the_curvature_that_the_mean_flattens():
    # a sloped, curved field known mostly along lines (what grout lines give the correlation)
    ys, xs = np.mgrid[0:200, 0:200].astype(np.float32)
    sloped = 0.02 * xs + 0.01 * ys
    curved = (sloped + 1e-4 * (xs - 100) ** 2 + 5e-5 * (ys - 80) ** 2)[..., None]
    lines = ((xs % 25 < 2) | (ys % 31 < 2)).astype(np.float32)
    confidence = cv2.GaussianBlur(lines, (0, 0), 3.0)
    inner = np.s_[40:-40, 40:-40]

    def error(smoothed, field):
        return float(np.median(np.abs(smoothed - field)[inner]))

    mean = error(smooth_by_confidence(curved, confidence, 12.0), curved)
    quadric = error(smooth_by_confidence_polynomial(curved, confidence, 12.0, order=2), curved)
    assert quadric < 0.35 * mean and quadric < 0.01, (quadric, mean)
    # with uniform confidence the plane is exact for a plane, the quadric for a quadric up
    # to its ridge and the interpolation from its 4x smaller copy
    uniform = np.ones_like(confidence)
    for order, field, tolerance in ((1, sloped[..., None], 1e-4), (2, curved, 3e-3)):
        smoothed = smooth_by_confidence_polynomial(field, uniform, 12.0, order=order)
        assert error(smoothed, field) < tolerance, order


def test_low_texture_pixels_get_low_confidence_and_a_smooth_fill():
    rng = np.random.default_rng(1)
    texture = cv2.GaussianBlur(
        make_named_texture("rock", (300, 300), rng, texel_mm=0.02, pixel_mm=0.02) * 3000,
        (0, 0),
        0.8,
    )
    texture[116:180, 116:180] = 1500.0  # a featureless patch (e.g. a saturated or flat grain)
    reference = texture[20:276, 20:276].copy()
    shift = 0.4
    m = np.float32([[1, 0, 20 - shift], [0, 1, 20]])
    image = cv2.warpAffine(texture, m, (256, 256), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    result = estimate_parallax(reference, image, np.eye(3), n_levels=2)
    flat = np.s_[110:146, 110:146]
    textured = np.s_[20:80, 20:80]
    assert np.median(result.confidence[flat]) < 0.1 < np.median(result.confidence[textured])
    # the flat patch takes its textured surroundings' shift instead of noise
    x_shift = result.parallax[..., 0]
    assert np.abs(x_shift[flat] - shift).max() < 0.1
    assert np.std(x_shift[flat]) < 0.05


def test_unseen_reference_pixels_are_nan():
    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur(
        make_named_texture("rock", (300, 340), rng, texel_mm=0.02, pixel_mm=0.02) * 3000,
        (0, 0),
        0.8,
    )
    reference = texture[20:276, 20:276]
    image = texture[20:276, 50:306]  # image is the scene moved 30 px: reference(x) = image(x - 30)
    h = np.array([[1, 0, -30.0], [0, 1, 0], [0, 0, 1]])
    result = estimate_parallax(reference, image, h, n_levels=1)
    assert np.isnan(result.correspondence_map[:, :20]).all()
    assert np.isfinite(result.correspondence_map[:, 40:]).all()

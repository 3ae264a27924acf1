"""The band matte's refinement by closed-form matting (`mitk_ops.shadow.matting`)."""

import cv2
import numpy as np

from mitk_ops.shadow.matting import matting_refinement


def _disk_matte(shape, radius, penumbra_px):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    distance = np.hypot(yy - shape[0] / 2, xx - shape[1] / 2) - radius
    sigma = penumbra_px / (2 * 1.2815516)
    return (0.5 * (1 - np.tanh(distance / (sigma * 1.7)))).astype(np.float32)


def _scene(texture_rms, seed=0, shape=(256, 256)):
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.standard_normal(shape), (0, 0), 3.0)
    texture *= texture_rms / texture.std()
    lit = 3000.0 * (1.0 + texture)
    matte = _disk_matte(shape, 70.0, 8.0)
    a, b = 0.35, 100.0
    observed = lit * (1 - (1 - a) * matte) + b * matte + rng.normal(0, 5.0, shape)
    gain = np.full(shape, 1 / a, np.float32)
    offset = np.full(shape, -b / a, np.float32)
    return observed.astype(np.float32), matte, gain, offset


def _band_rms(estimate, truth):
    band = (truth > 0.02) & (truth < 0.98)
    return float(np.sqrt(np.mean((estimate - truth)[band] ** 2)))


def test_matting_moves_a_misplaced_edge_onto_the_image_s_edge_on_faint_texture():
    observed, truth, gain, offset = _scene(0.003)
    start = _disk_matte(truth.shape, 71.5, 8.0)  # the edge 1.5 px out, as the band matte's
    refined, info = matting_refinement(observed, start, gain, offset)
    before, after = _band_rms(start, truth), _band_rms(refined, truth)
    print(f"band matte RMS {before:.4f} -> {after:.4f}; {info}")
    assert info["used"]
    assert after < 0.5 * before


def test_matting_is_not_made_on_texture_of_the_shadow_s_own_contrast():
    observed, truth, gain, offset = _scene(0.15)
    start = _disk_matte(truth.shape, 71.5, 8.0)
    refined, info = matting_refinement(observed, start, gain, offset)
    assert not info["used"] and info["texture"] > 0.03
    np.testing.assert_array_equal(refined, start)

"""Two images of one texture, each sharp where the other is blurred, are compared as equals.

The window correlation between differently defocused images is biased at strong edges; the
parallax step blurs the sharper side to the other's defocus, estimated from the pair.
"""

import cv2
import numpy as np
import pytest

from mitk_ops.defocus import blur_by_variance, blur_stack, equalise_defocus, refine_relative_blur
from mitk_ops.parallax import estimate_parallax
from mitk_ops.pyramid import homography_grid
from mitk_ops.textures import make_named_texture

SIDE = 384
INNER = np.s_[40:-40, 40:-40]


@pytest.fixture(scope="module")
def crossed_focus():
    """Sharp tiles (grout every 40 px) seen twice: the reference blurred more to the right
    (Gaussian variance 0.3 -> 5.3 px^2), the image more to the left, 3 DN of noise each, as
    two frames of a stack straddle a slope."""
    rng = np.random.default_rng(5)
    tiles = 3000 * make_named_texture(
        "tiles", (SIDE, SIDE), rng, texel_mm=0.02, pixel_mm=0.02, options={"period_px": 40}
    )
    sharp = blur_stack(tiles)
    across = np.broadcast_to(np.linspace(0, 1, SIDE, dtype=np.float32), (SIDE, SIDE))
    variance_ref = 0.3 + 5.0 * across
    variance_img = 0.3 + 5.0 * (1 - across)
    reference = blur_by_variance(sharp, variance_ref, grid_px=1)
    image = blur_by_variance(sharp, variance_img, grid_px=1)
    reference += rng.normal(0, 3, reference.shape).astype(np.float32)
    image += rng.normal(0, 3, image.shape).astype(np.float32)
    return reference, image, variance_img - variance_ref


def test_a_uniform_variance_is_the_gaussian_blur_of_that_variance():
    rng = np.random.default_rng(1)
    texture = 3000 * make_named_texture("rock", (256, 256), rng, texel_mm=0.02, pixel_mm=0.02)
    stack = blur_stack(texture)
    for variance in (0.5, 4.0, 16.0):  # on a level: exact
        blurred = blur_by_variance(stack, np.full(texture.shape, variance, np.float32))
        truth = cv2.GaussianBlur(
            texture, (0, 0), np.sqrt(variance), borderType=cv2.BORDER_REPLICATE
        )
        assert np.abs(blurred - truth)[16:-16, 16:-16].max() < 0.01 * texture.std()
    # between levels, linear in the variance: within a few per cent of the texture's contrast
    blurred = blur_by_variance(stack, np.full(texture.shape, 3.0, np.float32))
    truth = cv2.GaussianBlur(texture, (0, 0), np.sqrt(3.0), borderType=cv2.BORDER_REPLICATE)
    assert np.sqrt(np.mean((blurred - truth)[16:-16, 16:-16] ** 2)) < 0.03 * texture.std()


def test_the_relative_blur_is_measured_from_the_pair(crossed_focus):
    reference, image, true_relative = crossed_focus
    valid = np.ones(reference.shape, bool)
    reference_blurs, image_blurs = blur_stack(reference), blur_stack(image)
    relative = np.zeros(reference.shape, np.float32)
    for _ in range(3):
        relative = refine_relative_blur(
            *equalise_defocus(reference_blurs, image_blurs, relative), valid, relative
        )
    error = np.abs(relative - true_relative)[INNER]
    # over a range of -5..+5 px^2
    assert np.median(error) < 0.1
    assert np.percentile(error, 90) < 0.25


def test_crossed_defocus_does_not_bias_the_correspondence(crossed_focus):
    reference, image, _ = crossed_focus
    identity = homography_grid(np.eye(3), reference.shape)

    def end_point_errors(result):
        return np.linalg.norm(result.correspondence_map - identity, axis=-1)[INNER]

    biased = end_point_errors(
        estimate_parallax(reference, image, np.eye(3), defocus_equalisation=False)
    )
    equalised = end_point_errors(estimate_parallax(reference, image, np.eye(3)))
    # compared as they are, the grout lines pull the windows by hundredths of a pixel
    assert np.median(biased) > 0.02
    assert np.median(equalised) < 0.01
    assert np.percentile(equalised, 90) < 0.025

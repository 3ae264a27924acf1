"""`process_stack`: the whole 2-D path, with and without cast shadows."""

import pytest

from mitk_ops.metrics import psnr
from mitk_ops.process import process_stack
from mitk_ops.simulate import simulate_stack
from tests.conftest import seen_by_all


@pytest.fixture(scope="module")
def shadowed_stack():
    """A rough rock at 512x512 where the arm's shadow covers a fifth of images 1 and 2."""
    return simulate_stack(n_images=4, relief_mm=8.0, seed=14, binning=2, shadow_images=(1, 2))


def test_cast_shadows_are_found_in_exactly_the_shadowed_images(shadowed_stack):
    result = process_stack(shadowed_stack.images, 0)
    assert [r.has_shadow for r in result.shadows.results] == [False, True, True, False]


def test_shadow_handling_keeps_the_merge_clean(shadowed_stack, small_rough_stack):
    mask = seen_by_all(shadowed_stack)
    truth = shadowed_stack.sharp_reference
    handled = psnr(process_stack(shadowed_stack.images, 0).merge.merged, truth, mask)
    ignored = psnr(process_stack(shadowed_stack.images, 0, shadow=False).merge.merged, truth, mask)
    assert handled >= ignored + 10.0, (handled, ignored)
    assert handled >= 45.0  # dB; the same rock without any shadow merges to ~52 dB


@pytest.mark.slow
def test_without_parallax_removal_the_merge_is_worse_on_a_rough_rock(small_rough_stack):
    mask = seen_by_all(small_rough_stack)
    truth = small_rough_stack.sharp_reference
    full = process_stack(small_rough_stack.images, 0)
    homography_only = process_stack(small_rough_stack.images, 0, parallax=False)
    assert full.parallax is not None and homography_only.parallax is None
    assert psnr(full.merge.merged, truth, mask) > psnr(homography_only.merge.merged, truth, mask)

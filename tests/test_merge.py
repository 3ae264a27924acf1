"""The focal section merge is nearly as good as an oracle and far better than plain stacking."""

import cv2
import numpy as np
import pytest

from bench.baselines import laplacian_energy_merge
from mitk_ops.errors import BadInputError
from mitk_ops.merge import focal_section_merge
from mitk_ops.metrics import psnr
from mitk_ops.sharpness import local_variation, sharpness_in_reference
from mitk_ops.simulate import oracle_merge
from mitk_ops.zoo import simulate_zoo_stack, zoo_scenes
from tests.conftest import seen_by_all


@pytest.fixture(scope="module")
def rough_merge(rough_stack, rough_processed):
    registrations, parallax = rough_processed
    return focal_section_merge(
        rough_stack.images,
        [p.correspondence_map for p in parallax],
        [r.gain for r in registrations],
        [r.offset for r in registrations],
        camera_distances_mm=rough_stack.camera_distances_mm,
        focus_distance_mm=rough_stack.focus_distance_mm,
    )


def test_merge_psnr_within_2_db_of_the_oracle(rough_stack, rough_merge):
    mask = seen_by_all(rough_stack)
    oracle, _ = oracle_merge(rough_stack)
    ours = psnr(rough_merge.merged, rough_stack.sharp_reference, mask)
    best = psnr(oracle, rough_stack.sharp_reference, mask)
    assert ours >= best - 2.0, (ours, best)


def test_merge_beats_the_reference_and_ecc_laplacian_stacking_by_6_db(rough_stack, rough_merge):
    mask = seen_by_all(rough_stack)
    truth = rough_stack.sharp_reference
    ours = psnr(rough_merge.merged, truth, mask)
    reference_alone = psnr(rough_stack.images[0], truth, mask)
    baseline = laplacian_energy_merge(
        rough_stack.images[0].astype(np.float32), list(rough_stack.images)
    )
    assert ours >= reference_alone + 6.0, (ours, reference_alone)
    assert ours >= psnr(baseline, truth, mask) + 6.0, (ours, psnr(baseline, truth, mask))


def test_merge_keeps_the_reference_photometry_in_12_bit_dn(rough_stack, rough_merge):
    mask = seen_by_all(rough_stack)
    merged = rough_merge.merged
    assert merged.dtype == np.float32 and merged.shape == rough_stack.images[0].shape
    # same brightness as the reference (not rescaled), to a few DN out of ~2000
    bias = float(np.mean((merged - rough_stack.sharp_reference)[mask]))
    assert abs(bias) < 5.0
    assert 0 <= merged[mask].min() and merged[mask].max() <= 4095 * 1.05


def test_no_seams_or_halos_at_winner_boundaries(rough_stack, rough_merge):
    """Error in a 3 px band around winner boundaries is no worse than elsewhere (x1.5)."""
    mask = seen_by_all(rough_stack)
    index = rough_merge.index
    boundary = cv2.dilate(
        (cv2.morphologyEx(index, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0).astype(
            np.uint8
        ),
        np.ones((7, 7), np.uint8),
    ).astype(bool)
    error = np.abs(rough_merge.merged - rough_stack.sharp_reference)
    near = error[boundary & mask]
    far = error[~boundary & mask]
    assert near.size > 10_000 and far.size > 10_000  # the stack really has several winners
    assert np.sqrt(np.mean(near**2)) <= 1.5 * np.sqrt(np.mean(far**2))


def test_winners_follow_the_true_focus_and_give_depth(rough_stack, rough_merge):
    mask = seen_by_all(rough_stack)
    _, oracle_index = oracle_merge(rough_stack)
    index = rough_merge.index
    assert index.dtype == np.uint8
    # most pixels pick the least blurred image or its stack neighbour
    near_oracle = np.abs(index.astype(int) - oracle_index.astype(int)) <= 1
    assert np.mean(near_oracle[mask]) > 0.95
    depth_error = np.abs(rough_merge.depth_mm - rough_stack.depth_mm)[mask]
    step = abs(rough_stack.camera_distances_mm[1] - rough_stack.camera_distances_mm[0])
    # on textured rock the depth of nine pixels in ten can be told (NaN where it cannot:
    # measured 93 %), to a few hundredths of the stack's step (0.02), with no speckle
    decided = np.isfinite(depth_error)
    assert decided.mean() > 0.9
    assert np.median(depth_error[decided]) < 0.1 * step
    assert np.mean(depth_error[decided] > step) < 0.01
    assert rough_merge.sharpness_gain > 1.0


def test_sharpness_is_measured_on_the_original_image_not_the_resampled_one():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.normal(2000, 300, (128, 128)).astype(np.float32), (0, 0), 0.7)
    # a map that samples the image half-way between pixels everywhere
    ys, xs = np.mgrid[0:128, 0:128].astype(np.float32)
    half = np.stack([xs + 0.5, ys + 0.5], axis=-1)
    on_original = sharpness_in_reference(image, half)
    resampled = cv2.remap(image, half[..., 0], half[..., 1], cv2.INTER_LINEAR)
    on_resampled = local_variation(resampled)
    inner = np.s_[8:-8, 8:-8]
    # resampling at half a pixel low-passes the image: its variation drops by a lot;
    # looked up on the original, the sharpness is unchanged by where the map samples
    assert np.median(on_resampled[inner]) < 0.8 * np.median(on_original[inner])
    assert np.median(on_original[inner]) == pytest.approx(
        np.median(local_variation(image)[inner]), rel=0.05
    )


def test_a_single_image_merges_to_itself():
    image = np.random.default_rng(1).uniform(100, 4000, (64, 64)).astype(np.float32)
    ys, xs = np.mgrid[0:64, 0:64].astype(np.float32)
    identity = np.stack([xs, ys], axis=-1)
    result = focal_section_merge([image], [identity], [1.0], [0.0])
    np.testing.assert_allclose(result.merged, image, atol=0.5)
    assert np.all(result.index == 0)


def test_mismatched_inputs_are_refused():
    image = np.zeros((32, 32), np.float32)
    identity = np.zeros((32, 32, 2), np.float32)
    with pytest.raises(BadInputError, match="shape"):
        focal_section_merge([image, image[:16]], [identity, identity], [1, 1], [0, 0])
    with pytest.raises(BadInputError, match="same length"):
        focal_section_merge([image, image], [identity], [1, 1], [0, 0])


def test_an_unsorted_stack_gives_the_same_depth(small_rough_stack):
    stack = small_rough_stack
    order = [2, 0, 3, 1]
    maps = [stack.correspondence_maps[i] for i in order]
    kwargs = dict(focus_distance_mm=stack.focus_distance_mm)
    sorted_merge = focal_section_merge(
        stack.images,
        stack.correspondence_maps,
        stack.gains,
        stack.offsets,
        0,
        camera_distances_mm=stack.camera_distances_mm,
        **kwargs,
    )
    shuffled = focal_section_merge(
        [stack.images[i] for i in order],
        maps,
        [stack.gains[i] for i in order],
        [stack.offsets[i] for i in order],
        order.index(0),
        camera_distances_mm=[stack.camera_distances_mm[i] for i in order],
        **kwargs,
    )
    mask = seen_by_all(stack)
    np.testing.assert_allclose(shuffled.depth_mm[mask], sorted_merge.depth_mm[mask], atol=1e-4)
    # identical but for ties in the contest, broken by position (a few pixels in 10^4)
    assert np.mean(np.abs(shuffled.merged - sorted_merge.merged)[mask] > 0.1) < 1e-3
    assert np.mean(np.array(order)[shuffled.index][mask] == sorted_merge.index[mask]) > 0.999


def test_glint_halos_do_not_outbid_the_sharp_texture_around_them():
    # glints clip at 4095 DN; defocused, each is a broad ramp of thousands of DN whose local
    # variation beat the sharp texture around it, and the merge took the blurred image there
    # (a stack of the zoo's tuning split)
    scene = next(s for s in zoo_scenes("tuning", 30, start=20) if s.category == "specular")
    stack = simulate_zoo_stack(scene, binning=2)
    assert np.mean(stack.images[0] >= 4095) > 1e-3
    mask = seen_by_all(stack)
    oracle = psnr(oracle_merge(stack)[0], stack.sharp_reference, mask)
    args = (stack.images, stack.correspondence_maps, stack.gains, stack.offsets)
    kwargs = dict(camera_distances_mm=stack.camera_distances_mm)
    capped = psnr(focal_section_merge(*args, **kwargs).merged, stack.sharp_reference, mask)
    uncapped = focal_section_merge(*args, highlight_percentile=None, **kwargs).merged
    assert capped >= oracle - 0.5
    assert capped > psnr(uncapped, stack.sharp_reference, mask) + 1.0


def test_depth_from_focus_is_smooth_nan_where_nothing_is_sharp_and_has_a_confidence():
    rng = np.random.default_rng(4)
    texture = cv2.GaussianBlur(rng.normal(2000, 400, (160, 160)).astype(np.float32), (0, 0), 0.7)
    texture[40:120, 40:120] = 2000.0  # featureless: no image can be sharper than another
    distances = [72.0, 71.0, 70.0, 69.0, 68.0]
    # in best focus in image 2 everywhere: the others blurred by their distance from it
    images = [
        cv2.GaussianBlur(texture, (0, 0), 0.3 + 0.8 * abs(k - 2)) for k in range(len(distances))
    ]
    identity = np.stack(np.meshgrid(np.arange(160), np.arange(160)), axis=-1).astype(np.float32)
    merge = focal_section_merge(
        images,
        [identity] * 5,
        [1.0] * 5,
        [0.0] * 5,
        camera_distances_mm=distances,
        focus_distance_mm=70.0,
    )
    # image 2's focus plane is 2 mm nearer than the reference's: depth 70 + 72 - 70
    textured = np.zeros((160, 160), bool)
    textured[10:30, 10:150] = True
    depth = merge.depth_mm
    # NaN beyond the reach of the smoothing scales (6 + 10 px) into the patch
    assert np.isnan(depth[70:90, 70:90]).all()
    assert np.nanmax(np.abs(depth[textured] - 72.0)) < 0.25  # a quarter of the 1 mm step
    assert merge.depth_confidence.shape == depth.shape
    assert merge.depth_confidence[70:90, 70:90].max() == 0.0
    assert np.median(merge.depth_confidence[textured]) > 0.5


def _hard_merge(stack, photometries, index):
    """The oracle's winners, through the true maps, in the given photometry (per image)."""
    from mitk_ops.pyramid import sample_through_map

    merged = np.zeros(index.shape, np.float32)
    for i, (image, p) in enumerate(zip(stack.images, photometries, strict=True)):
        values = sample_through_map(image, stack.correspondence_maps[i], cv2.INTER_CUBIC)
        gain = p.gain_over_frame(index.shape)
        merged = np.where(index == i, gain * values + p.offset, merged)
    return merged


def _values_through_true_map(stack, i):
    from mitk_ops.pyramid import sample_through_map

    return sample_through_map(stack.images[i], stack.correspondence_maps[i], cv2.INTER_CUBIC)


@pytest.mark.slow
def test_the_exposure_through_the_map_is_blind_to_defocus():
    # woven, 12.5 mm of relief, 8 images (the tuning split) at the MI's resolution: through
    # the homography the defocus left the registration's gain 0.6-1.3 % low (the merge lost
    # 1.1 dB to it); started from a gain 1.2 % low, the fit through the map on a 32 px
    # low-pass is within 0.5 % of the true gain (measured 0.14-0.47 % below)
    from mitk_ops.merge import photometry_through_map

    scene = zoo_scenes("tuning", 1, start=13)[0]
    stack = simulate_zoo_stack(scene, binning=1)
    for i in range(1, len(stack.images)):
        values = _values_through_true_map(stack, i)
        start = 0.988 * stack.gains[i]
        offset = stack.offsets[i] + (stack.gains[i] - start) * float(np.nanmean(values))
        p = photometry_through_map(stack.images[0], values, gain=start, offset=offset)
        assert p.field is None
        assert abs(p.gain / stack.gains[i] - 1) < 0.005, (i, p.gain, stack.gains[i])


def test_the_exposure_through_the_map_follows_vignetting_with_a_gain_field():
    # a flat stack with 40 % vignetting (the tuning split, 2 x 2 binned): one gain per image
    # cannot follow vignetting that moves with the arm, not even the true one (the oracle's);
    # through the map the exposure is fitted with a quadratic gain field (the oracle's
    # winners: 52.7 dB with the field, 48.0 dB in the true scalar photometry)
    from mitk_ops.merge import Photometry, photometry_through_map

    scene = zoo_scenes("tuning", 1, start=157)[0]
    assert scene.flat and scene.vignetting >= 0.4
    stack = simulate_zoo_stack(scene, binning=2)
    fitted = [Photometry(1.0, 0.0)]
    for i in range(1, len(stack.images)):
        p = photometry_through_map(
            stack.images[0], _values_through_true_map(stack, i),
            gain=stack.gains[i], offset=stack.offsets[i],
        )
        assert p.field is not None, i
        fitted.append(p)
    mask = seen_by_all(stack)
    oracle, index = oracle_merge(stack)
    ours = psnr(_hard_merge(stack, fitted, index), stack.sharp_reference, mask)
    assert ours > psnr(oracle, stack.sharp_reference, mask) + 3


@pytest.mark.slow
def test_a_defocused_edge_halo_does_not_win_the_contest():
    # tiles (11.2 mm of relief, 5 images, the tuning split) at the MI's resolution: off every
    # grout edge the nearest image's defocused ramp had the larger variance in the 1.5 px
    # window, won a band along the edges (4 % of the frame) and cost 2.9 dB; the wide
    # window's check keeps the merge within 0.3 dB of the oracle, through the true maps
    scene = zoo_scenes("tuning", 1, start=21)[0]
    stack = simulate_zoo_stack(scene, binning=1)
    mask = seen_by_all(stack)
    oracle = psnr(oracle_merge(stack)[0], stack.sharp_reference, mask)
    args = (stack.images, stack.correspondence_maps, stack.gains, stack.offsets)
    kwargs = dict(camera_distances_mm=stack.camera_distances_mm, refit_photometry=False)
    checked = psnr(focal_section_merge(*args, **kwargs).merged, stack.sharp_reference, mask)
    unchecked = focal_section_merge(*args, wide_sigma_px=None, **kwargs).merged
    assert checked >= oracle - 0.3, (checked, oracle)
    assert checked > psnr(unchecked, stack.sharp_reference, mask) + 2.0


def test_an_undetected_shadow_is_not_taken_for_an_exposure():
    # half of one image a third as bright (a shadow the check missed): no gain and offset
    # relate the two, and the refit keeps the registration's photometry instead of
    # splitting the difference; an exposure the registration's left 1 % low is corrected
    from mitk_ops.merge import photometry_through_map

    rng = np.random.default_rng(3)
    # brightness varying on the scale of the fit's low-pass, which pins gain against offset
    broad = cv2.GaussianBlur(rng.normal(0, 1, (512, 512)).astype(np.float32), (0, 0), 24)
    reference = (2000 + 300 * broad / broad.std()).astype(np.float32)
    shadowed = reference.copy()
    shadowed[:, 256:] *= 0.35
    p = photometry_through_map(reference, shadowed, gain=1.0, offset=0.0)
    assert (p.gain, p.offset, p.field) == (1.0, 0.0, None)
    exposed = (reference - 40.0) / 1.05  # the reference is 1.05 x this + 40 DN
    start = 1.04  # right at the mean brightness, as the registration's bias leaves it
    offset = 40.0 + (1.05 - start) * float(exposed.mean())
    p = photometry_through_map(reference, exposed, gain=start, offset=offset)
    assert abs(p.gain - 1.05) < 0.002 and abs(p.offset - 40.0) < 4 and p.field is None

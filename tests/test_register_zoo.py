"""Registration holds on textures the default simulator never made, or says it does not.

Measured on the zoo's *validation* split (`mitk_ops.zoo`), never on the seeds used to develop
the method: every stack is within spec or flagged, and no registration more than 1 px off is
published without a flag.
"""

import numpy as np
import pytest

from mitk_ops.errors import RegistrationError
from mitk_ops.metrics import homography_error_rms, psnr
from mitk_ops.process import process_stack
from mitk_ops.register import (
    PRECISION_TARGET_PX,
    register_image,
    register_stack,
    trusted_indices,
)
from mitk_ops.simulate import oracle_merge, simulate_stack
from mitk_ops.zoo import map_end_point_errors, seen_by_all, simulate_zoo_stack, zoo_scenes


def image_errors(scene, stack, result):
    """Per non-reference image: registration error (flat: homography RMS vs the true plane;
    rough: map end-point error median) in px."""
    if scene.flat:
        return [
            homography_error_rms(r.homography_ref_to_img, h, stack.images[0].shape)
            for r, h in zip(
                result.registrations[1:], stack.homographies_ref_to_img[1:], strict=True
            )
        ]
    return map_end_point_errors(stack, result.correspondence_maps)[1:]


# the first 20 validation stacks (all ten categories twice); bench/bench_zoo.py reports 30+
N_VALIDATION = 20


@pytest.fixture(scope="module")
def validation_results():
    rows = []
    for scene in zoo_scenes("validation", N_VALIDATION):
        stack = simulate_zoo_stack(scene, binning=2)
        try:
            result = process_stack(
                stack.images, 0, shadow=False, camera_distances_mm=stack.camera_distances_mm
            )
        except RegistrationError as exc:
            rows.append((scene, stack, None, str(exc)))
            continue
        rows.append((scene, stack, result, None))
    return rows


def flagged(result) -> bool:
    """The stack says it is short of trust or of precision: an image left out, or a
    registration flagged (e.g. a noise-predicted error above the precision target)."""
    return bool(result.excluded) or any(r.flags for r in result.registrations)


def within_spec(scene, stack, result) -> bool:
    errors = image_errors(scene, stack, result)
    mask = seen_by_all(stack)
    ours = psnr(result.merge.merged, stack.sharp_reference, mask)
    oracle = psnr(oracle_merge(stack)[0], stack.sharp_reference, mask)
    limit = 0.01 if scene.flat else 0.05
    return max(errors) <= limit and ours >= oracle - 1.0


@pytest.mark.slow
def test_no_validation_product_is_silently_more_than_a_pixel_off(validation_results):
    silent_wrong = [
        (scene.name, i, err)
        for scene, stack, result, _ in validation_results
        if result is not None
        for i, err in enumerate(image_errors(scene, stack, result), start=1)
        if err > 1.0 and i in result.used
    ]
    assert silent_wrong == []


@pytest.mark.slow
def test_periodic_validation_stacks_have_no_wrong_peak_registration(validation_results):
    periodic = [(s, st, r) for s, st, r, _ in validation_results if s.periodic]
    assert len(periodic) >= 8
    worst = [max(image_errors(s, st, r)) if r is not None else np.inf for s, st, r in periodic]
    # every periodic stack registered, none a period (or any pixel) off
    assert max(worst) <= 0.1, worst


@pytest.mark.slow
def test_validation_stacks_are_within_spec_or_flagged(validation_results):
    # every stack within spec or flagged, and at least 90 % within spec (bench/bench_zoo.py
    # over 30: 27 within spec, the 3 low-texture dust stacks flagged by their predicted error)
    within = [
        scene.name
        for scene, stack, result, _ in validation_results
        if result is not None and not result.excluded and within_spec(scene, stack, result)
    ]
    unaccounted = [
        scene.name
        for scene, stack, result, _ in validation_results
        if result is not None and not flagged(result) and scene.name not in within
    ]
    assert unaccounted == []
    assert len(within) >= 0.9 * len(validation_results), within


@pytest.mark.slow
def test_no_precise_flat_stack_carries_a_precision_flag(validation_results):
    flat = [(s, st, r) for s, st, r, _ in validation_results if s.flat and r is not None]
    assert len(flat) >= 4
    for scene, stack, result in flat:
        if max(image_errors(scene, stack, result)) <= 0.5 * PRECISION_TARGET_PX:
            assert not any(r.flags for r in result.registrations), scene.name


@pytest.mark.slow
def test_a_low_texture_stack_is_flagged_by_its_predicted_error():
    # the validation split's flat dust stack: its images are noise-limited (noise-free:
    # ~0.001 px), and the error the LM system predicts from the noise is each image's true
    # error within the scatter of one noise draw; above the target, each is flagged, merged
    scene = zoo_scenes("validation", 1, start=25)[0]
    assert scene.flat and scene.category == "dust"
    stack = simulate_zoo_stack(scene, binning=2)
    result = process_stack(
        stack.images, 0, shadow=False, camera_distances_mm=stack.camera_distances_mm
    )
    errors = image_errors(scene, stack, result)
    assert max(errors) > PRECISION_TARGET_PX  # really short of the target
    for err, reg in zip(errors, result.registrations[1:], strict=True):
        assert err / 2.5 < reg.predicted_error_px < 2.5 * err, (err, reg.predicted_error_px)
        if reg.predicted_error_px > PRECISION_TARGET_PX:
            assert reg.trusted and "predicted" in reg.flags[0]
    assert flagged(result) and result.excluded == []


@pytest.mark.slow
def test_a_wrong_period_shifted_start_loses_to_the_true_one():
    # a start one brick period away (what a single phase-correlation peak gets wrong) is a
    # rival the lattice check finds and beats
    scene = next(s for s in zoo_scenes("validation", 10) if s.category == "bricks")
    stack = simulate_zoo_stack(scene, binning=2)
    period = scene.texture_options["period_px"] / 2
    truth = stack.homographies_ref_to_img[1]
    shifted = truth @ np.array([[1, 0, period], [0, 1, 0.3 * period], [0, 0, 1.0]])
    reg = register_image(stack.images[0], stack.images[1], initial_homography=shifted)
    unforced = register_image(stack.images[0], stack.images[1])
    shape = stack.images[0].shape
    # the same solution as from the proposers' own starts, and it is the true one: within the
    # relief's departure from a plane (1 px) of the true mean-plane homography
    assert (
        homography_error_rms(reg.homography_ref_to_img, unforced.homography_ref_to_img, shape)
        < 0.01
    )
    assert homography_error_rms(reg.homography_ref_to_img, truth, shape) < 1.0
    assert reg.trusted


@pytest.mark.slow
def test_images_of_another_target_are_flagged_exactly():
    a = simulate_stack(n_images=4, relief_mm=0.0, binning=4, seed=201)
    b = simulate_stack(n_images=2, relief_mm=0.0, binning=4, seed=202, texture="tiles")
    images = [a.images[0], a.images[1], a.images[2], b.images[1], a.images[3]]
    registrations = register_stack(images, 0)
    assert [r.trusted for r in registrations] == [True, True, True, False, True]
    assert registrations[3].flags
    assert trusted_indices(registrations, 0) == [0, 1, 2, 4]
    result = process_stack(images, 0, shadow=False)
    assert result.excluded == [3] and 3 not in np.unique(result.merge.index)


@pytest.mark.slow
def test_two_unrelated_images_are_refused():
    a = simulate_stack(n_images=1, binning=4, seed=203).images[0]
    b = simulate_stack(n_images=1, binning=4, seed=204, texture="grains").images[0]
    with pytest.raises(RegistrationError, match="no image registers"):
        process_stack([a, b], 0, shadow=False)


@pytest.mark.slow
def test_half_the_stack_of_another_target_fails_the_stack():
    a = simulate_stack(n_images=3, relief_mm=0.0, binning=4, seed=205)
    b = simulate_stack(n_images=3, relief_mm=0.0, binning=4, seed=206, texture="woven")
    with pytest.raises(RegistrationError, match="doubtful"):
        process_stack(
            [a.images[0], b.images[1], a.images[1], b.images[2], a.images[2]], 0, shadow=False
        )


@pytest.mark.slow
def test_confidence_separates_good_from_wrong_registrations():
    # good: zoo registrations within 0.05 px; wrong: forced to stay a period off by refusing
    # every other start (the confidence must then say so)
    good, wrong = [], []
    for scene in zoo_scenes("validation", 6):
        stack = simulate_zoo_stack(scene, binning=4)
        truth = stack.homographies_ref_to_img[1]
        reg = register_image(stack.images[0], stack.images[1])
        if (
            scene.flat
            and homography_error_rms(reg.homography_ref_to_img, truth, stack.images[0].shape)
            <= 0.05
        ):
            good.append(reg.confidence)
        other = simulate_stack(n_images=2, binning=4, seed=scene.seed + 7, texture="rock")
        try:
            stranger = register_image(stack.images[0], other.images[1])
            wrong.append(stranger.confidence)
        except RegistrationError:
            wrong.append(0.0)
    assert good and wrong
    assert max(wrong) < min(good), (wrong, good)


@pytest.mark.slow
@pytest.mark.parametrize("start", [0, 7, 22])
def test_full_resolution_stacks_merge_within_a_db_of_the_oracle(start):
    # at the MI's 1024 x 1024 the registration's photometry (fitted through the homography,
    # biased by the defocus) cost these validation stacks 1.4-1.7 dB against the oracle with
    # maps and homographies in spec: bricks of 15 mm relief in 4 images (steps of ~6 mm, the
    # depth of field +-3 mm), a flat stack with 40 % vignetting, laminated of 13.8 mm in 4.
    # The merge's photometry through the maps brings them within spec (bench/bench_zoo.py
    # --binning 1: 48.1 vs 48.9, 55.1 vs 50.3, 53.2 vs 53.2 dB)
    scene = zoo_scenes("validation", 1, start=start)[0]
    stack = simulate_zoo_stack(scene, binning=1)
    result = process_stack(
        stack.images, 0, shadow=False, camera_distances_mm=stack.camera_distances_mm
    )
    assert not flagged(result), scene.name
    assert within_spec(scene, stack, result), scene.name


@pytest.mark.slow
def test_a_full_resolution_high_relief_mosaic_is_within_spec():
    # its maps' errors at the tesserae's edges (window correlation between differently
    # defocused images, worst image's EPE median 0.038 px) cost it 1.1 dB against the oracle
    # before the defocus equalisation (parallax-1.3): 51.5 vs 52.6 dB, silently
    scene = zoo_scenes("validation", 1, start=16)[0]
    assert scene.category == "mosaic" and scene.relief_mm > 12
    stack = simulate_zoo_stack(scene, binning=1)
    result = process_stack(
        stack.images, 0, shadow=False, camera_distances_mm=stack.camera_distances_mm
    )
    assert not flagged(result)
    assert within_spec(scene, stack, result)

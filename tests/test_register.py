"""Registration recovers the true homography and photometry to hundredths of a pixel."""

import cv2
import numpy as np
import pytest

from mitk_ops.errors import BadInputError, RegistrationError
from mitk_ops.imageio import read_image
from mitk_ops.metrics import homography_error_rms
from mitk_ops.register import (
    PRECISION_TARGET_PX,
    estimate_noise_dn,
    register_image,
    register_stack,
)
from mitk_ops.simulate import simulate_stack
from mitk_ops.simulate_sensor import add_sensor_noise
from tests.conftest import MI_FRAME


@pytest.fixture(scope="module")
def flat_registrations(flat_stack):
    return register_stack(flat_stack.images)


def test_flat_target_homographies_within_two_hundredths_of_a_pixel(flat_stack, flat_registrations):
    shape = flat_stack.images[0].shape
    errors = [
        homography_error_rms(r.homography_ref_to_img, h, shape)
        for r, h in zip(flat_registrations, flat_stack.homographies_ref_to_img, strict=True)
    ]
    assert errors[0] == 0.0
    assert max(errors) <= 0.02, errors


def test_flat_target_exposure_changes_are_recovered(flat_stack, flat_registrations):
    # the simulated exposures really do change by up to +-15 % and +-60 DN
    assert max(abs(g - 1) for g in flat_stack.gains) > 0.05
    for reg, gain, offset in zip(
        flat_registrations, flat_stack.gains, flat_stack.offsets, strict=True
    ):
        assert reg.gain == pytest.approx(gain, rel=0.01)
        # compare the photometric mapping where the data are (500..3500 DN), not the intercept
        for dn in (800.0, 2000.0, 3200.0):
            assert reg.gain * dn + reg.offset == pytest.approx(gain * dn + offset, abs=8.0)
        assert reg.converged
        assert reg.overlap > 0.7


def test_cast_shadow_over_a_fifth_of_the_frame_does_not_drag_the_homography(shadow_stack):
    shadowed = [i for i, m in enumerate(shadow_stack.shadow_mattes) if m is not None]
    assert shadowed == [1, 3]
    for i in shadowed:
        assert 0.15 < float(np.mean(shadow_stack.shadow_mattes[i] > 0.5)) < 0.3
    registrations = register_stack(shadow_stack.images)
    shape = shadow_stack.images[0].shape
    for reg, truth in zip(registrations, shadow_stack.homographies_ref_to_img, strict=True):
        assert homography_error_rms(reg.homography_ref_to_img, truth, shape) <= 0.05


def test_real_mi_frame_warped_blurred_and_reexposed_is_recovered():
    frame = read_image(MI_FRAME)
    assert frame.shape == (1024, 1024)
    rows, cols = frame.shape
    angle, scale = np.deg2rad(1.5), 1.04
    cx, cy = cols / 2, rows / 2
    truth = np.array(
        [
            [scale * np.cos(angle), -scale * np.sin(angle), 0.0],
            [scale * np.sin(angle), scale * np.cos(angle), 0.0],
            [2e-6, -3e-6, 1.0],
        ]
    )
    centre = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
    truth = (
        np.linalg.inv(centre) @ truth @ centre @ np.array([[1, 0, 7.3], [0, 1, -4.6], [0, 0, 1]])
    )
    truth /= truth[2, 2]
    # image(H x) = frame(x): the moved camera's view, then defocus and a new exposure
    moved = cv2.warpPerspective(
        frame, truth, (cols, rows), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )
    moved = 0.87 * cv2.GaussianBlur(moved, (0, 0), 1.2) + 45.0
    rng = np.random.default_rng(0)
    moved = np.clip(np.rint(moved + rng.normal(0, 2.0, moved.shape)), 0, 4095).astype(np.uint16)
    reg = register_image(frame, moved)
    assert homography_error_rms(reg.homography_ref_to_img, truth, frame.shape) <= 0.02
    assert reg.gain == pytest.approx(1 / 0.87, rel=0.01)


def test_images_of_different_sizes_are_refused():
    a = simulate_stack(n_images=2, binning=4, seed=2).images
    with pytest.raises(BadInputError, match="one size"):
        register_stack([a[0], a[1][:200, :200]], names=["a.png", "b.png"])


def test_a_stack_of_one_is_refused():
    a = simulate_stack(n_images=1, binning=4, seed=2).images
    with pytest.raises(BadInputError, match="at least 2 images"):
        register_stack(a)


def test_flat_image_is_refused_naming_it():
    a = simulate_stack(n_images=2, binning=4, seed=2).images
    flat = np.full_like(a[1], 1000)
    with pytest.raises(BadInputError, match="flat.png.*flat"):
        register_stack([a[0], flat], names=["ref.png", "flat.png"])


def test_nan_pixels_are_refused():
    a = simulate_stack(n_images=2, binning=4, seed=2).images
    bad = a[1].astype(np.float32)
    bad[10:20, 10:20] = np.nan
    with pytest.raises(BadInputError, match="NaN"):
        register_image(a[0], bad)


def test_non_overlapping_images_fail_clearly():
    a = simulate_stack(n_images=1, binning=4, seed=2).images[0]
    b = simulate_stack(n_images=1, binning=4, seed=99).images[0]  # another rock
    with pytest.raises(RegistrationError, match="other.png"):
        register_image(a, b, name="other.png")


def test_16_bit_data_register_like_12_bit_data():
    stack = simulate_stack(n_images=2, relief_mm=0.0, binning=4, seed=31)
    deep = [im.astype(np.uint32) * 16 for im in stack.images]  # 16-bit range, nothing clipped
    reg = register_stack(deep)[1]
    shape = stack.images[0].shape
    assert (
        homography_error_rms(reg.homography_ref_to_img, stack.homographies_ref_to_img[1], shape)
        <= 0.02
    )
    assert reg.overlap > 0.7


def test_prepared_images_are_what_is_registered_each_prepared_once():
    # `prepare` stands for the shadow check: what it returns replaces the image (here a
    # brighter copy, so the fitted gain halves) and it runs once per image, the reference first
    stack = simulate_stack(n_images=3, relief_mm=0.0, binning=4, seed=31)
    calls = []

    def brighter(i):
        calls.append(i)
        return np.asarray(stack.images[i], np.float32) * (1.0 if i == 0 else 2.0), None

    plain = register_stack(stack.images, 0)
    prepared = register_stack(stack.images, 0, prepare=brighter)
    assert calls[0] == 0 and sorted(calls) == [0, 1, 2]
    shape = stack.images[0].shape
    for i in (1, 2):
        assert prepared[i].gain == pytest.approx(plain[i].gain / 2, rel=1e-3)
        assert homography_error_rms(
            prepared[i].homography_ref_to_img, stack.homographies_ref_to_img[i], shape
        ) <= 0.02


@pytest.mark.slow
def test_clipped_highlights_do_not_bias_the_exposure():
    stack = simulate_stack(
        n_images=2,
        relief_mm=0.0,
        binning=2,
        seed=32,
        gain_range=0.0,
        offset_range_dn=0.0,
        noise=False,
    )
    reference = stack.images[0].astype(np.float32)
    brighter = np.minimum(stack.images[1].astype(np.float32) * 1.9, 4095.0)  # clips >10 %
    assert np.mean(brighter >= 4095) > 0.1
    reg = register_image(reference, brighter)
    # I_ref = gain * I_img + offset with I_img = 1.9 * I_true (where not clipped)
    assert reg.gain == pytest.approx(stack.gains[1] / 1.9, rel=0.01)
    # a tenth of the texture is gone under the clipping: a little less precise, still far
    # below the 0.1 px that would show in a merge
    error = homography_error_rms(
        reg.homography_ref_to_img, stack.homographies_ref_to_img[1], reference.shape
    )
    assert error <= 0.05


def test_tiny_images_are_refused():
    rng = np.random.default_rng(0)
    tiny = [rng.uniform(0, 4000, (20, 20)) for _ in range(2)]
    with pytest.raises(BadInputError, match="too small"):
        register_stack(tiny, names=["a.tif", "b.tif"])


def test_vignetting_that_moves_with_the_arm_does_not_shift_the_homography():
    # 40 % fall-off at the corners, fixed to the camera: one gain and offset per image cannot
    # describe it, and the least-squares homography shifted by 0.02-0.05 px to absorb it; the
    # gain field the LM fits with the homography leaves the noise's ~0.002 px
    stack = simulate_stack(
        n_images=3, relief_mm=0.0, binning=2, seed=17, lateral_error_mm=0.9, vignetting=0.4
    )
    shape = stack.images[0].shape
    for k in (1, 2):
        reg = register_image(stack.images[0], stack.images[k])
        assert reg.levels[-1].get("exposure_field")
        truth = stack.homographies_ref_to_img[k]
        error = homography_error_rms(reg.homography_ref_to_img, truth, shape)
        assert error <= 0.005, (k, error)


def test_uniform_exposure_gets_no_gain_field():
    stack = simulate_stack(n_images=2, relief_mm=0.0, binning=2, seed=18, lateral_error_mm=0.9)
    reg = register_image(stack.images[0], stack.images[1])
    assert not reg.levels[-1].get("exposure_field")


def test_the_exposure_of_high_contrast_stripes_is_not_biased_by_interpolation():
    # laminated texture: bilinear resampling damped the stripes by an amount that varies
    # with the sub-pixel phase, which biased the gain by 0.5-1 % (the merge lost ~1 dB)
    stack = simulate_stack(
        n_images=4,
        relief_mm=0.0,
        binning=2,
        seed=22,
        texture="laminated",
        texture_options={"period_px": 30.0},
    )
    for k in range(1, 4):
        reg = register_image(stack.images[0], stack.images[k])
        assert reg.gain == pytest.approx(stack.gains[k], abs=0.0015), k


def test_the_noise_estimate_is_the_sensor_noise():
    # the simulator's sensor: shot noise at 30 e-/DN plus 0.8 DN read noise, on dust at
    # ~1700 DN: sqrt(1700 / 30 + 0.64) = 7.6 DN; the few specks do not inflate the estimate
    clean = simulate_stack(
        n_images=1, relief_mm=0.0, binning=2, seed=31, texture="dust", noise=False
    ).images[0]
    noisy = add_sensor_noise(clean, np.random.default_rng(31))
    expected = float(np.sqrt(np.median(clean) / 30.0 + 0.8**2))
    assert estimate_noise_dn(noisy) == pytest.approx(expected, rel=0.1)
    assert estimate_noise_dn(clean) < 0.2 * expected


@pytest.mark.slow
def test_the_predicted_error_is_the_error_noise_leaves():
    # one noise-free pair of a low-texture target, registered under 8 draws of white noise:
    # the RMS over the draws of the true error is what the LM system predicts from the noise
    stack = simulate_stack(
        n_images=2, relief_mm=0.0, binning=4, seed=32, texture="dust", noise=False
    )
    truth = stack.homographies_ref_to_img[1]
    shape = stack.images[0].shape
    rng = np.random.default_rng(5)
    errors, predicted = [], []
    for _ in range(8):
        ref, img = (im + rng.normal(0.0, 12.0, shape) for im in stack.images)
        reg = register_image(ref, img, initial_homography=truth)
        errors.append(homography_error_rms(reg.homography_ref_to_img, truth, shape))
        predicted.append(reg.predicted_error_px)
    actual = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.6 < actual / float(np.mean(predicted)) < 1.6, (errors, predicted)
    # and it is large enough here to be flagged, with its figure
    assert all(p > PRECISION_TARGET_PX for p in predicted)
    assert "predicted" in reg.flags[0] and reg.trusted

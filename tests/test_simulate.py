"""The stack simulator is physically consistent and returns ground truth that matches its images."""

import cv2
import numpy as np
import pvl
import pytest

from mitk_ops.metrics import homography_error_rms
from mitk_ops.simulate import MICamera, simulate_stack
from tests.conftest import MI_FRAME, seen_by_all


def test_camera_is_the_real_mi_cahvor_model():
    label = pvl.load(str(MI_FRAME) + ".lbl")
    model = label["GEOMETRIC_CAMERA_MODEL"]
    a = np.array(model["MODEL_COMPONENT_2"], float)
    h = np.array(model["MODEL_COMPONENT_3"], float)
    v = np.array(model["MODEL_COMPONENT_4"], float)
    camera = MICamera()
    assert camera.fx == pytest.approx(np.linalg.norm(np.cross(a, h)), abs=0.01)
    assert camera.fy == pytest.approx(np.linalg.norm(np.cross(a, v)), abs=0.01)
    assert camera.cx == pytest.approx(a @ h, abs=0.01)
    assert camera.cy == pytest.approx(a @ v, abs=0.01)


def test_thin_lens_gives_the_mi_focus_distance_and_depth_of_field():
    camera = MICamera()
    # 20.2 mm lens imaging on a 28.4 mm image distance: best focus ~70 mm, ~30 um/px there
    assert 68.0 < camera.focus_distance_mm < 72.0
    assert camera.focus_distance_mm / camera.fx * 1000 == pytest.approx(29.5, abs=1.0)
    # +-3 mm depth of field: a blur disk ~2 px across (sigma ~0.5 px) at the edge of it
    z = camera.focus_distance_mm
    assert camera.blur_sigma_px(np.array(z)) < 1e-6
    assert 0.35 < float(camera.blur_sigma_px(np.array(z + 3.0))) < 0.8
    assert float(camera.blur_sigma_px(np.array(z + 9.0))) > 1.0


def test_same_seed_same_stack_and_different_seed_different_stack():
    a = simulate_stack(n_images=2, binning=8, seed=5)
    b = simulate_stack(n_images=2, binning=8, seed=5)
    c = simulate_stack(n_images=2, binning=8, seed=6)
    assert all(np.array_equal(x, y) for x, y in zip(a.images, b.images, strict=True))
    assert not np.array_equal(a.images[1], c.images[1])


def test_images_are_12_bit_mi_frames_ordered_far_to_near():
    stack = simulate_stack(n_images=3, binning=4, seed=1)
    assert [im.shape for im in stack.images] == [(256, 256)] * 3
    assert all(im.dtype == np.uint16 and im.max() <= 4095 for im in stack.images)
    assert np.all(np.diff(stack.camera_distances_mm) < 0)
    np.testing.assert_allclose(stack.homographies_ref_to_img[0], np.eye(3), atol=1e-12)
    assert stack.gains[0] == 1.0 and stack.offsets[0] == 0.0


def test_true_maps_and_photometry_explain_the_images(small_rough_stack):
    """Warping image i by its true map and exposure reproduces the reference up to defocus."""
    stack = small_rough_stack
    reference = stack.images[0].astype(np.float32)
    rows, cols = reference.shape
    mask = seen_by_all(stack, border_px=24)
    for cmap in stack.correspondence_maps:  # keep the blur window inside every image
        with np.errstate(invalid="ignore"):
            mask &= (cmap[..., 0] > 12) & (cmap[..., 0] < cols - 13)
            mask &= (cmap[..., 1] > 12) & (cmap[..., 1] < rows - 13)
    low = lambda im: cv2.GaussianBlur(im, (0, 0), 3.0)  # noqa: E731 - blur removes defocus
    for i in range(1, len(stack.images)):
        cmap = np.nan_to_num(stack.correspondence_maps[i], nan=-100).astype(np.float32)
        warped = cv2.remap(
            stack.images[i].astype(np.float32), cmap[..., 0], cmap[..., 1], cv2.INTER_LINEAR
        )
        predicted = stack.gains[i] * warped + stack.offsets[i]
        residual = (low(predicted) - low(reference))[mask]
        assert np.sqrt(np.mean(residual**2)) < 6.0  # DN, against ~2000 DN signal


def test_rough_target_has_parallax_beyond_the_homography(rough_stack):
    stack = rough_stack
    rows, cols = stack.images[0].shape
    ys, xs = np.mgrid[0:rows, 0:cols]
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    last = len(stack.images) - 1
    q = stack.homographies_ref_to_img[last] @ pts
    predicted = (q[:2] / q[2]).T.reshape(rows, cols, 2)
    parallax = np.linalg.norm(stack.correspondence_maps[last] - predicted, axis=-1)
    seen = seen_by_all(stack)
    assert np.max(parallax[seen]) >= 5.0  # px, towards the frame edges
    assert np.ptp(stack.depth_mm[seen]) >= 8.0


def test_flat_target_maps_are_exactly_the_plane_homography(flat_stack):
    rows, cols = flat_stack.images[0].shape
    ys, xs = np.mgrid[0:rows, 0:cols]
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    for h, cmap in zip(
        flat_stack.homographies_ref_to_img, flat_stack.correspondence_maps, strict=True
    ):
        q = h @ pts
        predicted = (q[:2] / q[2]).T.reshape(rows, cols, 2)
        assert np.nanmax(np.abs(cmap - predicted)) < 1e-3


def test_homography_error_rms_measures_pixel_displacement():
    shift = np.array([[1, 0, 0.3], [0, 1, -0.4], [0, 0, 1.0]])
    assert homography_error_rms(shift, np.eye(3), (64, 64)) == pytest.approx(0.5, abs=1e-9)

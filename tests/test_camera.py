"""CAHV / CAHVOR / CAHVORE models on the real MER labels: projection, rays, OpenCV form."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mitk_ops.camera import (
    CAHV,
    CAHVOR,
    CAHVORE,
    camera_model_from_label,
    from_record,
)
from mitk_ops.pds import read_label

DATA = Path(__file__).parent / "data" / "mer"
LABELS = {
    "mi": DATA / "1m581290805ilfd2fcp2907m2m1.img.lbl",
    "pancam": DATA / "1p581379812rsdd2fcp2398l2m1.img.lbl",
    "navcam": DATA / "1n579700548ffld2fcp1981l0m1.img.lbl",
    "hazcam": DATA / "1f581291004ednd2fcp1121r0m1.img.lbl",
}


@pytest.fixture(scope="module")
def models():
    out = {}
    for name, path in LABELS.items():
        label = read_label(path)
        model = from_record(camera_model_from_label(label["GEOMETRIC_CAMERA_MODEL"]))
        out[name] = (model, label["IMAGE"]["LINE_SAMPLES"], label["IMAGE"]["LINES"])
    return out


def _pixel_grid(width: int, height: int, n: int = 17) -> np.ndarray:
    xs, ys = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0, height - 1, n))
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def test_labels_give_the_expected_model_types(models):
    kinds = {name: type(m).__name__ for name, (m, _w, _h) in models.items()}
    assert kinds == {"mi": "CAHVOR", "pancam": "CAHVOR", "navcam": "CAHV", "hazcam": "CAHVORE"}
    hazcam = models["hazcam"][0]
    assert (hazcam.T, hazcam.P, hazcam.linearity) == (3, 0.37, 0.37)


def test_mi_focal_length_is_about_2370_px(models):
    mi = models["mi"][0]
    hs, vs = mi.focal_lengths_px
    assert hs == pytest.approx(2369.8, abs=0.1)
    assert vs == pytest.approx(2367.2, abs=0.1)
    assert mi.focal_length_px == pytest.approx(2370, abs=3)
    assert mi.ifov_rad * 1e3 == pytest.approx(0.42, abs=0.005)  # mrad per pixel
    # ~30 um per pixel at the 70 mm working distance
    assert 0.070 * mi.ifov_rad * 1e6 == pytest.approx(29.5, abs=0.2)
    assert mi.principal_point == pytest.approx((528.69, 521.69), abs=0.01)


@pytest.mark.parametrize("name", list(LABELS))
def test_projecting_the_backprojected_ray_returns_the_pixel(models, name):
    model, width, height = models[name]
    pixels = _pixel_grid(width, height)
    origins, rays = model.backproject(pixels)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    for distance_m in (0.05, 1.0, 30.0):
        back = model.project(origins + distance_m * rays)
        assert np.abs(back - pixels).max() < 1e-6


@pytest.mark.parametrize("name", ["mi", "pancam", "navcam"])
def test_rays_of_cahv_and_cahvor_start_at_the_camera_centre(models, name):
    model, width, height = models[name]
    origins, _rays = model.backproject(_pixel_grid(width, height, 5))
    assert np.array_equal(origins, np.broadcast_to(model.C, origins.shape))


def test_cahvore_entrance_pupil_moves_along_the_optical_axis(models):
    hazcam, width, height = models["hazcam"]
    origins, _rays = hazcam.backproject(_pixel_grid(width, height, 5))
    shifts = (origins - hazcam.C) @ hazcam.O
    lateral = (origins - hazcam.C) - shifts[:, None] * hazcam.O
    assert np.abs(lateral).max() < 1e-12
    assert shifts.max() > 1e-4  # E terms move the pupil by a fraction of a millimetre or more


def test_axis_point_projects_to_the_principal_point(models):
    navcam = models["navcam"][0]  # CAHV: exact
    assert navcam.project(navcam.C + 2.0 * navcam.A)[0] == pytest.approx(
        navcam.principal_point, abs=1e-9
    )
    mi = models["mi"][0]
    # CAHVOR: A is 2.4 degrees off the distortion axis O, so the axis point moves slightly
    shift = mi.project(mi.C + 0.07 * mi.A)[0] - np.array(mi.principal_point)
    assert 0.05 < np.linalg.norm(shift) < 0.3
    # ...while a point on O is not distorted at all: CAHV and CAHVOR agree there
    linear = CAHV(mi.C, mi.A, mi.H, mi.V)
    on_o = mi.C + 0.07 * mi.O
    assert mi.project(on_o)[0] == pytest.approx(linear.project(on_o)[0], abs=1e-9)


def test_points_behind_the_camera_do_not_project(models):
    mi = models["mi"][0]
    assert np.isnan(mi.project(mi.C - 0.1 * mi.A)).all()


@pytest.mark.parametrize("name", list(LABELS))
def test_projection_jacobian_matches_finite_differences(models, name):
    model, width, height = models[name]
    origins, rays = model.backproject(_pixel_grid(width, height, 4))
    points = origins + 0.5 * rays
    jac = model.project_jacobian(points)
    step = 1e-6
    numeric = np.stack(
        [(model.project(points + step * e) - model.project(points - step * e)) / (2 * step)
         for e in np.eye(3)],
        axis=2,
    )
    assert jac.shape == (len(points), 2, 3)
    assert np.abs(jac - numeric).max() < 1e-5 * np.abs(jac).max()


def test_cahvore_reduces_to_cahv_without_distortion(models):
    mi = models["mi"][0]
    plain = CAHVORE(mi.C, mi.A, mi.H, mi.V, mi.A, [0, 0, 0], [0, 0, 0], T=1, P=1.0)
    linear = CAHV(mi.C, mi.A, mi.H, mi.V)
    _o, rays = linear.backproject(_pixel_grid(1024, 1024, 5))
    points = mi.C + 0.07 * rays
    assert np.abs(plain.project(points) - linear.project(points)).max() < 1e-9


@pytest.mark.parametrize(("mtype", "mparm"), [(1, 1.0), (2, 0.0), (3, 0.37), (3, -0.2)])
def test_cahvore_round_trip_for_each_model_type(models, mtype, mparm):
    h = models["hazcam"][0]
    model = CAHVORE(h.C, h.A, h.H, h.V, h.O, h.R, h.E, T=mtype, P=mparm)
    pixels = _pixel_grid(512, 512, 9)
    origins, rays = model.backproject(pixels)
    assert np.abs(model.project(origins + 1.5 * rays) - pixels).max() < 1e-6


def test_opencv_approximation_errors_are_stated(models):
    errors = {}
    for name, (model, width, height) in models.items():
        approx = model.to_opencv(width, height)
        K, dist, error_px = approx  # unpacks as (K, dist, error)
        assert K.shape == (3, 3) and K[0, 1] == 0 and dist.shape == (5,)
        errors[name] = error_px
    assert errors["navcam"] < 0.01  # CAHV is a pinhole: exact
    assert errors["pancam"] < 0.1
    assert errors["mi"] < 2.0  # decentred 4th-order CAHVOR distortion; OpenCV has no skew
    assert errors["hazcam"] > 20.0  # a fisheye is no pinhole: the error says so


def test_opencv_pose_and_intrinsics_reproduce_the_mi_model(models):
    mi = models["mi"][0]
    approx = mi.to_opencv(1024, 1024)
    _o, rays = mi.backproject(_pixel_grid(1024, 1024, 9))
    points = mi.C + 0.07 * rays
    rvec, _ = cv2.Rodrigues(approx.R)
    projected, _ = cv2.projectPoints(points, rvec, approx.t, approx.K, approx.dist)
    error = np.linalg.norm(projected.reshape(-1, 2) - mi.project(points), axis=1)
    assert error.max() <= approx.error_px + 1e-6
    assert approx.K[0, 0] == pytest.approx(2370, abs=10)


def test_from_pinhole_builds_the_model_a_pinhole_describes():
    rotation = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    model = CAHV.from_pinhole([0.1, 0.2, 0.3], rotation, 1000.0, 1010.0, 320.0, 240.0)
    point = np.array([0.1 + 0.02, 0.2 - 0.01, 0.3 + 0.5])
    expected = (1000.0 * 0.02 / 0.5 + 320.0, 1010.0 * -0.01 / 0.5 + 240.0)
    assert model.project(point)[0] == pytest.approx(expected, abs=1e-9)
    assert model.principal_point == pytest.approx((320.0, 240.0))
    assert model.focal_lengths_px == pytest.approx((1000.0, 1010.0))
    distorted = CAHVOR.from_pinhole([0, 0, 0], rotation, 1000, 1000, 320, 240, R=[0, 0.1, 0])
    assert np.array_equal(distorted.O, distorted.A)


def test_record_round_trip_keeps_every_vector(models):
    for model, _w, _h in models.values():
        again = from_record(model.to_record())
        assert type(again) is type(model)
        for letter in ("C", "A", "H", "V"):
            assert np.allclose(getattr(again, letter), getattr(model, letter))


def test_bad_vectors_are_refused():
    with pytest.raises(ValueError, match="unit vector"):
        CAHV([0, 0, 0], [0, 0, 2], [1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="3 finite numbers"):
        CAHV([0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="unsupported camera MODEL_TYPE"):
        camera_model_from_label({"MODEL_TYPE": "PSPH"})

"""Stereo against ground truth: Middlebury's Motorcycle (skimage) and simulated MI pairs.

Simulated pairs: seeds 1-3 were used while developing (tuning); the asserted figures are on
the validation seeds below, never tuned on. Figures are printed (``pytest -s``) for the report.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mitk_ops import stereo as st
from mitk_ops.errors import BadInputError
from mitk_ops.simulate_stereo import simulate_stereo_pair

VALIDATION_SEEDS = (101, 102)


# --- Motorcycle (real images, structured-light ground truth) -------------------------------
@pytest.fixture(scope="module")
def motorcycle():
    from skimage import data

    left, right, truth = data.stereo_motorcycle()  # shipped with scikit-image, no download
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32) for im in (left, right)]
    return gray[0], gray[1], np.where(np.isfinite(truth), truth, np.nan)


def disparity_scores(disparity: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(bad-2px rate with invalid counted as bad, mean end-point error on valid pixels)."""
    known = np.isfinite(truth)
    error = np.abs(disparity - truth)
    bad = float((~np.isfinite(disparity) | (error > 2))[known].mean())
    valid = known & np.isfinite(disparity)
    return bad, float(error[valid].mean())


def opencv_sgbm_hh(left: np.ndarray, right: np.ndarray, num: int = 64) -> np.ndarray:
    """OpenCV's SGBM (8 paths) with its documented parameter recipe, as a peer."""
    block = 5
    matcher = cv2.StereoSGBM.create(0, num, block, P1=8 * block**2, P2=32 * block**2,
                                    disp12MaxDiff=1, uniquenessRatio=10,
                                    speckleWindowSize=100, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_HH)
    out = matcher.compute(st.stretch_to_uint8(left, (0, 255)),
                          st.stretch_to_uint8(right, (0, 255))).astype(np.float32) / 16
    out[out < 0] = np.nan
    return out


@pytest.fixture(scope="module")
def motorcycle_result(motorcycle):
    left, right, truth = motorcycle
    ours = st.rectified_disparity(left, right, (0, 64))
    peer = opencv_sgbm_hh(left, right)
    return disparity_scores(ours, truth), disparity_scores(peer, truth)


def test_motorcycle_beats_opencv_sgbm(motorcycle_result):
    (bad, epe), (peer_bad, peer_epe) = motorcycle_result
    print(f"\nmotorcycle: ours bad-2px {bad:.1%} EPE {epe:.3f} px; "
          f"OpenCV SGBM HH bad-2px {peer_bad:.1%} EPE {peer_epe:.3f} px")
    assert bad < peer_bad - 0.025
    assert epe < peer_epe


@pytest.mark.slow
def test_motorcycle_targets(motorcycle_result):
    (bad, epe), _ = motorcycle_result
    assert bad <= 0.12 and epe <= 0.7


@pytest.mark.slow
def test_only_unseen_border_pixels_are_filled(motorcycle):
    """The filled pixels are the rows' starts the right image cannot see (by the ground
    truth: ``x - d < 0``, give or take the matcher's edge margin), and they are right."""
    left, right, truth = motorcycle
    result = st.dense_disparity(left, right, 80, fill_border=True)
    filled = result.filled & np.isfinite(truth)
    xs = np.arange(left.shape[1])[None, :]
    unseen = xs - truth < 12  # the margin: 2 band-pass sigmas plus the block
    error = np.abs(result.disparity - truth)[filled]
    print(f"\nfilled {filled.sum()} px, {unseen[filled].mean():.1%} unseen by the truth, "
          f"{(error > 2).mean():.1%} wrong by > 2 px")
    assert filled.sum() > 0.02 * np.isfinite(truth).sum()
    assert unseen[filled].mean() > 0.98
    assert (error > 2).mean() < 0.02


# --- the subpixel refinement does not pixel-lock --------------------------------------------
def test_refinement_removes_pixel_locking():
    rng = np.random.default_rng(5)
    rows, cols = 200, 300
    texture = cv2.GaussianBlur(rng.uniform(0, 4000, (rows, cols + 80)).astype(np.float32),
                               (0, 0), 1.2)
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float32)
    truth = 20.0 + 4.0 * xs / cols + 1.5 * ys / rows  # a slanted plane: every fraction occurs
    right = texture[:, 40 : 40 + cols]
    # left(x) = right(x - d): sample the texture at x - d (+40 for the margin)
    left = cv2.remap(texture, xs - truth + 40, ys, cv2.INTER_CUBIC)
    result = st.dense_disparity(left, right, 32)
    inner = (slice(20, -20), slice(40, -20))
    frac = (truth[inner] % 1.0).ravel()
    for name, estimate in (("sgbm", result.sgbm), ("refined", result.disparity)):
        err = (estimate[inner] - truth[inner]).ravel()
        ok = np.isfinite(err)
        bins = [np.mean(err[ok & (frac >= b) & (frac < b + 0.125)]) for b in np.arange(0, 1, .125)]
        print(f"\n{name}: RMS {np.sqrt(np.mean(err[ok] ** 2)):.3f} px, bias by fraction "
              f"{np.round(bins, 3).tolist()}")
    err = (result.disparity[inner] - truth[inner]).ravel()
    ok = np.isfinite(err)
    assert ok.mean() > 0.99
    assert np.sqrt(np.mean(err[ok] ** 2)) < 0.03
    bins = [np.mean(err[ok & (frac >= b) & (frac < b + 0.125)]) for b in np.arange(0, 1, .125)]
    assert np.ptp(bins) < 0.02


# --- simulated MI pairs -----------------------------------------------------------------------
def height_figures(result: st.StereoResult, pair) -> dict:
    """Coverage of the true overlap, height RMSE, and shape RMSE after depth scale + offset."""
    z = result.xyz[..., 2].astype(np.float64)
    z_true = pair.xyz[..., 2].astype(np.float64)
    ok = pair.overlap & np.isfinite(z)
    design = np.column_stack([z[ok], np.ones(int(ok.sum()))])
    coef, *_ = np.linalg.lstsq(design, z_true[ok], rcond=None)
    return {
        "coverage": float(ok.sum() / pair.overlap.sum()),
        "rmse_um": float(np.sqrt(np.mean((z[ok] - z_true[ok]) ** 2)) * 1e6),
        "shape_rmse_um": float(np.sqrt(np.mean((design @ coef - z_true[ok]) ** 2)) * 1e6),
        "scale": float(coef[0]),
    }


@pytest.fixture(scope="module", params=VALIDATION_SEEDS)
def validation_pair(request):
    pair = simulate_stereo_pair(seed=request.param)
    exact = st.reconstruct_pair(pair.left, pair.right, pair.left_model, pair.right_model,
                                refine_pose=False)
    arm = st.reconstruct_pair(pair.left, pair.right, pair.left_model, pair.right_model_arm)
    return pair, exact, arm


@pytest.mark.slow
def test_simulated_pair_exact_cameras(validation_pair):
    pair, exact, _ = validation_pair
    fig = height_figures(exact, pair)
    print(f"\nseed {pair.parameters['seed']} exact cameras: {fig}")
    assert fig["coverage"] >= 0.90
    assert fig["rmse_um"] <= 10.0


@pytest.mark.slow
def test_simulated_pair_arm_error(validation_pair):
    pair, _, arm = validation_pair
    fig = height_figures(arm, pair)
    true_length = np.linalg.norm(pair.right_model.C - pair.left_model.C)
    print(f"\nseed {pair.parameters['seed']} right camera 1 mm off: {fig}; arm baseline "
          f"{arm.pose.baseline_m * 1e3:.3f} mm (true {true_length * 1e3:.3f}); pose residual "
          f"{arm.pose.residual_rms_px:.3f} px")
    assert fig["coverage"] >= 0.90
    assert fig["shape_rmse_um"] <= 15.0
    # the baseline length comes from the arm: the depth scale is off by about their ratio
    assert fig["scale"] == pytest.approx(true_length / arm.pose.baseline_m, abs=0.01)
    assert arm.pose.scale_uncertainty == pytest.approx(np.sqrt(2) * 1e-3 / arm.pose.baseline_m)
    assert arm.reliable


@pytest.mark.slow
def test_pose_refinement_recovers_direction(validation_pair):
    pair, _, arm = validation_pair
    truth = pair.right_model.C - pair.left_model.C
    arm_dir = pair.right_model_arm.C - pair.left_model.C
    refined = arm.pose.right_model.C - pair.left_model.C

    def angle(a, b):
        return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))

    print(f"\nbaseline direction error: arm {angle(arm_dir, truth):.3f} deg, refined "
          f"{angle(refined, truth):.3f} deg (1-sigma {arm.pose.direction_uncertainty_deg:.3f})")
    assert angle(refined, truth) < 0.25 * angle(arm_dir, truth)


# --- bad input --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_pair():
    return simulate_stereo_pair(seed=7, binning=2)


def test_identical_images_rejected(small_pair):
    with pytest.raises(BadInputError, match="identical"):
        st.reconstruct_pair(small_pair.left, small_pair.left, small_pair.left_model,
                            small_pair.right_model)


def test_nan_image_rejected(small_pair):
    bad = small_pair.right.astype(np.float32)
    bad[10, 10] = np.nan
    with pytest.raises(BadInputError, match="NaN"):
        st.reconstruct_pair(small_pair.left, bad, small_pair.left_model, small_pair.right_model)


@pytest.mark.slow
def test_non_overlapping_pair_rejected(small_pair):
    other = simulate_stereo_pair(seed=8, binning=2)
    with pytest.raises(BadInputError, match="overlap"):
        st.reconstruct_pair(small_pair.left, other.right, small_pair.left_model,
                            small_pair.right_model)


@pytest.mark.slow
def test_binned_pair_reconstructs(small_pair):
    result = st.reconstruct_pair(small_pair.left, small_pair.right, small_pair.left_model,
                                 small_pair.right_model_arm)
    fig = height_figures(result, small_pair)
    print(f"\nbinned 2x2 pair, seed 7, 1 mm arm error: {fig}")
    assert result.xyz.shape == small_pair.left.shape + (3,)
    assert result.xyz.dtype == np.float32
    assert fig["coverage"] >= 0.9 and fig["shape_rmse_um"] <= 30


def _distorted(pair, image: np.ndarray, pinhole, distorted) -> tuple[np.ndarray, np.ndarray]:
    """Re-image `image` (taken through `pinhole`) through `distorted` (same centre): every
    distorted pixel samples the pinhole image where its ray lands. Returns the image and the
    pinhole pixel of every distorted pixel."""
    rows, cols = image.shape
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float64)
    origins, rays = distorted.backproject(np.column_stack([xs.ravel(), ys.ravel()]))
    source = pinhole.project(origins + 0.07 * rays).reshape(rows, cols, 2).astype(np.float32)
    out = cv2.remap(image.astype(np.float32), source[..., 0], source[..., 1], cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REFLECT)
    return out, source


@pytest.mark.slow
def test_cahvor_distortion_is_removed_by_the_models(small_pair):
    """Ten times the real MI's radial distortion (R terms of 1M581290805's CAHVOR, whose own
    move pixels by < 1 px at this binning), axis O 2.4 degrees off A. The pair re-imaged
    through CAHVOR models reconstructs with those models about as well as the pinhole pair
    (the re-imaging itself resamples the texture once more, which costs some accuracy), and
    far better than when the distortion is ignored."""
    from mitk_ops.camera import CAHVOR

    radial = [0.01715, 0.70042, -7.24357]

    def with_distortion(model):
        tilt = np.deg2rad(2.4)
        axis = np.cos(tilt) * model.A + np.sin(tilt) * model.H / np.linalg.norm(model.H)
        return CAHVOR(model.C, model.A, model.H, model.V, axis / np.linalg.norm(axis), radial)

    left_model = with_distortion(small_pair.left_model)
    right_model = with_distortion(small_pair.right_model)
    left, source = _distorted(small_pair, small_pair.left, small_pair.left_model, left_model)
    right, _ = _distorted(small_pair, small_pair.right, small_pair.right_model, right_model)
    grid = np.dstack(np.meshgrid(np.arange(512), np.arange(512)))
    inside = ((source[..., 0] >= 0) & (source[..., 0] <= 511) & (source[..., 1] >= 0)
              & (source[..., 1] <= 511))
    shift = np.linalg.norm(source - grid, axis=-1)[inside].max()
    truth_xyz = np.dstack([cv2.remap(small_pair.xyz[..., k], source[..., 0], source[..., 1],
                                     cv2.INTER_LINEAR) for k in range(3)])
    overlap = cv2.remap(small_pair.overlap.astype(np.uint8), source[..., 0], source[..., 1],
                        cv2.INTER_NEAREST) > 0
    truth = type("Truth", (), {"xyz": truth_xyz, "overlap": overlap & inside})
    with_models = height_figures(
        st.reconstruct_pair(left, right, left_model, right_model, refine_pose=False), truth)
    ignored = height_figures(
        st.reconstruct_pair(left, right, small_pair.left_model, small_pair.right_model,
                            refine_pose=False), truth)
    print(f"\ndistortion moves pixels by up to {shift:.1f} px; with the CAHVOR models "
          f"{with_models}; distortion ignored {ignored}")
    assert shift > 5
    assert with_models["coverage"] >= 0.9 and with_models["rmse_um"] <= 15.0
    assert ignored["rmse_um"] > 3 * with_models["rmse_um"]

"""MI stereo: relative pose from image matches, rectification, dense disparity, triangulation.

An MI stereo pair is two frames taken after a sideways arm move. The arm knows each camera
position to about a millimetre, far too loosely for stereo (1 mm in a 15 mm baseline at 65 mm
range is millimetres of depth error), so the relative pose is refined from the images:

1. SIFT matches, turned into rays by the full camera models (CAHV, CAHVOR, CAHVORE: lens
   distortion is removed by the models themselves), inliers by an essential matrix (USAC).
2. A small bundle adjustment of the right camera's attitude and baseline *direction*, the arm's
   pose as a prior, minimising the Sampson distance of the matches. Image matches cannot fix
   the baseline *length*: it comes from the arm, and the product says so together with the
   relative scale uncertainty it implies.
3. Rectification to a common pinhole whose x axis is the baseline, sampled straight through
   the camera models (exact for CAHVOR), cropped to the overlap with the right image shifted by
   the smallest expected disparity, so the search covers only the scene's depth range.
4. OpenCV's semi-global matcher (Hirschmuller 2008), a left-right check, then a subpixel
   refinement that does not pixel-lock: the right image is warped by the current disparity,
   the residual shift is measured by Gaussian-windowed least squares on the image gradient
   (Lucas-Kanade; exact at the solution, unlike a quadratic fitted to integer-shift costs)
   and the disparity field is re-smoothed by confidence (`mitk_ops.parallax`'s normalised
   convolution), repeatedly. Pixels at the start of a row whose match would leave the right
   image (nothing can measure them) take the row's first valid disparity, and are counted.
5. Triangulation on the LEFT input image's grid in the camera models' frame, metres.

Conventions (docs/design.md): disparity is ``d = x_left - x_right`` of the rectified pair,
float32 on the rectified left grid, NaN where invalid; `xyz` is float32 (H, W, 3) on the left
image's grid, NaN where nothing was reconstructed.

References
----------
.. [1] H. Hirschmuller, "Stereo Processing by Semiglobal Matching and Mutual Information",
   IEEE TPAMI 30(2), 2008.
.. [2] R. Hartley and A. Zisserman, "Multiple View Geometry in Computer Vision", 2nd ed.,
   ch. 9-11 (essential matrix, Sampson distance), 2004.
.. [3] D. G. Lowe, "Distinctive Image Features from Scale-Invariant Keypoints", IJCV 60, 2004.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.camera import CAHV, CAHVOR, CAHVORE
from mitk_ops.errors import BadInputError
from mitk_ops.parallax import correlate_3x3, smooth_by_confidence

# Bump when the results change for the same inputs (caches and the catalog key on it).
ALGORITHM_VERSION = "stereo-1.1"

MIN_INLIERS = 30  # fewer essential-matrix inliers than this: the pair does not overlap
_STRETCH_PERCENTILES = (0.5, 99.5)  # 8-bit stretch for features, SGBM and textures
_MAP_STEP_PX = 8  # rectification maps are computed on this lattice and interpolated
_HIGHPASS_PX = 2.5  # sigma of the local mean the subpixel refinement removes, px


# --- small helpers --------------------------------------------------------------------------
def stretch_limits(image: np.ndarray) -> tuple[float, float]:
    """The DN at the 0.5 and 99.5 percentiles of an image's finite pixels (the 8-bit stretch)."""
    finite = np.asarray(image, np.float32)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0, 1.0
    low, high = np.percentile(finite[:: max(1, finite.size // 200_000)], _STRETCH_PERCENTILES)
    return float(low), float(high)


def stretch_to_uint8(image: np.ndarray, limits: tuple[float, float] | None = None) -> np.ndarray:
    """Linear stretch of a DN image to uint8 (default between its 0.5 and 99.5 percentiles).

    Parameters
    ----------
    image : (H, W) array
        DN image; NaN pixels become 0.
    limits : (float, float), optional
        DN mapped to 0 and 255 (default `stretch_limits`).

    Returns
    -------
    (H, W) uint8 ndarray

    Examples
    --------
    >>> stretch_to_uint8(np.array([[0.0, 2000.0], [4000.0, np.nan]]), (0, 4000)).tolist()
    [[0, 128], [255, 0]]
    """
    image = np.asarray(image, np.float32)
    low, high = stretch_limits(image) if limits is None else limits
    high = max(float(high), float(low) + 1e-6)
    scaled = (np.nan_to_num(image, nan=low) - low) * (255.0 / (high - low))
    return np.clip(np.rint(scaled), 0, 255).astype(np.uint8)


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def _normalised(model: CAHV, pixels: np.ndarray) -> np.ndarray:
    """Pixels -> ideal pinhole coordinates ``(x/z, y/z)`` in the model's OpenCV camera frame."""
    rotation, _t = model.opencv_extrinsics()
    _origins, rays = model.backproject(pixels)
    cam = rays @ rotation.T
    return cam[:, :2] / cam[:, 2:3]


def moved_model(model: CAHV, rotation: np.ndarray, centre: np.ndarray) -> CAHV:
    """The same camera (intrinsics, distortion) with a new attitude and centre.

    Parameters
    ----------
    model : CAHV, CAHVOR or CAHVORE
    rotation : (3, 3) float64
        New world-to-camera rotation (rows: the OpenCV camera axes in the model frame).
    centre : (3,) float64
        New camera centre, m.

    Returns
    -------
    A model of the same type.
    """
    old, _t = model.opencv_extrinsics()
    turn = np.asarray(rotation).T @ old  # old world directions -> new ones
    args = [centre, turn @ model.A, turn @ model.H, turn @ model.V]
    if isinstance(model, CAHVOR):
        args += [turn @ model.O, model.R]
    if isinstance(model, CAHVORE):
        args += [model.E, model.T, model.P]
    return type(model)(*args)


# --- matching and relative pose -------------------------------------------------------------
def match_features(
    left: np.ndarray, right: np.ndarray, *, max_features: int = 6000, ratio: float = 0.8
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT matches between two DN images (Lowe's ratio test).

    Parameters
    ----------
    left, right : (H, W) arrays
        DN images.
    max_features : int
        Keypoints kept per image (strongest first).
    ratio : float
        Ratio test threshold.

    Returns
    -------
    points_left, points_right : (N, 2) float64
        Matched ``(x, y)`` pixel coordinates.
    """
    cv2.setRNGSeed(0)  # FLANN's randomised trees: the same matches whatever ran before
    sift = cv2.SIFT.create(nfeatures=max_features)
    kp_l, desc_l = sift.detectAndCompute(stretch_to_uint8(left), None)
    kp_r, desc_r = sift.detectAndCompute(stretch_to_uint8(right), None)
    if desc_l is None or desc_r is None or len(kp_l) < 2 or len(kp_r) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    # approximate nearest neighbours (FLANN k-d trees): ~10x faster than brute force here
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    pairs = matcher.knnMatch(desc_l, desc_r, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    points_l = np.array([kp_l[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    points_r = np.array([kp_r[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    return points_l, points_r


@dataclass
class RelativePose:
    """The right camera refined relative to the left one.

    Attributes
    ----------
    right_model : CAHV family
        The right camera model with the refined attitude and centre (left model unchanged).
    baseline_m : float
        Baseline length, m: taken from the arm (image matches fix only its direction).
    scale_uncertainty : float
        Relative 1-sigma uncertainty of every length in the reconstruction that the arm's
        baseline length implies (arm position sigma times sqrt(2) over the baseline).
    direction_uncertainty_deg : float
        1-sigma uncertainty of the baseline direction from the fit.
    rotation_change_deg, position_change_mm : float
        How far the refinement moved the right camera from the arm's pose.
    residual_rms_px : float
        RMS Sampson distance of the inlier matches after the fit, px.
    n_matches, n_inliers : int
    inlier_left, inlier_right : (N, 2) float64
        The inlier matches, pixels.
    """

    right_model: CAHV
    baseline_m: float
    scale_uncertainty: float
    direction_uncertainty_deg: float
    rotation_change_deg: float
    position_change_mm: float
    residual_rms_px: float
    n_matches: int
    n_inliers: int
    inlier_left: np.ndarray = field(repr=False)
    inlier_right: np.ndarray = field(repr=False)

    def as_dict(self) -> dict:
        """JSON-ready summary (the models' vectors, figures, and where the scale comes from)."""
        return {
            "right_model": self.right_model.to_record().model_dump(exclude_none=True),
            "baseline_m": self.baseline_m,
            "baseline_length_source": "arm (image matches fix only the baseline direction)",
            "scale_uncertainty": self.scale_uncertainty,
            "direction_uncertainty_deg": self.direction_uncertainty_deg,
            "rotation_change_deg": self.rotation_change_deg,
            "position_change_mm": self.position_change_mm,
            "residual_rms_px": self.residual_rms_px,
            "n_matches": self.n_matches,
            "n_inliers": self.n_inliers,
        }


def _sampson(essential: np.ndarray, n_l: np.ndarray, n_r: np.ndarray) -> np.ndarray:
    """Sampson distance of normalised matches under an essential matrix (normalised units)."""
    h_l = np.column_stack([n_l, np.ones(len(n_l))])
    h_r = np.column_stack([n_r, np.ones(len(n_r))])
    e_l = h_l @ essential.T
    e_r = h_r @ essential
    algebraic = np.einsum("ij,ij->i", h_r, e_l)
    return algebraic / np.sqrt(e_l[:, 0] ** 2 + e_l[:, 1] ** 2 + e_r[:, 0] ** 2 + e_r[:, 1] ** 2)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _pose_from_params(params, rot_l, c_l, rot_r0, c_r0, baseline):
    rot_r = cv2.Rodrigues(params[:3].reshape(3, 1))[0] @ rot_r0
    c_r = c_l + baseline * _unit(c_r0 - c_l + params[3:])
    essential = _skew(rot_r @ (c_l - c_r)) @ rot_r @ rot_l.T
    return rot_r, c_r, essential


def refine_relative_pose(
    left_model: CAHV,
    right_model: CAHV,
    points_left: np.ndarray,
    points_right: np.ndarray,
    *,
    arm_position_sigma_m: float = 1e-3,
    arm_rotation_sigma_deg: float = 0.5,
    inlier_px: float = 1.0,
) -> RelativePose:
    """Refine the right camera's attitude and baseline direction from image matches.

    Parameters
    ----------
    left_model, right_model : CAHV family
        The arm's camera models (same frame, metres); the left one is kept fixed.
    points_left, points_right : (N, 2) array
        Matched pixels (e.g. `match_features`).
    arm_position_sigma_m, arm_rotation_sigma_deg : float
        1-sigma accuracy of the arm's camera pose: the prior of the fit.
    inlier_px : float
        Sampson distance threshold of the essential-matrix inliers, px.

    Returns
    -------
    RelativePose

    Raises
    ------
    BadInputError
        Fewer than `MIN_INLIERS` consistent matches (the images do not overlap) or a zero
        baseline.
    """
    from scipy.optimize import least_squares

    baseline = float(np.linalg.norm(right_model.C - left_model.C))
    if baseline < 1e-5:
        raise BadInputError(
            f"the camera models are {baseline * 1e3:.3f} mm apart: not a stereo pair"
        )
    focal = 0.5 * (left_model.focal_length_px + right_model.focal_length_px)
    n_matches = len(points_left)
    if n_matches < MIN_INLIERS:
        raise BadInputError(
            f"only {n_matches} feature matches between the images: they do not overlap"
        )
    n_l = _normalised(left_model, points_left)
    n_r = _normalised(right_model, points_right)
    cv2.setRNGSeed(0)  # MAGSAC's samples: the same inliers whatever ran before
    _e, mask = cv2.findEssentialMat(
        n_l, n_r, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.9999, threshold=inlier_px / focal
    )
    inliers = mask.ravel().astype(bool) if mask is not None else np.zeros(n_matches, bool)
    if inliers.sum() < MIN_INLIERS:
        raise BadInputError(
            f"only {int(inliers.sum())} of {n_matches} feature matches agree on one relative "
            "pose: the images do not overlap (or show no common texture)"
        )
    rot_l, _ = left_model.opencv_extrinsics()
    rot_r0, _ = right_model.opencv_extrinsics()
    c_l, c_r0 = left_model.C, right_model.C
    sigma_rot = np.deg2rad(arm_rotation_sigma_deg)
    fit_l, fit_r = n_l[inliers], n_r[inliers]

    def residuals(params: np.ndarray, noise_px: float) -> np.ndarray:
        _rot, _c, essential = _pose_from_params(params, rot_l, c_l, rot_r0, c_r0, baseline)
        data = focal * _sampson(essential, fit_l, fit_r) / noise_px
        prior = np.concatenate([params[:3] / sigma_rot, params[3:] / arm_position_sigma_m])
        return np.concatenate([data, prior])

    # Two passes: the matches' noise (needed to weigh them against the arm's prior) is
    # measured on the first fit's residuals; robust loss beyond 3 sigma.
    x_scale = np.r_[[sigma_rot] * 3, [arm_position_sigma_m] * 3]
    params, noise = np.zeros(6), inlier_px
    for _ in range(2):
        fit = least_squares(residuals, params, args=(noise,), loss="soft_l1", f_scale=3.0,
                            x_scale=x_scale)
        params = fit.x
        data = np.abs(fit.fun[: len(fit_l)]) * noise
        noise = max(1.4826 * float(np.median(data)), 0.01)
        # the inliers again, under the fitted pose: MAGSAC's set can hold matches that
        # only its essential matrix (not the arm-constrained pose) explains
        _rot, _c, essential = _pose_from_params(params, rot_l, c_l, rot_r0, c_r0, baseline)
        keep = focal * np.abs(_sampson(essential, n_l, n_r)) < max(3 * noise, 0.1)
        if keep.sum() >= MIN_INLIERS:
            fit_l, fit_r = n_l[keep], n_r[keep]
    rot_r, c_r, essential = _pose_from_params(fit.x, rot_l, c_l, rot_r0, c_r0, baseline)
    distances = focal * np.abs(_sampson(essential, n_l, n_r))
    final = distances < 3 * inlier_px
    residual_rms = float(np.sqrt(np.mean(distances[final] ** 2))) if final.any() else np.inf
    # Covariance of the parameters from the Gauss-Newton normal matrix, data scaled by the
    # residual spread; the baseline direction's uncertainty is that of the centre offset
    # across the baseline, over the baseline.
    jac = fit.jac  # residuals already in units of their sigma
    try:
        cov = np.linalg.inv(jac.T @ jac)
        across = np.eye(3) - np.outer(_unit(c_r0 - c_l), _unit(c_r0 - c_l))
        pos_cov = across @ cov[3:, 3:] @ across
        direction_sigma = float(np.sqrt(max(np.trace(pos_cov), 0.0)) / baseline)
    except np.linalg.LinAlgError:
        direction_sigma = float("nan")
    return RelativePose(
        right_model=moved_model(right_model, rot_r, c_r),
        baseline_m=baseline,
        scale_uncertainty=float(np.sqrt(2.0) * arm_position_sigma_m / baseline),
        direction_uncertainty_deg=float(np.rad2deg(direction_sigma)),
        rotation_change_deg=float(np.rad2deg(np.linalg.norm(fit.x[:3]))),
        position_change_mm=float(np.linalg.norm(c_r - c_r0) * 1e3),
        residual_rms_px=residual_rms,
        n_matches=n_matches,
        n_inliers=int(final.sum()),
        inlier_left=points_left[final],
        inlier_right=points_right[final],
    )


def triangulate_points(
    left_model: CAHV, right_model: CAHV, points_left: np.ndarray, points_right: np.ndarray
) -> np.ndarray:
    """Midpoint triangulation of matched pixels through two camera models.

    Returns
    -------
    points : (N, 3) float64
        Model-frame points, m.
    """
    o_l, d_l = left_model.backproject(points_left)
    o_r, d_r = right_model.backproject(points_right)
    w = o_l - o_r
    a = np.einsum("ij,ij->i", d_l, d_l)
    b = np.einsum("ij,ij->i", d_l, d_r)
    c = np.einsum("ij,ij->i", d_r, d_r)
    d = np.einsum("ij,ij->i", d_l, w)
    e = np.einsum("ij,ij->i", d_r, w)
    denom = np.where(np.abs(a * c - b * b) > 1e-15, a * c - b * b, np.nan)
    s = (b * e - c * d) / denom
    t = (a * e - b * d) / denom
    return 0.5 * ((o_l + s[:, None] * d_l) + (o_r + t[:, None] * d_r))


# --- rectification --------------------------------------------------------------------------
@dataclass
class Rectification:
    """A rectified pair: common pinhole, baseline along its x axis.

    Rectified left pixel ``(j, i)`` (column, row) looks along ``R^T ((j - cx) / f,
    (i - cy) / f, 1)`` from the left centre; rectified right pixel ``(j, i)`` along
    ``R^T ((j - cx - offset) / f, ...)`` from the right centre. A point at rectified depth Z has
    ``d = x_left - x_right = f b / Z`` and array columns differing by ``d - offset``.

    Attributes
    ----------
    rotation : (3, 3) float64
        World-to-rectified rotation (rows x, y, z).
    focal_px, cx, cy : float
        Rectified pinhole, px.
    shape : (int, int)
        Rectified images' shape.
    disparity_offset : int
        ``d`` of array column difference 0 (the right image is shifted by it).
    num_disparities : int
        Search range above the offset (multiple of 16).
    baseline_m : float
    left_centre, right_centre : (3,) float64
    map_left, map_right : (Hr, Wr, 2) float32
        Input-image ``(x, y)`` sampled by each rectified pixel.
    """

    rotation: np.ndarray
    focal_px: float
    cx: float
    cy: float
    shape: tuple[int, int]
    disparity_offset: int
    num_disparities: int
    baseline_m: float
    left_centre: np.ndarray
    right_centre: np.ndarray
    map_left: np.ndarray = field(repr=False)
    map_right: np.ndarray = field(repr=False)

    def as_dict(self) -> dict:
        return {
            "rotation_world_to_rectified": self.rotation.tolist(),
            "focal_px": self.focal_px,
            "cx": self.cx,
            "cy": self.cy,
            "shape": list(self.shape),
            "disparity_offset": self.disparity_offset,
            "num_disparities": self.num_disparities,
            "baseline_m": self.baseline_m,
        }


def _border_pixels(shape: tuple[int, int], n: int = 33) -> np.ndarray:
    rows, cols = shape
    xs, ys = np.linspace(0, cols - 1, n), np.linspace(0, rows - 1, n)
    return np.concatenate([
        np.column_stack([xs, np.zeros(n)]), np.column_stack([xs, np.full(n, rows - 1.0)]),
        np.column_stack([np.zeros(n), ys]), np.column_stack([np.full(n, cols - 1.0), ys]),
    ])


def _rectified_extent(model: CAHV, shape, rotation, focal) -> tuple[float, float, float, float]:
    """Inner box of an image's border in rectified coordinates relative to the axis (px)."""
    _o, rays = model.backproject(_border_pixels(shape))
    rect = rays @ rotation.T
    u, v = focal * rect[:, 0] / rect[:, 2], focal * rect[:, 1] / rect[:, 2]
    n = len(u) // 4
    # top, bottom, left, right edges: the inner box is inside the (slightly curved) border
    return (float(u[2 * n : 3 * n].max()), float(u[3 * n :].min()),
            float(v[:n].max()), float(v[n : 2 * n].min()))


def _sample_map(model: CAHV, centre, rotation, focal, cols_u, rows_v, depth_m) -> np.ndarray:
    """Input pixels seen by rectified directions ``(u, v)`` (px from the axis), on a lattice."""
    uu, vv = np.meshgrid(cols_u, rows_v)
    dirs = np.stack([uu / focal, vv / focal, np.ones_like(uu)], axis=-1).reshape(-1, 3)
    points = centre + depth_m * dirs @ rotation
    return model.project(points).reshape(uu.shape + (2,)).astype(np.float32)


def _dense_map(model, centre, rotation, focal, u0, v0, shape, depth_m) -> np.ndarray:
    """`_sample_map` on a coarse lattice, bilinearly interpolated to every rectified pixel."""
    rows, cols = shape
    step = _MAP_STEP_PX
    n_cols, n_rows = cols // step + 2, rows // step + 2
    coarse = _sample_map(model, centre, rotation, focal, u0 + step * np.arange(n_cols),
                         v0 + step * np.arange(n_rows), depth_m)
    xs = np.broadcast_to((np.arange(cols, dtype=np.float32) / step)[None, :], shape)
    ys = np.broadcast_to((np.arange(rows, dtype=np.float32) / step)[:, None], shape)
    return cv2.remap(coarse, np.ascontiguousarray(xs), np.ascontiguousarray(ys),
                     cv2.INTER_LINEAR)


def rectify(
    left_model: CAHV,
    right_model: CAHV,
    left_shape: tuple[int, int],
    right_shape: tuple[int, int],
    disparity_range: tuple[float, float],
) -> Rectification:
    """Rectification of a pair cropped to the left image's overlap with the right one.

    Parameters
    ----------
    left_model, right_model : CAHV family
        Camera models of one frame (metres); the right one refined (`refine_relative_pose`).
    left_shape, right_shape : (int, int)
        Input image shapes.
    disparity_range : (float, float)
        Smallest and largest expected disparity ``f b / Z``, px.

    Returns
    -------
    Rectification
    """
    c_l, c_r = left_model.C, right_model.C
    x_axis = _unit(c_r - c_l)
    mean_axis = _unit(left_model.A + right_model.A)
    z_axis = _unit(mean_axis - (mean_axis @ x_axis) * x_axis)
    rotation = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    focal = 0.5 * (left_model.focal_length_px + right_model.focal_length_px)
    baseline = float(np.linalg.norm(c_r - c_l))
    d_min, d_max = disparity_range
    lu0, lu1, lv0, lv1 = _rectified_extent(left_model, left_shape, rotation, focal)
    ru0, ru1, rv0, rv1 = _rectified_extent(right_model, right_shape, rotation, focal)
    u0, u1 = max(lu0, ru0 + d_min), min(lu1, ru1 + d_max)
    v0, v1 = max(lv0, rv0), min(lv1, rv1)
    if u1 - u0 < 16 or v1 - v0 < 16:
        raise BadInputError(
            f"the images' fields overlap by only {max(u1 - u0, 0):.0f} x {max(v1 - v0, 0):.0f} "
            "px once rectified"
        )
    u0, v0 = np.floor(u0), np.floor(v0)
    shape = (int(np.ceil(v1 - v0)) + 1, int(np.ceil(u1 - u0)) + 1)
    offset = int(np.floor(d_min))
    num = int(16 * np.ceil((d_max - offset + 1) / 16))
    depth = focal * baseline / max(0.5 * (d_min + d_max), 1e-6)
    map_l = _dense_map(left_model, c_l, rotation, focal, u0, v0, shape, depth)
    map_r = _dense_map(right_model, c_r, rotation, focal, u0 - offset, v0, shape, depth)
    return Rectification(rotation=rotation, focal_px=float(focal), cx=float(-u0),
                         cy=float(-v0), shape=shape, disparity_offset=offset,
                         num_disparities=num, baseline_m=baseline, left_centre=c_l.copy(),
                         right_centre=c_r.copy(), map_left=map_l, map_right=map_r)


def resample(image: np.ndarray, pixel_map: np.ndarray) -> np.ndarray:
    """Bilinear resampling of `image` at `pixel_map` ``(x, y)``; NaN outside the image."""
    image = np.asarray(image, np.float32)
    out = cv2.remap(image, pixel_map[..., 0], pixel_map[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    rows, cols = image.shape
    outside = ~((pixel_map[..., 0] >= 0) & (pixel_map[..., 0] <= cols - 1)
                & (pixel_map[..., 1] >= 0) & (pixel_map[..., 1] <= rows - 1))
    out[outside] = np.nan
    return out


# --- dense disparity ------------------------------------------------------------------------
@dataclass
class DisparityResult:
    """Dense disparity of a rectified pair (array columns: ``x_left - x_right - offset``).

    Attributes
    ----------
    disparity : (H, W) float32
        Refined disparity in array columns, NaN where invalid.
    sgbm : (H, W) float32
        The semi-global matcher's disparity after the left-right check (its own subpixel
        parabola), NaN where invalid: the baseline the refinement improves on.
    confidence : (H, W) float32
        0..1 texture confidence of the refinement's windows.
    filled : (H, W) bool
        Pixels whose disparity is extrapolated, not measured (`fill_unseen_border`).
    """

    disparity: np.ndarray
    sgbm: np.ndarray
    confidence: np.ndarray
    filled: np.ndarray


def _sgbm(left8: np.ndarray, right8: np.ndarray, num: int, block_px: int,
          speckle_px: int, uniqueness: int = 5) -> np.ndarray:
    """OpenCV SGBM (8 paths), padded on the left so the first `num` columns get a result."""
    matcher = cv2.StereoSGBM.create(
        minDisparity=0, numDisparities=num, blockSize=block_px, P1=8 * block_px**2,
        P2=32 * block_px**2, disp12MaxDiff=-1, uniquenessRatio=uniqueness,
        speckleWindowSize=speckle_px, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_HH,
    )
    pad_l = cv2.copyMakeBorder(left8, 0, 0, num, 0, cv2.BORDER_REPLICATE)
    pad_r = cv2.copyMakeBorder(right8, 0, 0, num, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(pad_l, pad_r)[:, num:].astype(np.float32) / 16.0
    raw[raw < 0] = np.nan
    return raw


def left_right_check(
    disparity_left: np.ndarray, disparity_right: np.ndarray, tolerance_px: float = 1.0
) -> np.ndarray:
    """Keep left disparities whose right-image pixel points back within `tolerance_px`.

    Parameters
    ----------
    disparity_left : (H, W) float32
        ``x_left - x_right`` per left pixel, NaN invalid.
    disparity_right : (H, W) float32
        The same quantity per right pixel (so the right pixel's match is ``x + d``).

    Returns
    -------
    (H, W) float32
        `disparity_left` with inconsistent pixels NaN (and those whose match leaves the image).
    """
    rows, cols = disparity_left.shape
    xs = np.arange(cols, dtype=np.float32)[None, :]
    x_right = np.rint(xs - disparity_left)
    inside = np.isfinite(x_right) & (x_right >= 0) & (x_right <= cols - 1)
    idx = np.where(inside, x_right, 0).astype(np.int64)
    back = np.take_along_axis(disparity_right, idx, axis=1)
    ok = inside & (np.abs(back - disparity_left) <= tolerance_px)
    return np.where(ok, disparity_left, np.nan).astype(np.float32)


def fill_outside(image: np.ndarray) -> np.ndarray:
    """NaN pixels take the nearest finite value of their row (then of their column), so that
    the matcher's paths and the refinement's filters see no artificial edge where a
    rectified image leaves its input image."""
    out = np.asarray(image, np.float32).copy()
    for axis in (1, 0):
        view = out if axis == 1 else out.T
        finite = np.isfinite(view)
        if finite.all() or not finite.any():
            break
        cols = view.shape[1]
        position = np.arange(cols)[None, :]
        before = np.maximum.accumulate(np.where(finite, position, -1), axis=1)
        after = np.minimum.accumulate(np.where(finite, position, cols)[:, ::-1], axis=1)[:, ::-1]
        nearest = np.where((position - before <= after - position) & (before >= 0)
                           | (after >= cols), before, after)
        ok = (nearest >= 0) & (nearest < cols)
        filled = np.take_along_axis(view, np.clip(nearest, 0, cols - 1), axis=1)
        view[~finite & ok] = filled[~finite & ok]
    out[~np.isfinite(out)] = float(np.nanmean(out)) if np.isfinite(out).any() else 0.0
    return out


def _local_median(image: np.ndarray) -> np.ndarray:
    """5 x 5 median of a float image with NaN holes (holes filled from their surroundings
    first, so they do not drag the median); NaN where the input is NaN."""
    finite = np.isfinite(image)
    values = np.where(finite, image, 0).astype(np.float32)
    weight = cv2.GaussianBlur(finite.astype(np.float32), (0, 0), 3.0)
    fill = cv2.GaussianBlur(values, (0, 0), 3.0) / np.maximum(weight, 1e-6)
    median = cv2.medianBlur(np.where(finite, values, fill).astype(np.float32), 5)
    return np.where(finite, median, np.nan)


def _gradient_shift(
    reference: np.ndarray, warped: np.ndarray, valid: np.ndarray, sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal shift s with ``reference(x) ~= warped(x + s)`` by Gaussian-windowed least
    squares on the image gradient (Lucas-Kanade, symmetric gradient). At the true shift the
    residual is zero, so the estimate is unbiased there, unlike a fit to integer-shift costs.

    Returns
    -------
    shift : (H, W) float32, px, clipped to +-1
    strength : (H, W) float32
        Windowed squared gradient (DN^2 / px^2): the confidence of the estimate.
    """
    weight = valid.astype(np.float32)
    grad = 0.25 * (cv2.Sobel(reference, cv2.CV_32F, 1, 0, ksize=1)
                   + cv2.Sobel(warped, cv2.CV_32F, 1, 0, ksize=1)) * weight
    residual = (reference - warped) * weight
    num = cv2.GaussianBlur(grad * residual, (0, 0), sigma_px)
    strength = cv2.GaussianBlur(grad * grad, (0, 0), sigma_px)
    shift = num / np.maximum(strength, 1e-9)
    return np.clip(shift, -1.0, 1.0).astype(np.float32), strength


def _bandpass(image: np.ndarray, fine_px: float, coarse_px: float) -> np.ndarray:
    """Difference of Gaussians: no local mean (exposure, shading) and no texture finer than
    the resampling of the warped image can reproduce."""
    filled = fill_outside(image)
    fine = cv2.GaussianBlur(filled, (0, 0), fine_px) if fine_px > 0 else filled
    return (fine - cv2.GaussianBlur(filled, (0, 0), coarse_px)).astype(np.float32)


def refine_disparity(
    left: np.ndarray,
    right: np.ndarray,
    disparity: np.ndarray,
    *,
    window_px: int = 5,
    smoothing_px: float = 3.0,
    iterations: int = 4,
    max_change_px: float = 1.5,
    presmooth_px: float = 0.0,
    method: str = "gradient",
    outlier_px: float = 1.0,
    highpass_px: float = _HIGHPASS_PX,
) -> tuple[np.ndarray, np.ndarray]:
    """Subpixel refinement by iterative warping and windowed matching (no pixel locking).

    Each iteration warps the right image by the current disparity, measures the residual
    horizontal shift of every window against the left image (Gaussian-windowed least
    squares on the gradient of both band-passed images) and re-smooths the updated field by
    confidence (`mitk_ops.parallax.smooth_by_confidence`). The estimate is exact at the
    solution, so no bias towards integer shifts remains; pixels next to depth jumps (large
    disparity gradients) keep the matcher's value and get no say in the smoothing. Values
    disagreeing with their neighbourhood's median by more than `outlier_px`, and matches
    too close to either image's edge, are set invalid.

    References
    ----------
    .. [1] B. D. Lucas and T. Kanade, "An Iterative Image Registration Technique with an
       Application to Stereo Vision", IJCAI 1981.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> right = cv2.GaussianBlur(rng.uniform(0, 4000, (48, 96)).astype(np.float32), (0, 0), 1)
    >>> xs = np.arange(96, dtype=np.float32)[None].repeat(48, 0)
    >>> ys = np.arange(48, dtype=np.float32)[:, None].repeat(96, 1)
    >>> left = cv2.remap(right, xs - 5.3, ys, cv2.INTER_CUBIC)  # left(x) = right(x - 5.3)
    >>> d, _ = refine_disparity(left, right, np.full((48, 96), 5.0, np.float32))
    >>> round(float(np.nanmedian(d[8:-8, 16:-8])), 2)
    5.3

    Parameters
    ----------
    left, right : (H, W) float32
        Rectified images (DN; NaN outside).
    disparity : (H, W) float32
        Starting disparity in array columns, NaN invalid (e.g. SGBM's).
    window_px : int
        Window size: the gradient fit's Gaussian window has sigma ``window_px / 3``
        (``method="correlation"``: the side of the box window of `correlate_3x3`).
    smoothing_px : float
        Gaussian sigma of the correction's confidence-weighted smoothing.
    iterations : int
    max_change_px : float
        Largest correction from the start; beyond it the start value is kept.
    presmooth_px : float
        Gaussian sigma applied to both images first (0: none).
    outlier_px : float
        Refined values farther than this from their neighbourhood's median become NaN.
    highpass_px : float
        Sigma of the local mean removed from both images (exposure and shading); pixels
        whose match lies within twice this of either image's edge are left invalid.
    method : {"gradient", "correlation"}
        Residual-shift estimator: windowed least squares on the image gradient (default;
        unbiased at the solution) or `mitk_ops.parallax.correlate_3x3`'s quadratic fit to
        integer-shift costs (kept for comparison: on MI texture its window-boundary bias
        leaves ~0.1 px of noise).

    Returns
    -------
    disparity : (H, W) float32
        Refined, NaN invalid.
    confidence : (H, W) float32
        0..1.
    """
    valid = np.isfinite(disparity)
    rows, cols = disparity.shape
    start = cv2.medianBlur(np.where(valid, disparity, 0).astype(np.float32), 5)
    start = np.where(valid, start, 0).astype(np.float32)
    slope = np.hypot(cv2.Sobel(start, cv2.CV_32F, 1, 0, ksize=3),
                     cv2.Sobel(start, cv2.CV_32F, 0, 1, ksize=3)) / 8
    # depth jumps and a band around them (as wide as a window) stay out of the smoothing
    band = np.ones((window_px, window_px), np.uint8)
    interior = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    edge = cv2.dilate(((slope > 0.7) & interior).astype(np.uint8), band) > 0
    sigma_hp = highpass_px
    left_hp = _bandpass(left, presmooth_px, sigma_hp)
    right_hp = _bandpass(right, presmooth_px, sigma_hp)
    left_ok = np.isfinite(left)
    right_ok = np.isfinite(right).astype(np.float32)
    xs = np.broadcast_to(np.arange(cols, dtype=np.float32)[None, :], (rows, cols))
    ys = np.ascontiguousarray(
        np.broadcast_to(np.arange(rows, dtype=np.float32)[:, None], (rows, cols)))
    current = start.copy()
    confidence = np.zeros_like(start)
    for _ in range(iterations):
        x_right = np.ascontiguousarray(xs - current)
        warped = cv2.remap(right_hp, x_right, ys, cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REPLICATE)
        seen = cv2.remap(right_ok, x_right, ys, cv2.INTER_NEAREST, borderValue=0.0) > 0.5
        usable = valid & left_ok & seen
        if method == "gradient":
            shift_x, curvature = _gradient_shift(left_hp, warped, usable, window_px / 3.0)
        else:
            shift, curvature = correlate_3x3(left_hp, warped, usable, window_px)
            shift_x = shift[..., 0]
        textured = curvature[usable & (curvature > 0)]
        scale = float(np.median(textured)) if textured.size else 1.0
        confidence = (np.clip(curvature / max(scale, 1e-12), 0, 1) * usable).astype(np.float32)
        # left(x) ~ warped(x + s) = right(x + s - d): the disparity decreases by s. The whole
        # field is regularised, not only this correction: the window cannot see errors finer
        # than itself, which would otherwise stay (or add up over the iterations).
        updated = current - shift_x
        smoothed = smooth_by_confidence(updated[..., None], confidence * ~edge,
                                        smoothing_px)[..., 0]
        current = np.where(edge, start, smoothed).astype(np.float32)
    # At depth jumps a window mixes two surfaces, and a correction beyond `max_change_px` is
    # no subpixel correction (a low-texture fill): the matcher's value stands there.
    keep = edge | ~(np.abs(current - disparity) <= max_change_px)
    out = np.where(keep, disparity, current)
    out[~valid] = np.nan
    # windows reaching past either image's edge (or the right image's) are unreliable
    margin = int(np.ceil(2 * sigma_hp))
    inside_left = cv2.erode(left_ok.astype(np.uint8), np.ones((1, 2 * margin + 1), np.uint8)) > 0
    x_right = xs - out
    inside_right = cv2.remap(cv2.erode(np.isfinite(right).astype(np.uint8),
                                       np.ones((1, 2 * margin + 1), np.uint8)),
                             np.ascontiguousarray(np.nan_to_num(x_right, nan=-1.0)), ys,
                             cv2.INTER_NEAREST, borderValue=0) > 0
    out[~(inside_left & inside_right)] = np.nan
    # isolated values that disagree with their neighbourhood's median are mismatches
    local = _local_median(out)
    out[~edge & (np.abs(out - local) > outlier_px)] = np.nan
    return out.astype(np.float32), confidence.astype(np.float32)


def dense_disparity(
    left: np.ndarray,
    right: np.ndarray,
    num_disparities: int,
    *,
    block_px: int = 3,
    refine: bool = True,
    lr_tolerance_px: float = 1.0,
    speckle_fraction: float = 3e-4,
    uniqueness: int = 15,
    max_change_px: float = 0.75,
    fill_border: bool = False,
) -> DisparityResult:
    """Semi-global matching, left-right check and subpixel refinement of a rectified pair.

    Parameters
    ----------
    left, right : (H, W) float array
        Rectified images (DN; NaN outside the input images). Array column disparities
        ``0 .. num_disparities - 1`` are searched (``x_left - x_right``).
    num_disparities : int
        Search range, rounded up to a multiple of 16.
    block_px : int
        SGBM block size (odd).
    refine : bool
        Apply `refine_disparity` (False: SGBM and the check only).
    lr_tolerance_px : float
        Left-right consistency tolerance.
    speckle_fraction : float
        Connected blobs of disparity (2 px steps) smaller than this fraction of the image
        (at least 100 px) are invalid: mismatches, not surfaces.
    uniqueness : int
        SGBM's uniqueness margin, percent: the best cost must beat the second best by it.
    max_change_px : float
        Largest subpixel correction `refine_disparity` may make (beyond it SGBM's value
        stands).
    fill_border : bool
        Extrapolate the disparity into the pixels at the start of each row that the right
        image cannot see (`fill_unseen_border`; flagged in `DisparityResult.filled`).

    Returns
    -------
    DisparityResult

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> right = cv2.GaussianBlur(rng.uniform(0, 4000, (64, 160)).astype(np.float32), (0, 0), 1)
    >>> left = np.roll(right, 7, axis=1)  # left(x) = right(x - 7)
    >>> d = dense_disparity(left, right, 16).disparity
    >>> round(float(np.nanmedian(d[:, 40:150])), 1)
    7.0
    """
    num = int(16 * np.ceil(max(num_disparities, 16) / 16))
    limits = stretch_limits(np.concatenate([left[np.isfinite(left)], right[np.isfinite(right)]]))
    left8 = stretch_to_uint8(fill_outside(left), limits)
    right8 = stretch_to_uint8(fill_outside(right), limits)
    # blobs of wrong disparity smaller than this are removed (SGBM's speckle filter)
    speckle = int(max(100, speckle_fraction * left.size))
    disp_l = _sgbm(left8, right8, num, block_px, speckle, uniqueness)
    # the right image's disparity: match the mirrored pair (right becomes the left image)
    disp_r = _sgbm(np.ascontiguousarray(right8[:, ::-1]), np.ascontiguousarray(left8[:, ::-1]),
                   num, block_px, speckle, uniqueness)[:, ::-1]
    outside = ~(np.isfinite(left))
    disp_l[outside] = np.nan
    checked = left_right_check(disp_l, np.ascontiguousarray(disp_r), lr_tolerance_px)
    if refine:
        final, confidence = refine_disparity(np.asarray(left, np.float32),
                                             np.asarray(right, np.float32), checked,
                                             max_change_px=max_change_px)
    else:
        final, confidence = checked.copy(), np.isfinite(checked).astype(np.float32)
    filled = np.zeros(final.shape, bool)
    if fill_border:
        # the refinement leaves matches within 2 sigma of an image edge invalid
        margin = int(np.ceil(2 * _HIGHPASS_PX)) + block_px
        filled = fill_unseen_border(final, np.isfinite(left), np.isfinite(right),
                                    margin_px=margin)
    return DisparityResult(final, checked, confidence, filled)


def fill_unseen_border(
    disparity: np.ndarray, left_valid: np.ndarray, right_valid: np.ndarray, *, margin_px: int
) -> np.ndarray:
    """Pixels at the start of a row that the right image cannot see take the row's first
    valid disparity (constant extrapolation).

    Left of the first valid pixel of a row, a left pixel ``x`` whose match ``x - d`` would fall
    left of the right image's first pixel on that row (plus `margin_px`, the band in which
    the matcher's windows are cut off) has no match at all: nothing measures its disparity,
    and the surface next to it on its row is the best estimate. Other invalid pixels
    (occlusions inside the image, untextured or inconsistent areas) stay NaN.

    Parameters
    ----------
    disparity : (H, W) float32
        Array-column disparity, NaN invalid.
    left_valid, right_valid : (H, W) bool
        Pixels inside the rectified left and right images.
    margin_px : int

    Returns
    -------
    filled : (H, W) bool
        The pixels given a value (`disparity` is changed in place).

    Examples
    --------
    >>> d = np.array([[np.nan, np.nan, 3.0, 3.5], [np.nan, np.nan, np.nan, np.nan]], np.float32)
    >>> inside = np.ones_like(d, bool)
    >>> fill_unseen_border(d, inside, inside, margin_px=0).sum(), d[0].tolist()
    (np.int64(2), [3.0, 3.0, 3.0, 3.5])
    """
    finite = np.isfinite(disparity)
    rows, cols = disparity.shape
    first = np.argmax(finite, axis=1)
    value = disparity[np.arange(rows), first]
    right_start = np.argmax(right_valid, axis=1)
    xs = np.arange(cols)[None, :]
    filled = ((xs < first[:, None]) & left_valid & finite.any(axis=1)[:, None]
              & (xs - value[:, None] < right_start[:, None] + margin_px))
    disparity[filled] = np.broadcast_to(value[:, None], disparity.shape)[filled]
    return filled


# --- triangulation and the whole pair -------------------------------------------------------
def triangulate_left_grid(
    disparity: np.ndarray, rect: Rectification, left_model: CAHV, left_shape: tuple[int, int]
) -> np.ndarray:
    """3-D points of every left input pixel from the rectified disparity.

    Parameters
    ----------
    disparity : (Hr, Wr) float32
        Array-column disparity (`DisparityResult.disparity`), NaN invalid.
    rect : Rectification
    left_model : CAHV family
    left_shape : (int, int)

    Returns
    -------
    xyz : (H, W, 3) float32
        Model-frame points, m, on the left image's grid; NaN where nothing was reconstructed.
    """
    rows, cols = left_shape
    step = _MAP_STEP_PX
    gx, gy = np.meshgrid(np.arange(0, cols + step, step, dtype=np.float64),
                         np.arange(0, rows + step, step, dtype=np.float64))
    _origins, rays = left_model.backproject(np.column_stack([gx.ravel(), gy.ravel()]))
    rect_dirs = rays @ rect.rotation.T
    coarse = np.stack([rect.focal_px * rect_dirs[:, 0] / rect_dirs[:, 2] + rect.cx,
                       rect.focal_px * rect_dirs[:, 1] / rect_dirs[:, 2] + rect.cy],
                      axis=-1).reshape(gx.shape + (2,)).astype(np.float32)
    xs = np.broadcast_to((np.arange(cols, dtype=np.float32) / step)[None, :], left_shape)
    ys = np.broadcast_to((np.arange(rows, dtype=np.float32) / step)[:, None], left_shape)
    rect_xy = cv2.remap(coarse, np.ascontiguousarray(xs), np.ascontiguousarray(ys),
                        cv2.INTER_LINEAR)
    d = resample(disparity, rect_xy) + rect.disparity_offset
    # ray of each left pixel in the rectified frame, from its rectified coordinates
    dir_rect = np.stack([(rect_xy[..., 0] - rect.cx) / rect.focal_px,
                         (rect_xy[..., 1] - rect.cy) / rect.focal_px,
                         np.ones(left_shape, np.float32)], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(d > 0, rect.focal_px * rect.baseline_m / d, np.nan)
    points = rect.left_centre + (dir_rect * depth[..., None]) @ rect.rotation
    return points.astype(np.float32)


@dataclass
class StereoResult:
    """Everything `reconstruct_pair` found.

    Attributes
    ----------
    xyz : (H, W, 3) float32
        Left-grid points, m, NaN where not reconstructed.
    disparity : (Hr, Wr) float32
        ``d = x_left - x_right`` on the rectified left grid, px, NaN invalid.
    rectification : Rectification
    pose : RelativePose
    coverage : float
        Reconstructed fraction of the left pixels the right camera is expected to see.
    confidence : float
        0..1 overall: coverage times the share of the pose residual budget left (1 px).
    reliable : bool
        ``confidence >= 0.5``; below it the products are flagged.
    filled_fraction : float
        Share of the valid disparities extrapolated where the right image sees nothing
        (`fill_unseen_border`), not measured.
    """

    xyz: np.ndarray
    disparity: np.ndarray
    rectification: Rectification
    pose: RelativePose
    coverage: float
    confidence: float
    reliable: bool
    filled_fraction: float = 0.0

    def as_dict(self) -> dict:
        return {
            "algorithm_version": ALGORITHM_VERSION,
            "pose": self.pose.as_dict(),
            "rectification": self.rectification.as_dict(),
            "coverage": self.coverage,
            "confidence": self.confidence,
            "reliable": self.reliable,
            "filled_fraction": self.filled_fraction,
        }


def check_pair(left: np.ndarray, right: np.ndarray) -> None:
    """Raise `BadInputError` for pairs no stereo can use (NaN pixels, identical images)."""
    for name, image in (("left", left), ("right", right)):
        if image.ndim != 2:
            raise BadInputError(f"the {name} image is not a 2-D image (shape {image.shape})")
        if not np.isfinite(image).all():
            raise BadInputError(f"the {name} image has NaN or infinite pixels")
        if float(np.std(image)) == 0:
            raise BadInputError(f"the {name} image is uniform: no texture to match")
    if left.shape == right.shape and np.array_equal(left, right):
        raise BadInputError("the left and right images are identical: no parallax")


def disparity_range_from_points(
    points: np.ndarray, left_model: CAHV, right_model: CAHV, focal: float,
    margin_px: float = 8.0,
) -> tuple[float, float]:
    """Disparity range ``f b / Z`` (px) spanned by triangulated matches (0.5-99.5 percentiles),
    widened by `margin_px` plus 15 % of the span; for `rectify`."""
    baseline_dir = _unit(right_model.C - left_model.C)
    axis = _unit(left_model.A + right_model.A)
    axis = _unit(axis - (axis @ baseline_dir) * baseline_dir)
    depth = (points - left_model.C) @ axis
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if depth.size < MIN_INLIERS:
        raise BadInputError("the matched features do not triangulate in front of the cameras")
    baseline = float(np.linalg.norm(right_model.C - left_model.C))
    d = focal * baseline / depth
    low, high = np.percentile(d, [0.5, 99.5])
    pad = margin_px + 0.15 * (high - low)
    return float(max(low - pad, 0.0)), float(high + pad)


def reconstruct_pair(
    left: np.ndarray,
    right: np.ndarray,
    left_model: CAHV,
    right_model: CAHV,
    *,
    refine_pose: bool = True,
    disparity_range: tuple[float | None, float | None] = (None, None),
    arm_position_sigma_m: float = 1e-3,
    refine: bool = True,
) -> StereoResult:
    """A stereo pair with camera models to a left-grid point cloud (metres, models' frame).

    Parameters
    ----------
    left, right : (H, W) arrays
        DN images.
    left_model, right_model : CAHV family
        The arm's camera models of one frame, metres.
    refine_pose : bool
        Refine the right camera from image matches (False: trust the models as given).
    disparity_range : (float or None, float or None)
        Smallest / largest disparity ``f b / Z`` to search, px (default from the matches).
    arm_position_sigma_m : float
        Prior accuracy of the arm's camera positions.
    refine : bool
        Subpixel refinement of the disparity (False: SGBM only).

    Returns
    -------
    StereoResult

    Raises
    ------
    BadInputError
        Unusable images (`check_pair`), images that do not overlap, zero baseline.
    """
    left = np.asarray(left, np.float32)
    right = np.asarray(right, np.float32)
    check_pair(left, right)
    points_l, points_r = match_features(left, right)
    if refine_pose:
        pose = refine_relative_pose(left_model, right_model, points_l, points_r,
                                    arm_position_sigma_m=arm_position_sigma_m)
    else:
        pose = _fixed_pose(left_model, right_model, points_l, points_r)
    right_model = pose.right_model
    focal = 0.5 * (left_model.focal_length_px + right_model.focal_length_px)
    sparse = triangulate_points(left_model, right_model, pose.inlier_left, pose.inlier_right)
    auto_range = disparity_range_from_points(sparse, left_model, right_model, focal)
    d_range = (auto_range[0] if disparity_range[0] is None else float(disparity_range[0]),
               auto_range[1] if disparity_range[1] is None else float(disparity_range[1]))
    if d_range[1] <= d_range[0]:
        raise BadInputError(f"empty disparity range {d_range[0]:.1f} .. {d_range[1]:.1f} px")
    rect = rectify(left_model, right_model, left.shape, right.shape, d_range)
    left_r = resample(left, rect.map_left)
    right_r = resample(right, rect.map_right)
    result = dense_disparity(left_r, right_r, rect.num_disparities, refine=refine)
    xyz = triangulate_left_grid(result.disparity, rect, left_model, left.shape)
    expected = _expected_overlap(left_model, right_model, left.shape, right.shape,
                                 focal * rect.baseline_m / max(0.5 * sum(d_range), 1e-6))
    reconstructed = np.isfinite(xyz[..., 2])
    coverage = float(reconstructed[expected].mean()) if expected.any() else 0.0
    confidence = float(coverage * np.clip(1.0 - pose.residual_rms_px, 0.0, 1.0) ** 0.5)
    n_valid = int(np.isfinite(result.disparity).sum())
    return StereoResult(xyz=xyz, disparity=result.disparity + np.float32(rect.disparity_offset),
                        rectification=rect, pose=pose, coverage=coverage,
                        confidence=confidence, reliable=confidence >= 0.5,
                        filled_fraction=float(result.filled.sum() / max(n_valid, 1)))


def _fixed_pose(left_model, right_model, points_l, points_r) -> RelativePose:
    """The models as given, with their inlier matches (for exact cameras)."""
    rot_l, _ = left_model.opencv_extrinsics()
    rot_r, _ = right_model.opencv_extrinsics()
    baseline = float(np.linalg.norm(right_model.C - left_model.C))
    if baseline < 1e-5 or len(points_l) < MIN_INLIERS:
        raise BadInputError(f"only {len(points_l)} feature matches: the images do not overlap")
    essential = _skew(rot_r @ (left_model.C - right_model.C)) @ rot_r @ rot_l.T
    focal = 0.5 * (left_model.focal_length_px + right_model.focal_length_px)
    dist = focal * np.abs(_sampson(essential, _normalised(left_model, points_l),
                                   _normalised(right_model, points_r)))
    ok = dist < 3.0
    if ok.sum() < MIN_INLIERS:
        raise BadInputError(f"only {int(ok.sum())} feature matches fit the camera models")
    return RelativePose(right_model, baseline, 0.0, 0.0, 0.0, 0.0,
                        float(np.sqrt(np.mean(dist[ok] ** 2))), len(points_l), int(ok.sum()),
                        points_l[ok], points_r[ok])


def _expected_overlap(left_model, right_model, left_shape, right_shape, depth_m) -> np.ndarray:
    """Left pixels whose ray, at `depth_m`, lands inside the right image."""
    rows, cols = left_shape
    step = _MAP_STEP_PX
    gx, gy = np.meshgrid(np.arange(0, cols, step, dtype=np.float64),
                         np.arange(0, rows, step, dtype=np.float64))
    origins, rays = left_model.backproject(np.column_stack([gx.ravel(), gy.ravel()]))
    seen = right_model.project(origins + depth_m * rays / (rays @ left_model.A)[:, None])
    r_rows, r_cols = right_shape
    inside = ((seen[:, 0] >= 0) & (seen[:, 0] <= r_cols - 1) & (seen[:, 1] >= 0)
              & (seen[:, 1] <= r_rows - 1)).reshape(gx.shape).astype(np.uint8)
    return cv2.resize(inside, (cols, rows), interpolation=cv2.INTER_NEAREST).astype(bool)


def rectified_disparity(
    left: np.ndarray,
    right: np.ndarray,
    disparity_range: tuple[float | None, float | None] = (None, None),
    *,
    refine: bool = True,
    fill_border: bool = True,
) -> np.ndarray:
    """Disparity of an already rectified pair (rows are epipolar lines).

    Parameters
    ----------
    left, right : (H, W) arrays
        DN images of equal shape.
    disparity_range : (float or None, float or None)
        Smallest / largest ``x_left - x_right`` to search (default: from feature matches).
    refine : bool
        Subpixel refinement (False: SGBM only).
    fill_border : bool
        Extrapolate into the row starts the right image cannot see (`fill_unseen_border`):
        uncropped rectified pairs have such a band as wide as the disparity, and a dense map
        is what stereo benchmarks score. The camera-model path (`reconstruct_pair`) crops
        its rectification to the overlap instead and does not extrapolate.

    Returns
    -------
    (H, W) float32
        ``x_left - x_right``, NaN invalid.
    """
    left = np.asarray(left, np.float32)
    right = np.asarray(right, np.float32)
    check_pair(left, right)
    if left.shape != right.shape:
        raise BadInputError(f"rectified images differ in shape: {left.shape} vs {right.shape}")
    low, high = disparity_range
    if low is None or high is None:
        points_l, points_r = match_features(left, right)
        same_row = np.abs(points_l[:, 1] - points_r[:, 1]) < 2.0
        if same_row.sum() < MIN_INLIERS:
            raise BadInputError(
                f"only {int(same_row.sum())} feature matches on common rows: the images do "
                "not overlap or are not rectified"
            )
        d = points_l[same_row, 0] - points_r[same_row, 0]
        d_low, d_high = np.percentile(d, [1, 99])
        pad = 8 + 0.15 * (d_high - d_low)
        low = d_low - pad if low is None else low
        high = d_high + pad if high is None else high
    if high <= low:
        raise BadInputError(f"empty disparity range {low} .. {high} px")
    offset = int(np.floor(low))
    num = int(16 * np.ceil((high - offset + 1) / 16))
    # shift the right image so that array disparity 0 is `offset`
    shifted = np.full_like(right, np.nan)
    # shifted(x) = right(x - offset), so left(x) = shifted(x - (d - offset))
    if offset >= 0:
        shifted[:, offset:] = right[:, : right.shape[1] - offset]
    else:
        shifted[:, : right.shape[1] + offset] = right[:, -offset:]
    result = dense_disparity(left, shifted, num, refine=refine, fill_border=fill_border)
    return (result.disparity + np.float32(offset)).astype(np.float32)

"""Registration of MI stack images to the reference by a homography with gain and offset.

Minimises ``sum_x rho(I_ref(x) - (gain * I_img(H x) + offset))`` over the 8 homography
parameters, gain and offset by Levenberg-Marquardt (Gauss-Newton with adaptive damping),
coarse to fine on a Gaussian pyramid: rotation + scale + translation on the coarse levels, the
full homography on the two finest. ``rho`` is the Cauchy loss with a scale re-estimated from
the residuals' MAD at every iteration, so shadows, dust and changed pixels get small weights
instead of dragging the solution; saturated and off-image pixels get zero weight.

A global search (phase correlation over a grid of scales and rotations) on the coarsest level
gives the starting point, so no initial guess is needed for arm placement errors of the MI's
size (lateral ~0.5 mm = ~17 px, rotation ~2 degrees, scale change ~20 % across a stack).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.errors import BadInputError, RegistrationError
from mitk_ops.parallel import map_in_threads
from mitk_ops.pyramid import (
    gaussian_pyramid,
    homography_from_level,
    homography_grid,
    homography_to_level,
    n_levels_for,
)

# Bump when the results change for the same inputs: the pipeline's caches and the
# catalog's "stale" status key on it.
ALGORITHM_VERSION = "register-1.0"

CAUCHY_C = 2.385  # 95 % efficiency on Gaussian residuals
MIN_TEXTURE_DN = 2.0  # below this standard deviation an image is "flat" for 12-bit MI data


@dataclass
class Registration:
    """Result of registering one image to the reference.

    Attributes
    ----------
    homography_ref_to_img : (3, 3) float64
        Maps reference pixel coordinates to image pixel coordinates; ``H[2, 2] == 1``.
    gain, offset : float
        Photometry: ``I_ref(x) ~= gain * I_img(H x) + offset`` (DN).
    rms_dn : float
        RMS of the final residuals on the raw images over trusted inlier pixels (DN): noise,
        defocus difference and parallax (see `residual_rms`).
    overlap : float
        Fraction of reference pixels that fall inside the image.
    converged : bool
        On the finest level, the last update moved no image corner by more than
        `tolerance_px`, or no step lowered the cost any further.
    iterations : int
        LM iterations over all levels.
    inlier_fraction : float
        Fraction of overlapping pixels with a robust weight above 0.5.
    levels : list of dict
        Per-level diagnostics (model, iterations, rms).
    """

    homography_ref_to_img: np.ndarray
    gain: float
    offset: float
    rms_dn: float
    overlap: float
    converged: bool
    iterations: int = 0
    inlier_fraction: float = 1.0
    levels: list[dict] = field(default_factory=list)

    @classmethod
    def identity(cls) -> Registration:
        """The reference's own registration."""
        return cls(np.eye(3), 1.0, 0.0, 0.0, 1.0, True)

    def to_dict(self) -> dict:
        """JSON-ready summary (DESIGN.md's registration.json entry, without the path)."""
        return {
            "homography_ref_to_img": self.homography_ref_to_img.tolist(),
            "gain": self.gain,
            "offset": self.offset,
            "rms_dn": self.rms_dn,
            "overlap": self.overlap,
            "converged": self.converged,
            "iterations": self.iterations,
            "inlier_fraction": self.inlier_fraction,
        }


def registration_document(
    paths: list[str], registrations: list[Registration], reference_index: int
) -> dict:
    """The ``registration.json`` of DESIGN.md: reference index and one entry per input."""
    return {
        "reference": reference_index,
        "images": [
            {"path": path, **reg.to_dict()} for path, reg in zip(paths, registrations, strict=True)
        ],
    }


def check_registrable(image: np.ndarray, name: str = "image") -> None:
    """Raise `BadInputError` for arrays that cannot be registered (NaN, flat, wrong shape)."""
    if image.ndim != 2:
        raise BadInputError(f"{name} must be 2-D, got shape {image.shape}")
    if not np.isfinite(image).all():
        raise BadInputError(f"{name} contains NaN or infinite pixels")
    if float(np.std(image[::4, ::4])) < MIN_TEXTURE_DN:
        raise BadInputError(f"{name} is flat (no texture to register): std < {MIN_TEXTURE_DN} DN")


def _normaliser(shape: tuple[int, int]) -> np.ndarray:
    """T taking pixel coordinates to a centred unit-scale frame (conditions the LM system)."""
    rows, cols = shape
    scale = 2.0 / max(rows, cols)
    return np.array(
        [[scale, 0, -scale * (cols - 1) / 2], [0, scale, -scale * (rows - 1) / 2], [0, 0, 1]]
    )


def _similarity_about_centre(scale: float, angle_rad: float, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    c, s = scale * np.cos(angle_rad), scale * np.sin(angle_rad)
    cx, cy = (cols - 1) / 2, (rows - 1) / 2
    return np.array([[c, -s, cx - c * cx + s * cy], [s, c, cy - s * cx - c * cy], [0, 0, 1.0]])


def local_contrast_normalise(image: np.ndarray, sigma_px: float = 4.0) -> np.ndarray:
    """``(I - local mean) / local std`` with Gaussian windows: invariant to local gain/offset."""
    image = np.asarray(image, np.float32)
    mean = cv2.GaussianBlur(image, (0, 0), sigma_px)
    centred = image - mean
    std = np.sqrt(cv2.GaussianBlur(centred * centred, (0, 0), sigma_px))
    return centred / (std + 1e-3 * float(std.mean()) + 1e-6)


def global_search(
    reference: np.ndarray,
    image: np.ndarray,
    scales: np.ndarray | None = None,
    angles_deg: np.ndarray | None = None,
) -> np.ndarray:
    """Coarse initial homography (a similarity) by phase correlation over scales and rotations.

    Parameters
    ----------
    reference, image : (H, W) float32
        Small (coarsest pyramid level) images of equal shape.
    scales, angles_deg : 1-D arrays, optional
        Candidate scale factors and rotations of ``H`` (ref -> img).

    Returns
    -------
    homography_ref_to_img : (3, 3) float64
    """
    if scales is None:
        scales = np.exp(np.linspace(np.log(0.75), np.log(1.33), 29))
    if angles_deg is None:
        angles_deg = np.arange(-5.0, 5.01, 1.0)
    shape = reference.shape
    window = cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)
    # Local contrast normalisation makes the search blind to exposure and to cast shadows
    # (a local gain change), which would otherwise dominate the correlation with their edges.
    reference = local_contrast_normalise(reference)
    image = local_contrast_normalise(image)
    ref = (reference - reference.mean()).astype(np.float32)
    best = (-np.inf, np.eye(3))
    for scale in scales:
        for angle in angles_deg:
            similarity = _similarity_about_centre(scale, np.deg2rad(angle), shape)
            warped = cv2.warpPerspective(
                image,
                similarity,
                (shape[1], shape[0]),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REFLECT,
            )
            warped = (warped - warped.mean()).astype(np.float32)
            (dx, dy), response = cv2.phaseCorrelate(ref, warped, window)
            if response > best[0]:
                # warped(x) = image(S x) matches ref(x - d): ref(x) = image(S (x + d))
                shift = np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]])
                best = (response, similarity @ shift)
    return best[1] / best[1][2, 2]


def _warp(
    image: np.ndarray, homography: np.ndarray, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Sample `image` at ``H x`` on a grid of `shape`; also return the (H, W, 2) grid."""
    grid = homography_grid(homography, shape)
    warped = cv2.remap(
        image, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return warped, grid


def _inside(grid: np.ndarray, shape: tuple[int, int], margin: float = 1.0) -> np.ndarray:
    rows, cols = shape
    return (
        (grid[..., 0] >= margin)
        & (grid[..., 0] <= cols - 1 - margin)
        & (grid[..., 1] >= margin)
        & (grid[..., 1] <= rows - 1 - margin)
    )


def _gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # central differences, the derivative of the bilinear interpolant at pixel centres
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    return gx, gy


def _robust_weights(
    residual: np.ndarray, valid: np.ndarray, scale_floor: float = 0.5
) -> tuple[np.ndarray, float]:
    """Cauchy IRLS weights and the residual scale (1.4826 MAD over valid pixels).

    `scale_floor` keeps the scale above the data's quantisation (half a DN for DN images).
    """
    sample = residual[valid][:: max(1, int(valid.sum() // 20_000))]
    if sample.size == 0:
        return np.zeros_like(residual), np.inf
    scale = 1.4826 * float(np.median(np.abs(sample - np.median(sample))))
    scale = max(scale, scale_floor)
    weights = 1.0 / (1.0 + (residual / (CAUCHY_C * scale)) ** 2)
    return weights * valid, scale


def _cauchy_cost(
    residual: np.ndarray, valid: np.ndarray, scale: float, trust: np.ndarray | None = None
) -> float:
    """Mean Cauchy loss over valid pixels, weighted by the caller's per-pixel trust: the same
    objective whose weighted Gauss-Newton step the LM takes."""
    z = np.log1p((residual[valid] / (CAUCHY_C * scale)) ** 2)
    if trust is None:
        return float(z.sum()) / max(int(valid.sum()), 1)
    t = trust[valid]
    return float((z * t).sum()) / max(float(t.sum()), 1e-12)


class _SamplePoints:
    """The reference pixels one LM level works on: a regular subgrid with stride `stride`.

    Full resolution carries far more pixels than 10 parameters need; the stride is chosen for
    ~100 000 samples per level (3 on a full MI frame), which still cover every fractional
    warp position.
    """

    def __init__(self, shape: tuple[int, int], stride: int):
        rows, cols = shape
        ys, xs = np.mgrid[0:rows:stride, 0:cols:stride]
        self.x = xs.ravel().astype(np.float64)
        self.y = ys.ravel().astype(np.float64)
        self.index = (ys.ravel(), xs.ravel())
        self.grid_shape = ys.shape  # remap needs 2-D maps under 32767 on a side

    def warp(self, homography: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = homography
        den = h[2, 0] * self.x + h[2, 1] * self.y + h[2, 2]
        u = (h[0, 0] * self.x + h[0, 1] * self.y + h[0, 2]) / den
        v = (h[1, 0] * self.x + h[1, 1] * self.y + h[1, 2]) / den
        return (
            u.astype(np.float32).reshape(self.grid_shape),
            v.astype(np.float32).reshape(self.grid_shape),
        )


def _sample_at(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return cv2.remap(image, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def _level_lm(
    reference: np.ndarray,
    image: np.ndarray,
    homography: np.ndarray,
    gain: float,
    offset: float,
    model: str,
    weights_ref: np.ndarray | None,
    max_iterations: int,
    tolerance_px: float,
    stride: int = 1,
    scale_floor: float = 0.5,
    weights_img: np.ndarray | None = None,
) -> tuple[np.ndarray, float, float, dict]:
    """LM iterations on one pyramid level. Returns the new H, gain, offset and diagnostics."""
    shape = reference.shape
    rows, cols = shape
    norm = _normaliser(shape)
    norm_inv = np.linalg.inv(norm)
    gx_img, gy_img = _gradients(image)
    points = _SamplePoints(shape, stride)
    ref_values = reference[points.index]
    xn = (norm[0, 0] * points.x + norm[0, 2]).astype(np.float32)
    yn = (norm[1, 1] * points.y + norm[1, 2]).astype(np.float32)
    pixel_scale = np.float32(1.0 / norm[0, 0])  # d(pixel)/d(normalised)
    base_valid = np.ones(ref_values.shape, bool)
    user_weights = None if weights_ref is None else weights_ref[points.index].astype(np.float32)
    corners = np.array([[0, cols - 1, cols - 1, 0], [0, 0, rows - 1, rows - 1], [1, 1, 1, 1.0]])
    margin = 1.0

    def evaluate(h: np.ndarray, g: float, o: float):
        u, v = points.warp(h)
        warped = _sample_at(image, u, v)
        uf, vf = u.ravel(), v.ravel()
        valid = base_valid & (uf >= margin) & (uf <= cols - 1 - margin)
        valid &= (vf >= margin) & (vf <= rows - 1 - margin)
        residual = ref_values - (g * warped + o)
        trust = user_weights
        if weights_img is not None:  # the image's own trust, where each pixel lands now
            sampled = _sample_at(weights_img, u, v)
            trust = sampled if trust is None else trust * sampled
        return (u, v), warped, valid, residual, trust

    lam = 1e-3
    diag = {"model": model, "iterations": 0, "converged": False}
    uv, warped, valid, residual, trust = evaluate(homography, gain, offset)
    weights, scale = _robust_weights(residual, valid, scale_floor)
    cost = _cauchy_cost(residual, valid, scale, trust)
    for iteration in range(max_iterations):
        diag["iterations"] = iteration + 1
        # Jacobian of the warp in normalised coordinates: w_n = Hn x_n
        h_n = norm @ homography @ norm_inv
        h_n /= h_n[2, 2]
        den = (h_n[2, 0] * xn + h_n[2, 1] * yn + 1.0).astype(np.float32)
        un = ((h_n[0, 0] * xn + h_n[0, 1] * yn + h_n[0, 2]) / den).astype(np.float32)
        vn = ((h_n[1, 0] * xn + h_n[1, 1] * yn + h_n[1, 2]) / den).astype(np.float32)
        gx = _sample_at(gx_img, *uv) * np.float32(gain * pixel_scale)
        gy = _sample_at(gy_img, *uv) * np.float32(gain * pixel_scale)
        w = weights.astype(np.float32)
        if trust is not None:
            w = w * trust
        if model == "similarity":
            # H = [[a, -b, tx], [b, a, ty], [0, 0, 1]] in normalised coordinates
            columns = [gx * xn + gy * yn, -gx * yn + gy * xn, gx, gy]
        else:
            gxd, gyd = gx / den, gy / den
            proj = gxd * un + gyd * vn
            columns = [gxd * xn, gxd * yn, gxd, gyd * xn, gyd * yn, gyd, -proj * xn, -proj * yn]
        columns += [warped, np.ones_like(xn)]
        # parameters in rows: (P, N) rows are contiguous, so building and weighting are cheap
        jac = np.stack(columns)  # d(model)/d(theta); residual = ref - model
        jw = jac * w[None, :]
        hessian = (jw @ jac.T).astype(np.float64)
        gradient = (jw @ residual).astype(np.float64)
        improved = False
        for _ in range(8):
            damped = hessian + lam * np.diag(np.diag(hessian) + 1e-9)
            try:
                step = np.linalg.solve(damped, gradient)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            h_new_n = _apply_step(h_n, step[:-2], model)
            h_new = norm_inv @ h_new_n @ norm
            h_new /= h_new[2, 2]
            g_new, o_new = gain + step[-2], offset + step[-1]
            uv2, w2, v2, r2, t2 = evaluate(h_new, g_new, o_new)
            if v2.sum() < 0.05 * v2.size:
                lam *= 10
                continue
            new_cost = _cauchy_cost(r2, v2, scale, t2)
            if new_cost <= cost:
                moved = _corner_motion(homography, h_new, corners)
                homography, gain, offset = h_new, float(g_new), float(o_new)
                uv, warped, valid, residual, trust = uv2, w2, v2, r2, t2
                weights, scale = _robust_weights(residual, valid, scale_floor)
                cost = _cauchy_cost(residual, valid, scale, trust)
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or moved < tolerance_px:
            diag["converged"] = True
            break
    inliers = weights > 0.5
    diag["rms_dn"] = (
        float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("inf")
    )
    diag["overlap"] = float(valid.mean())
    diag["inlier_fraction"] = float(inliers.sum() / max(int(valid.sum()), 1))
    diag["scale_dn"] = scale
    diag["gain"], diag["offset"] = gain, offset
    return homography, gain, offset, diag


def _apply_step(h_n: np.ndarray, dh: np.ndarray, model: str) -> np.ndarray:
    h = h_n.copy()
    if model == "similarity":
        a, b, tx, ty = dh
        h[0, 0] += a
        h[1, 1] += a
        h[0, 1] -= b
        h[1, 0] += b
        h[0, 2] += tx
        h[1, 2] += ty
    else:
        h.flat[:8] += dh
    return h


def _corner_motion(h_old: np.ndarray, h_new: np.ndarray, corners: np.ndarray) -> float:
    a = h_old @ corners
    b = h_new @ corners
    return float(np.max(np.hypot(*(a[:2] / a[2] - b[:2] / b[2]))))


def robust_line_fit(
    x: np.ndarray, y: np.ndarray, n_candidates: int = 200, seed: int = 0
) -> tuple[float, float]:
    """Least-median-of-squares fit ``y ~= gain * x + offset`` (breakdown 50 %).

    The starting photometry of the LM: a least-squares (or Theil-Sen) start is dragged by a cast
    shadow over a fifth of the frame and leaves the robust loss a scale too wide to reject it.
    Candidate lines through random pixel pairs; the one with the least median squared residual
    is refined by least squares on its inliers. Deterministic (fixed seed).
    """
    x_all = np.asarray(x, np.float64).ravel()
    y_all = np.asarray(y, np.float64).ravel()
    rng = np.random.default_rng(seed)
    # candidates are scored on a 2000-point subsample (ample for a median), refined on all
    x, y = x_all, y_all
    if x.size > 2000:
        pick = rng.choice(x.size, 2000, replace=False)
        x, y = x[pick], y[pick]
    i = rng.integers(0, x.size, n_candidates)
    j = rng.integers(0, x.size, n_candidates)
    dx = x[i] - x[j]
    keep = np.abs(dx) > 0.05 * max(float(np.std(x)), 1e-12)  # well-conditioned pairs only
    if keep.sum() < 10:
        return 1.0, float(np.median(y) - np.median(x))
    gains = (y[i] - y[j])[keep] / dx[keep]
    gains = gains[(gains > 0.05) & (gains < 20)]  # exposures never invert or change 20-fold
    if gains.size == 0:
        return 1.0, float(np.median(y) - np.median(x))
    offsets = np.median(y[None, :] - gains[:, None] * x[None, :], axis=1)
    residual = y[None, :] - (gains[:, None] * x[None, :] + offsets[:, None])
    median_sq = np.median(residual**2, axis=1)
    best = int(np.argmin(median_sq))
    gain, offset = float(gains[best]), float(offsets[best])
    scale = 1.4826 * np.sqrt(median_sq[best])
    inliers = np.abs(y_all - (gain * x_all + offset)) < 2.5 * max(scale, 1e-6)
    if inliers.sum() >= 10:
        gain, offset = (float(v) for v in np.polyfit(x_all[inliers], y_all[inliers], 1))
    return gain, offset


def photometric_fit(
    reference: np.ndarray,
    warped: np.ndarray,
    valid: np.ndarray,
    sigma_px: float = 4.0,
) -> tuple[float, float]:
    """Robust linear fit ``reference ~= gain * warped + offset`` on low-passed images.

    Images of one stack differ in defocus: on full-resolution pixels a least-squares gain is
    biased low by the contrast the blur removed. Blurring both images well past the largest
    defocus leaves only the exposure difference.
    """
    weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma_px)
    ok = weight > 0.99
    ref_lp = cv2.GaussianBlur(reference * valid, (0, 0), sigma_px)[ok] / weight[ok]
    img_lp = cv2.GaussianBlur(warped * valid, (0, 0), sigma_px)[ok] / weight[ok]
    step = max(1, ref_lp.size // 30_000)
    ref_lp, img_lp = ref_lp[::step].astype(np.float64), img_lp[::step].astype(np.float64)
    gain, offset = robust_line_fit(img_lp, ref_lp)
    for _ in range(6):  # Cauchy IRLS from the high-breakdown start (2x2 normal equations)
        r = ref_lp - (gain * img_lp + offset)
        scale = max(1.4826 * np.median(np.abs(r - np.median(r))), 0.25)
        w = 1.0 / (1.0 + (r / (CAUCHY_C * scale)) ** 2)
        sw, sx, sy = w.sum(), (w * img_lp).sum(), (w * ref_lp).sum()
        sxx, sxy = (w * img_lp * img_lp).sum(), (w * img_lp * ref_lp).sum()
        det = sw * sxx - sx * sx
        if det <= 0:
            break
        gain, offset = (sw * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det
    return float(gain), float(offset)


def register_image(
    reference: np.ndarray,
    image: np.ndarray,
    *,
    initial_homography: np.ndarray | None = None,
    weights_ref: np.ndarray | None = None,
    weights_img: np.ndarray | None = None,
    saturation_dn: float | str | None = "auto",
    n_levels: int | None = None,
    homography_levels: int = 2,
    tolerance_px: float = 2e-3,
    min_overlap: float = 0.3,
    presmooth_sigma_px: float = 1.5,
    name: str = "image",
) -> Registration:
    """Register `image` to `reference`: H, gain, offset with I_ref(x) ~= gain I_img(Hx) + offset.

    Parameters
    ----------
    reference, image : (H, W) array
        DN images of equal shape (any real dtype).
    initial_homography : (3, 3) array, optional
        Starting point (ref -> img); by default a global search on the coarsest level.
    weights_ref : (H, W) float array in 0..1, optional
        Per reference pixel confidence (e.g. 0 across shadow boundaries).
    weights_img : (H, W) float array in 0..1, optional
        The same for the image's own pixels (looked up where each reference pixel lands).
    saturation_dn : float, "auto" or None
        Pixels at or above this level in either raw image (and 3 px around them, where the
        presmoothing spreads the clipping) get zero weight. "auto": 4095 for 12-bit data,
        65535 for 16-bit data, none for float data beyond that.
    n_levels : int, optional
        Pyramid levels; by default down to a ~100 px coarsest level.
    homography_levels : int
        How many of the finest levels fit the full homography (the coarser fit a similarity).
    tolerance_px : float
        Convergence: the last update moves no corner more than this (level pixels).
    min_overlap : float
        Below this fraction of the reference covered by the image, registration fails.
    presmooth_sigma_px : float
        Both images are low-passed by this Gaussian before matching. Real MI frames are sharp
        to the pixel (aliased): resampling such data biases the SSD minimum by up to ~0.1 px;
        a 1.5 px blur removes that bias (real MI frame shifted by a known subpixel amount:
        0.125 -> 0.003 px) and costs nothing on band-limited data.
    name : str
        Used in error messages.

    Returns
    -------
    Registration

    Raises
    ------
    BadInputError
        Flat, non-finite or mismatched images.
    RegistrationError
        No overlap, or the optimisation diverged.
    """
    reference = np.asarray(reference, np.float32)
    image = np.asarray(image, np.float32)
    if reference.shape != image.shape:
        raise BadInputError(f"{name} has shape {image.shape}, the reference {reference.shape}")
    check_registrable(reference, "reference")
    check_registrable(image, name)
    raw_reference, raw_image = reference, image
    level = saturation_level(saturation_dn, reference, image)
    if level is not None:
        # clipped plateaus carry no photometry: out, with a margin for the presmoothing
        weights_ref = _unsaturated(reference, level, weights_ref)
        weights_img = _unsaturated(image, level, weights_img)
    levels = n_levels or n_levels_for(reference.shape)
    if presmooth_sigma_px > 0:
        reference = cv2.GaussianBlur(reference, (0, 0), presmooth_sigma_px)
        image = cv2.GaussianBlur(image, (0, 0), presmooth_sigma_px)
    ref_pyr = gaussian_pyramid(reference, levels)
    img_pyr = gaussian_pyramid(image, levels)
    w_pyr = (
        None
        if weights_ref is None
        else gaussian_pyramid(np.asarray(weights_ref, np.float32), levels)
    )
    w_img_pyr = (
        None
        if weights_img is None
        else gaussian_pyramid(np.asarray(weights_img, np.float32), levels)
    )

    coarsest = levels - 1
    if initial_homography is None:
        # the search runs one level below the coarsest (~50-100 px): a quarter of the cost
        h_level = homography_to_level(
            homography_from_level(
                global_search(cv2.pyrDown(ref_pyr[coarsest]), cv2.pyrDown(img_pyr[coarsest])),
                coarsest + 1,
            ),
            coarsest,
        )
    else:
        h_level = homography_to_level(np.asarray(initial_homography, np.float64), coarsest)
    diagnostics = []
    total_iterations = 0
    converged = False
    gain, offset = 1.0, 0.0
    previous_model = None
    for level in range(coarsest, -1, -1):
        model = "homography" if level < homography_levels else "similarity"
        if model == "similarity":
            # Coarse levels match locally contrast-normalised images: geometry only, blind to
            # exposure and to cast shadows, whose edges dominate a low-resolution image and
            # would otherwise pull the similarity and the photometry off together.
            ref_level = local_contrast_normalise(ref_pyr[level])
            img_level = local_contrast_normalise(img_pyr[level])
            level_gain, level_offset, floor = 1.0, 0.0, 1e-3
        else:
            ref_level, img_level = ref_pyr[level], img_pyr[level]
            if model != previous_model:
                # the paper's intensity model from here on, started by a high-breakdown fit
                warped, grid = _warp(img_level, h_level, ref_level.shape)
                inside = _inside(grid, img_level.shape)
                if inside.sum() < 16:
                    raise RegistrationError(f"{name} does not overlap the reference")
                gain, offset = robust_line_fit(warped[inside], ref_level[inside])
            level_gain, level_offset, floor = gain, offset, 0.5
        previous_model = model
        h_level, level_gain, level_offset, diag = _level_lm(
            ref_level,
            img_level,
            h_level,
            level_gain,
            level_offset,
            model,
            None if w_pyr is None else w_pyr[level],
            max_iterations=40 if level == coarsest else 12,
            # coarser levels only need to hand over a start well inside the capture range
            tolerance_px=tolerance_px if level == 0 else 0.05,
            # ~100 000 sample pixels per level are plenty for 10 parameters
            stride=max(1, int(round(np.sqrt(ref_pyr[level].size / 100_000)))),
            scale_floor=floor,
            weights_img=None if w_img_pyr is None else w_img_pyr[level],
        )
        if model == "homography":
            gain, offset = level_gain, level_offset
        diag["level"] = level
        diagnostics.append(diag)
        total_iterations += diag["iterations"]
        converged = diag["converged"]
        if diag["overlap"] < min_overlap:
            raise RegistrationError(
                f"{name} does not overlap the reference (only {diag['overlap']:.0%} of the frame "
                f"on pyramid level {level}; need {min_overlap:.0%})"
            )
        if level > 0:
            h_level = homography_to_level(homography_from_level(h_level, level), level - 1)

    homography = h_level / h_level[2, 2]
    final = diagnostics[-1]
    _check_plausible(homography, gain, final, reference.shape, name)
    # photometry on a half-resolution level: the low-pass fit needs no more, at a quarter the cost
    photo_level = min(1, levels - 1)
    ref_photo, img_photo = ref_pyr[photo_level], img_pyr[photo_level]
    homography_photo = homography_to_level(homography, photo_level)
    warped, grid = _warp(img_photo, homography_photo, ref_photo.shape)
    valid = _inside(grid, img_photo.shape)
    # only fully trusted pixels: shadow edges and clipped plateaus would bias the exposure
    if w_pyr is not None:
        valid &= w_pyr[photo_level] > 0.9
    if w_img_pyr is not None:
        valid &= _warp(w_img_pyr[photo_level], homography_photo, ref_photo.shape)[0] > 0.9
    if valid.sum() < 64:
        raise RegistrationError(f"{name}: too few usable pixels to fit the exposure")
    gain_lp, offset_lp = photometric_fit(ref_photo, warped, valid, sigma_px=4.0 / 2**photo_level)
    return Registration(
        homography_ref_to_img=homography,
        gain=gain_lp,
        offset=offset_lp,
        rms_dn=residual_rms(
            raw_reference, raw_image, homography, gain_lp, offset_lp, weights_ref, weights_img
        ),
        overlap=final["overlap"],
        converged=converged,
        iterations=total_iterations,
        inlier_fraction=final["inlier_fraction"],
        levels=diagnostics,
    )


def residual_rms(
    reference: np.ndarray,
    image: np.ndarray,
    homography: np.ndarray,
    gain: float,
    offset: float,
    weights_ref: np.ndarray | None = None,
    weights_img: np.ndarray | None = None,
) -> float:
    """RMS (DN) of ``I_ref - (gain I_img(H x) + offset)`` on the raw images.

    Over trusted overlapping pixels that are inliers of the robust loss (Cauchy weight > 0.5):
    what remains is noise, defocus difference and parallax, not shadows or dust.
    """
    warped, grid = _warp(image, homography, reference.shape)
    valid = _inside(grid, image.shape)
    if weights_ref is not None:
        valid &= weights_ref > 0.9
    if weights_img is not None:
        valid &= _warp(np.asarray(weights_img, np.float32), homography, reference.shape)[0] > 0.9
    residual = reference - (gain * warped + offset)
    weights, _ = _robust_weights(residual, valid)
    inliers = weights > 0.5
    return float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("inf")


def saturation_level(saturation_dn: float | str | None, *images: np.ndarray) -> float | None:
    """The clipping level to mask: explicit, or "auto" from the data's range."""
    if saturation_dn is None or saturation_dn != "auto":
        return None if saturation_dn is None else float(saturation_dn)
    top = max(float(np.max(im)) for im in images)
    if top <= 4095:
        return 4095.0  # MI data: 12 bits
    if top <= 65535:
        return 65535.0
    return None


def _unsaturated(
    image: np.ndarray, level: float, weights: np.ndarray | None, margin_px: int = 3
) -> np.ndarray | None:
    clipped = image >= level
    if not clipped.any():
        return weights
    kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
    keep = 1.0 - cv2.dilate(clipped.astype(np.uint8), kernel).astype(np.float32)
    return keep if weights is None else keep * np.asarray(weights, np.float32)


def _check_plausible(homography, gain, final, shape, name) -> None:
    """Turn a numerically finished but physically absurd result into a clear error."""
    det = float(np.linalg.det(homography[:2, :2]))
    if not np.all(np.isfinite(homography)) or det <= 0.25 or det >= 4.0:
        raise RegistrationError(f"{name}: registration diverged (homography scale^2 = {det:.3g})")
    if not 0.2 < gain < 5.0:
        raise RegistrationError(f"{name}: registration diverged (gain {gain:.3g} out of 0.2..5)")
    if final["inlier_fraction"] < 0.3:
        raise RegistrationError(
            f"{name}: registration failed: only {final['inlier_fraction']:.0%} of the overlap "
            "matches the reference (different target, or no texture in common)"
        )


def check_stack(
    images: list[np.ndarray], reference_index: int, names: list[str] | None = None
) -> list[str]:
    """Refuse stacks that cannot be registered (fewer than 2 images, sizes that differ, a bad
    reference index, tiny, flat or non-finite images), naming the file; returns the names to
    use in messages."""
    n = len(images)
    if n < 2:
        raise BadInputError(f"a stack needs at least 2 images to register, got {n}")
    if not 0 <= reference_index < n:
        raise BadInputError(f"reference index {reference_index} out of range 0..{n - 1}")
    names = names or [f"image {i}" for i in range(n)]
    shapes = {np.asarray(im).shape for im in images}
    if len(shapes) != 1:
        detail = ", ".join(
            f"{nm}: {np.asarray(im).shape}" for nm, im in zip(names, images, strict=True)
        )
        raise BadInputError(f"images of a stack must have one size ({detail})")
    if min(shapes.pop()) < 32:
        raise BadInputError(f"images are too small to register (need >= 32 px, {names[0]})")
    for image, name in zip(images, names, strict=True):
        check_registrable(np.asarray(image, np.float32), name)
    return names


def register_stack(
    images: list[np.ndarray],
    reference_index: int = 0,
    *,
    weights: list[np.ndarray | None] | None = None,
    names: list[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    workers: int | None = None,
    **options,
) -> list[Registration]:
    """Register every image of a stack to the reference image.

    Each image is registered directly against the reference (no chaining, so errors do not
    accumulate along the stack), starting from the coarse global search.

    Parameters
    ----------
    images : list of (H, W) arrays
    reference_index : int
    weights : list of (H, W) arrays or None, optional
        Per-image confidence in 0..1, each in its own image's grid (e.g. 0 on that image's
        shadow boundary); None entries mean full trust.
    names : list of str, optional
        For error messages (file names).
    progress : callable(done, total), optional
    workers : int, optional
        Threads registering images at once (default: one per core).
    **options
        Passed to `register_image`.

    Returns
    -------
    list of Registration, in input order (the reference's is the identity).
    """
    n = len(images)
    names = check_stack(images, reference_index, names)
    reference = np.asarray(images[reference_index], np.float32)
    weights = weights or [None] * n
    weights_ref = weights[reference_index]
    results: list[Registration | None] = [None] * n
    results[reference_index] = Registration.identity()
    others = [i for i in range(n) if i != reference_index]
    registered = map_in_threads(
        lambda i: register_image(
            reference,
            images[i],
            weights_ref=weights_ref,
            weights_img=weights[i],
            name=names[i],
            **options,
        ),
        others,
        workers=workers,
        progress=progress,
        total=n,
        already_done=1,
    )
    for i, registration in registered.items():
        results[i] = registration
    return results  # type: ignore[return-value]

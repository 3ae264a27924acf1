"""Registration of MI stack images to the reference by a homography with gain and offset.

Minimises ``sum_x rho(I_ref(x) - (gain * I_img(H x) + offset))`` over the 8 homography
parameters, gain and offset by Levenberg-Marquardt (Gauss-Newton with adaptive damping),
coarse to fine on a Gaussian pyramid: rotation + scale + translation on the coarse levels, the
full homography on the two finest. ``rho`` is the Cauchy loss with a scale re-estimated from
the residuals' MAD at every iteration, so shadows, dust and changed pixels get small weights
instead of dragging the solution; saturated and off-image pixels get zero weight. Where the
exposure varies over the frame (vignetting moving with the arm) the gain becomes a smooth
field fitted with the homography. Every solution carries the error that the images' noise
alone leaves in it (`estimate_noise_dn`, propagated through the final LM system): a
low-texture target registered less precisely than `PRECISION_TARGET_PX` is flagged.

A global search (phase correlation over a grid of scales and rotations) on the coarsest level
gives the starting point, so no initial guess is needed for arm placement errors of the MI's
size (lateral ~0.5 mm = ~17 px, rotation ~2 degrees, scale change ~20 % across a stack).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.errors import BadInputError, RegistrationError
from mitk_ops.imageio import saturation_level
from mitk_ops.parallel import map_in_threads
from mitk_ops.pyramid import (
    gaussian_pyramid,
    homography_from_level,
    homography_grid,
    homography_to_level,
    level_scaling,
    n_levels_for,
)
from mitk_ops.register_start import (
    ImageFeatures,
    SharedFeatures,
    StartHypothesis,
    corner_distance,
    feature_start,
    lattice_vectors,
    local_contrast_normalise,
    phase_correlation_starts,
)
from mitk_ops.robust import mad_sigma

# Bump when the results change for the same inputs: the pipeline's caches and the
# catalog's "stale" status key on it.
ALGORITHM_VERSION = "register-2.4"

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
    start : StartEvidence or None
        How the start was chosen among hypotheses (None for the reference).
    ncc : float
        Normalised cross-correlation of the contrast-normalised reference and registered image
        on the first homography level (blind to exposure, mildly sensitive to defocus).
    confidence : float
        0..1, see `registration_confidence`; below `CONFIDENCE_GATE` the image is not trusted.
    flags : list of str
        Why the registration is doubtful, or (trusted, but short of `PRECISION_TARGET_PX`)
        less precise than the toolkit's target.
    consistency : float or None
        Departure of its scale from the stack's (`scale_consistency`), when distances are known.
    predicted_error_px : float or None
        RMS error over the frame (px) that the images' noise alone leaves in the homography,
        from the final LM system (`estimate_noise_dn`, the sandwich covariance); None for the
        reference and failed images. Above `PRECISION_TARGET_PX` the registration is flagged.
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
    start: StartEvidence | None = None
    ncc: float = 1.0
    confidence: float = 1.0
    flags: list[str] = field(default_factory=list)
    consistency: float | None = None
    predicted_error_px: float | None = None

    @classmethod
    def identity(cls) -> Registration:
        """The reference's own registration."""
        return cls(np.eye(3), 1.0, 0.0, 0.0, 1.0, True)

    @classmethod
    def failed(cls, reason: str) -> Registration:
        """An image that could not be registered at all: zero confidence, the reason flagged."""
        return cls(
            np.eye(3),
            1.0,
            0.0,
            float("inf"),
            0.0,
            False,
            inlier_fraction=0.0,
            ncc=0.0,
            confidence=0.0,
            flags=[f"registration failed: {reason}"],
        )

    @property
    def is_failed(self) -> bool:
        """No solution at all (its homography is a placeholder, not an estimate)."""
        return any(f.startswith("registration failed") for f in self.flags)

    @property
    def trusted(self) -> bool:
        """At or above `CONFIDENCE_GATE`: fit to be merged."""
        return self.confidence >= CONFIDENCE_GATE

    def to_dict(self) -> dict:
        """JSON-ready summary (docs/design.md's registration.json entry, without the path)."""
        return {
            "homography_ref_to_img": self.homography_ref_to_img.tolist(),
            "gain": self.gain,
            "offset": self.offset,
            "rms_dn": self.rms_dn if np.isfinite(self.rms_dn) else None,
            "overlap": self.overlap,
            "converged": self.converged,
            "iterations": self.iterations,
            "inlier_fraction": self.inlier_fraction,
            "ncc": round(self.ncc, 4),
            "confidence": round(self.confidence, 4),
            "flags": list(self.flags),
            "trusted": self.trusted,
            "scale_departure": None if self.consistency is None else round(self.consistency, 5),
            "predicted_error_px": None
            if self.predicted_error_px is None
            else round(self.predicted_error_px, 5),
            **({} if self.start is None else self.start.to_dict()),
        }


def registration_document(
    paths: list[str], registrations: list[Registration], reference_index: int
) -> dict:
    """The ``registration.json`` of docs/design.md: reference index and one entry per input."""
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


def _warp(
    image: np.ndarray,
    homography: np.ndarray,
    shape: tuple[int, int],
    interpolation: int = cv2.INTER_LINEAR,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample `image` at ``H x`` on a grid of `shape`; also return the (H, W, 2) grid."""
    grid = homography_grid(homography, shape)
    warped = cv2.remap(
        image, grid[..., 0], grid[..., 1], interpolation, borderMode=cv2.BORDER_REPLICATE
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
    scale = mad_sigma(sample)
    scale = max(scale, scale_floor)
    weights = 1.0 / (1.0 + (residual / (CAUCHY_C * scale)) ** 2)
    return weights * valid, scale


def _cauchy_cost(
    residual: np.ndarray, valid: np.ndarray, scale: float, trust: np.ndarray | None = None
) -> float:
    """Mean Cauchy loss over valid pixels, weighted by the caller's per-pixel trust: the same
    objective whose weighted Gauss-Newton step the LM takes."""
    # log(1 + z^2) through float32 np.log: numpy's float32 log1p has no vectorised path and
    # costs ten times as much; below 1e-7 the terms it would keep do not move the mean
    z = np.square(residual[valid] / np.float32(CAUCHY_C * scale))
    z += np.float32(1.0)
    np.log(z, out=z)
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
        inverse_den = np.reciprocal(h[2, 0] * self.x + h[2, 1] * self.y + h[2, 2])
        u = (h[0, 0] * self.x + h[0, 1] * self.y + h[0, 2]) * inverse_den
        v = (h[1, 0] * self.x + h[1, 1] * self.y + h[1, 2]) * inverse_den
        return (
            u.astype(np.float32).reshape(self.grid_shape),
            v.astype(np.float32).reshape(self.grid_shape),
        )


# Relative exposure varying across the frame by more than this (95th percentile of the
# local gain's departure from 1, over `EXPOSURE_CHECK_SIGMA_PX`) is vignetting moving with the
# camera: the pair is registered again with a gain field. Tuning zoo: <= 0.0022 without
# vignetting, >= 0.0097 at 40 % fall-off.
EXPOSURE_FIELD_TOLERANCE = 0.005
# Scale of the local gain of that check (level-0 pixels): well above any texture.
EXPOSURE_CHECK_SIGMA_PX = 32.0


def _refine_under_exposure_field(
    ref_pyr: list[np.ndarray],
    img_pyr: list[np.ndarray],
    homography: np.ndarray,
    gain: float,
    offset: float,
    weights_ref: np.ndarray | None,
    weights_img: np.ndarray | None,
    tolerance_px: float,
    noise: _NoiseModel | None = None,
) -> tuple[np.ndarray, dict] | None:
    """Re-solve the homography with a gain field when the exposure varies over the frame.

    One gain and offset per image cannot describe vignetting that moves with the arm: the
    misfit is an intensity gradient, and the least-squares homography shifts to absorb it
    (0.02-0.05 px on flat targets at 40 % fall-off). Vignetting ``T`` fixed to the camera makes
    the gain between the images ``T(x) / T(H x)``, smooth over the frame: the LM fits it as a
    quadratic polynomial (`_level_lm`'s `gain_field`) together with the homography (figures:
    docs/registration.md). Returns None when the local gain of the registered pair is uniform
    within `EXPOSURE_FIELD_TOLERANCE` (nothing to correct; the check runs on a coarse level of
    the pyramids, ``ref_pyr`` and ``img_pyr``).
    """
    check = min(2, len(ref_pyr) - 1)
    reference, image = ref_pyr[check], img_pyr[check]
    warped, grid = _warp(image, homography_to_level(homography, check), reference.shape)
    valid = _inside(grid, image.shape).astype(np.float32)
    sigma = EXPOSURE_CHECK_SIGMA_PX / 2**check
    weight = cv2.GaussianBlur(valid, (0, 0), sigma)
    ref_mean = cv2.GaussianBlur(reference * valid, (0, 0), sigma)
    img_mean = cv2.GaussianBlur((gain * warped + offset) * valid, (0, 0), sigma)
    ok = (weight > 0.9) & (img_mean > 1e-3 * weight) & (ref_mean > 1e-3 * weight)
    if ok.sum() < 64:
        return None
    local_gain = ref_mean[ok] / img_mean[ok]
    spread = float(np.percentile(np.abs(local_gain - 1.0), 95))
    if spread < EXPOSURE_FIELD_TOLERANCE:
        return None
    h, _, _, diag = _level_lm(
        ref_pyr[0],
        img_pyr[0],
        homography,
        gain,
        offset,
        "homography",
        weights_ref,
        max_iterations=12,
        tolerance_px=tolerance_px,
        stride=_stride_for(ref_pyr[0].shape),
        scale_floor=0.5,
        weights_img=weights_img,
        noise=noise,
        gain_field=True,
    )
    diag["exposure_field"] = True
    return h, diag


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
    noise: _NoiseModel | None = None,
    gain_field: bool = False,
) -> tuple[np.ndarray, float, float, dict]:
    """LM iterations on one pyramid level. Returns the new H, gain, offset and diagnostics.

    With `noise` (a homography level), ``diag["predicted_error_px"]`` is the RMS error over
    the frame that the images' noise alone leaves in the solution (`_predicted_error`).
    With `gain_field` the gain is a quadratic polynomial over the reference frame (5 more
    parameters, ``diag["gain_field"]``; the returned gain is its value at the centre).
    """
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
    basis = (
        np.stack([xn, yn, xn * xn, xn * yn, yn * yn])
        if gain_field
        else np.empty((0, xn.size), np.float32)
    )
    n_geometric = 4 if model == "similarity" else 8

    def local_gain(g: float, f: np.ndarray) -> np.ndarray | np.float32:
        return (np.float32(g) + f.astype(np.float32) @ basis) if len(f) else np.float32(g)

    def evaluate(h: np.ndarray, g: float, o: float, f: np.ndarray):
        u, v = points.warp(h)
        warped = _sample_at(image, u, v)
        uf, vf = u.ravel(), v.ravel()
        valid = base_valid & (uf >= margin) & (uf <= cols - 1 - margin)
        valid &= (vf >= margin) & (vf <= rows - 1 - margin)
        residual = ref_values - (local_gain(g, f) * warped + o)
        trust = user_weights
        if weights_img is not None:  # the image's own trust, where each pixel lands now
            sampled = _sample_at(weights_img, u, v)
            trust = sampled if trust is None else trust * sampled
        return (u, v), warped, valid, residual, trust

    lam = 1e-3
    diag = {"model": model, "iterations": 0, "converged": False}
    field = np.zeros(len(basis))
    uv, warped, valid, residual, trust = evaluate(homography, gain, offset, field)
    weights, scale = _robust_weights(residual, valid, scale_floor)
    cost = _cauchy_cost(residual, valid, scale, trust)
    for iteration in range(max_iterations):
        diag["iterations"] = iteration + 1
        # Jacobian of the warp in normalised coordinates: w_n = Hn x_n
        h_n = norm @ homography @ norm_inv
        h_n /= h_n[2, 2]
        # float32 throughout: the Jacobian steers the steps, the cost decides them
        h32 = h_n.astype(np.float32)
        den = h32[2, 0] * xn + h32[2, 1] * yn + np.float32(1.0)
        inverse_den = np.reciprocal(den)
        un = (h32[0, 0] * xn + h32[0, 1] * yn + h32[0, 2]) * inverse_den
        vn = (h32[1, 0] * xn + h32[1, 1] * yn + h32[1, 2]) * inverse_den
        local = local_gain(gain, field) * pixel_scale
        gx = _sample_at(gx_img, *uv) * local
        gy = _sample_at(gy_img, *uv) * local
        w = weights.astype(np.float32)
        if trust is not None:
            w = w * trust
        if model == "similarity":
            # H = [[a, -b, tx], [b, a, ty], [0, 0, 1]] in normalised coordinates
            columns = [gx * xn + gy * yn, -gx * yn + gy * xn, gx, gy]
        else:
            gxd, gyd = gx * inverse_den, gy * inverse_den
            proj = gxd * un + gyd * vn
            columns = [gxd * xn, gxd * yn, gxd, gyd * xn, gyd * yn, gyd, -proj * xn, -proj * yn]
        columns += [warped * b for b in basis] + [warped, np.ones_like(xn)]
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
            h_new_n = _apply_step(h_n, step[:n_geometric], model)
            h_new = norm_inv @ h_new_n @ norm
            h_new /= h_new[2, 2]
            g_new, o_new = gain + step[-2], offset + step[-1]
            f_new = field + step[n_geometric:-2]
            uv2, w2, v2, r2, t2 = evaluate(h_new, g_new, o_new, f_new)
            if v2.sum() < 0.05 * v2.size:
                lam *= 10
                continue
            new_cost = _cauchy_cost(r2, v2, scale, t2)
            if new_cost <= cost:
                moved = _corner_motion(homography, h_new, corners)
                homography, gain, offset = h_new, float(g_new), float(o_new)
                field = f_new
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
    if noise is not None and model == "homography" and max_iterations > 0:
        diag["predicted_error_px"] = _predicted_error(
            jac, w, hessian, points, shape, stride, noise, gain, norm, homography
        )
    inliers = weights > 0.5
    diag["rms_dn"] = (
        float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("inf")
    )
    diag["overlap"] = float(valid.mean())
    diag["inlier_fraction"] = float(inliers.sum() / max(int(valid.sum()), 1))
    diag["scale_dn"] = scale
    diag["gain"], diag["offset"] = gain, offset
    if gain_field:
        diag["gain_field"] = field.tolist()
    return homography, gain, offset, diag


# Registrations whose noise-predicted error (`_predicted_error`) exceeds this are flagged: the
# toolkit's precision target for flat targets (px RMS over the frame). Such an image is still
# merged (it is far from wrong), but its registration.json says it is only this precise.
PRECISION_TARGET_PX = 0.01
# Immerkaer's noise-estimation kernel: the difference of two Laplacians, blind to planar
# intensity, ``sum(k^2) = 36``.
_NOISE_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def estimate_noise_dn(image: np.ndarray) -> float:
    """Standard deviation of the pixel noise of `image` (DN), robust to sparse texture.

    Immerkaer's estimator with a median instead of a mean: the image filtered by a kernel
    that cancels smooth intensity leaves white noise times 6, and 1.4826 times its median
    absolute value is a scale that the few textured pixels barely move.

    Parameters
    ----------
    image : (H, W) array
        Raw (not presmoothed) DN image.

    Returns
    -------
    sigma : float
        DN.

    References
    ----------
    .. [1] J. Immerkaer, "Fast noise variance estimation", Computer Vision and Image
       Understanding 64(2), 300-302, 1996.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> noisy = 1000 + rng.normal(0, 5.0, (256, 256)).astype(np.float32)
    >>> round(estimate_noise_dn(noisy), 1)
    5.0
    """
    filtered = cv2.filter2D(np.asarray(image, np.float32), -1, _NOISE_KERNEL)[1:-1, 1:-1]
    return float(1.4826 * np.median(np.abs(filtered[::2, ::2]))) / 6.0


@dataclass(frozen=True)
class _NoiseModel:
    """White pixel noise of the raw reference and image (DN^2), before the presmoothing."""

    variance_ref: float
    variance_img: float
    presmooth_sigma_px: float


def _predicted_error(
    jac: np.ndarray,
    w: np.ndarray,
    hessian: np.ndarray,
    points: _SamplePoints,
    shape: tuple[int, int],
    stride: int,
    noise: _NoiseModel,
    gain: float,
    norm: np.ndarray,
    homography: np.ndarray,
    n_grid: int = 16,
) -> float:
    """RMS over the frame (level px) of the homography error that the noise alone causes.

    The weighted Gauss-Newton solution moves by ``dtheta = A^-1 sum_i w_i J_i e_i`` for
    residual noise ``e``; its covariance is the sandwich ``A^-1 M A^-1`` with
    ``M = sum_ij w_i w_j J_i J_j^T cov(e_i, e_j)``. The residual noise is the two images'
    white noise (``var_ref + gain^2 var_img``) through the presmoothing Gaussian, so that
    samples closer than a few sigma are correlated: ``cov(d) = var exp(-d^2 / 4 sigma^2) /
    (4 pi sigma^2)``, a small convolution on the sample lattice. The 8 homography parameters'
    covariance (gain and offset marginalised) is propagated to the displacement of a grid of
    points over the frame.
    """
    variance = noise.variance_ref + gain**2 * noise.variance_img
    sigma = noise.presmooth_sigma_px
    if sigma > 0.3:
        radius = int(np.ceil(5.3 * sigma / stride))
        t = stride * np.arange(-radius, radius + 1, dtype=np.float64)
        k1 = np.exp(-(t**2) / (4 * sigma**2))
        kernel = (np.outer(k1, k1) / (4 * np.pi * sigma**2)).astype(np.float32)
    else:
        kernel = np.ones((1, 1), np.float32)
    scores = jac * w[None, :]  # (P, N)
    correlated = np.stack(
        [
            cv2.filter2D(
                row.reshape(points.grid_shape), -1, kernel, borderType=cv2.BORDER_CONSTANT
            ).ravel()
            for row in scores
        ]
    )
    meat = variance * (scores @ correlated.T).astype(np.float64)
    try:
        bread = np.linalg.inv(hessian)
    except np.linalg.LinAlgError:
        return float("inf")
    covariance = (bread @ meat @ bread)[:8, :8]
    # displacement (normalised units) of grid points per homography parameter
    rows, cols = shape
    ys, xs = np.mgrid[0 : rows - 1 : n_grid * 1j, 0 : cols - 1 : n_grid * 1j]
    xn = (norm[0, 0] * xs + norm[0, 2]).ravel()
    yn = (norm[1, 1] * ys + norm[1, 2]).ravel()
    h_n = norm @ homography @ np.linalg.inv(norm)
    h_n /= h_n[2, 2]
    den = h_n[2, 0] * xn + h_n[2, 1] * yn + 1.0
    un = (h_n[0, 0] * xn + h_n[0, 1] * yn + h_n[0, 2]) / den
    vn = (h_n[1, 0] * xn + h_n[1, 1] * yn + h_n[1, 2]) / den
    zero = np.zeros_like(xn)
    du = np.stack([xn, yn, np.ones_like(xn), zero, zero, zero, -un * xn, -un * yn]) / den
    dv = np.stack([zero, zero, zero, xn, yn, np.ones_like(xn), -vn * xn, -vn * yn]) / den
    variance_px = np.einsum("pn,pq,qn->n", du, covariance, du) + np.einsum(
        "pn,pq,qn->n", dv, covariance, dv
    )
    return float(np.sqrt(max(float(np.mean(variance_px)), 0.0)) / norm[0, 0])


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
        gain, offset = _least_squares_line(x_all[inliers], y_all[inliers], gain, offset)
    return gain, offset


def _least_squares_line(
    x: np.ndarray, y: np.ndarray, gain: float, offset: float
) -> tuple[float, float]:
    """Least-squares ``y ~= gain * x + offset`` in closed form, about the means (`gain`,
    `offset` are kept when x does not vary). The same line as ``np.polyfit(x, y, 1)``, whose
    SVD of the Vandermonde matrix costs ~100 times more on a frame's pixels."""
    x_mean, y_mean = float(x.mean()), float(y.mean())
    dx = x - x_mean
    spread = float(np.dot(dx, dx))
    if spread <= 0.0:
        return gain, offset
    slope = float(np.dot(dx, y - y_mean)) / spread
    return slope, y_mean - slope * x_mean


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
    # normalised convolution: half the window valid is plenty (clipped glints, shadow
    # edges and the frame border leave holes that a full-window rule would empty the fit by)
    ok = weight > 0.5
    if ok.sum() < 64:
        raise RegistrationError("too few usable pixels to fit the exposure")
    ref_lp = cv2.GaussianBlur(reference * valid, (0, 0), sigma_px)[ok] / weight[ok]
    img_lp = cv2.GaussianBlur(warped * valid, (0, 0), sigma_px)[ok] / weight[ok]
    step = max(1, ref_lp.size // 30_000)
    ref_lp, img_lp = ref_lp[::step].astype(np.float64), img_lp[::step].astype(np.float64)
    gain, offset = robust_line_fit(img_lp, ref_lp)
    for _ in range(6):  # Cauchy IRLS from the high-breakdown start (2x2 normal equations)
        r = ref_lp - (gain * img_lp + offset)
        scale = max(mad_sigma(r), 0.25)
        w = 1.0 / (1.0 + (r / (CAUCHY_C * scale)) ** 2)
        sw, sx, sy = w.sum(), (w * img_lp).sum(), (w * ref_lp).sum()
        sxx, sxy = (w * img_lp * img_lp).sum(), (w * img_lp * ref_lp).sum()
        det = sw * sxx - sx * sx
        if det <= 0:
            break
        gain, offset = (sw * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det
    return float(gain), float(offset)


# Fixed residual scale of the hypothesis cost on locally contrast-normalised images (unit
# local variance): the same yardstick for every hypothesis, unlike the LM's MAD scale.
HYPOTHESIS_SCALE = 0.5
# Registrations below this confidence are not trusted: flagged, and left out of merges.
CONFIDENCE_GATE = 0.5
# Distinct hypotheses must differ by more than this (full-resolution px, largest corner motion):
# a similarity refined on coarse levels misses the tilt by a few px at the corners, while rivals
# on periodic textures are a period (>= ~10 px) apart.
DISTINCT_HYPOTHESIS_PX = 6.0
# A relative cost margin below this, or a selection-level NCC below AMBIGUOUS_NCC, is doubt:
# the feature-based hypothesis is then tried too.
AMBIGUOUS_MARGIN = 0.15
# After the coarsest level, hypotheses whose NCC is below this fraction of the best's are
# dropped (not refined further).
PRUNE_NCC_FRACTION = 0.5
AMBIGUOUS_NCC = 0.6


@dataclass
class SharedReference:
    """What registering a stack's images to one reference computes of the reference alone
    (its noise, pyramids, contrast-normalised levels, lattice), computed once by whichever
    image needs it first: images are registered in threads, each would otherwise repeat it.

    Valid for one reference image and its weights only (`register_stack` makes one per
    stack).
    """

    _values: dict = field(default_factory=dict, repr=False)
    # re-entrant: a computation may itself ask for another shared value
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    def get(self, key: Hashable, compute: Callable[[], object]):
        """The value under `key`, from `compute()` on the first call."""
        with self._lock:
            if key not in self._values:
                self._values[key] = compute()
            return self._values[key]


@dataclass
class _Pyramids:
    """Everything one image pair's LM levels need, built once for all hypotheses."""

    ref: list[np.ndarray]
    img: list[np.ndarray]
    weights_ref: list[np.ndarray] | None
    weights_img: list[np.ndarray] | None
    shared: SharedReference = field(default_factory=lambda: SharedReference())
    # what identifies `ref` among the shared reference's pyramids
    ref_key: Hashable = None
    img_lcn: dict[int, np.ndarray] = field(default_factory=dict)

    def lcn(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        ref_lcn = self.shared.get(
            ("lcn", self.ref_key, level), lambda: local_contrast_normalise(self.ref[level])
        )
        if level not in self.img_lcn:
            self.img_lcn[level] = local_contrast_normalise(self.img[level])
        return ref_lcn, self.img_lcn[level]

    def weights(self, level: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        return (
            None if self.weights_ref is None else self.weights_ref[level],
            None if self.weights_img is None else self.weights_img[level],
        )


def _stride_for(shape: tuple[int, int], samples: int = 100_000) -> int:
    # ~100 000 sample pixels per level are plenty for 10 parameters
    return max(1, int(round(np.sqrt(shape[0] * shape[1] / samples))))


def _refine_similarity(
    pyramids: _Pyramids, homography: np.ndarray, from_level: int, to_level: int
) -> tuple[np.ndarray, list[dict]]:
    """Similarity LM on contrast-normalised levels `from_level` .. `to_level` (level-0 H).

    Coarse levels match locally contrast-normalised images: geometry only, blind to exposure
    and to cast shadows, whose edges dominate a low-resolution image and would otherwise pull
    the similarity and the photometry off together.
    """
    diagnostics = []
    h_level = homography_to_level(homography, from_level)
    for level in range(from_level, to_level - 1, -1):
        ref_level, img_level = pyramids.lcn(level)
        w_ref, w_img = pyramids.weights(level)
        h_level, _, _, diag = _level_lm(
            ref_level,
            img_level,
            h_level,
            1.0,
            0.0,
            "similarity",
            w_ref,
            max_iterations=40 if level == from_level else 12,
            tolerance_px=0.05,  # coarse levels only hand over a start inside the capture range
            stride=_stride_for(ref_level.shape),
            scale_floor=1e-3,
            weights_img=w_img,
        )
        diag["level"] = level
        diagnostics.append(diag)
        h_level = h_level / h_level[2, 2]
        if level > to_level:
            h_level = homography_to_level(homography_from_level(h_level, level), level - 1)
    return homography_from_level(h_level, to_level), diagnostics


def _hypothesis_score(
    pyramids: _Pyramids, homography: np.ndarray, level: int
) -> tuple[float, float, float]:
    """Fixed-scale Cauchy cost, NCC and overlap of a level-0 homography on one LCN level.

    Both are over the reference pixels the image covers (trusted ones where weights exist):
    the cost compares hypotheses (the same yardstick for all), the NCC says how well the best
    one explains the image.
    """
    ref_lcn, img_lcn = pyramids.lcn(level)
    h_level = homography_to_level(homography, level)
    stride = _stride_for(ref_lcn.shape, 40_000)
    points = _SamplePoints(ref_lcn.shape, stride)
    u, v = points.warp(h_level)
    rows, cols = ref_lcn.shape
    uf, vf = u.ravel(), v.ravel()
    valid = (uf >= 1) & (uf <= cols - 2) & (vf >= 1) & (vf <= rows - 2)
    overlap = float(valid.mean())
    w_ref, w_img = pyramids.weights(level)
    if w_ref is not None:
        valid &= w_ref[points.index] > 0.5
    if w_img is not None:
        valid &= _sample_at(w_img, u, v) > 0.5
    if valid.sum() < 64:
        return np.inf, 0.0, overlap
    ref_values = ref_lcn[points.index][valid]
    img_values = _sample_at(img_lcn, u, v)[valid]
    cost = _cauchy_cost(ref_values - img_values, np.ones(ref_values.shape, bool), HYPOTHESIS_SCALE)
    ncc = float(np.corrcoef(ref_values, img_values)[0, 1])
    return cost, (ncc if np.isfinite(ncc) else 0.0), overlap


@dataclass
class StartEvidence:
    """How the winning start was chosen, and how clearly.

    Attributes
    ----------
    source : str
        Where the winning hypothesis came from ("phase", "features", "given", "neighbour").
    n_hypotheses : int
        Distinct hypotheses compared (after refinement).
    margin : float
        Relative cost of the distinct runner-up over the winner, ``(c2 - c1) / c1``; inf
        when every hypothesis converged to the same solution.
    ncc : float
        Normalised cross-correlation of the contrast-normalised images at the selection level.
    selection_level : int
        Pyramid level the hypotheses were compared on.
    """

    source: str
    n_hypotheses: int
    margin: float
    ncc: float
    selection_level: int

    def to_dict(self) -> dict:
        return {
            "start_source": self.source,
            "n_hypotheses": self.n_hypotheses,
            "margin": None if not np.isfinite(self.margin) else round(self.margin, 4),
            "start_ncc": round(self.ncc, 4),
        }


def _choose_start(
    pyramids: _Pyramids,
    hypotheses: list[StartHypothesis],
    coarsest: int,
    selection_level: int,
    min_overlap: float,
    feature_level: int,
    reference_features: ImageFeatures | SharedFeatures | None,
    always_features: bool = False,
) -> tuple[np.ndarray, StartEvidence, list[dict]]:
    """Refine every hypothesis on the coarse levels, score all on `selection_level`, pick one.

    When the choice is in doubt (a close runner-up, or a poor match) the SIFT + MAGSAC
    hypothesis is added, refined from the selection level (it already carries the fine
    detail the coarse levels lose), and the choice is made again.
    """
    shape0 = pyramids.ref[0].shape
    refined: list[tuple[float, float, float, np.ndarray, str, list[dict]]] = []

    def add(
        homography: np.ndarray, source: str, from_level: int, diags_so_far: list | None = None
    ) -> None:
        h, diags = (
            _refine_similarity(pyramids, homography, from_level, selection_level + 1)
            if from_level > selection_level
            else (homography, [])
        )
        diags = (diags_so_far or []) + diags
        if not np.all(np.isfinite(h)):
            return
        cost, ncc, overlap = _hypothesis_score(pyramids, h, selection_level)
        if overlap < min_overlap or not np.isfinite(cost):
            return
        for k, (other_cost, *_rest) in enumerate(refined):
            if corner_distance(h, refined[k][3], shape0) < DISTINCT_HYPOTHESIS_PX:
                if cost < other_cost:
                    refined[k] = (cost, ncc, overlap, h, source, diags)
                return
        refined.append((cost, ncc, overlap, h, source, diags))

    # Every hypothesis is refined on the coarsest level first; only those that explain the
    # image about as well as the best one there (a periodic texture's rivals do, a stray peak
    # on rock does not) are refined further and compared on the selection level.
    first = []
    for hypothesis in hypotheses:
        if coarsest > selection_level:
            h, diags = _refine_similarity(
                pyramids, hypothesis.homography_ref_to_img, coarsest, coarsest
            )
            _, ncc, _ = _hypothesis_score(pyramids, h, coarsest)
        else:
            h, diags, ncc = hypothesis.homography_ref_to_img, [], 1.0
        if np.all(np.isfinite(h)):
            first.append((ncc, h, hypothesis.source, diags))
    best_ncc = max((f[0] for f in first), default=0.0)
    for ncc, h, source, diags in first:
        if ncc >= PRUNE_NCC_FRACTION * best_ncc:
            add(h, source, coarsest - 1, diags)

    def evidence() -> StartEvidence:
        refined.sort(key=lambda r: r[0])
        best = refined[0]
        margin = (refined[1][0] - best[0]) / max(best[0], 1e-9) if len(refined) > 1 else np.inf
        return StartEvidence(best[4], len(refined), float(margin), best[1], selection_level)

    def add_lattice_rivals() -> None:
        # a periodic reference admits rivals a lattice vector away from any solution: they
        # are the runner-ups that matter, whether or not a proposer found them
        best_h = refined[0][3]
        for v in lattice:
            for sign in (1.0, -1.0):
                shift = np.array([[1, 0, sign * v[0]], [0, 1, sign * v[1]], [0, 0, 1.0]])
                add(best_h @ shift, "lattice", selection_level)

    found_lattice = pyramids.shared.get(
        ("lattice", pyramids.ref_key, selection_level),
        lambda: lattice_vectors(pyramids.ref[selection_level]),
    )
    lattice = [v * 2.0**selection_level for v in found_lattice]
    current = None
    if refined:
        evidence()
        add_lattice_rivals()
        current = evidence()
    doubt = current is None or current.margin < AMBIGUOUS_MARGIN or current.ncc < AMBIGUOUS_NCC
    if doubt or always_features:
        scale_down = level_scaling(feature_level)
        ref_level = pyramids.ref[feature_level]
        found = feature_start(
            reference_features.get(ref_level)
            if isinstance(reference_features, SharedFeatures)
            else reference_features
            if reference_features is not None
            else ref_level,
            pyramids.img[feature_level],
        )
        if found is not None:
            h_feature = np.linalg.inv(scale_down) @ found[0].homography_ref_to_img @ scale_down
            add(h_feature / h_feature[2, 2], "features", selection_level)
        if refined:
            evidence()
            add_lattice_rivals()
            current = evidence()
    if current is None:
        raise RegistrationError("no start hypothesis overlaps the reference")
    return refined[0][3], current, refined[0][5]


def registration_confidence(*, ncc: float, margin: float, inlier_fraction: float) -> float:
    """Confidence (0..1) of one registration from independent pieces of evidence.

    The weakest piece decides: a registration is only as trustworthy as its worst sign.

    - ``ncc`` of the contrast-normalised images after alignment: a wrong alignment, an image
      of another target or a featureless pair correlates poorly (0.3 -> 0, 0.7 -> 1);
    - ``margin`` of the winning start over the distinct runner-up: two near-equal solutions
      (a period apart on a periodic texture) mean the choice could be wrong (0 -> 0, 0.2 -> 1;
      inf, no distinct competitor, -> 1);
    - ``inlier_fraction`` of the robust fit (0.3 -> 0, 0.6 -> 1).

    Parameters
    ----------
    ncc, margin, inlier_fraction : float

    Returns
    -------
    confidence : float

    Examples
    --------
    >>> registration_confidence(ncc=0.95, margin=float("inf"), inlier_fraction=0.9)
    1.0
    >>> registration_confidence(ncc=0.95, margin=0.05, inlier_fraction=0.9)
    0.25
    """
    pieces = (
        (ncc - 0.3) / 0.4,
        1.0 if not np.isfinite(margin) else margin / 0.2,
        (inlier_fraction - 0.3) / 0.3,
    )
    return float(np.clip(min(pieces), 0.0, 1.0))


def register_image(
    reference: np.ndarray,
    image: np.ndarray,
    *,
    initial_homography: np.ndarray | None = None,
    start_homographies: list[np.ndarray] | None = None,
    reference_features: ImageFeatures | SharedFeatures | None = None,
    shared_reference: SharedReference | None = None,
    n_hypotheses: int = 4,
    always_features: bool = False,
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
        The only starting point (ref -> img). By default the start is chosen among several
        hypotheses: the strongest distinct phase-correlation peaks on the coarsest level,
        `start_homographies`, and, when the choice is in doubt, SIFT matches + MAGSAC++ (see
        `mitk_ops.register_start`). Each is refined on the coarse levels and the one with the
        least robust cost on the first homography level wins; the margin to the runner-up is
        kept in ``Registration.start``.
    start_homographies : list of (3, 3) arrays, optional
        Further hypotheses (e.g. a neighbour's solution or the camera models' prediction).
    reference_features : ImageFeatures or SharedFeatures, optional
        The reference's SIFT features on the feature level, when a stack shares them.
    shared_reference : SharedReference, optional
        The reference's own intermediate results, when a stack shares them (the same
        `reference` and `weights_ref` for every call).
    n_hypotheses : int
        Phase-correlation peaks to try.
    always_features : bool
        Try the feature-based hypothesis even when the choice is clear (a second attempt).
    weights_ref : (H, W) float array in 0..1, optional
        Per reference pixel confidence (e.g. 0 across shadow boundaries).
    weights_img : (H, W) float array in 0..1, optional
        The same for the image's own pixels (looked up where each reference pixel lands).
    saturation_dn : float, "auto" or None
        Pixels at or above this level in either raw image (and 3 px around them, where the
        presmoothing spreads the clipping) get zero weight (see
        `mitk_ops.imageio.saturation_level`; "auto": the plateau a clipped sensor leaves).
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
        a 1.5 px blur removes that bias and costs nothing on band-limited data
        (docs/registration.md).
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
    shared = SharedReference() if shared_reference is None else shared_reference
    reference = np.asarray(reference, np.float32)
    image = np.asarray(image, np.float32)
    if reference.shape != image.shape:
        raise BadInputError(f"{name} has shape {image.shape}, the reference {reference.shape}")
    shared.get("checked", lambda: check_registrable(reference, "reference"))
    check_registrable(image, name)
    raw_reference, raw_image = reference, image
    level = saturation_level(saturation_dn, reference, image)
    if level is not None:
        # clipped plateaus carry no photometry: out, with a margin for the presmoothing
        given_weights_ref = weights_ref
        weights_ref = shared.get(
            ("unsaturated", level), lambda: _unsaturated(reference, level, given_weights_ref)
        )
        weights_img = _unsaturated(image, level, weights_img)
    levels = n_levels or n_levels_for(reference.shape)
    noise = _NoiseModel(
        shared.get("noise", lambda: estimate_noise_dn(raw_reference)) ** 2,
        estimate_noise_dn(raw_image) ** 2,
        max(presmooth_sigma_px, 0.0),
    )
    ref_key = (presmooth_sigma_px, levels)

    def reference_pyramid() -> list[np.ndarray]:
        smooth = raw_reference
        if presmooth_sigma_px > 0:
            smooth = cv2.GaussianBlur(raw_reference, (0, 0), presmooth_sigma_px)
        return gaussian_pyramid(smooth, levels)

    ref_pyr = shared.get(("pyramid", ref_key), reference_pyramid)
    if presmooth_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), presmooth_sigma_px)
    img_pyr = gaussian_pyramid(image, levels)
    trust_ref = weights_ref
    w_pyr = (
        None
        if weights_ref is None
        else shared.get(
            ("weights", level, levels),
            lambda: gaussian_pyramid(np.asarray(trust_ref, np.float32), levels),
        )
    )
    w_img_pyr = (
        None
        if weights_img is None
        else gaussian_pyramid(np.asarray(weights_img, np.float32), levels)
    )

    coarsest = levels - 1
    pyramids = _Pyramids(ref_pyr, img_pyr, w_pyr, w_img_pyr, shared, ref_key)
    selection_level = max(min(homography_levels, coarsest + 1) - 1, 0)
    if initial_homography is not None:
        hypotheses = [StartHypothesis(np.asarray(initial_homography, np.float64), "given", 0.0)]
    else:
        # the search runs one level below the coarsest (~50-100 px): a quarter of the cost
        search_down = level_scaling(coarsest + 1)
        hypotheses = [
            StartHypothesis(
                np.linalg.inv(search_down) @ h.homography_ref_to_img @ search_down,
                h.source,
                h.score,
            )
            for h in phase_correlation_starts(
                cv2.pyrDown(ref_pyr[coarsest]),
                cv2.pyrDown(img_pyr[coarsest]),
                n_hypotheses=n_hypotheses,
            )
        ]
    hypotheses += [
        StartHypothesis(np.asarray(h, np.float64), "neighbour", 0.0)
        for h in (start_homographies or [])
    ]
    feature_level = min(coarsest, max(0, int(np.ceil(np.log2(max(reference.shape) / 512)))))
    start_h, start, diagnostics = _choose_start(
        pyramids,
        hypotheses,
        coarsest,
        selection_level,
        min_overlap,
        feature_level,
        reference_features,
        always_features,
    )
    for diag in diagnostics:
        if diag["overlap"] < min_overlap:
            raise RegistrationError(
                f"{name} does not overlap the reference (only {diag['overlap']:.0%} of the "
                f"frame on pyramid level {diag['level']}; need {min_overlap:.0%})"
            )
    total_iterations = sum(d["iterations"] for d in diagnostics)
    converged = False
    h_level = homography_to_level(start_h, selection_level)
    gain, offset = 1.0, 0.0
    for level in range(selection_level, -1, -1):
        ref_level, img_level = ref_pyr[level], img_pyr[level]
        if level == selection_level:
            # the paper's intensity model from here on, started by a high-breakdown fit
            warped, grid = _warp(img_level, h_level, ref_level.shape)
            inside = _inside(grid, img_level.shape)
            if inside.sum() < 16:
                raise RegistrationError(f"{name} does not overlap the reference")
            gain, offset = robust_line_fit(warped[inside], ref_level[inside])
        h_level, gain, offset, diag = _level_lm(
            ref_level,
            img_level,
            h_level,
            gain,
            offset,
            "homography",
            None if w_pyr is None else w_pyr[level],
            max_iterations=12,
            tolerance_px=tolerance_px if level == 0 else 0.05,
            stride=_stride_for(ref_level.shape),
            scale_floor=0.5,
            weights_img=None if w_img_pyr is None else w_img_pyr[level],
            noise=noise if level == 0 else None,
        )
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
    refined = _refine_under_exposure_field(
        ref_pyr,
        img_pyr,
        homography,
        gain,
        offset,
        None if w_pyr is None else w_pyr[0],
        None if w_img_pyr is None else w_img_pyr[0],
        tolerance_px,
        noise,
    )
    if refined is not None:
        homography, diag = refined
        diag["level"] = 0
        diagnostics.append(diag)
        total_iterations += diag["iterations"]
        homography = homography / homography[2, 2]
    final = diagnostics[-1]
    _check_plausible(homography, gain, final, reference.shape, name)
    # Photometry: the raw image resampled into the reference grid first, so that every blur
    # after it (the pyramid, the fit's low-pass) is the same filter on the scene for both. The
    # pyramids above blur each image in its own grid, and the images of a stack differ in
    # magnification: on fine periodic texture that alone biases the gain by several percent.
    photo_level = min(1, levels - 1)
    # Lanczos: bilinear interpolation damps the texture by an amount that varies with the
    # sub-pixel phase, which on high-contrast stripes biased the gain by up to 1 %
    warped0, grid0 = _warp(raw_image, homography, raw_reference.shape, cv2.INTER_LANCZOS4)
    valid0 = _inside(grid0, raw_image.shape).astype(np.float32)
    # only fully trusted pixels: shadow edges and clipped plateaus would bias the exposure
    if weights_ref is not None:
        valid0 *= np.asarray(weights_ref, np.float32) > 0.9
    if weights_img is not None:
        valid0 *= (
            _warp(np.asarray(weights_img, np.float32), homography, raw_reference.shape)[0] > 0.9
        )
    ref_photo = shared.get(
        ("photometry level", photo_level),
        lambda: gaussian_pyramid(raw_reference, photo_level + 1)[photo_level],
    )
    warped = gaussian_pyramid(warped0, photo_level + 1)[photo_level]
    valid = gaussian_pyramid(valid0, photo_level + 1)[photo_level] > 0.99
    if valid.sum() < 64:
        raise RegistrationError(f"{name}: too few usable pixels to fit the exposure")
    gain_lp, offset_lp = photometric_fit(ref_photo, warped, valid, sigma_px=8.0 / 2**photo_level)
    _, ncc, _ = _hypothesis_score(pyramids, homography, selection_level)
    predicted = final.get("predicted_error_px")
    flags = []
    if predicted is not None and predicted > PRECISION_TARGET_PX:
        flags.append(
            f"low texture: the noise alone leaves a predicted {predicted:.3f} px RMS error "
            f"(target {PRECISION_TARGET_PX} px); merged, but only this precise"
        )
    return Registration(
        homography_ref_to_img=homography,
        gain=gain_lp,
        offset=offset_lp,
        # the photometry's resampled image and trusted pixels are residual_rms's
        rms_dn=_inlier_rms(raw_reference, warped0, valid0 > 0, gain_lp, offset_lp),
        overlap=final["overlap"],
        converged=converged,
        iterations=total_iterations,
        inlier_fraction=final["inlier_fraction"],
        levels=diagnostics,
        start=start,
        ncc=ncc,
        confidence=registration_confidence(
            ncc=ncc, margin=start.margin, inlier_fraction=final["inlier_fraction"]
        ),
        flags=flags,
        predicted_error_px=predicted,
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
    return _inlier_rms(reference, warped, valid, gain, offset)


def _inlier_rms(
    reference: np.ndarray, warped: np.ndarray, valid: np.ndarray, gain: float, offset: float
) -> float:
    """`residual_rms` of an image already resampled on the reference grid (`valid`: the
    trusted overlapping pixels)."""
    residual = reference - (gain * warped + offset)
    weights, _ = _robust_weights(residual, valid)
    inliers = weights > 0.5
    return float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("inf")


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


# Tolerance of the scale consistency check (relative scale): relief makes the fitted plane, and
# so the scale, differ by tenths of a percent between images; a wrong solution is off by more.
SCALE_CONSISTENCY_TOLERANCE = 0.02


def homography_scale(homography: np.ndarray) -> float:
    """Linear scale of a homography at the origin's affine part, ``sqrt(det(H[:2, :2]))``."""
    return float(np.sqrt(abs(np.linalg.det(homography[:2, :2] / homography[2, 2]))))


def scale_consistency(
    registrations: list[Registration],
    reference_index: int,
    camera_distances_mm: list[float],
) -> list[float | None]:
    """Each image's departure (relative scale) from what the stack's geometry predicts.

    Along one axis the homography's scale follows the camera distance: for a plane at depth
    ``Z`` from the reference, ``s_i = Z / (Z - (D_ref - D_i))``, so ``1 - 1 / s_i = k (D_ref -
    D_i)`` exactly, with ``k = 1 / Z``. ``k`` is fitted robustly (median of the images' own
    ratios) so that one wrong image cannot move it.

    Parameters
    ----------
    registrations : list of Registration
    reference_index : int
    camera_distances_mm : list of float
        Camera-to-target distance of every image (from the labels or arm poses).

    Returns
    -------
    list of float or None
        ``|1 - 1 / s_i - k (D_ref - D_i)|`` per image (~ relative scale error); None for the
        reference, failed images and images at the reference's distance.
    """
    d_ref = camera_distances_mm[reference_index]
    ratios = {}
    for i, reg in enumerate(registrations):
        step = d_ref - camera_distances_mm[i]
        if i != reference_index and not reg.is_failed and abs(step) > 1e-3:
            ratios[i] = ((1.0 - 1.0 / homography_scale(reg.homography_ref_to_img)) / step, step)
    if not ratios:
        return [None] * len(registrations)
    slope = float(np.median([r for r, _ in ratios.values()]))
    return [
        None
        if i not in ratios
        else abs(
            1.0
            - 1.0 / homography_scale(registrations[i].homography_ref_to_img)
            - slope * ratios[i][1]
        )
        for i in range(len(registrations))
    ]


def _apply_consistency(registration: Registration, departure: float | None) -> None:
    if departure is None:
        return
    registration.consistency = departure
    score = 1.0 - departure / (2 * SCALE_CONSISTENCY_TOLERANCE)
    if departure > SCALE_CONSISTENCY_TOLERANCE:
        registration.flags.append(
            f"scale departs from the stack's by {departure:.2%} (tolerance "
            f"{SCALE_CONSISTENCY_TOLERANCE:.1%}): inconsistent with its neighbours"
        )
    registration.confidence = float(np.clip(min(registration.confidence, score), 0.0, 1.0))


def _flag_low_confidence(registration: Registration) -> None:
    if not registration.trusted and not registration.is_failed:
        registration.flags.append(
            f"confidence {registration.confidence:.2f} below {CONFIDENCE_GATE} "
            f"(ncc {registration.ncc:.2f}, start margin "
            f"{'inf' if registration.start is None else f'{registration.start.margin:.2f}'}, "
            f"inliers {registration.inlier_fraction:.0%})"
        )


def register_stack(
    images: list[np.ndarray],
    reference_index: int = 0,
    *,
    weights: list[np.ndarray | None] | None = None,
    names: list[str] | None = None,
    camera_distances_mm: list[float] | None = None,
    progress: Callable[[int, int], None] | None = None,
    workers: int | None = None,
    prepare: Callable[[int], tuple[np.ndarray, np.ndarray | None]] | None = None,
    **options,
) -> list[Registration]:
    """Register every image of a stack to the reference image, each with a confidence.

    Each image is registered directly against the reference (no chaining, so errors do not
    accumulate along the stack), from several start hypotheses (`register_image`). An image
    that cannot be registered at all gets a failed registration (confidence 0, the reason in
    its flags) instead of stopping the stack; `trusted_indices` decides what the stack can
    still be used for. With camera distances the stack is checked for consistency (scale
    against distance, `scale_consistency`); an image that disagrees, or whose confidence is
    below `CONFIDENCE_GATE`, is solved once more with its neighbours' solutions and the
    feature-based hypothesis as extra starts, and flagged if it still disagrees.

    Parameters
    ----------
    images : list of (H, W) arrays
    reference_index : int
    weights : list of (H, W) arrays or None, optional
        Per-image confidence in 0..1, each in its own image's grid (e.g. 0 on that image's
        shadow boundary); None entries mean full trust.
    names : list of str, optional
        For error messages (file names).
    camera_distances_mm : list of float, optional
        Camera-to-target distances (mm), enabling the consistency check.
    progress : callable(done, total), optional
    workers : int, optional
        Threads registering images at once (default: one per core).
    prepare : callable(i) -> (image, weights), optional
        Per-image work that decides what is registered, run on the worker thread just before
        image i is registered, the reference's first on the calling thread (e.g. the shadow
        check and correction, `mitk_ops.process.process_stack`): its image and weights
        replace ``images[i]`` and ``weights[i]``. It runs once per image, so a pure-Python
        step overlaps with the other threads' registrations instead of preceding them all.
    **options
        Passed to `register_image`.

    Returns
    -------
    list of Registration, in input order (the reference's is the identity).
    """
    n = len(images)
    names = check_stack(images, reference_index, names)
    images = list(images)
    weights = list(weights or [None] * n)
    if prepare is not None:
        images[reference_index], weights[reference_index] = prepare(reference_index)
    reference = np.asarray(images[reference_index], np.float32)
    weights_ref = weights[reference_index]
    results: list[Registration | None] = [None] * n
    results[reference_index] = Registration.identity()
    others = [i for i in range(n) if i != reference_index]
    options.setdefault("reference_features", SharedFeatures())
    options.setdefault("shared_reference", SharedReference())

    def solve(i: int, **extra) -> Registration:
        try:
            return register_image(
                reference,
                images[i],
                weights_ref=weights_ref,
                weights_img=weights[i],
                name=names[i],
                **options,
                **extra,
            )
        except RegistrationError as exc:
            return Registration.failed(str(exc).removeprefix(f"{names[i]}: "))

    def prepare_and_solve(i: int) -> Registration:
        images[i], weights[i] = prepare(i)
        return solve(i)

    registered = map_in_threads(
        solve if prepare is None else prepare_and_solve,
        others,
        workers=workers,
        progress=progress,
        total=n,
        already_done=1,
    )
    for i, registration in registered.items():
        results[i] = registration
    if camera_distances_mm is not None:
        for i, departure in enumerate(
            scale_consistency(results, reference_index, camera_distances_mm)
        ):
            _apply_consistency(results[i], departure)
    for i in others:
        if results[i].trusted:
            continue
        neighbours = sorted(
            (j for j in others if j != i and results[j].trusted),
            key=lambda j: (
                abs(j - i)
                if camera_distances_mm is None
                else abs(camera_distances_mm[j] - camera_distances_mm[i])
            ),
        )[:2]
        retry = solve(
            i,
            start_homographies=[results[j].homography_ref_to_img for j in neighbours],
            always_features=True,
        )
        if camera_distances_mm is not None and not retry.is_failed:
            trial = list(results)
            trial[i] = retry
            _apply_consistency(
                retry, scale_consistency(trial, reference_index, camera_distances_mm)[i]
            )
        if retry.confidence > results[i].confidence:
            results[i] = retry
    for i in others:
        _flag_low_confidence(results[i])
    return results  # type: ignore[return-value]


def trusted_indices(
    registrations: list[Registration], reference_index: int, names: list[str] | None = None
) -> list[int]:
    """The images a stack's products may use; raise when the stack itself is not trustworthy.

    Parameters
    ----------
    registrations : list of Registration
    reference_index : int
    names : list of str, optional
        File names for the message.

    Returns
    -------
    list of int
        Indices of the trusted images, the reference included.

    Raises
    ------
    RegistrationError
        Fewer than two trusted images, or at most half of the others trusted (then the
        reference itself is doubtful: it matches its own stack no better than a stranger).
    """
    names = names or [f"image {i}" for i in range(len(registrations))]
    others = [i for i in range(len(registrations)) if i != reference_index]
    trusted = [i for i in others if registrations[i].trusted]
    doubtful = [i for i in others if i not in trusted]
    detail = "; ".join(
        f"{names[i]}: {registrations[i].flags[-1] if registrations[i].flags else 'doubtful'}"
        for i in doubtful
    )
    if not trusted:
        raise RegistrationError(
            f"no image registers to the reference {names[reference_index]} with confidence "
            f">= {CONFIDENCE_GATE} ({detail})"
        )
    if len(others) >= 3 and len(trusted) * 2 <= len(others):
        raise RegistrationError(
            f"the reference {names[reference_index]} is doubtful: only {len(trusted)} of "
            f"{len(others)} images register to it with confidence >= {CONFIDENCE_GATE} ({detail})"
        )
    return sorted([reference_index, *trusted])

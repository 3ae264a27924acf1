"""Parallax removal: dense subpixel correspondence after the homography.

The paper's iterative window correlation: warp the image by the current correspondence
estimate, compare it with the reference over windows at the 3x3 integer shifts around zero,
fit a quadratic to the cost basin for the subpixel minimum, compose that correction into the
estimate, and repeat until the corrections are negligible. Because every iteration measures a
small residual shift of an already aligned image, the quadratic's bias towards integer shifts
vanishes as the iteration converges. Coarse to fine on a pyramid, so parallax of several pixels
is found with the same 3x3 search.

Corrections are smoothed by normalised convolution with the fit's curvature as confidence:
low-texture pixels take the estimate of their textured neighbourhood (or keep the coarser
level's) instead of noise.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.defocus import (
    blur_stack,
    equalise_defocus,
    extend_blur_stack,
    refine_relative_blur,
)
from mitk_ops.errors import BadInputError
from mitk_ops.parallel import map_in_threads
from mitk_ops.pyramid import gaussian_pyramid, homography_grid, homography_to_level, outside_image
from mitk_ops.robust import mad_sigma, median

# Bump when the results change for the same inputs: the pipeline's caches and the
# catalog's "stale" status key on it.
ALGORITHM_VERSION = "parallax-1.4"

# `estimate_parallax`'s default: compare each pair at equal defocus (`mitk_ops.defocus`)
EQUALISE_DEFOCUS = True

# the 3x3 integer shifts (dx, dy) the costs are compared at, dx fastest
_SHIFTS = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


@dataclass
class ParallaxResult:
    """Dense correspondence of one image to the reference.

    Attributes
    ----------
    correspondence_map : (H, W, 2) float32
        ``(x, y)`` in the image of every reference pixel; NaN where the image does not see it.
    parallax : (H, W, 2) float32
        Map minus the homography's prediction (px).
    confidence : (H, W) float32
        0..1: how well the local texture pins the correspondence (1 = as good as the median
        textured pixel). Low-confidence pixels carry smoothed/filled values.
    residual_dn, homography_residual_dn : float
        Robust RMS (1.4826 MAD, DN) of ``I_ref - (gain I_img(map) + offset)`` through this
        map and through the homography alone (see `warp_residual`).
    flags : list of str
        Why the map is not trusted (`check_stack_parallax`); empty when it is.
    notes : list of str
        What the check changed without distrusting the image (a map replaced by the
        homography's where the correlation made the alignment worse).
    iterations : list of int
        Correlation iterations per pyramid level (coarse to fine).
    final_update_px : float
        Median correction of the last iteration.
    """

    correspondence_map: np.ndarray
    parallax: np.ndarray
    confidence: np.ndarray
    iterations: list[int]
    final_update_px: float
    residual_dn: float = 0.0
    homography_residual_dn: float = 0.0
    flags: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @classmethod
    def identity(cls, shape: tuple[int, int]) -> ParallaxResult:
        """The reference's own result: the identity map, no parallax, full confidence."""
        grid = homography_grid(np.eye(3), shape)
        return cls(grid, np.zeros_like(grid), np.ones(shape, np.float32), [], 0.0)

    @property
    def trusted(self) -> bool:
        """No flag: the map may be merged."""
        return not self.flags

    @property
    def magnitude(self) -> np.ndarray:
        """Parallax magnitude (H, W) float32 in px."""
        return np.hypot(self.parallax[..., 0], self.parallax[..., 1])


# Rows of the full-resolution images `correlate_3x3` works on at a time: a band's nine squared
# differences and window sums stay in the cache instead of streaming through memory as whole
# frames.
_BAND_ROWS = 128


def _band_costs(
    reference: np.ndarray,
    padded: np.ndarray,
    masks: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    window_px: int,
    stride: int,
    first: int,
    out: np.ndarray,
) -> None:
    """`correlate_3x3`'s nine window costs for its output rows ``first .. first + len(out[0])``.

    Parameters
    ----------
    reference : (H, W) float array
    padded : (H + 2, W + 2) float array of the same type
        The warped image with a replicated 1-pixel border.
    masks : (valid, valid as float, padded float valid), or None when every pixel is valid
    window_px, stride : int
        As in `correlate_3x3`.
    first : int
        The band's first output row.
    out : (9, n, w) float32
        The band of the costs, written doubled (`_quadratic_minimum` takes them so: a power of
        two scales every step of its arithmetic exactly, and the halving is saved).

    Notes
    -----
    Output row i sits on image row ``stride * i``; its costs average the windows at rows
    ``stride * i`` and ``stride * i - dy`` (edges replicated), so the band needs the window
    sums of rows ``stride * first - 1 ..`` one past its last, and those need the differences
    of `window_px // 2` more rows on either side. The box filter reflects at the band's own
    edges, which are the image's wherever they coincide (the same border as on the whole
    frame) and beyond the rows kept otherwise.
    """
    rows, cols = reference.shape
    n, out_cols = out.shape[1:]
    reach = window_px // 2
    top, bottom = stride * first - 1, stride * (first + n - 1) + 2  # window-sum rows, unclipped
    lo, hi = max(0, top - reach), min(rows, bottom + reach)  # difference rows
    diff = np.empty((hi - lo, cols), reference.dtype)
    # window sums with a replicated 1-pixel border: summed[j + 1, x + 1] is row lo + j, column x
    summed = np.empty((hi - lo + 2, cols + 2), reference.dtype)
    cost = summed[1:-1, 1:-1]
    centre_row = stride * first - lo + 1
    centre = summed[centre_row::stride, 1::stride][:n, :out_cols]
    spans = [] if masks is None else _masked_spans(masks[0], lo, hi)
    for k, (dx, dy) in enumerate(_SHIFTS):
        rows_shifted = slice(1 + dy + lo, 1 + dy + hi)
        cv2.subtract(reference[lo:hi], padded[rows_shifted, 1 + dx : 1 + dx + cols], dst=diff)
        cv2.multiply(diff, diff, dst=diff)
        for start, stop in spans:  # elsewhere both masks are ones
            _, valid_f, padded_valid = masks
            diff[:, start:stop] *= valid_f[lo:hi, start:stop]
            diff[:, start:stop] *= padded_valid[rows_shifted, 1 + dx + start : 1 + dx + stop]
        cv2.blur(diff, (window_px, window_px), dst=cost)
        if not (dx or dy):
            np.multiply(centre, 2, out=out[k])
            continue
        # centre the window on the midpoints of the compared pixel pairs (x, x + d): the
        # average of the windows at x and x - d (here their sum). A window fixed on the
        # reference's pixels sums different pixel pairs for +d and -d, and their difference
        # (the squared texture gradient at the window's edges) biases the subpixel minimum
        # even where the images agree exactly, by up to ~0.04 px on sharp periodic texture.
        if top < 0:
            summed[0, 1:-1] = summed[1, 1:-1]
        if bottom > rows:
            summed[-1, 1:-1] = summed[-2, 1:-1]
        summed[:, 0] = summed[:, 1]
        summed[:, -1] = summed[:, -2]
        behind = summed[centre_row - dy :: stride, 1 - dx :: stride][:n, :out_cols]
        np.add(centre, behind, out=out[k])


def _masked_spans(valid: np.ndarray, lo: int, hi: int) -> list[tuple[int, int]]:
    """Column ranges outside which both of `_band_costs`' masks are ones on rows ``lo .. hi``.

    The columns with an invalid pixel within a pixel of the band (either mask looks one pixel
    away), widened by a pixel: at most a run from the left edge and one spanning the rest.
    """
    rows, cols = valid.shape
    bad = ~valid[max(0, lo - 1) : min(rows, hi + 1)].all(axis=0)
    if not bad.any():
        return []
    bad[1:] |= bad[:-1].copy()
    bad[:-1] |= bad[1:].copy()
    bad_columns = np.flatnonzero(bad)
    good_columns = np.flatnonzero(~bad)
    if bad[0] and good_columns.size:  # a run from the left edge, then whatever remains
        left = int(good_columns[0])
        rest = bad_columns[bad_columns > left]
        return [(0, left)] + ([(int(rest[0]), int(rest[-1]) + 1)] if rest.size else [])
    return [(int(bad_columns[0]), int(bad_columns[-1]) + 1)]


def _quadratic_minimum(costs: np.ndarray, shift: np.ndarray, curvature: np.ndarray) -> None:
    """Fit ``c + b . d + d' A d`` to the costs at the 3x3 shifts `_SHIFTS` and find its minimum.

    Parameters
    ----------
    costs : (9, h, w) float32
        Twice the costs, in the order of `_SHIFTS` (`_band_costs`).
    shift : (h, w, 2) float32
        The minimum, clipped to +-1 px (0 where the fit has none), written.
    curvature : (h, w) float32
        The smaller eigenvalue of the fit's Hessian (0 where it has no minimum), written.
    """
    c = costs
    # the least-squares fit on the 3x3 grid in closed form: sums over its columns (dx = -1,
    # 0, 1) and rows (dy = -1, 0, 1) give the slopes and the second differences
    left, centre_x, right = c[0] + c[3] + c[6], c[1] + c[4] + c[7], c[2] + c[5] + c[8]
    top, centre_y, bottom = c[0] + c[1] + c[2], c[3] + c[4] + c[5], c[6] + c[7] + c[8]
    bx = (right - left) / np.float32(6)
    by = (bottom - top) / np.float32(6)
    # Hessian [[hxx, hxy], [hxy, hyy]] = [[2 a_xx, a_xy], [a_xy, 2 a_yy]]
    hxx = (left + right - 2 * centre_x) / np.float32(3)
    hyy = (top + bottom - 2 * centre_y) / np.float32(3)
    hxy = (c[0] - c[2] - c[6] + c[8]) / np.float32(4)
    det = hxx * hyy - hxy * hxy  # 4 x that of the costs
    positive = (det > 4e-6) & (hxx > 0)
    safe_det = np.where(positive, det, np.float32(1))
    # minimum: H d = -b
    for k, solution in enumerate((hxy * by - hyy * bx, hxy * bx - hxx * by)):
        solution /= safe_det
        bounded = np.where(positive, solution, np.float32(0))
        np.maximum(bounded, -1, out=bounded)
        np.minimum(bounded, 1, out=shift[..., k])
    trace_half = (hxx + hyy) / np.float32(2)
    root = trace_half * trace_half - det
    np.sqrt(np.maximum(root, 0, out=root), out=root)
    np.subtract(trace_half, root, out=curvature)
    np.copyto(curvature, np.float32(0), where=~positive)
    curvature *= np.float32(0.5)  # of the costs themselves


def correlate_3x3(
    reference: np.ndarray,
    warped: np.ndarray,
    valid: np.ndarray,
    window_px: int,
    stride: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Subpixel shift d per pixel with ``reference(x) ~= warped(x + d)`` from windowed SSD.

    Parameters
    ----------
    reference, warped : (H, W) float32
        Photometrically matched images on the same grid.
    valid : (H, W) bool
        Pixels with data in `warped`.
    window_px : int
        Side of the square (box) correlation window, odd.
    stride : int
        Return results every `stride` pixels (the windows still use every pixel).

    Returns
    -------
    shift : (H, W, 2) float32
        Subpixel minimum of the fitted quadratic, clipped to +-1 px.
    curvature : (H, W) float32
        Smaller eigenvalue of the quadratic's Hessian (DN^2 per px^2): the confidence.
    """
    rows, cols = reference.shape
    out_shape = (-(-rows // stride), -(-cols // stride))
    dtype = np.result_type(reference, warped)
    reference = np.asarray(reference, dtype)
    # padded once for all nine shifts (edge replication)
    padded = cv2.copyMakeBorder(np.asarray(warped, dtype), 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    everywhere = bool(valid.all())  # then the masks are ones: nothing to multiply by
    masks = None
    if not everywhere:
        valid_f = valid.astype(dtype)
        masks = valid, valid_f, cv2.copyMakeBorder(valid_f, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    band = max(1, _BAND_ROWS // stride)
    costs = np.empty((9, band, out_shape[1]), np.float32)  # one band's, reused
    shift = np.empty(out_shape + (2,), np.float32)
    curvature = np.empty(out_shape, np.float32)
    for first in range(0, out_shape[0], band):
        n = min(band, out_shape[0] - first)
        _band_costs(reference, padded, masks, window_px, stride, first, costs[:, :n])
        _quadratic_minimum(costs[:, :n], shift[first : first + n], curvature[first : first + n])
    if not everywhere:
        # only windows entirely on data (the erosion of `valid` by the window)
        window_valid = cv2.erode(valid.astype(np.uint8), np.ones((window_px, window_px), np.uint8))
        np.copyto(curvature, np.float32(0), where=window_valid[::stride, ::stride] == 0)
    return shift, curvature


def smooth_by_confidence(
    field: np.ndarray, confidence: np.ndarray, sigma_px: float, min_weight: float = 0.2
) -> np.ndarray:
    """Confidence-weighted Gaussian average of a (H, W, C) field, with a push-pull fill.

    Normalised convolution at `sigma_px`; where the confident pixels within reach carry less
    than `min_weight` (low texture, e.g. a featureless grain), the value blends into the
    normalised convolution of ever coarser pyramid levels, so holes of any size take their
    surroundings' value instead of zero or noise.
    """
    weight = cv2.GaussianBlur(confidence, (0, 0), sigma_px)
    numerators = [
        cv2.GaussianBlur(field[..., c] * confidence, (0, 0), sigma_px)
        for c in range(field.shape[-1])
    ]
    local = np.stack([n / np.maximum(weight, 1e-12) for n in numerators], axis=-1)
    if float(weight.min()) >= min_weight:
        return local
    fill = _push_pull(np.stack(numerators, axis=-1), weight)
    alpha = np.clip(weight / min_weight, 0.0, 1.0)[..., None]
    return (alpha * local + (1 - alpha) * fill).astype(np.float32)


def smooth_by_confidence_polynomial(
    field: np.ndarray,
    confidence: np.ndarray,
    sigma_px: float,
    *,
    order: int = 2,
    min_weight: float = 0.2,
    ridge: float = 0.1,
) -> np.ndarray:
    """Normalised convolution of order 1 or 2 of a (H, W, C) field: a local polynomial fit.

    Each value is the intercept of the confidence- and Gaussian-weighted least-squares plane
    (order 1) or quadric (order 2) ``f(x + t) ~= a + b . t (+ t' C t)`` around it. The
    zeroth-order average (`smooth_by_confidence`) is pulled towards the centroid of the
    confident pixels where they are spread unevenly (grout lines of tiles, a few grains in
    dust) and flattens the relief's curvature by ``sigma^2 / 2`` times the Laplacian; the
    fit is exact for a plane (quadric), so the field can be smoothed over a wider window
    against noise without flattening the relief. `ridge` (relative to the powers of
    ``sigma_px``) damps the higher terms where the confident pixels do not pin them (all on
    a line). Holes are filled as in `smooth_by_confidence`. From ``sigma_px >= 4`` (8) the
    fit runs on a copy 2 (4) times smaller, the result being smooth on that scale, and is
    interpolated back.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    confidence = np.ascontiguousarray(confidence, np.float32)
    weighted = [np.ascontiguousarray(field[..., c] * confidence) for c in range(field.shape[-1])]
    down = 2 if sigma_px >= 8 else 1 if sigma_px >= 4 else 0
    for _ in range(down):
        confidence = cv2.pyrDown(confidence)
        weighted = [cv2.pyrDown(w) for w in weighted]
    fitted = _polynomial_fit(confidence, weighted, sigma_px / 2**down, order, min_weight, ridge)
    if not down:
        return fitted
    return _resample_field(fitted, field.shape[:2], 0.5**down)


def _polynomial_fit(
    confidence: np.ndarray,
    weighted: list[np.ndarray],
    sigma_px: float,
    order: int,
    min_weight: float,
    ridge: float,
) -> np.ndarray:
    """`smooth_by_confidence_polynomial` on the confidence and the confidence-weighted field
    channels (``field[..., c] * confidence``), at this resolution."""
    radius = int(np.ceil(3 * sigma_px))
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (t / sigma_px) ** 2)
    g /= g.sum()
    kernels = [(t**p * g).astype(np.float32) for p in range(2 * order + 1)]
    # monomials t_x^i t_y^j of the fit
    basis = [(i, total - i) for total in range(order + 1) for i in range(total, -1, -1)]

    def moment(image: np.ndarray, px: int, py: int) -> np.ndarray:
        return cv2.sepFilter2D(
            image, cv2.CV_32F, kernels[px], kernels[py], borderType=cv2.BORDER_CONSTANT
        )

    cache: dict[tuple[int, int], np.ndarray] = {}
    for ix, iy in basis:
        for jx, jy in basis:
            key = (ix + jx, iy + jy)
            if key not in cache:
                cache[key] = moment(confidence, *key)
    s0 = cache[0, 0]
    ok = s0 > 1e-6 * max(float(s0.max()), 1e-12)
    unpinned = None if ok.all() else ~ok  # the identity there: the mean is taken instead
    # the normal equations, unknowns first and pixels last (each coefficient one plane); the
    # ridge is added in float32, the elimination runs in float64
    n = len(basis)
    normal = np.empty((n, n) + confidence.shape, np.float64)
    for i, (ix, iy) in enumerate(basis):
        for j, (jx, jy) in enumerate(basis):
            entry = cache[ix + jx, iy + jy]
            if i == j and i:
                entry = entry + np.float32(ridge * sigma_px ** (2 * (ix + iy))) * s0
            normal[i, j] = entry
    if unpinned is not None:
        normal[:, :, unpinned] = np.eye(n)[:, :, None]
    rhs = np.empty((n, len(weighted)) + confidence.shape, np.float64)
    for i, (bx, by) in enumerate(basis):
        for c, w in enumerate(weighted):
            rhs[i, c] = moment(w, bx, by)
    # the weighted means' numerators, before the elimination overwrites them
    numerators = np.stack(list(rhs[0].astype(np.float32)), axis=-1)
    intercept = np.moveaxis(_intercepts(normal, rhs), 0, -1)
    mean = numerators / np.maximum(s0, 1e-12)[..., None]
    out = np.where(ok[..., None], intercept, mean).astype(np.float32)
    if float(s0.min()) >= min_weight:
        return out
    fill = _push_pull(numerators, s0)
    alpha = np.clip(s0 / min_weight, 0.0, 1.0)[..., None]
    return (alpha * out + (1 - alpha) * fill).astype(np.float32)


def _intercepts(normal: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """First unknown of every pixel's system ``normal x = rhs``: (n, n, ...), (n, C, ...) ->
    (C, ...) float32.

    Gaussian elimination of the unknowns n-1 .. 1, vectorised over the pixels (each step one
    array operation over all of them), in float64; the systems are symmetric positive
    definite (moments of a positive weight, ridged), so no pivoting is needed. Only the
    intercept is wanted: no back substitution. Many times faster than a batched
    `np.linalg.solve`, whose per-matrix overhead dominates on 6 x 6 systems. `normal` and
    `rhs` (float64) are overwritten.
    """
    n = normal.shape[0]
    a, b = normal, rhs
    for k in range(n - 1, 0, -1):
        inverse_pivot = 1.0 / a[k, k]
        for i in range(k):
            factor = a[i, k] * inverse_pivot
            # the remaining block stays symmetric: only its upper triangle is updated and read
            a[i, i:k] -= factor * a[i:k, k]
            b[i] -= factor * b[k]
    return (b[0] / a[0, 0]).astype(np.float32)


def _push_pull(numerator: np.ndarray, weight: np.ndarray, min_weight: float = 0.2) -> np.ndarray:
    """Fill a weighted field everywhere from coarser levels (pull down, push up)."""
    if min(weight.shape) <= 4 or float(weight.min()) >= min_weight:
        return numerator / np.maximum(weight, 1e-12)[..., None]
    coarse_num = cv2.pyrDown(numerator)
    coarse_w = cv2.pyrDown(weight)
    if coarse_num.ndim == 2:
        coarse_num = coarse_num[..., None]
    coarse = _push_pull(coarse_num, coarse_w, min_weight)
    up = cv2.resize(coarse, (weight.shape[1], weight.shape[0]), interpolation=cv2.INTER_LINEAR)
    if up.ndim == 2:
        up = up[..., None]
    here = numerator / np.maximum(weight, 1e-12)[..., None]
    alpha = np.clip(weight / min_weight, 0.0, 1.0)[..., None]
    return alpha * here + (1 - alpha) * up


def _map_jacobian_times(
    correspondence_map: np.ndarray, shift: np.ndarray, spacing: int
) -> np.ndarray:
    """(dM/dx) d: how the map M moves when sampled at x + d instead of x (first order).

    The new map is ``M'(x) = M(x + d(x))`` (the image location whose warped value matched
    ref(x)). Finite differences of the smooth map on a grid of `spacing` level pixels; unlike
    resampling M with `cv2.remap`, free of its 1/32-pixel quantisation of positions, which
    would random-walk the map by ~0.02 px per iteration.
    """
    out = np.empty_like(shift)
    shift_x, shift_y = np.ascontiguousarray(shift[..., 0]), np.ascontiguousarray(shift[..., 1])
    for c in range(2):
        # np.gradient: central differences inside, one-sided on the field's border
        d_dy, d_dx = np.gradient(np.ascontiguousarray(correspondence_map[..., c]), spacing)
        d_dx *= shift_x
        d_dy *= shift_y
        np.add(d_dx, d_dy, out=out[..., c])
    return out


def estimate_parallax(
    reference: np.ndarray,
    image: np.ndarray,
    homography_ref_to_img: np.ndarray,
    gain: float = 1.0,
    offset: float = 0.0,
    *,
    n_levels: int = 3,
    window_px: int = 11,
    smoothing_px: float = 18.0,
    max_iterations: int = 6,
    tolerance_px: float = 0.01,
    fine_stride: int = 2,
    coarse_iterations: int = 1,
    weights_ref: np.ndarray | None = None,
    local_gain_sigma_px: float = 16.0,
    smoothing_order: int = 2,
    defocus_equalisation: bool = EQUALISE_DEFOCUS,
    reference_blur_stack: list[np.ndarray] | None = None,
    reference_blur_lock: threading.Lock | None = None,
) -> ParallaxResult:
    """Dense correspondence map of `image` to `reference`, starting from a homography.

    Parameters
    ----------
    reference, image : (H, W) array
        DN images of equal shape.
    homography_ref_to_img : (3, 3) array
        From registration (docs/design.md direction).
    gain, offset : float
        Registration photometry, ``I_ref ~= gain * I_img + offset``.
    n_levels : int
        Pyramid levels for the coarse-to-fine search (3 handles ~8 px of parallax).
    window_px : int
        Correlation window side at full resolution (halved, kept odd, per coarser level).
    smoothing_px : float
        Gaussian sigma of the confidence-weighted smoothing of the parallax field.
    smoothing_order : int
        0: weighted mean (`smooth_by_confidence`); 1 or 2: local plane or quadric
        (`smooth_by_confidence_polynomial`), which does not flatten the relief's slopes and
        curvature and so can smooth the noise over a wider window (tuning zoo at 10-15 mm:
        map error 0.04-0.08 px -> 0.02-0.06 px).
    max_iterations : int
        Iterations on the finest level at most (it stops earlier once the update is
        negligible).
    coarse_iterations : int
        Iterations on each coarser level.
    tolerance_px : float
        Stop a level when the median correction falls below this (level pixels).
    fine_stride : int
        On the finest level the parallax field is solved every `fine_stride` pixels (the
        window costs still use every pixel) and interpolated: it is smooth on that scale.
    weights_ref : (H, W) float array in 0..1, optional
        Extra confidence per reference pixel (e.g. 0 across shadow boundaries).
    local_gain_sigma_px : float
        Scale of the local exposure correction (`_local_gain`; 0 = none): vignetting that
        moves with the arm leaves an intensity gradient that would shift the windows.
    defocus_equalisation : bool
        On the finest level, compare the pair with the sharper side blurred to the other's
        defocus (`mitk_ops.defocus`), its relative blur estimated from the pair and refined
        at every iteration: between differently defocused images the window correlation is
        biased at strong edges (tuning zoo at full resolution, 11-15 mm of relief: worst
        image's map error 0.034-0.071 px -> 0.019-0.028 px).
    reference_blur_stack : list of (H, W) float32, optional
        `mitk_ops.defocus.blur_stack` of `reference`, when the caller compares several images
        with it (computed here otherwise); it may be cut short (down to ``[reference]``): it
        is extended, in place, as far as the pairs need (`mitk_ops.defocus.extend_blur_stack`).
    reference_blur_lock : threading.Lock, optional
        Held while `reference_blur_stack` grows, when other threads share it.

    Returns
    -------
    ParallaxResult
    """
    reference = np.asarray(reference, np.float32)
    image = np.asarray(image, np.float32)
    if reference.shape != image.shape:
        raise BadInputError(
            f"image shape {image.shape} differs from the reference {reference.shape}"
        )
    homography = np.asarray(homography_ref_to_img, np.float64)
    ref_pyr = gaussian_pyramid(reference, n_levels)
    img_pyr = gaussian_pyramid(image, n_levels)
    w_pyr = (
        None
        if weights_ref is None
        else gaussian_pyramid(np.asarray(weights_ref, np.float32), n_levels)
    )
    coarsest = n_levels - 1
    if smoothing_order:

        def smoother(values: np.ndarray, weights: np.ndarray, sigma_px: float) -> np.ndarray:
            return smooth_by_confidence_polynomial(
                values, weights, sigma_px, order=smoothing_order
            )

    else:
        smoother = smooth_by_confidence
    # The unknown is the parallax field p (map minus the homography), kept on a "field grid":
    # every level pixel, except on the finest level where every `fine_stride`-th one suffices
    # (p is smoothed over `smoothing_px` anyway) while the correlation still uses every pixel.
    field = np.zeros((1, 1, 2), np.float32)
    relative_blur: np.ndarray | None = None
    last_compared: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
    confidence_field = np.ones((1, 1), np.float32)
    iterations: list[int] = []
    update = np.inf
    for level in range(coarsest, -1, -1):
        ref_l, img_l = ref_pyr[level], img_pyr[level]
        stride = fine_stride if level == 0 else 1
        field_shape = (-(-ref_l.shape[0] // stride), -(-ref_l.shape[1] // stride))
        if level == coarsest:
            field = np.zeros(field_shape + (2,), np.float32)
        else:
            # the previous field is on the level-above grid, in that level's pixel units: its
            # pixel j is this level's pixel 2j, i.e. field-grid pixel 2j / stride
            field = _resample_field(field, field_shape, stride / 2.0) * np.float32(2.0)
        prediction = homography_grid(homography_to_level(homography, level), ref_l.shape)
        prediction_field = np.ascontiguousarray(prediction[::stride, ::stride])
        window = max(5, (window_px >> level) | 1)
        sigma = max(1.5, smoothing_px / 2**level / stride)
        rows, cols = img_l.shape
        count = 0
        # coarser levels hand their estimate down after one pass: the finer level corrects
        # whatever remains, and only the finest level iterates until the update is negligible
        for _ in range(max_iterations if level == 0 else coarse_iterations):
            count += 1
            correspondence = prediction + _resample_field(field, ref_l.shape, 1.0 / stride)
            # the (x, y) map as one two-channel array: no copies of its planes
            warped = cv2.remap(
                img_l, correspondence, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
            warped *= gain
            warped += offset
            # inside the image's outer pixel centres in x and in y
            valid = cv2.inRange(correspondence, (0, 0), (cols - 1, rows - 1)).astype(bool)
            if local_gain_sigma_px:
                if count == 1:  # smooth and slow: once per level
                    exposure = _local_gain(
                        ref_l, warped, valid, max(2.0, local_gain_sigma_px / 2**level)
                    )
                warped *= exposure
            compared_ref, compared_img = ref_l, warped
            if defocus_equalisation and level == 0:
                if reference_blur_stack is None:  # the reference does not move: blurred once,
                    # as far as the pairs need (before each equalisation)
                    reference_blur_stack = [ref_l]
                # the image's blurs only as far as it is the sharper anywhere
                warped_blurs = None
                if relative_blur is None:  # the first pass: from the pair as it is, refined
                    relative_blur = refine_relative_blur(
                        ref_l, warped, valid, np.zeros(ref_l.shape, np.float32)
                    )
                    # the stack serves this pass's two equalisations
                    warped_blurs = blur_stack(warped, max_variance_px2=-float(relative_blur.min()))
                    extend_blur_stack(
                        reference_blur_stack, float(relative_blur.max()), lock=reference_blur_lock
                    )
                    last_compared = equalise_defocus(
                        reference_blur_stack, warped_blurs, relative_blur
                    )
                # refined on the pair last compared (the estimate hardly depends on the
                # hundredths of a pixel the map has moved since)
                relative_blur = refine_relative_blur(*last_compared, valid, relative_blur)
                if warped_blurs is None:
                    warped_blurs = [warped]
                extend_blur_stack(warped_blurs, max_variance_px2=-float(relative_blur.min()))
                extend_blur_stack(
                    reference_blur_stack, float(relative_blur.max()), lock=reference_blur_lock
                )
                compared_ref, compared_img = equalise_defocus(
                    reference_blur_stack, warped_blurs, relative_blur
                )
                last_compared = (compared_ref, compared_img)
            shift, curvature = correlate_3x3(
                compared_ref, compared_img, valid, window, stride=stride
            )
            confidence_field = _normalise_confidence(curvature)
            if w_pyr is not None:
                confidence_field *= w_pyr[level][::stride, ::stride]
            # Regularise the accumulated parallax, not only this iteration's correction: the
            # window measurement cannot see map errors finer than the window, so unsmoothed
            # jitter would add up over the iterations instead of being corrected.
            correction = _map_jacobian_times(prediction_field + field, shift, stride)
            new_field = smoother(field + correction, confidence_field, sigma)
            step = new_field - field
            field = new_field
            magnitude = np.hypot(step[..., 0], step[..., 1])
            valid_field = valid[::stride, ::stride]
            # (the median partitions its own copy)
            update = (
                median(magnitude[valid_field], overwrite_input=True) if valid_field.any() else 0.0
            )
            if (
                update < tolerance_px
                and float(np.percentile(magnitude, 99, overwrite_input=True)) < 10 * tolerance_px
            ):
                break
        iterations.append(count)

    # `prediction` is the finest level's: the homography's own grid
    correspondence = prediction + _resample_field(field, reference.shape, 1.0 / fine_stride)
    confidence = _resample_field(confidence_field[..., None], reference.shape, 1.0 / fine_stride)
    outside = outside_image(correspondence, image.shape)
    correspondence.reshape(-1, 2)[np.flatnonzero(outside)] = np.nan
    parallax = correspondence - prediction
    return ParallaxResult(
        correspondence_map=correspondence,
        parallax=parallax,
        confidence=np.where(outside, 0.0, confidence[..., 0]).astype(np.float32),
        iterations=iterations,
        final_update_px=update,
    )


def _local_gain(
    reference: np.ndarray, warped: np.ndarray, valid: np.ndarray, sigma_px: float
) -> np.ndarray:
    """Smooth gain field ``G`` with ``reference ~= G * warped`` (ratio of local means).

    The registration's photometry is one gain and offset per image, but vignetting fixed to
    the camera moves over the scene with the arm: the residual exposure then varies across
    the frame, and an intensity gradient inside a correlation window shifts its minimum.
    Means over `sigma_px` are blind to the defocus and the small misalignment the correlation
    corrects.
    """
    valid_f = valid.astype(np.float32)
    # on a copy 4x smaller (the field is smooth over sigma_px >= 2), then upsampled
    down = 2 if sigma_px >= 8 else 0
    planes = [valid_f, reference * valid_f, warped * valid_f]
    for _ in range(down):
        planes = [cv2.pyrDown(p) for p in planes]
    weight, ref_mean, img_mean = (
        cv2.GaussianBlur(p, (0, 0), sigma_px / 2**down) for p in planes
    )
    ok = (weight > 0.1) & (img_mean > 1e-3 * weight) & (ref_mean > 1e-3 * weight)
    gain = np.clip(np.where(ok, ref_mean / np.where(ok, img_mean, 1.0), 1.0), 0.5, 2.0)
    if down:
        gain = cv2.resize(gain, (valid.shape[1], valid.shape[0]), interpolation=cv2.INTER_LINEAR)
    return gain.astype(np.float32)


def _resample_field(field: np.ndarray, shape: tuple[int, int], factor: float) -> np.ndarray:
    """Sample a (h, w, C) field on a grid of `shape` whose pixel x sits at ``x * factor`` of the
    field's grid (pyrDown convention: field pixel j at target pixel j / factor). Values are not
    scaled. Identity when the shapes agree and factor is 1."""
    if factor == 1.0 and field.shape[:2] == tuple(shape):
        return field
    rows, cols = shape
    # bilinear at exact positions, one channel at a time: OpenCV's single-channel affine warp
    # is many times faster than its remap of a multi-channel array
    affine = np.array([[factor, 0.0, 0.0], [0.0, factor, 0.0]])
    planes = [
        cv2.warpAffine(
            np.ascontiguousarray(field[..., c], np.float32),
            affine,
            (cols, rows),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        for c in range(field.shape[-1])
    ]
    return cv2.merge(planes).reshape(shape + (field.shape[-1],))


def _normalise_confidence(curvature: np.ndarray) -> np.ndarray:
    """Curvature scaled so the median textured pixel has confidence 1 (clipped to 0..1)."""
    textured = curvature[curvature > 0]
    if textured.size == 0:
        return np.zeros_like(curvature)
    samples = textured[:: max(1, textured.size // 100_000)]
    reference_level = median(samples, overwrite_input=True)
    return np.clip(curvature / max(reference_level, 1e-12), 0.0, 1.0).astype(np.float32)


# A map whose residual exceeds the homography's by this factor made things worse; one whose
# residual exceeds the median of the stack's other maps by NEIGHBOUR_RESIDUAL_RATIO is an outlier.
WORSE_THAN_HOMOGRAPHY = 1.15
NEIGHBOUR_RESIDUAL_RATIO = 3.0


def lowpass_for_residual(image: np.ndarray, sigma_px: float = 1.5) -> np.ndarray:
    """The Gaussian low-pass `warp_residual` compares images through, as float32."""
    return cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), sigma_px)


def warp_residual(
    reference: np.ndarray,
    image: np.ndarray,
    correspondence_map: np.ndarray,
    gain: float,
    offset: float,
    *,
    sigma_px: float = 1.5,
    presmoothed: bool = False,
    sample_step: int = 4,
) -> float:
    """Robust RMS (DN) of ``I_ref - (gain I_img(map) + offset)`` over the pixels the map sees.

    Both images are low-passed by `sigma_px` first, so that sensor noise and the finest
    defocus differences count less than misplaced texture. The scale is 1.4826 x the median
    absolute residual, so a shadow or a dust grain cannot dominate it; its medians are taken
    over every `sample_step`-th seen pixel (a scale needs far fewer than a million samples,
    and the low-passed residuals of neighbours are correlated anyway).

    Parameters
    ----------
    reference, image : (H, W) arrays (DN)
    correspondence_map : (H, W, 2) float32
    gain, offset : float
        Photometry from registration.
    sigma_px : float
    presmoothed : bool
        The images are already low-passed by `sigma_px` (`lowpass_for_residual`; a stack
        blurs its reference once for all maps).
    sample_step : int
        Stride over the seen pixels (in raster order) of the samples of the medians.

    Returns
    -------
    residual : float
        DN; inf when the map sees nothing.
    """
    if presmoothed:
        ref = np.asarray(reference, np.float32)
        img = np.asarray(image, np.float32)
    else:
        ref = lowpass_for_residual(reference, sigma_px)
        img = lowpass_for_residual(image, sigma_px)
    # the samples: every `sample_step`-th seen pixel in raster order, and only they are warped
    samples = np.flatnonzero(np.isfinite(correspondence_map[..., 0]))[:: max(1, sample_step)]
    if samples.size == 0:
        return float("inf")
    # remapped as rows of 1024 (OpenCV's images are narrower than 2^15), the last one padded
    # ((x, y) pairs gathered as single complex64 items, and remapped as a two-channel map)
    pairs = np.ascontiguousarray(correspondence_map, np.float32).reshape(-1).view(np.complex64)
    block = np.zeros(-(-samples.size // 1024) * 1024, np.complex64)
    np.take(pairs, samples, out=block[: samples.size])
    warped = cv2.remap(
        img,
        block.view(np.float32).reshape(-1, 1024, 2),
        None,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).reshape(-1)[: samples.size]
    residual = ref.reshape(-1)[samples] - (gain * warped + offset)
    return mad_sigma(residual)


def check_stack_parallax(results: list[ParallaxResult], reference_index: int) -> None:
    """Fall back to the homography where a map made the alignment worse; flag outliers.

    A map whose residual exceeds its homography's by `WORSE_THAN_HOMOGRAPHY` is replaced by
    the homography's map (noted). A map whose residual is over `NEIGHBOUR_RESIDUAL_RATIO`
    times the median of the stack's other maps is flagged: its image must not be merged.

    Parameters
    ----------
    results : list of ParallaxResult
        With ``residual_dn`` and ``homography_residual_dn`` set; changed in place.
    reference_index : int
    """
    others = [i for i in range(len(results)) if i != reference_index]
    for i in others:
        r = results[i]
        if r.residual_dn > WORSE_THAN_HOMOGRAPHY * max(r.homography_residual_dn, 1e-6):
            # the correlation made things worse (a flat or featureless target): the
            # homography alone is the better map, and the image stays in the merge
            r.notes.append(
                f"parallax map discarded: it left {r.residual_dn:.1f} DN residual, the "
                f"homography alone {r.homography_residual_dn:.1f} DN"
            )
            r.correspondence_map = r.correspondence_map - r.parallax
            r.parallax = np.where(np.isfinite(r.parallax), 0.0, r.parallax).astype(np.float32)
            r.residual_dn = r.homography_residual_dn
        rest = [results[j].residual_dn for j in others if j != i]
        if rest and r.residual_dn > NEIGHBOUR_RESIDUAL_RATIO * max(float(np.median(rest)), 1e-6):
            r.flags.append(
                f"parallax residual {r.residual_dn:.1f} DN is over {NEIGHBOUR_RESIDUAL_RATIO:g}x "
                f"the other images' median ({float(np.median(rest)):.1f} DN)"
            )


def estimate_stack_parallax(
    images: list[np.ndarray],
    registrations: list,
    reference_index: int = 0,
    *,
    weights_ref: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
    workers: int | None = None,
    **options,
) -> list[ParallaxResult]:
    """`estimate_parallax` for every image of a stack (the reference gets the identity map).

    Parameters
    ----------
    images : list of (H, W) arrays
    registrations : list of `mitk_ops.register.Registration`
    reference_index : int
    weights_ref : (H, W) array, optional
    progress : callable(done, total), optional
    workers : int, optional
        Threads working on images at once (default: one per core).
    **options
        Passed to `estimate_parallax`.

    Returns
    -------
    list of ParallaxResult
        In stack order; every map's residual is measured and doubtful maps are flagged
        (`check_stack_parallax`): their images must not be merged.
    """
    reference = np.asarray(images[reference_index], np.float32)
    reference_lowpass = lowpass_for_residual(reference)
    if options.get("defocus_equalisation", EQUALISE_DEFOCUS):  # one stack for every pair
        # (grown by the pairs as far as they need it)
        options.setdefault("reference_blur_stack", [reference])
        options.setdefault("reference_blur_lock", threading.Lock())  # the images' threads

    def one(i: int) -> ParallaxResult:
        if i == reference_index:
            return ParallaxResult.identity(reference.shape)
        reg = registrations[i]
        result = estimate_parallax(
            reference,
            images[i],
            reg.homography_ref_to_img,
            reg.gain,
            reg.offset,
            weights_ref=weights_ref,
            **options,
        )
        image_lowpass = lowpass_for_residual(images[i])
        result.residual_dn = warp_residual(
            reference_lowpass,
            image_lowpass,
            result.correspondence_map,
            reg.gain,
            reg.offset,
            presmoothed=True,
        )
        result.homography_residual_dn = warp_residual(
            reference_lowpass,
            image_lowpass,
            result.correspondence_map - result.parallax,
            reg.gain,
            reg.offset,
            presmoothed=True,
        )
        return result

    results = map_in_threads(one, list(range(len(images))), workers=workers, progress=progress)
    ordered = [results[i] for i in range(len(images))]
    check_stack_parallax(ordered, reference_index)
    return ordered

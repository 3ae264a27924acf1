"""Cast-shadow detection and removal (the toolkit's shadow section, with seamless edges).

Three steps, each usable on its own, and `remove_shadow` running all of them:

1. `fit_histogram_mixture`: a two-Gaussian mixture (shadow, lit) fitted by EM on the
   intensity histogram, with a bimodality test, so an image without a shadow says so.
2. `label_shadow`: the MAP binary labelling of an MRF whose data term is the mixture's log
   posterior ratio and whose prior is a contrast-sensitive Potts term, solved exactly by a
   graph cut (PyMaxflow's grid API). `label_shadow_ml` is the pixel-wise labelling it improves
   on (`count_isolated` measures the difference).
3. `correct_shadow`: a linear photometric transform of the shadowed pixels, fitted on the
   image (texture contrast and mean matched on either side of the boundary, locally), applied
   through a soft matte estimated across the penumbra (`estimate_matte`), so pixels near the
   edge get only the part of the correction their partial shadow needs.

The shadow model is the one `mitk_ops.simulate_shadow.apply_shadow` simulates: with the matte
``m`` (0 lit .. 1 full shadow), the transmission ``t`` (diffuse skylight left in the shadow)
and an additive ``o``::

    observed = lit * (1 - m * (1 - t)) + m * o

The correction is stated, like registration's photometric model, as ``lit = gain * observed
+ offset`` in full shadow (``gain = 1 / t``, ``offset = -o / t``); across the penumbra it is
the exact inverse of the model::

    lit = (gain * observed + m * offset) / (gain - m * (gain - 1))

How the matte is found (the part beyond the original toolkit, whose binary correction left
bright and dark fringes along every shadow edge): the graph-cut boundary is only
pixel-accurate and wanders with the texture, and a matte error of a few hundredths already
costs tens of DN. The penumbra's width and the boundary's sub-pixel position are therefore
fitted to the image itself, by averaging intensity along long stretches of the edge, where
texture cancels and the blurred step remains: the cut's contour is split into straight edges
(cast shadows of the arm and the rover are bounded by straight-ish edges; curved boundaries
become many short ones), each long edge is re-fitted as a line in 32 px windows, corners are
re-intersected, and the silhouette is rendered with sub-pixel coverage and blurred by the
fitted penumbra (a shadow edge is the occluder's silhouette blurred by the sun's disc).
Once the correction is fitted, the whole outline is fitted again at once, every line from
all of its pixels against the corrected scene (`mitk_ops.shadow_outline.refine_outline`),
which more than halves the matte's error in the penumbra.

`boundary_weights` gives registration and merging per-pixel weights that are zero on the
shadow edge, so the edge neither drags the homography nor wins the sharpness contest.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import maxflow
import numpy as np
from scipy.special import ndtr

from mitk_ops.errors import BadInputError
from mitk_ops.shadow_outline import (
    _intersect,
    _Line,
    _project,
    _strip_pixels,
    blur_coverage,
    refine_outline,
    render_matte,
)

#: Products of another version are stale (backfill redoes them). 1.1: the whole outline
#: fitted at once (`mitk_ops.shadow_outline`). 1.2: its lines pass through their rendered
#: corners, merges and prunings checked against the image, coarse first on full frames.
ALGORITHM_VERSION = "shadow-1.2"

__all__ = [
    "ALGORITHM_VERSION",
    "EdgeProfile",
    "MatteFit",
    "MixtureFit",
    "ShadowCorrection",
    "ShadowResult",
    "absorb_small_regions",
    "apply_correction",
    "boundary_weights",
    "contrast_weights",
    "correct_shadow",
    "count_isolated",
    "default_label_binning",
    "estimate_matte",
    "fit_edge_profile",
    "fit_histogram_mixture",
    "label_shadow",
    "label_shadow_ml",
    "remove_shadow",
    "shadow_data_cost",
    "signed_distance",
]

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)
# Data costs are clipped: a single pixel's evidence never outweighs this many nats, so the
# prior can still overrule a hot pixel or an outlier.
_MAX_DATA_COST = 8.0
# 10-90 % rise distance of a Gaussian-blurred step, in sigmas
_PENUMBRA_PER_SIGMA = 2.0 * 1.2815516
# the matte is within 1 % of 0 or 1 beyond this many sigmas from the edge
_BAND_SIGMAS = 2.33
# penumbrae at least this wide (Gaussian sigma) are fitted on binned pixels
_BINNED_OUTLINE_SIGMA_PX = 2.0
# frames at least this big are full MI frames (1024 px; binned ones and test scenes are not):
# they are cut on 2 x 2 blocks, and their outline is fitted on pixels binned twice as much
# first, then for at most `_FINE_ITERATIONS` steps at the fit's own binning
_FULL_FRAME_PX = 768
_FINE_ITERATIONS = 6
# outlines of more lines than this per 512 px of frame side, or with fewer than this share
# of them fitted as lines, are curved: not refined as a whole
_MAX_OUTLINE_LINES = 48
_MIN_FITTED_SHARE = 0.25


# --------------------------------------------------------------------------- mixture (EM)


@dataclass(frozen=True)
class MixtureFit:
    """Two-Gaussian mixture of intensities; component 0 is the shadow (darker), 1 the lit.

    Attributes
    ----------
    weights, means, sigmas : (2,) float64 ndarray
        Mixing proportions (sum 1), means (DN) and standard deviations (DN).
    bimodality : float
        Ashman's D, ``|mu1 - mu0| * sqrt(2) / sqrt(s0**2 + s1**2)``; above 2 the two modes
        are separated.
    valley_ratio : float
        Lowest mixture density between the means over the lower of the densities at the
        means (1 = no dip).
    is_bimodal : bool
        The histogram holds two populations, by the tests of `fit_histogram_mixture`.
    reason : str
        Why it is not bimodal ("" when it is).
    threshold : float
        Intensity (DN) between the means where both posteriors are equal.
    log_likelihood : float
        Mean log-likelihood per pixel at convergence (nats).
    n_iter, n_pixels : int
        EM iterations used; pixels in the histogram.
    """

    weights: np.ndarray
    means: np.ndarray
    sigmas: np.ndarray
    bimodality: float
    valley_ratio: float
    is_bimodal: bool
    reason: str
    threshold: float
    log_likelihood: float
    n_iter: int
    n_pixels: int

    def to_dict(self) -> dict:
        """JSON-serialisable summary (DN units)."""
        return {
            "weights": [float(x) for x in self.weights],
            "means_dn": [float(x) for x in self.means],
            "sigmas_dn": [float(x) for x in self.sigmas],
            "bimodality_ashman_d": float(self.bimodality),
            "valley_ratio": float(self.valley_ratio),
            "is_bimodal": bool(self.is_bimodal),
            "reason": self.reason,
            "threshold_dn": float(self.threshold),
            "log_likelihood_per_px": float(self.log_likelihood),
            "n_iter": int(self.n_iter),
            "n_pixels": int(self.n_pixels),
        }


def _component_log_density(values, weights, means, sigmas):
    """``log(w_k N(v; mu_k, s_k))``, shape ``(2, len(values))``."""
    v = np.asarray(values, np.float64)[None]
    return (
        np.log(weights)[:, None]
        - np.log(sigmas)[:, None]
        - _LOG_SQRT_2PI
        - 0.5 * ((v - means[:, None]) / sigmas[:, None]) ** 2
    )


def _otsu_split(centres: np.ndarray, counts: np.ndarray) -> int:
    """Index of the last bin of the lower class by Otsu's criterion."""
    w0 = np.cumsum(counts)
    m0 = np.cumsum(counts * centres)
    total, mtotal = w0[-1], m0[-1]
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (m0 * total - mtotal * w0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    return int(np.argmax(between[:-1]))


def fit_histogram_mixture(
    image: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    n_bins: int = 256,
    max_iter: int = 200,
    tol: float = 1e-7,
    min_separation: float = 2.0,
    min_weight: float = 0.01,
    max_valley_ratio: float = 0.8,
) -> MixtureFit:
    """Fit a two-Gaussian mixture to the intensity histogram by EM.

    EM runs on the histogram's bin centres weighted by their counts, not on every pixel:
    with a few hundred bins, each narrower than either component, the fit is the same and
    ~50x faster.

    Parameters
    ----------
    image : (H, W) array
        Intensities in DN.
    valid : (H, W) bool array, optional
        Pixels to use (e.g. without saturated or missing ones); all when omitted.
    n_bins : int
        Histogram bins across the 0.05-99.95 percentile range of the valid pixels.
    max_iter, tol : int, float
        EM stops after `max_iter` iterations or when the mean log-likelihood changes by less
        than `tol` nats.
    min_separation : float
        Smallest Ashman's D of a shadow/lit histogram.
    min_weight : float
        Smallest fraction of the pixels either population must hold.
    max_valley_ratio : float
        The mixture density must dip between the means to this fraction of the lower mode:
        two populations, not one skewed one.

    Returns
    -------
    MixtureFit
        Component 0 is the darker (shadow) population. A flat image or one with too few
        valid pixels gives ``is_bimodal=False`` with the reason, never an exception.
    """
    values = np.asarray(image, np.float32)
    values = values[valid] if valid is not None else values.ravel()
    values = values[np.isfinite(values)]
    n = int(values.size)
    if n < 64:
        return _degenerate_fit(values, "too few valid pixels")
    # percentiles of a subsample: the range only sets the bins
    lo, hi = (float(x) for x in np.percentile(values[:: max(1, n // 200_000)], [0.05, 99.95]))
    if not hi - lo > 1e-6 * max(1.0, abs(hi)):
        return _degenerate_fit(values, "flat image (no intensity variation)")
    bin_width = (hi - lo) / n_bins
    index = ((values - np.float32(lo)) * np.float32(1.0 / bin_width)).astype(np.int64)
    inside = (index >= 0) & (index < n_bins)
    counts = np.bincount(index[inside], minlength=n_bins).astype(np.float64)
    centres = lo + (np.arange(n_bins) + 0.5) * bin_width
    total = counts.sum()

    # initialisation: Otsu's split gives each side's weight, mean and spread
    k = _otsu_split(centres, counts)
    sides = [slice(0, k + 1), slice(k + 1, None)]
    weights = np.array([counts[s].sum() for s in sides]) / total
    means = np.array([np.average(centres[s], weights=counts[s] + 1e-12) for s in sides])
    sigmas = np.array(
        [
            np.sqrt(np.average((centres[s] - m) ** 2, weights=counts[s] + 1e-12))
            for s, m in zip(sides, means, strict=True)
        ]
    )
    # a component narrower than a bin is an artefact of binning, not a population
    sigma_floor = 0.5 * bin_width
    sigmas = np.maximum(sigmas, sigma_floor)
    weights = np.clip(weights, 1e-6, 1.0)
    weights /= weights.sum()

    previous = -np.inf
    log_likelihood = -np.inf
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 (n_iter is reported)
        log_p = _component_log_density(centres, weights, means, sigmas)
        log_norm = np.logaddexp(log_p[0], log_p[1])
        resp = np.exp(log_p - log_norm) * counts
        log_likelihood = float((log_norm * counts).sum() / total)
        nk = resp.sum(axis=1) + 1e-12
        weights = np.clip(nk / total, 1e-6, 1.0)
        weights /= weights.sum()
        means = (resp * centres).sum(axis=1) / nk
        # Sheppard's correction: binning adds bin_width**2 / 12 to each variance
        var = (resp * (centres[None] - means[:, None]) ** 2).sum(axis=1) / nk
        sigmas = np.sqrt(np.maximum(var + bin_width**2 / 12.0, sigma_floor**2))
        if abs(log_likelihood - previous) < tol:
            break
        previous = log_likelihood

    order = np.argsort(means)
    weights, means, sigmas = weights[order], means[order], sigmas[order]
    separation = float(abs(means[1] - means[0]) * np.sqrt(2.0) / np.sqrt((sigmas**2).sum()))
    grid = np.linspace(means[0], means[1], 1025)
    log_p = _component_log_density(grid, weights, means, sigmas)
    diff = log_p[0] - log_p[1]
    crossing = np.flatnonzero(np.diff(np.sign(diff)) != 0)
    threshold = float(grid[crossing[0]] if crossing.size else grid[np.argmin(np.abs(diff))])
    density = np.exp(log_p).sum(axis=0)
    valley_ratio = float(density.min() / min(density[0], density[-1]))

    reason = ""
    if weights.min() < min_weight:
        reason = f"one population holds only {weights.min():.1%} of the pixels"
    elif separation < min_separation:
        reason = f"histogram not bimodal (Ashman's D {separation:.2f} < {min_separation})"
    elif valley_ratio > max_valley_ratio:
        reason = f"no dip between the modes (valley/peak {valley_ratio:.2f})"
    return MixtureFit(
        weights=weights,
        means=means,
        sigmas=sigmas,
        bimodality=separation,
        valley_ratio=valley_ratio,
        is_bimodal=not reason,
        reason=reason,
        threshold=threshold,
        log_likelihood=log_likelihood,
        n_iter=int(n_iter),
        n_pixels=n,
    )


def _degenerate_fit(values: np.ndarray, reason: str) -> MixtureFit:
    mean = float(values.mean()) if values.size else 0.0
    sigma = max(float(values.std()) if values.size else 0.0, 1e-3)
    return MixtureFit(
        weights=np.array([0.5, 0.5]),
        means=np.array([mean, mean]),
        sigmas=np.array([sigma, sigma]),
        bimodality=0.0,
        valley_ratio=1.0,
        is_bimodal=False,
        reason=reason,
        threshold=mean,
        log_likelihood=0.0,
        n_iter=0,
        n_pixels=int(values.size),
    )


# --------------------------------------------------------------------------- labelling


def shadow_data_cost(
    image: np.ndarray,
    fit: MixtureFit,
    valid: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pixel evidence against shadow: ``log P(lit | I) - log P(shadow | I)``, clipped.

    This is the labelling's data term: the cost of calling a pixel shadow minus the cost of
    calling it lit; negative values favour shadow. It is made monotone in intensity
    (anything darker than the shadow mean is never lit, anything brighter than the lit mean
    never shadow), so a broad shadow component cannot claim the brightest pixels.

    Parameters
    ----------
    image : (H, W) array
        DN.
    fit : MixtureFit
    valid : (H, W) bool array, optional
        Pixels outside it carry no evidence (0): their label comes from their neighbours.
    saturated : (H, W) bool array, optional
        Clipped pixels: lit, with the strongest evidence (a shadow cannot saturate).

    Returns
    -------
    cost : (H, W) float32 ndarray
        Nats, in ``[-8, 8]``.
    """
    image = np.asarray(image, np.float32)
    mu0, mu1 = (float(m) for m in fit.means)
    s0, s1 = (float(s) for s in fit.sigmas)
    w0, w1 = (float(w) for w in fit.weights)
    # float32 throughout: this runs on every pixel of a 1 Mpx frame
    z0 = (image - np.float32(mu0)) * np.float32(1.0 / s0)
    z1 = (image - np.float32(mu1)) * np.float32(1.0 / s1)
    cost = np.float32(0.5) * (z0 * z0 - z1 * z1)
    cost += np.float32(np.log(w1 / w0) - np.log(s1 / s0))
    np.clip(cost, -_MAX_DATA_COST, _MAX_DATA_COST, out=cost)
    darker = image <= np.float32(mu0)
    cost[darker] = np.minimum(cost[darker], 0.0)
    brighter = image >= np.float32(mu1)
    cost[brighter] = np.maximum(cost[brighter], 0.0)
    if valid is not None:
        cost[~valid] = 0.0
    if saturated is not None:
        cost[saturated] = _MAX_DATA_COST
    return cost


def label_shadow_ml(
    image: np.ndarray,
    fit: MixtureFit | None = None,
    valid: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
) -> np.ndarray:
    """Pixel-wise maximum-likelihood labelling, each pixel on its own: the baseline.

    Parameters
    ----------
    image : (H, W) array
        DN.
    fit : MixtureFit, optional
        Fitted on `image` when omitted.
    valid, saturated : (H, W) bool arrays, optional
        As in `shadow_data_cost`; pixels without evidence are labelled lit.

    Returns
    -------
    mask : (H, W) bool ndarray
        True = shadow.
    """
    image = np.asarray(image, np.float32)
    if fit is None:
        fit = fit_histogram_mixture(image, valid)
    return shadow_data_cost(image, fit, valid, saturated) < 0.0


def contrast_weights(
    image: np.ndarray, smoothing_px: float = 1.0, valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Contrast-sensitive Potts weights ``exp(-(u_p - u_q)**2 / (2 <(u_p - u_q)**2>))``.

    ``u`` is the log of the lightly smoothed image: a shadow scales radiance, so in ``log I``
    the texture has the same contrast on both sides while the shadow edge is a step of
    ``-log(t)``. Smoothing removes pixel noise and fine grain, not the (smooth) penumbra. The
    mean squared difference normalises the exponent (Boykov & Jolly 2001).

    Parameters
    ----------
    image : (H, W) array
        DN.
    smoothing_px : float
        Gaussian sigma applied before differencing.
    valid : (H, W) bool array, optional
        Edges touching an invalid pixel get weight 1, so invalid pixels follow their
        neighbours instead of being cut off along their (meaningless) contrast.

    Returns
    -------
    right, down : (H, W) float32 ndarrays
        Weights, in 0..1, of the edges from ``(y, x)`` to ``(y, x + 1)`` and to
        ``(y + 1, x)``; the last column / row are 0.
    """
    u = np.asarray(image, np.float32)
    if smoothing_px > 0:
        u = cv2.GaussianBlur(u, (0, 0), smoothing_px, borderType=cv2.BORDER_REFLECT)
    u = np.log(np.maximum(u, 1.0))
    dx = u[:, 1:] - u[:, :-1]
    dy = u[1:] - u[:-1]
    dx *= dx
    dy *= dy
    mean_sq = (float(dx.mean()) + float(dy.mean())) / 2.0
    scale = np.float32(-0.5 / max(mean_sq, 1e-12))
    right = np.zeros(u.shape, np.float32)
    down = np.zeros(u.shape, np.float32)
    right[:, :-1] = np.exp(dx * scale)
    down[:-1] = np.exp(dy * scale)
    if valid is not None:
        right[:, :-1][~(valid[:, :-1] & valid[:, 1:])] = 1.0
        down[:-1][~(valid[:-1] & valid[1:])] = 1.0
    return right, down


_RIGHT = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 0]], np.float32)
_DOWN = np.array([[0, 0, 0], [0, 0, 0], [0, 1, 0]], np.float32)


def _graph_cut(cost: np.ndarray, right: np.ndarray, down: np.ndarray) -> np.ndarray:
    """Exact minimiser of ``sum_p [x_p] cost_p + sum w [x_p != x_q]`` on the grid (x: shadow)."""
    graph = maxflow.Graph[float](cost.size, 2 * cost.size)
    nodes = graph.add_grid_nodes(cost.shape)
    graph.add_grid_edges(nodes, weights=right, structure=_RIGHT, symmetric=True)
    graph.add_grid_edges(nodes, weights=down, structure=_DOWN, symmetric=True)
    # sink side = shadow: a node on the sink side cuts its source edge, so the source
    # capacity is what calling it shadow costs (only cost differences matter)
    graph.add_grid_tedges(nodes, np.maximum(cost, 0.0), np.maximum(-cost, 0.0))
    graph.maxflow()
    return graph.get_grid_segments(nodes)


def _block_sum(values: np.ndarray, b: int) -> np.ndarray:
    h, w = values.shape
    return values[: h // b * b, : w // b * b].reshape(h // b, b, w // b, b).sum(axis=(1, 3))


def label_shadow(
    image: np.ndarray,
    fit: MixtureFit | None = None,
    smoothness: float = 16.0,
    *,
    valid: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
    contrast_smoothing_px: float = 1.0,
    binning: int = 1,
) -> np.ndarray:
    """MAP shadow labelling by graph cut: mixture data term + contrast-sensitive Potts prior.

    Minimises ``sum_p D_p(x_p) + smoothness * sum_(p,q) w_pq [x_p != x_q]`` over the
    4-connected grid exactly (binary labels, submodular prior) with PyMaxflow's grid API.
    ``D`` is `shadow_data_cost`, ``w`` are `contrast_weights`: cutting along a strong edge is
    cheap, so the boundary follows the shadow's edge rather than cutting corners.

    Parameters
    ----------
    image : (H, W) array
        DN.
    fit : MixtureFit, optional
        Fitted on `image` (valid pixels) when omitted.
    smoothness : float
        Prior strength, nats per unit edge weight. 0 gives `label_shadow_ml`.
    valid, saturated : (H, W) bool arrays, optional
        As in `shadow_data_cost`.
    contrast_smoothing_px : float
        See `contrast_weights`.
    binning : int
        Solve exactly over labellings constant on ``binning x binning`` blocks (data costs
        summed per block, a block edge counting as `binning` pixel edges): ~binning**2 times
        faster, for when the cut only needs to be right to a pixel or two (`remove_shadow`
        refits the boundary to sub-pixel precision afterwards). Rows and columns beyond the
        last whole block take their neighbours' labels.

    Returns
    -------
    mask : (H, W) bool ndarray
        True = shadow.
    """
    image = np.asarray(image, np.float32)
    if fit is None:
        fit = fit_histogram_mixture(image, valid)
    cost = shadow_data_cost(image, fit, valid, saturated)
    if smoothness <= 0:
        return cost < 0.0
    b = int(binning)
    if b <= 1:
        right, down = contrast_weights(image, contrast_smoothing_px, valid)
        right *= np.float32(smoothness)
        down *= np.float32(smoothness)
        return _graph_cut(cost, right, down)
    h, w = image.shape
    if h < 2 * b or w < 2 * b:
        raise ValueError(f"binning {b} too coarse for a {w}x{h} image")
    block_cost = _block_sum(cost, b)
    block_image = _block_sum(image, b) / np.float32(b * b)
    block_valid = None if valid is None else _block_sum(valid.astype(np.float32), b) > 0
    right, down = contrast_weights(block_image, contrast_smoothing_px / b, block_valid)
    right *= np.float32(smoothness * b)
    down *= np.float32(smoothness * b)
    labels = _graph_cut(block_cost, right, down)
    full = np.repeat(np.repeat(labels, b, axis=0), b, axis=1)
    return np.pad(full, ((0, h - full.shape[0]), (0, w - full.shape[1])), mode="edge")


def count_isolated(mask: np.ndarray) -> int:
    """Pixels whose label differs from all 8 neighbours (the image's outer ring excluded)."""
    m = np.asarray(mask, bool)
    h, w = m.shape
    core = m[1:-1, 1:-1]
    agrees = np.zeros(core.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                agrees |= m[1 + dy : h - 1 + dy, 1 + dx : w - 1 + dx] == core
    return int((~agrees).sum())


def absorb_small_regions(mask: np.ndarray, min_area_px: int) -> np.ndarray:
    """Flip connected regions (of either label, 4-connected) smaller than `min_area_px`.

    A cast shadow is a few large regions. A small shadow-labelled island in the light is a
    dark grain or a self-shadowed pit, and a small lit island in the shadow a bright rock
    face; the exact MAP labelling keeps such islands when their evidence is strong, but they
    are not the cast shadow, and correcting them would paint halos.

    Parameters
    ----------
    mask : (H, W) bool array
        True = shadow.
    min_area_px : int
        Regions with fewer pixels take the label that surrounds them.

    Returns
    -------
    mask : (H, W) bool ndarray
    """
    out = np.asarray(mask, bool).copy()
    for label in (True, False):
        n, components, stats, _ = cv2.connectedComponentsWithStats(
            (out == label).astype(np.uint8), connectivity=4
        )
        small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < min_area_px)
        small = small[small > 0]  # component 0 is the other label
        if small.size:
            flip = np.zeros(n, bool)
            flip[small] = True
            out[flip[components]] = not label
    return out


# --------------------------------------------------------------------------- edge profile


def signed_distance(mask: np.ndarray, precise: bool = True) -> np.ndarray:
    """Euclidean distance (px) to the shadow boundary: positive in the light, negative inside.

    The boundary lies half-way between a shadow pixel and its lit neighbour, so the pixels on
    either side of it are at +-0.5.

    Parameters
    ----------
    mask : (H, W) bool array
        True = shadow.
    precise : bool
        Exact Euclidean distances; False uses OpenCV's 5x5 chamfer approximation (within
        ~2 %, 4x faster), enough for binning pixels by distance.

    Returns
    -------
    distance : (H, W) float32 ndarray
        Px; very large (the image diagonal) everywhere when the mask has a single label.
    """
    mask = np.asarray(mask, bool)
    if mask.all() or not mask.any():
        big = float(np.hypot(*mask.shape))
        return np.full(mask.shape, -big if mask.all() else big, np.float32)
    kernel = cv2.DIST_MASK_PRECISE if precise else cv2.DIST_MASK_5
    to_shadow = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, kernel)
    to_lit = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, kernel)
    return np.where(mask, 0.5 - to_lit, to_shadow - 0.5).astype(np.float32)


@dataclass(frozen=True)
class EdgeProfile:
    """Mean intensity across a shadow edge: ``A + G d - B Phi((c - d) / sigma)``.

    Attributes
    ----------
    centre_px : float
        ``c``: where the matte is 0.5, in px of signed distance (positive towards the light).
    sigma_px : float
        Gaussian width of the penumbra (its 10-90 % width is 2.563 sigma).
    lit_dn, slope_dn_per_px, depth_dn : float
        ``A``, ``G``, ``B``: level at the edge without the shadow, trend across the edge, and
        the step the shadow takes out.
    rms_dn : float
        RMS residual of the binned profile.
    """

    centre_px: float
    sigma_px: float
    lit_dn: float
    slope_dn_per_px: float
    depth_dn: float
    rms_dn: float


def _binned_profile(distance, values, max_distance_px, bin_px=0.5):
    """Mean distance, mean value and count per `bin_px` bin of ``|distance| <= max``."""
    keep = np.abs(distance) < max_distance_px
    distance, values = distance[keep], values[keep]
    idx = ((distance + max_distance_px) * (1.0 / bin_px)).astype(np.int64)
    nb = int(np.ceil(2 * max_distance_px / bin_px)) + 1
    cnt = np.bincount(idx, minlength=nb).astype(np.float64)
    sd = np.bincount(idx, distance, minlength=nb)
    sv = np.bincount(idx, values, minlength=nb)
    ok = cnt > 0
    return sd[ok] / cnt[ok], sv[ok] / cnt[ok], cnt[ok]


def _fit_step_grid(dc, vc, cnt, centres, sigmas):
    """Least-squares step fit on a (centre, sigma) grid, linear parameters solved exactly.

    Returns ``(centre, sigma, A, G, B, rms)`` of the best grid point with ``B > 0``, or None.
    """
    w = cnt / cnt.sum()
    m = ndtr((centres[:, None, None] - dc) / sigmas[None, :, None])  # (nc, ns, nb)
    # weighted normal equations of v = A + G d - B m, batched over the grid
    d1 = np.broadcast_to(dc, m.shape)
    gram = np.empty(m.shape[:2] + (3, 3))
    rhs = np.empty(m.shape[:2] + (3,))
    sw, sd, sdd = w.sum(), (w * dc).sum(), (w * dc * dc).sum()
    sm, smd, smm = (m * w).sum(-1), (m * d1 * w).sum(-1), (m * m * w).sum(-1)
    gram[..., 0, 0], gram[..., 0, 1], gram[..., 1, 1] = sw, sd, sdd
    gram[..., 0, 2], gram[..., 1, 2], gram[..., 2, 2] = -sm, -smd, smm
    gram[..., 1, 0], gram[..., 2, 0], gram[..., 2, 1] = sd, -sm, -smd
    rhs[..., 0], rhs[..., 1] = (w * vc).sum(), (w * dc * vc).sum()
    rhs[..., 2] = -(m * vc * w).sum(-1)
    gram += np.eye(3) * 1e-9 * (1.0 + np.abs(gram).max())
    coef = np.linalg.solve(gram, rhs[..., None])[..., 0]
    model = coef[..., 0:1] + coef[..., 1:2] * dc - coef[..., 2:3] * m
    resid = ((model - vc) ** 2 * w).sum(-1)
    resid[coef[..., 2] <= 0] = np.inf
    if not np.isfinite(resid).any():
        return None
    i, j = np.unravel_index(np.argmin(resid), resid.shape)
    a, g, b = coef[i, j]
    centre = float(centres[i])
    if 0 < i < len(centres) - 1 and np.isfinite(resid[i - 1 : i + 2, j]).all():
        # parabola through the minimum and its neighbours: the centre between grid points
        r0, r1, r2 = resid[i - 1 : i + 2, j]
        curvature = r0 - 2.0 * r1 + r2
        if curvature > 0:
            centre += 0.5 * (r0 - r2) / curvature * float(centres[i + 1] - centres[i])
    return (centre, float(sigmas[j]), float(a), float(g), float(b), float(np.sqrt(resid[i, j])))


def _fit_step(dc, vc, cnt, centre_range, sigmas, coarse_step=0.5, fine_step=0.05):
    """`_fit_step_grid` coarse-to-fine in the centre (sigma grid as given, then refined)."""
    best = _fit_step_grid(
        dc, vc, cnt, np.arange(centre_range[0], centre_range[1] + 1e-9, coarse_step), sigmas
    )
    if best is None:
        return None
    c0, s0 = best[:2]
    fine_sigmas = s0 * np.geomspace(0.92, 1.08, 17) if len(sigmas) > 1 else sigmas
    fine = _fit_step_grid(
        dc, vc, cnt, c0 + np.arange(-coarse_step, coarse_step + 1e-9, fine_step), fine_sigmas
    )
    return fine or best


def fit_edge_profile(
    image: np.ndarray,
    distance: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    max_distance_px: float = 30.0,
    sigma_range_px: tuple[float, float] = (0.3, 20.0),
    sigma_px: float | None = None,
) -> EdgeProfile | None:
    """Fit the penumbra's position and width to the mean intensity across the whole edge.

    Averaging over every pixel at the same signed distance from the labelled boundary
    cancels the texture; what remains is the shadow's step, blurred by the penumbra.

    Parameters
    ----------
    image : (H, W) array
        DN.
    distance : (H, W) array
        Signed distance to the boundary (px, positive in the light), e.g. `signed_distance`.
    valid : (H, W) bool array, optional
        Pixels to use.
    max_distance_px : float
        Half-width of the strip around the boundary that is fitted.
    sigma_range_px : (float, float)
        Range of penumbra sigmas searched.
    sigma_px : float, optional
        Fix the width and fit only the position.

    Returns
    -------
    EdgeProfile or None
        None when the strip shows no step darker on the shadow side.
    """
    near = np.abs(distance) < max_distance_px
    if valid is not None:
        near &= valid
    if near.sum() < 64:
        return None
    dc, vc, cnt = _binned_profile(
        np.asarray(distance)[near].astype(np.float64),
        np.asarray(image)[near].astype(np.float64),
        max_distance_px,
    )
    if (dc < -1).sum() < 3 or (dc > 1).sum() < 3:
        return None
    sigmas = np.array([sigma_px]) if sigma_px else np.geomspace(*sigma_range_px, 48)
    best = _fit_step(dc, vc, cnt, (-10.0, 10.0), sigmas)
    return None if best is None else EdgeProfile(*best)


# --------------------------------------------------------------------------- sub-pixel edges


def _on_image_border(p0, p1, shape) -> bool:
    h, w = shape
    return bool(
        (abs(p0[0] - p1[0]) < 1e-6 and (p0[0] <= 0 or p0[0] >= w - 1))
        or (abs(p0[1] - p1[1]) < 1e-6 and (p0[1] <= 0 or p0[1] >= h - 1))
    )


@dataclass
class _EdgeContext:
    image: np.ndarray
    valid: np.ndarray | None
    sigma: float
    half_width: float
    window_px: float
    max_shift: float
    max_residual: float
    samples: list = field(default_factory=list)


def _fit_line(ctx: _EdgeContext, p0, p1, normal):
    """Fit the edge between contour points p0, p1 as a line: per-window step positions, then
    a weighted straight-line fit to them.

    Returns ``(line, residuals of the window positions (px), (distances to the line, values)
    of the strip's pixels)``, or None when the windows show no step or the line moves too far.
    """
    length = float(np.hypot(*(p1 - p0)))
    direction = (p1 - p0) / length
    # the ends are corners: their profile is not a straight edge's
    trim = min(2.0 * ctx.sigma + 2.0, 0.25 * length)
    strip = _strip_pixels(
        p0, direction, normal, (trim, length - trim), ctx.half_width, ctx.image.shape
    )
    if strip is None:
        return None
    ys, xs, u, v = strip
    if ctx.valid is not None:
        keep = ctx.valid[ys, xs]
        ys, xs, u, v = ys[keep], xs[keep], u[keep], v[keep]
    values = ctx.image[ys, xs].astype(np.float64)
    n_windows = max(1, int(round((length - 2 * trim) / ctx.window_px)))
    bounds = np.linspace(trim, length - trim, n_windows + 1)
    sigma = np.array([ctx.sigma])
    at, offset, weight = [], [], []
    for j in range(n_windows):
        sel = (u >= bounds[j]) & (u <= bounds[j + 1])
        if sel.sum() < 32:
            continue
        dc, vc, cnt = _binned_profile(v[sel], values[sel], ctx.half_width)
        if (dc < -1).sum() < 3 or (dc > 1).sum() < 3:
            continue
        best = _fit_step(dc, vc, cnt, (-ctx.max_shift, ctx.max_shift), sigma)
        if best is None:
            continue
        at.append(u[sel].mean())
        offset.append(best[0])
        weight.append(sel.sum())
    if not at:
        return None
    at, offset, weight = (np.asarray(x, np.float64) for x in (at, offset, weight))
    mid_u = length / 2.0
    if at.size >= 2:
        design = np.stack([np.ones_like(at), at - mid_u], axis=1) * np.sqrt(weight)[:, None]
        a, b = np.linalg.lstsq(design, offset * np.sqrt(weight), rcond=None)[0]
    else:
        a, b = float(offset[0]), 0.0
    residuals = offset - (a + b * (at - mid_u))
    if abs(a) > ctx.max_shift - 0.1 or abs(b) > 0.15:
        return None
    new_direction = direction + b * normal
    new_direction /= np.hypot(*new_direction)
    new_normal = np.array([-new_direction[1], new_direction[0]])
    new_normal *= np.sign(new_normal @ normal)
    point = p0 + mid_u * direction + a * normal
    line = _Line(point, new_direction, new_normal, "fitted")
    vrel = (xs - point[0]) * new_normal[0] + (ys - point[1]) * new_normal[1]
    return line, residuals, (vrel, values)


def _farthest_from_chord(points, i0, i1):
    if i1 - i0 < 2:
        return None, 0.0
    p0, p1 = points[i0], points[i1]
    chord = p1 - p0
    length = np.hypot(*chord)
    if length < 1e-9:
        return None, 0.0
    normal = np.array([-chord[1], chord[0]]) / length
    dist = np.abs((points[i0 + 1 : i1] - p0) @ normal)
    j = int(np.argmax(dist))
    return i0 + 1 + j, float(dist[j])


def _lit_side(mask, vertices) -> float:
    """+1 if the left-hand normal ``(-t_y, t_x)`` of the contour points into the light."""
    h, w = mask.shape
    votes = 0
    for p0, p1 in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
        t = p1 - p0
        length = np.hypot(*t)
        if length < 1e-9:
            continue
        n = np.array([-t[1], t[0]]) / length
        mid = (p0 + p1) / 2.0
        a = np.round(mid + 1.5 * n).astype(int)
        b = np.round(mid - 1.5 * n).astype(int)
        if 0 <= a[0] < w and 0 <= a[1] < h and 0 <= b[0] < w and 0 <= b[1] < h:
            votes += int(mask[b[1], b[0]]) - int(mask[a[1], a[0]])
    return 1.0 if votes >= 0 else -1.0


def _vertex(a: _Line, b: _Line, corner, reach: float):
    """Where consecutive boundary lines meet, near the contour's corner point."""
    if a.kind == "border" and b.kind == "border":
        return corner
    if "border" in (a.kind, b.kind):
        free, wall = (b, a) if a.kind == "border" else (a, b)
        x, sin_angle = _intersect(free, wall)
        return x if x is not None and sin_angle > 1e-3 else _project(free, corner)
    x, sin_angle = _intersect(a, b)
    if x is not None and sin_angle > np.sin(np.radians(10.0)) and np.hypot(*(x - corner)) < reach:
        return x
    return 0.5 * (_project(a, corner) + _project(b, corner))


def _refine_contour(ctx: _EdgeContext, mask, contour, centre_px, eps_px, min_length_px):
    """Straight-edge model of one contour: split until each long edge fits a line."""
    points = contour[:, 0].astype(np.float64)
    n = len(points)
    approx = cv2.approxPolyDP(contour, eps_px, True)[:, 0]
    index = {tuple(p): i for i, p in enumerate(contour[:, 0].tolist())}
    starts = sorted(index[tuple(p)] for p in approx.tolist())
    if len(starts) < 3:
        return None
    sign = _lit_side(mask, points[starts])
    ring = np.vstack([points, points])  # index i + n is point i again
    todo = [
        (starts[i], starts[i + 1] if i + 1 < len(starts) else starts[0] + n)
        for i in range(len(starts))
    ]
    edges = []
    while todo:
        i0, i1 = todo.pop()
        p0, p1 = ring[i0], ring[i1]
        length = float(np.hypot(*(p1 - p0)))
        if length < 1e-9:
            continue
        direction = (p1 - p0) / length
        normal = sign * np.array([-direction[1], direction[0]])
        if _on_image_border(p0, p1, mask.shape):
            edges.append((i0, _Line(p0, direction, normal, "border")))
            continue
        split, deviation = _farthest_from_chord(ring, i0, i1)
        fitted = None
        if length >= min_length_px:
            fitted = _fit_line(ctx, p0, p1, normal)
            if fitted is not None and fitted[1].size and np.abs(fitted[1]).max() > ctx.max_residual:
                fitted = None  # the edge bends: split it where the cut is farthest from straight
        if fitted is not None:
            line, _, sample = fitted
            ctx.samples.append(sample)
            edges.append((i0, line))
        elif split is not None and (length >= min_length_px or deviation > 1.5):
            todo += [(split, i1), (i0, split)]
        else:
            # the contour runs through the shadow's boundary pixels, half a pixel inside the
            # labelled boundary; the global profile says where the matte's 0.5 is from there
            edges.append((i0, _Line(p0 + (centre_px + 0.5) * normal, direction, normal, "cut")))
    edges.sort(key=lambda e: e[0])
    lines = [line for _, line in edges]
    corners = [ring[i] for i, _ in edges]
    reach = 3.0 * ctx.sigma + 6.0
    vertices = np.array(
        [_vertex(lines[i - 1], lines[i], corners[i], reach) for i in range(len(lines))]
    )
    return vertices, lines, sign


@dataclass(frozen=True)
class MatteFit:
    """How the soft matte was estimated.

    Attributes
    ----------
    sigma_px : float
        Gaussian width of the penumbra.
    penumbra_px : float
        Its 10-90 % width (2.563 sigma).
    band_px : float
        Half-width of the band where the matte is strictly between 0.01 and 0.99.
    profile : EdgeProfile
        Intensity profile across the fitted edges (position relative to them, width, levels).
    edges, fitted_edges : int
        Straight boundary pieces, and how many were fitted to the image (the rest follow the
        labelling, moved by the global profile's offset).
    outline_iterations : int
        Steps of the joint fit of the whole outline (`refine_outline`), 0 if not run or
        not kept.
    """

    sigma_px: float
    penumbra_px: float
    band_px: float
    profile: EdgeProfile
    edges: int
    fitted_edges: int
    outline_iterations: int = 0

    def to_dict(self) -> dict:
        return {
            "penumbra_sigma_px": self.sigma_px,
            "penumbra_10_90_px": self.penumbra_px,
            "band_px": self.band_px,
            "edge_profile": {k: float(v) for k, v in self.profile.__dict__.items()},
            "edges": self.edges,
            "fitted_edges": self.fitted_edges,
            "outline_iterations": self.outline_iterations,
        }


def _edge_pass(image, mask, valid, sigma, centre_px, window_px):
    half_width = float(np.clip(3.5 * sigma + 3.0, 6.0, 30.0))
    ctx = _EdgeContext(
        image=image,
        valid=valid,
        sigma=sigma,
        half_width=half_width,
        window_px=window_px,
        max_shift=6.0,
        max_residual=1.0,
    )
    contours, hierarchy = cv2.findContours(
        mask.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE
    )
    eps = float(np.clip(2.0 * sigma, 3.0, 10.0))
    min_length = max(24.0, 1.5 * half_width)
    polygons = []
    for i, contour in enumerate(contours):
        if len(contour) < 8:
            continue
        refined = _refine_contour(ctx, mask, contour, centre_px, eps, min_length)
        if refined is None:
            continue
        vertices, lines, sign = refined
        is_hole = hierarchy[0][i][3] != -1
        polygons.append((vertices, lines, sign, is_hole, cv2.contourArea(contour)))
    return polygons, ctx.samples


def _pooled_step(samples, half_width, sigmas):
    """Step fit to the pooled (distance to its line, value) samples of the fitted edges."""
    if not samples:
        return None
    distance = np.concatenate([d for d, _ in samples])
    values = np.concatenate([v for _, v in samples])
    dc, vc, cnt = _binned_profile(distance, values, half_width)
    if (dc < -1).sum() < 3 or (dc > 1).sum() < 3:
        return None
    return _fit_step(dc, vc, cnt, (-1.0, 1.0), sigmas)


def estimate_matte(
    image: np.ndarray,
    mask: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    window_px: float = 32.0,
) -> tuple[np.ndarray, MatteFit]:
    """Soft shadow matte from a binary labelling, with the penumbra fitted to the image.

    1. The penumbra's width and the offset of its middle from the labelled boundary are
       fitted to the mean intensity profile across the whole boundary (`fit_edge_profile`).
    2. The labelled region, lightly smoothed, is outlined by straight edges; each edge long
       enough is re-fitted to the image as a line (its position in `window_px` windows along
       it, then a straight-line fit through them); an edge that does not fit one line is
       split where it bends. Short pieces keep the labelling's outline, moved by the global
       offset. Corners are re-intersected.
    3. The width is re-fitted on the fitted edges and step 2 repeated with it.
    4. The outline is rendered with sub-pixel coverage and blurred by the penumbra.

    Parameters
    ----------
    image : (H, W) array
        DN.
    mask : (H, W) bool array
        Labelled shadow (True), e.g. from `label_shadow`; needs both labels.
    valid : (H, W) bool array, optional
        Pixels usable for fitting (not saturated, missing or on the frame border).
    window_px : float
        Length of boundary over which one position is measured.

    Returns
    -------
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    fit : MatteFit

    Raises
    ------
    BadInputError
        The boundary shows no intensity step (nothing to fit).
    """
    matte, fit, _polygons = _estimate_outline(image, mask, valid, window_px)
    return matte, fit


def _refinable(polygons, shape) -> bool:
    """Whether `_refine_matte` fits this outline as a whole: a curved one (many short
    pieces, most not fitted as lines) has nothing to gain from a joint fit of straight
    lines, which would cost seconds. The same straight outline is cut into more pieces on
    a bigger frame (the real 1024 px MI frame's curved shadow: 112 pieces, 10 fitted; an
    arm's: 30-60, a third to a half fitted)."""
    free_lines = sum(line.kind != "border" for p in polygons for line in p[1])
    fitted = sum(line.kind == "fitted" for p in polygons for line in p[1])
    most = _MAX_OUTLINE_LINES * max(1.0, max(shape) / 512.0)
    return 0 < free_lines <= most and fitted >= _MIN_FITTED_SHARE * free_lines


def _matte_fit(
    sigma: float, profile: EdgeProfile, polygons, outline_iterations: int = 0
) -> MatteFit:
    """The `MatteFit` of an outline rendered with penumbra `sigma`."""
    return MatteFit(
        sigma_px=float(sigma),
        penumbra_px=float(sigma * _PENUMBRA_PER_SIGMA),
        band_px=float(_BAND_SIGMAS * sigma + 1.0),
        profile=profile,
        edges=int(sum(len(p[1]) for p in polygons)),
        fitted_edges=int(sum(line.kind == "fitted" for p in polygons for line in p[1])),
        outline_iterations=int(outline_iterations),
    )


def _estimate_outline(image, mask, valid, window_px, refined_next: bool = False):
    """`estimate_matte`, and the outline's polygons it rendered (empty if none).

    With `refined_next` the edges are not fitted a second time with the re-fitted width when
    the outline will be fitted as a whole next (`_refine_matte`), which fits both again.
    """
    image = np.asarray(image, np.float32)
    mask = np.asarray(mask, bool)
    if mask.all() or not mask.any():
        raise BadInputError("the shadow mask has a single label: no boundary to fit")
    first = fit_edge_profile(image, signed_distance(mask, precise=False), valid)
    if first is None:
        raise BadInputError("no intensity step across the labelled shadow boundary")
    sigma = first.sigma_px
    # smoothing at the penumbra's scale removes the cut's texture-driven wiggles, which the
    # blurred shadow cannot have anyway
    smooth = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), max(1.0, sigma)) >= 0.5
    if smooth.all() or not smooth.any():
        smooth = mask
    profile = fit_edge_profile(image, signed_distance(smooth, precise=False), valid) or first

    polygons, samples = _edge_pass(image, smooth, valid, sigma, profile.centre_px, window_px)
    # the width again, now on the fitted edges' own (sub-pixel) coordinates, then the edges
    # again with it
    half = float(np.clip(3.5 * sigma + 3.0, 6.0, 30.0))
    refit = _pooled_step(samples, half, np.geomspace(0.3, 20.0, 64))
    if refit is not None and refined_next and _refinable(polygons, mask.shape):
        sigma = refit[1]
    elif refit is not None:
        sigma = refit[1]
        polygons, samples = _edge_pass(image, smooth, valid, sigma, profile.centre_px, window_px)
        final = _pooled_step(samples, half, np.array([sigma]))
        if final is not None:
            profile = EdgeProfile(*final)
    if polygons:
        matte = render_matte(polygons, mask.shape, sigma)
    else:
        matte = blur_coverage(
            np.clip(profile.centre_px - signed_distance(smooth) + 0.5, 0, 1), sigma
        )
    return matte, _matte_fit(sigma, profile, polygons), polygons


def _refine_matte(image, matte, matte_fit, polygons, gain_map, offset_map, usable, distance):
    """The outline fitted as a whole (`refine_outline`) against the corrected scene.

    `distance` is the signed distance to ``matte >= 0.5``. The scene without the shadow is
    known outside the penumbra band (the correction) and interpolated across it (normalised
    Gaussian convolution at the band's scale); the fit is kept when the image prefers it.
    The interpolation is used on both sides of the band's edge too, not the corrected image
    itself: the misfit is then the texture the smooth scene leaves out everywhere, which is
    what its spread model describes, instead of texture in the band and almost nothing
    beyond it (that step in the misfit biased the edges; 15 px penumbra, 8 scenes: band/far
    2.69 -> 2.30).
    """
    if not _refinable(polygons, image.shape):
        return matte, matte_fit
    corrected = apply_correction(image, matte, gain_map, offset_map)
    reach = matte_fit.band_px + 2.0
    known = (np.abs(distance) > reach) & usable
    scale = max(reach, 3.0)
    num = cv2.GaussianBlur(np.where(known, corrected, 0).astype(np.float32), (0, 0), scale)
    den = cv2.GaussianBlur(known.astype(np.float32), (0, 0), scale)
    lit = num / np.maximum(den, 1e-6)
    # full shadow: observed = (lit - offset) / gain, i.e. it takes lit - that away
    depth = lit * (1.0 - 1.0 / gain_map) + offset_map / gain_map
    # a penumbra of several pixels is fitted on 2 x 2 binned pixels: as accurate, 4x faster
    binning = 2 if matte_fit.sigma_px >= _BINNED_OUTLINE_SIGMA_PX else 1
    # on a big frame the outline's topology and most of the steps are found on pixels
    # binned twice as much (as long as the penumbra stays a pixel wide there), the last
    # steps at the fit's own binning
    coarse_first = (
        min(image.shape) >= _FULL_FRAME_PX
        and matte_fit.sigma_px >= _BINNED_OUTLINE_SIGMA_PX * binning / 2
    )
    fit = refine_outline(
        image,
        polygons,
        matte_fit.sigma_px,
        lit,
        depth,
        usable,
        binning=2 * binning if coarse_first else binning,
    )
    if fit.iterations == 0 or not fit.misfit_ratio < 1.0:
        return matte, matte_fit
    iterations = fit.iterations
    if coarse_first:
        fine = refine_outline(
            image,
            fit.polygons,
            fit.sigma_px,
            lit,
            depth,
            usable,
            binning=binning,
            max_iterations=_FINE_ITERATIONS,
            prune=False,
        )
        if fine.iterations and fine.misfit_ratio < 1.0:
            fit = fine
            iterations += fine.iterations
    return fit.matte, _matte_fit(fit.sigma_px, matte_fit.profile, fit.polygons, iterations)


# --------------------------------------------------------------------------- correction


@dataclass(frozen=True)
class ShadowCorrection:
    """A shadow correction: ``lit = gain * observed + offset`` in full shadow, through a matte.

    Attributes
    ----------
    corrected : (H, W) float32 ndarray
        DN; lit pixels unchanged.
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    gain, offset : float
        The linear correction of fully shadowed pixels fitted on the whole boundary
        (offset in DN).
    gain_map, offset_map : (H, W) float32 ndarray
        The correction actually applied: fitted in windows along the boundary and
        interpolated smoothly, because the light in a shadow (sky, rover, arm) varies across
        the frame; equal to `gain`, `offset` far from any boundary.
    transmission, shadow_offset_dn : float
        `gain`, `offset` as a shadow model, ``observed = lit * t + o`` (``t = 1 / gain``,
        ``o = -offset / gain``).
    band_px : float
        Half-width of the penumbra band (matte strictly between 0.01 and 0.99).
    local_windows : int
        Boundary windows that contributed to the maps.
    matte_fit : MatteFit
    """

    corrected: np.ndarray
    matte: np.ndarray
    gain: float
    offset: float
    gain_map: np.ndarray
    offset_map: np.ndarray
    transmission: float
    shadow_offset_dn: float
    band_px: float
    local_windows: int
    matte_fit: MatteFit

    def to_dict(self) -> dict:
        return {
            "gain": self.gain,
            "offset_dn": self.offset,
            "transmission": self.transmission,
            "shadow_offset_dn": self.shadow_offset_dn,
            "band_px": self.band_px,
            "local_windows": self.local_windows,
            "gain_map_range": [float(self.gain_map.min()), float(self.gain_map.max())],
            "offset_map_range_dn": [float(self.offset_map.min()), float(self.offset_map.max())],
            "model": "lit = (gain * observed + m * offset) / (gain - m * (gain - 1))",
            "matte": self.matte_fit.to_dict(),
        }


def apply_correction(image: np.ndarray, matte: np.ndarray, gain, offset) -> np.ndarray:
    """``(gain * image + matte * offset) / (gain - matte * (gain - 1))``: the model's inverse.

    Parameters
    ----------
    image, matte : (H, W) arrays
        DN; 0 lit .. 1 full shadow.
    gain, offset : float or (H, W) arrays
        Correction of fully shadowed pixels, ``lit = gain * observed + offset``.

    Returns
    -------
    corrected : (H, W) float32 ndarray
    """
    image = np.asarray(image, np.float32)
    matte = np.asarray(matte, np.float32)
    g = np.asarray(gain, np.float32)
    o = np.asarray(offset, np.float32)
    corrected = ((g * image + matte * o) / (g - matte * (g - 1))).astype(np.float32)
    # lit pixels are returned exactly as they were, not up to rounding
    return np.where(matte > 0, corrected, image)


def _tile_sums(values: np.ndarray, block: int) -> np.ndarray:
    """Sums over ``block x block`` tiles (the image padded with zeros to whole tiles)."""
    h, w = values.shape
    ny, nx = -(-h // block), -(-w // block)
    padded = np.zeros((ny * block, nx * block), np.float32)
    padded[:h, :w] = values
    means = cv2.resize(padded, (nx, ny), interpolation=cv2.INTER_AREA)
    return means.astype(np.float64) * (block * block)


def _ring_statistics(image, fine, ring, block, reach_blocks):
    """Per tile: pixel count, mean of `image` and variance of `fine` over the ring pixels
    within `reach_blocks` tiles (a square neighbourhood)."""
    ring_f = ring.astype(np.float32)
    sums = [
        _tile_sums(x, block) for x in (ring_f, image * ring_f, fine * ring_f, fine * fine * ring_f)
    ]
    size = 2 * reach_blocks + 1
    sums = [
        cv2.boxFilter(x, -1, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT)
        for x in sums
    ]
    n, s_img, s_fine, s_fine2 = sums
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s_img / n
        var = s_fine2 / n - (s_fine / n) ** 2
    return n, mean, var


def _upsample(grid: np.ndarray, block: int, shape) -> np.ndarray:
    """Bilinear interpolation of tile-centre values to every pixel."""
    ny, nx = grid.shape
    full = cv2.resize(
        grid.astype(np.float32), (nx * block, ny * block), interpolation=cv2.INTER_LINEAR
    )
    return full[: shape[0], : shape[1]]


def _trimmed_stats(values: np.ndarray, trim: float = 1.0) -> tuple[float, float]:
    lo, hi = np.percentile(values, [trim, 100.0 - trim])
    kept = values[(values >= lo) & (values <= hi)]
    return float(kept.mean()), float(kept.std())


def correct_shadow(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    ring_px: float = 48.0,
    contrast_scale_px: float = 4.0,
    local_px: float | None = 128.0,
    window_px: float = 32.0,
    refine_outline_fit: bool = True,
) -> ShadowCorrection:
    """Fit and apply the shadow correction, soft across the penumbra.

    The correction ``lit = gain * observed + offset`` is fitted to make the two sides of the
    boundary alike, in rings of `ring_px` just beyond the penumbra on either side: the gain
    is the ratio of their fine-scale contrast (the image minus its Gaussian blur at
    `contrast_scale_px`; at fine scales the texture is statistically the same on both sides,
    coarse albedo patches are not), and the offset then matches their means. Two parameters,
    because sunlight adds shading and micro-shadows to the texture that skylight does not:
    the shadow is not just a dimmer copy. The fit is done on the whole boundary and, with
    `local_px`, in overlapping windows of that size along it, smoothly interpolated, because
    the light reaching a shadow varies across the frame.

    Parameters
    ----------
    image : (H, W) array
        DN.
    mask : (H, W) bool array
        Labelled shadow (True), with both labels.
    valid : (H, W) bool array, optional
        Pixels usable for fitting.
    ring_px, contrast_scale_px : float
        See above.
    local_px : float or None
        Size of the local fitting windows (px); None: one correction for the frame.
    window_px : float
        See `estimate_matte`.
    refine_outline_fit : bool
        Fit the whole outline jointly once the correction is known
        (`mitk_ops.shadow_outline.refine_outline`), starting from `estimate_matte`'s.

    Returns
    -------
    ShadowCorrection

    Raises
    ------
    BadInputError
        No step at the boundary, too few pixels beside it, or no darker texture inside.
    """
    image = np.asarray(image, np.float32)
    matte, matte_fit, polygons = _estimate_outline(
        image, mask, valid, window_px, refined_next=refine_outline_fit
    )
    distance = signed_distance(matte >= 0.5, precise=False)
    band = matte_fit.band_px
    usable = np.ones(image.shape, bool) if valid is None else np.asarray(valid, bool)
    # the rings start where neither the penumbra nor the high-pass filter's response to the
    # edge reaches
    start = band + 3.0 * contrast_scale_px
    lit_ring = usable & (distance > start) & (distance <= start + ring_px)
    shadow_ring = usable & (distance < -start) & (distance >= -start - ring_px)
    if lit_ring.sum() < 200 or shadow_ring.sum() < 200:
        raise BadInputError(
            f"too few pixels beside the shadow edge to fit the correction "
            f"({int(lit_ring.sum())} lit, {int(shadow_ring.sum())} shadowed)"
        )
    fine = image - cv2.GaussianBlur(image, (0, 0), contrast_scale_px, borderType=cv2.BORDER_REFLECT)
    mean_lit, _ = _trimmed_stats(image[lit_ring])
    mean_shadow, _ = _trimmed_stats(image[shadow_ring])
    _, contrast_lit = _trimmed_stats(fine[lit_ring])
    _, contrast_shadow = _trimmed_stats(fine[shadow_ring])
    if not (contrast_shadow > 0 and contrast_lit > contrast_shadow):
        raise BadInputError(
            "the shadowed side has no less texture contrast than the lit side "
            f"({contrast_shadow:.1f} vs {contrast_lit:.1f} DN)"
        )
    gain = contrast_lit / contrast_shadow
    offset = mean_lit - gain * mean_shadow

    gain_map = np.full(image.shape, gain, np.float32)
    offset_map = np.full(image.shape, offset, np.float32)
    n_windows = 0
    if local_px:
        block = max(8, int(local_px) // 4)
        reach = 2  # a window is 5 x 5 tiles, ~1.25 local_px across
        n_l, mean_l, var_l = _ring_statistics(image, fine, lit_ring, block, reach)
        n_s, mean_s, var_s = _ring_statistics(image, fine, shadow_ring, block, reach)
        count = np.minimum(n_l, n_s)
        ok = (count >= 200) & (var_s > 0) & (var_l > var_s)
        n_windows = int(ok.sum())
        if n_windows:
            g_local = np.where(ok, np.sqrt(np.where(ok, var_l / np.where(ok, var_s, 1), 1)), 0)
            o_local = np.where(ok, mean_l - g_local * mean_s, 0)
            weight = np.where(ok, count, 0.0)
            # smooth over about one window; far from the boundary the global fit takes over
            sigma_blocks = local_px / block
            prior = 0.05 * float(weight[ok].mean())
            w_s = cv2.GaussianBlur(weight, (0, 0), sigma_blocks) + prior
            g_s = (cv2.GaussianBlur(weight * g_local, (0, 0), sigma_blocks) + prior * gain) / w_s
            o_s = (cv2.GaussianBlur(weight * o_local, (0, 0), sigma_blocks) + prior * offset) / w_s
            gain_map = _upsample(g_s, block, image.shape)
            offset_map = _upsample(o_s, block, image.shape)
    if refine_outline_fit:
        matte, matte_fit = _refine_matte(
            image, matte, matte_fit, polygons, gain_map, offset_map, usable, distance
        )
        band = matte_fit.band_px
    corrected = apply_correction(image, matte, gain_map, offset_map)
    return ShadowCorrection(
        corrected=corrected,
        matte=matte,
        gain=float(gain),
        offset=float(offset),
        gain_map=gain_map,
        offset_map=offset_map,
        transmission=float(1.0 / gain),
        shadow_offset_dn=float(-offset / gain),
        band_px=float(band),
        local_windows=n_windows,
        matte_fit=matte_fit,
    )


# --------------------------------------------------------------------------- weights


def boundary_weights(
    matte_or_mask: np.ndarray, band_px: float | None = None, *, ramp_px: float = 0.0
) -> np.ndarray:
    """Per-pixel weights that ignore the shadow edge: 0 on the edge band, 1 elsewhere.

    For registration (so the shadowed/lit edge does not drag the homography) and merging
    (so it does not win the sharpness contest).

    Parameters
    ----------
    matte_or_mask : (H, W) array
        A float matte (0 lit .. 1 shadow) or a bool mask (True = shadow).
    band_px : float, optional
        Half-width of the zero band around the boundary (the matte's 0.5 level). Defaults: 2
        px beyond the penumbra for a matte (whose penumbra, ``0.01 < m < 0.99``, is always
        zero), 8 px for a mask.
    ramp_px : float
        Beyond the zero band, weights rise linearly to 1 over this many pixels (0: a step).

    Returns
    -------
    weights : (H, W) float32 ndarray
        0..1; all ones when there is no boundary.
    """
    values = np.asarray(matte_or_mask)
    is_mask = values.dtype == bool
    core = values if is_mask else values >= 0.5
    zero = np.zeros(values.shape, bool) if is_mask else (values > 0.01) & (values < 0.99)
    if core.any() and not core.all():
        if band_px is None:
            band_px = 8.0 if is_mask else 2.0
        zero |= np.abs(signed_distance(core)) <= band_px
    if not zero.any():
        return np.ones(values.shape, np.float32)
    if ramp_px <= 0:
        return (~zero).astype(np.float32)
    beyond = cv2.distanceTransform((~zero).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.clip(beyond / ramp_px, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- all of it


@dataclass(frozen=True)
class ShadowResult:
    """Outcome of `remove_shadow`.

    Attributes
    ----------
    has_shadow : bool
        False for images without a detectable cast shadow (then `mask` is all False,
        `matte` all 0 and `corrected` the input); `params["reason"]` says why.
    mask : (H, W) bool ndarray
        True = shadow (the matte's 0.5 level).
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    corrected : (H, W) float32 ndarray
        DN.
    params : dict
        JSON-serialisable: mixture, labelling, correction, pixel classes, timings.
    """

    has_shadow: bool
    mask: np.ndarray
    matte: np.ndarray
    corrected: np.ndarray
    params: dict


def default_label_binning(shape) -> int:
    """`remove_shadow`'s default `label_shadow` binning for a frame of `shape`: 2 for a full
    MI frame (768 px and more), 1 below."""
    return 2 if min(shape) >= _FULL_FRAME_PX else 1


def _saturation_level(image: np.ndarray, saturation_dn) -> float | None:
    if saturation_dn is None:
        return None
    if saturation_dn != "auto":
        return float(saturation_dn)
    if image.size == 0:  # every pixel missing (e.g. an all-zero frame): nothing is clipped
        return None
    top = float(image.max())
    # a clipped sensor leaves a plateau at its maximum; an unclipped image has a few pixels
    at_top = int((image >= top).sum())
    return top if at_top >= max(16, image.size // 10_000) and at_top < image.size else None


def remove_shadow(
    image: np.ndarray,
    *,
    smoothness: float = 16.0,
    saturation_dn: float | str | None = "auto",
    missing_dn: float | None = 0.0,
    border_px: int = 4,
    min_region_fraction: float = 0.01,
    window_px: float = 32.0,
    label_binning: int | None = None,
) -> ShadowResult:
    """Detect the cast shadow, label it and correct it (all steps of this module).

    Parameters
    ----------
    image : (H, W) array
        DN (any real dtype).
    smoothness : float
        Prior strength of `label_shadow`.
    saturation_dn : float, "auto" or None
        Pixels at or above this level are clipped: lit, and not used in fits. "auto" takes
        the image maximum when it is a plateau (a clipped sensor); None: no saturation.
    missing_dn : float or None
        Value of missing pixels (MI products use 0): no evidence, left unchanged.
    border_px : int
        Outer rows and columns not used as evidence (the MI's edge columns are artefacts).
    min_region_fraction : float
        Regions smaller than this fraction of the frame are not cast shadow (or cast light).
    window_px : float
        See `estimate_matte`.
    label_binning : int, optional
        `label_shadow`'s binning; by default 2 for frames of 768 px and more (a full MI
        frame), 1 below. The cut only seeds the boundary, which is refitted to sub-pixel
        precision on the full-resolution image.

    Returns
    -------
    ShadowResult
        ``has_shadow=False`` with a reason for flat, unimodal (including fully shadowed)
        images, or when the labelling finds no region big enough: no invented shadow.

    Raises
    ------
    BadInputError
        Not a 2-D array, or non-finite pixels.
    """
    t_start = time.perf_counter()
    image = np.asarray(image)
    if image.ndim != 2:
        raise BadInputError(f"expected a 2-D image, got shape {image.shape}")
    image = image.astype(np.float32)
    if not np.isfinite(image).all():
        raise BadInputError(f"{int((~np.isfinite(image)).sum())} pixels are NaN or infinite")
    timings: dict[str, float] = {}

    valid = np.ones(image.shape, bool)
    missing = (image == np.float32(missing_dn)) if missing_dn is not None else np.zeros_like(valid)
    level = _saturation_level(image[~missing] if missing.any() else image, saturation_dn)
    saturated = (image >= np.float32(level)) if level is not None else np.zeros_like(valid)
    valid &= ~missing & ~saturated
    if border_px > 0 and min(image.shape) > 4 * border_px:
        border = np.ones(image.shape, bool)
        border[border_px:-border_px, border_px:-border_px] = False
        valid &= ~border
    params: dict = {
        "pixels": {
            "total": int(image.size),
            "saturated": int(saturated.sum()),
            "saturation_dn": level,
            "missing": int(missing.sum()),
            "border_px": int(border_px),
        },
        "parameters": {
            "smoothness": smoothness,
            "saturation_dn": saturation_dn,
            "missing_dn": missing_dn,
            "border_px": border_px,
            "min_region_fraction": min_region_fraction,
            "window_px": window_px,
            "label_binning": label_binning,
        },
    }

    def no_shadow(reason: str, fit: MixtureFit | None = None) -> ShadowResult:
        timings["total"] = time.perf_counter() - t_start
        params.update(
            has_shadow=False,
            reason=reason,
            shadow_fraction=0.0,
            mixture=None if fit is None else fit.to_dict(),
            correction=None,
            timings_s={k: round(v, 4) for k, v in timings.items()},
        )
        return ShadowResult(
            has_shadow=False,
            mask=np.zeros(image.shape, bool),
            matte=np.zeros(image.shape, np.float32),
            corrected=image.copy(),
            params=params,
        )

    t0 = time.perf_counter()
    fit = fit_histogram_mixture(image, valid)
    timings["mixture"] = time.perf_counter() - t0
    if not fit.is_bimodal:
        return no_shadow(f"no shadow: {fit.reason}", fit)

    t0 = time.perf_counter()
    if label_binning is None:
        label_binning = default_label_binning(image.shape)
    params["parameters"]["label_binning"] = label_binning
    labels = label_shadow(
        image, fit, smoothness, valid=valid, saturated=saturated, binning=label_binning
    )
    min_area = int(min_region_fraction * image.size)
    labels = absorb_small_regions(labels, min_area)
    timings["labelling"] = time.perf_counter() - t0
    shadow_fraction = float(labels.mean())
    params["labelling"] = {
        "smoothness": smoothness,
        "binning": label_binning,
        "cut_shadow_fraction": shadow_fraction,
        "min_region_px": min_area,
    }
    if shadow_fraction * image.size < min_area or (1 - shadow_fraction) * image.size < min_area:
        side = "lit" if shadow_fraction > 0.5 else "shadowed"
        return no_shadow(f"no shadow: no {side} region of at least {min_area} px", fit)

    t0 = time.perf_counter()
    try:
        correction = correct_shadow(image, labels, valid=valid, window_px=window_px)
    except BadInputError as exc:
        return no_shadow(f"no shadow: {exc.problem}", fit)
    timings["correction"] = time.perf_counter() - t0

    corrected = correction.corrected
    if missing.any():
        corrected[missing] = image[missing]  # missing data stays missing
    timings["total"] = time.perf_counter() - t_start
    mask = correction.matte >= 0.5
    params.update(
        has_shadow=True,
        reason="",
        shadow_fraction=float(mask.mean()),
        mixture=fit.to_dict(),
        correction=correction.to_dict(),
        timings_s={k: round(v, 4) for k, v in timings.items()},
    )
    return ShadowResult(
        has_shadow=True, mask=mask, matte=correction.matte, corrected=corrected, params=params
    )

"""Stage 1: the intensity mixture (shadow, lit) fitted by EM on the histogram, with a
bimodality test, so that an image without two populations says so."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)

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

    Examples
    --------
    >>> from mitk_ops.simulate_shadow import shadowed_scene
    >>> scene = shadowed_scene((256, 256), coverage=0.25, seed=1)
    >>> fit = fit_histogram_mixture(scene.observed)
    >>> fit.is_bimodal, round(float(fit.weights[0]), 2)
    (True, 0.22)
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

    weights, means, sigmas, log_likelihood, n_iter = _expectation_maximisation(
        centres, counts, weights, means, sigmas, bin_width, sigma_floor, max_iter, tol
    )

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


def _expectation_maximisation(
    centres: np.ndarray,
    counts: np.ndarray,
    weights: np.ndarray,
    means: np.ndarray,
    sigmas: np.ndarray,
    bin_width: float,
    sigma_floor: float,
    max_iter: int,
    tol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    """EM of two Gaussians on a histogram (bin `centres`, `counts`) from a start; returns
    the weights, means, sigmas, the mean log-likelihood per pixel and the iterations used.
    No sigma falls below `sigma_floor` (DN).

    The two components' parameters are Python floats and every array operation is in place
    on one 1-D histogram: EM on a histogram runs up to a few hundred iterations of a few
    dozen operations on 256 values, whose cost is numpy's per-call overhead, not arithmetic.
    The moments are accumulated about the histogram's middle, where they do not cancel.
    """
    total = float(counts.sum())
    middle = 0.5 * float(centres[0] + centres[-1])
    x = centres - middle
    x2 = x * x
    (w0, w1), (m0, m1), (s0, s1) = (
        [float(v) for v in weights],
        [float(v) - middle for v in means],
        [float(v) for v in sigmas],
    )
    # Sheppard's correction: binning adds bin_width**2 / 12 to each variance
    sheppard = bin_width**2 / 12.0
    floor_var = sigma_floor**2
    log_p0, log_p1, log_norm = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    previous = log_likelihood = -np.inf
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 (n_iter is reported)
        for log_p, w, m, s in ((log_p0, w0, m0, s0), (log_p1, w1, m1, s1)):
            # log(w N(x; m, s))
            np.subtract(x, m, out=log_p)
            log_p *= log_p
            log_p *= -0.5 / (s * s)
            log_p += math.log(w) - math.log(s) - _LOG_SQRT_2PI
        np.logaddexp(log_p0, log_p1, out=log_norm)
        log_likelihood = float(log_norm @ counts) / total
        # responsibilities times counts: the shadow's, and the lit's as the rest
        resp0 = log_p0
        resp0 -= log_norm
        np.exp(resp0, out=resp0)
        resp0 *= counts
        resp1 = counts - resp0
        n0, n1 = float(resp0.sum()) + 1e-12, float(resp1.sum()) + 1e-12
        w0, w1 = (min(max(n / total, 1e-6), 1.0) for n in (n0, n1))
        w0, w1 = w0 / (w0 + w1), w1 / (w0 + w1)
        m0, m1 = float(resp0 @ x) / n0, float(resp1 @ x) / n1
        v0 = float(resp0 @ x2) / n0 - m0 * m0
        v1 = float(resp1 @ x2) / n1 - m1 * m1
        s0 = math.sqrt(max(v0 + sheppard, floor_var))
        s1 = math.sqrt(max(v1 + sheppard, floor_var))
        if abs(log_likelihood - previous) < tol:
            break
        previous = log_likelihood
    return (
        np.array([w0, w1]),
        np.array([m0, m1]) + middle,
        np.array([s0, s1]),
        log_likelihood,
        n_iter,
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

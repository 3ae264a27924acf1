"""The matte across the penumbra estimated from the image, with no outline or profile model.

`mitk_ops.shadow.matte` renders the matte from a polygonal outline blurred by one Gaussian
penumbra; a shadow whose outline is curved, whose penumbra is not a Gaussian or whose width
changes along the edge (the arm's distance to the ground changes) is not that. Here the
matte is measured instead, pixel by pixel in a band around a smooth contour of the
labelling, from the photometric model itself: with the light map ``lit`` and the correction
``lit = gain * observed + offset`` of fully shadowed pixels (transmission ``a = 1 / gain``,
skylight ``b = -offset / gain``)::

    observed = lit * (1 - (1 - a) m) + b m   =>   m = (lit - observed) / ((1 - a) lit - b)

``lit`` inside the band is not known; its smooth part is interpolated from the corrected
image beyond the band (normalised convolution), and what it leaves out (the texture) is
averaged away along the edge: each pixel gets coordinates ``(s, d)``, its nearest contour
point's arc length and its signed distance, and the single-pixel estimates are averaged in
``(s, d)`` bins, smoothed along ``s`` over `along_px` (so the width and position of the edge
are free to change along it, on that scale) and made monotone across it. The matte of a
pixel is its bin's value, interpolated.

References
----------
.. [1] Levin, A., Lischinski, D., Weiss, Y. "A closed-form solution to natural image
   matting", IEEE TPAMI 30(2), 2008 (the matte as an unknown per pixel; here the shadow's
   photometric model stands in for the local colour-line model).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mitk_ops.shadow.labelling import signed_distance
from mitk_ops.shadow.model import apply_correction

__all__ = ["BandMatte", "estimate_band_matte"]

_D_BIN_PX = 0.5
_S_BIN_PX = 8.0


@dataclass(frozen=True)
class BandMatte:
    """Outcome of `estimate_band_matte`.

    Attributes
    ----------
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    band_px : float
        Half-width of the band in which the matte was estimated.
    along_px : float
        Smoothing scale along the edge (px).
    contours : int
        Contours of the labelling the band follows.
    width_px : tuple of float
        10th, 50th and 90th percentile along the edge of the estimated 10-90 % width.
    """

    matte: np.ndarray
    band_px: float
    along_px: float
    contours: int
    width_px: tuple[float, float, float]

    def to_dict(self) -> dict:
        return {
            "method": "band profile",
            "band_px": self.band_px,
            "along_px": self.along_px,
            "contours": self.contours,
            "width_10_50_90_px": [round(w, 2) for w in self.width_px],
        }


def _contour_coordinates(core: np.ndarray, min_length_px: float):
    """Per pixel, the contour id and arc length of the nearest point of `core`'s contours.

    Returns ``(contour_id, arc_px, lengths)``; contour id -1 for pixels nearest to a contour
    shorter than `min_length_px` (or none)."""
    contours, _ = cv2.findContours(core.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    h, w = core.shape
    seeds = np.ones(core.shape, np.uint8)
    kept = []
    for c in contours:
        pts = c[:, 0, :]
        steps = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
        if steps.sum() >= min_length_px:
            kept.append((pts, np.concatenate([[0.0], np.cumsum(steps)[:-1]]), steps.sum()))
            seeds[pts[:, 1], pts[:, 0]] = 0
    if not kept:
        return None
    _, labels = cv2.distanceTransformWithLabels(
        seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # DIST_LABEL_PIXEL numbers the zero pixels in scan order from 1
    ys, xs = np.nonzero(seeds == 0)
    lookup_id = np.full(len(ys) + 1, -1, np.int32)
    lookup_arc = np.zeros(len(ys) + 1, np.float32)
    where = np.full((h, w), -1, np.int64)
    where[ys, xs] = np.arange(1, len(ys) + 1)
    for k, (pts, arc, _) in enumerate(kept):
        idx = where[pts[:, 1], pts[:, 0]]
        lookup_id[idx] = k
        lookup_arc[idx] = arc
    return lookup_id[labels], lookup_arc[labels], [length for _, _, length in kept]


def _smooth_light(corrected: np.ndarray, known: np.ndarray, sigma_px: float) -> np.ndarray:
    """Normalised convolution: `corrected` averaged over `known` pixels at `sigma_px`."""
    w = known.astype(np.float32)
    num = cv2.GaussianBlur(corrected * w, (0, 0), sigma_px)
    den = cv2.GaussianBlur(w, (0, 0), sigma_px)
    return num / np.maximum(den, 1e-6)


def _filled_profile(total: np.ndarray, count: np.ndarray, d_centres: np.ndarray) -> np.ndarray:
    """Bin means (rows: along the edge, columns: across it), bins with (almost) no pixels
    filled from their neighbours across the edge (distances come in discrete values), the
    labelling's 1 / 0 beyond the outermost filled bins; then made monotone."""
    profile = np.empty_like(total)
    prior = (d_centres < 0).astype(np.float64)
    for row in range(total.shape[0]):
        filled = count[row] > 0.05 * max(float(count[row].max()), 1e-12)
        if filled.sum() < 2:
            profile[row] = prior
            continue
        means = total[row, filled] / count[row, filled]
        profile[row] = np.interp(d_centres, d_centres[filled], means, left=1.0, right=0.0)
    return _monotone(profile)


def _monotone(profile: np.ndarray) -> np.ndarray:
    """Non-increasing along axis 1 (from shadow, d < 0, to lit), in 0..1: the mean of the
    running upper and lower envelopes."""
    p = np.clip(profile, 0.0, 1.0)
    upper = np.maximum.accumulate(p[:, ::-1], axis=1)[:, ::-1]
    lower = np.minimum.accumulate(p, axis=1)
    return 0.5 * (upper + lower)


def estimate_band_matte(
    image: np.ndarray,
    mask: np.ndarray,
    gain,
    offset,
    *,
    valid: np.ndarray | None = None,
    band_px: float = 24.0,
    along_px: float = 40.0,
    contour_smoothing_px: float = 4.0,
) -> BandMatte:
    """Estimate the shadow's matte in a band around the labelled boundary (module docstring).

    Parameters
    ----------
    image : (H, W) array
        DN.
    mask : (H, W) bool array
        The labelling (True = shadow), e.g. the graph cut's.
    gain, offset : float or (H, W) arrays
        Correction of fully shadowed pixels, ``lit = gain * observed + offset``.
    valid : (H, W) bool array, optional
        Pixels usable as evidence.
    band_px : float
        Half-width of the band (px): the widest penumbra's half-width plus the labelling's
        error.
    along_px : float
        Gaussian smoothing along the edge (px): the shortest scale on which the penumbra's
        width or position may change.
    contour_smoothing_px : float
        The labelling is smoothed this much (Gaussian sigma) before its contour is taken.

    Returns
    -------
    BandMatte

    Examples
    --------
    >>> import numpy as np
    >>> from mitk_ops.simulate_shadow import apply_shadow, cast_shadow_matte, textured_scene
    >>> truth = cast_shadow_matte((256, 256), 0.3, 8.0, seed=1)
    >>> image = apply_shadow(textured_scene((256, 256), 2000.0, 100.0, seed=2), truth, 0.3)
    >>> est = estimate_band_matte(image, truth >= 0.5, 1 / 0.3, 0.0)
    >>> bool(np.abs(est.matte - truth).mean() < 0.01)
    True
    """
    image = np.asarray(image, np.float32)
    mask = np.asarray(mask, bool)
    usable = np.ones(image.shape, bool) if valid is None else np.asarray(valid, bool)
    gain = np.broadcast_to(np.asarray(gain, np.float32), image.shape)
    offset = np.broadcast_to(np.asarray(offset, np.float32), image.shape)
    smooth = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), contour_smoothing_px) >= 0.5
    base = smooth.astype(np.float32)
    coords = _contour_coordinates(smooth, 4 * along_px)
    if coords is None or smooth.all() or not smooth.any():
        return BandMatte(base, float(band_px), float(along_px), 0, (0.0, 0.0, 0.0))
    contour_id, arc, lengths = coords
    distance = signed_distance(smooth)  # > 0 lit, < 0 shadow
    band = (np.abs(distance) <= band_px) & (contour_id >= 0)

    # the light the scene would have without the shadow: the binary correction beyond the
    # band, its smooth part interpolated across
    corrected = apply_correction(image, base, gain, offset)
    light = _smooth_light(corrected, usable & ~band, band_px)
    transmission = 1.0 / gain
    skylight = -offset / gain
    depth = (1.0 - transmission) * light - skylight
    ok = band & usable & (depth > 1.0)
    single = np.where(ok, (light - image) / np.where(ok, depth, 1.0), 0.0)

    n_d = int(np.ceil(2 * band_px / _D_BIN_PX)) + 1
    d_index = np.clip(np.rint((distance + band_px) / _D_BIN_PX), 0, n_d - 1).astype(np.int64)
    # SciPy only when a shadow is being matted: the shadow check of a shadow-free stack
    # (`mitk merge`) does without its import
    from scipy.ndimage import gaussian_filter1d

    matte = base.copy()
    widths = []
    for k, length in enumerate(lengths):
        n_s = max(1, int(np.ceil(length / _S_BIN_PX)))
        on = ok & (contour_id == k)
        s_index = np.minimum((arc[on] / _S_BIN_PX).astype(np.int64), n_s - 1)
        flat = s_index * n_d + d_index[on]
        total = np.bincount(flat, single[on], n_s * n_d).reshape(n_s, n_d)
        count = np.bincount(flat, None, n_s * n_d).reshape(n_s, n_d)
        sigma_bins = along_px / _S_BIN_PX
        # contours are closed: smoothing wraps around
        total = gaussian_filter1d(total, sigma_bins, axis=0, mode="wrap")
        count = gaussian_filter1d(count, sigma_bins, axis=0, mode="wrap")
        d_centres = np.arange(n_d) * _D_BIN_PX - band_px
        profile = _filled_profile(total, count, d_centres)
        widths.extend(np.abs(np.sum((profile > 0.1) & (profile < 0.9), axis=1) * _D_BIN_PX))
        # bilinear in (s, d) for the band's pixels of this contour
        members = band & (contour_id == k)
        s_pos = arc[members] / _S_BIN_PX - 0.5
        d_pos = (distance[members] + band_px) / _D_BIN_PX
        s0 = np.floor(s_pos).astype(np.int64)
        fs = s_pos - s0
        d0 = np.clip(np.floor(d_pos).astype(np.int64), 0, n_d - 2)
        fd = np.clip(d_pos - d0, 0.0, 1.0)
        s_a, s_b = s0 % n_s, (s0 + 1) % n_s
        value = (1 - fs) * ((1 - fd) * profile[s_a, d0] + fd * profile[s_a, d0 + 1]) + fs * (
            (1 - fd) * profile[s_b, d0] + fd * profile[s_b, d0 + 1]
        )
        matte[members] = value
    w = np.percentile(widths, [10, 50, 90]) if widths else np.zeros(3)
    return BandMatte(
        matte.astype(np.float32),
        float(band_px),
        float(along_px),
        len(lengths),
        (float(w[0]), float(w[1]), float(w[2])),
    )

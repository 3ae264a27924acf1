"""The matte across the penumbra estimated from the image, with no outline or profile model.

`mitk_ops.shadow.matte` renders the matte from a polygonal outline blurred by one Gaussian
penumbra; a shadow whose outline is curved, whose penumbra is not a Gaussian or whose width
changes along the edge (the arm's distance to the ground changes) is not that. Here the
matte is measured instead, in a band around a smooth contour of the labelling, as

    m(x) = P((delta(s) - d) / w(s))

with ``(s, d)`` a pixel's coordinates along the contour (arc length of its nearest contour
point) and across it (signed distance, positive towards the light), ``delta(s)`` and
``w(s)`` the edge's position and 10-90 % width, free to change along the edge (smooth on
the scale `along_px`), and ``P`` the penumbra's profile: a non-decreasing function from 0
to 1, not a parametric one, estimated from the whole edge (all of its pixels at the same
``(delta - d) / w``). The photometric model gives each pixel's evidence: with the light map
``lit`` and the correction ``lit = gain * observed + offset`` of fully shadowed pixels
(transmission ``a = 1 / gain``, skylight ``b = -offset / gain``)::

    observed = lit - depth * m,   depth = (1 - a) lit - b

so ``(lit - observed) / depth`` estimates ``m`` and ``-d(observed)/dd / depth`` estimates
``dm/dd``. ``lit`` inside the band is only known smooth (interpolated from beyond it): the
first rounds fit the matte itself against that, the later ones its derivative across the
edge, where a 1/f^2 texture's error is about white instead of a random walk (the same
reason `mitk_ops.shadow.outline` fits neighbour differences). Each pixel's evidence is
averaged in ``(s, d)`` bins, weighted by its expected spread (the texture is dimmed in the
shadow, so shadowed pixels say more), and ``delta``, ``w`` are fitted per bin of ``s`` by
Gauss-Newton, ``P`` by binning all of it in ``(delta - d) / w`` (alternately). The
labelling's contour wanders with the texture by more than the matte may: its lobes and bays
narrower than `open_close_px` are removed first, its pixel staircase smoothed into a
sub-pixel edge (`distance_smoothing_px`), ``delta`` is refitted on the shorter scale
`delta_along_px`, and the whole estimate is repeated around the first estimate's edge.

References
----------
.. [1] Levin, A., Lischinski, D., Weiss, Y. "A closed-form solution to natural image
   matting", IEEE TPAMI 30(2), 2008 (the matte as an unknown per pixel; here the shadow's
   photometric model stands in for the local colour-line model, and the edge's own
   length for the local windows).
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
#: the profile's table: ``u = (delta - d) / w`` in 10-90 % widths, positive into the shadow
_U = np.linspace(-3.0, 3.0, 301)
#: the profile's derivative is taken as zero beyond this many widths (its tails are noise)
_DENSITY_REACH = 1.6
_ROUNDS = 6  # profile/geometry alternations; the first half on the matte, then its derivative
_GN_STEPS = 8
_PENUMBRA_PER_SIGMA = 2.0 * 1.2815516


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
        Smoothing scale of the penumbra's width along the edge (px).
    contours : int
        Contours of the labelling the band follows.
    width_px : tuple of float
        10th, 50th and 90th percentile along the edge of the estimated 10-90 % width.
    profile : (N,) float ndarray
        The estimated profile ``P`` at ``u = -3 .. 3`` widths (N = 301).
    """

    matte: np.ndarray
    band_px: float
    along_px: float
    contours: int
    width_px: tuple[float, float, float]
    profile: np.ndarray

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

    The frame's border is no edge: where the labelling reaches it, its contour is cut there
    into open pieces (their points on the border dropped), so that pixels by the border take
    the position and width of the edge that crosses it, not of a fit to the border itself.

    Returns ``(contour_id, arc_px, lengths, closed)``; contour id -1 for pixels nearest to a
    contour shorter than `min_length_px` (or none); `closed` per piece (False: cut by the
    frame's border)."""
    contours, _ = cv2.findContours(core.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    h, w = core.shape
    seeds = np.ones(core.shape, np.uint8)
    kept = []
    for c in contours:
        pts = c[:, 0, :]
        steps = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
        if steps.sum() < min_length_px:
            continue
        on_border = (pts[:, 0] <= 0) | (pts[:, 0] >= w - 1) | (pts[:, 1] <= 0) | (
            pts[:, 1] >= h - 1)
        if not on_border.any():
            kept.append((pts, np.concatenate([[0.0], np.cumsum(steps)[:-1]]), steps.sum(), True))
            seeds[pts[:, 1], pts[:, 0]] = 0
            continue
        # open pieces between the border's runs, starting just after one
        start = int(np.argmax(on_border))
        order = np.roll(np.arange(len(pts)), -start)
        inner = ~on_border[order]
        edges = np.diff(np.concatenate([[0], inner.astype(np.int8), [0]]))
        for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True):
            piece = pts[order[a:b]]
            if len(piece) < 2 * _S_BIN_PX:
                continue
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(piece, axis=0).T))])
            kept.append((piece, arc, float(arc[-1]) + 1.0, False))
            seeds[piece[:, 1], piece[:, 0]] = 0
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
    for k, (pts, arc, _, _) in enumerate(kept):
        idx = where[pts[:, 1], pts[:, 0]]
        lookup_id[idx] = k
        lookup_arc[idx] = arc
    return (lookup_id[labels], lookup_arc[labels], [piece[2] for piece in kept],
            [piece[3] for piece in kept])


def _smooth_light(corrected: np.ndarray, known: np.ndarray, sigma_px: float) -> np.ndarray:
    """Normalised convolution: `corrected` averaged over `known` pixels at `sigma_px`,
    computed on pixels binned to a quarter of `sigma_px` (as smooth, ~10x faster)."""
    h, w = corrected.shape
    b = max(1, int(sigma_px // 4))
    weight = known.astype(np.float32)
    small = (max(1, w // b), max(1, h // b))
    num = cv2.resize(corrected * weight, small, interpolation=cv2.INTER_AREA)
    den = cv2.resize(weight, small, interpolation=cv2.INTER_AREA)
    num = cv2.GaussianBlur(num, (0, 0), sigma_px / b)
    den = cv2.GaussianBlur(den, (0, 0), sigma_px / b)
    light = num / np.maximum(den, 1e-6)
    return cv2.resize(light, (w, h), interpolation=cv2.INTER_LINEAR)


def _monotone(profile: np.ndarray) -> np.ndarray:
    """Non-decreasing in 0..1: the mean of the running upper and lower envelopes."""
    p = np.clip(profile, 0.0, 1.0)
    upper = np.minimum.accumulate(p[::-1])[::-1]
    lower = np.maximum.accumulate(p)
    return 0.5 * (upper + lower)


def _normalised(table: np.ndarray, delta, width):
    """`table` re-expressed so that P(0) = 0.5 and its 10-90 % width is 1, and the edge's
    positions and widths that keep the same matte."""
    ramp = table + np.arange(len(_U)) * 1e-9  # strictly increasing for the inversion
    u10, u50, u90 = (float(np.interp(q, ramp, _U)) for q in (0.1, 0.5, 0.9))
    k = max(u90 - u10, 1e-3)
    renorm = np.interp(u50 + _U * k, _U, table, left=0.0, right=1.0)
    return renorm, delta - width * u50, width * k


def _gauss_newton(evidence, weight, d_centres, table, delta, width, band_px, *, derivative,
                  delta_only=False):
    """Per row (a bin along the edge): ``delta``, ``w`` of ``P((delta - d) / w)`` (or of its
    derivative across the edge, ``P'(u) / w``) fitted to the binned evidence."""
    value = np.gradient(table, _U) if derivative else table
    slope = np.gradient(value, _U)
    for _ in range(_GN_STEPS):
        w = width[:, None]
        u = (delta[:, None] - d_centres[None, :]) / w
        f = np.interp(u, _U, value)
        df = np.interp(u, _U, slope)
        if derivative:
            residual = evidence - f / w
            j_delta = df / (w * w)
            j_width = -(f + df * u) / (w * w)
        else:
            residual = evidence - f
            j_delta = df / w
            j_width = -df * u / w
        w_delta, w_width = weight * j_delta, weight * j_width
        a11 = (w_delta * j_delta).sum(1)
        a12 = (w_delta * j_width).sum(1)
        a22 = (w_width * j_width).sum(1)
        b1 = (w_delta * residual).sum(1)
        b2 = (w_width * residual).sum(1)
        damping = 1e-2 * (a11 + a22) + 1e-12
        a11, a22 = a11 + damping, a22 + damping
        if delta_only:
            step_d, step_w = b1 / a11, 0.0
        else:
            det = a11 * a22 - a12 * a12
            step_d = (a22 * b1 - a12 * b2) / det
            step_w = (a11 * b2 - a12 * b1) / det
        delta = np.clip(delta + np.clip(step_d, -2.0, 2.0), -0.75 * band_px, 0.75 * band_px)
        width = np.clip(width + np.clip(step_w, -0.3 * width, 0.3 * width), 1.0, band_px)
    return delta, width


def _profile_table(evidence, weight, d_centres, delta, width, *, derivative):
    """``P`` from every bin at its ``u = (delta - d) / w``, normalised (`_normalised`)."""
    u = (delta[:, None] - d_centres[None, :]) / width[:, None]
    inside = (u > _U[0]) & (u < _U[-1])
    idx = np.clip(np.rint((u - _U[0]) / (_U[1] - _U[0])).astype(np.int64), 0, len(_U) - 1)
    if derivative:
        # the evidence is P'(u) / w: P'(u) is w times it, with w^2 times its variance
        weight = weight / width[:, None] ** 2
        evidence = evidence * width[:, None]
    total_w = np.bincount(idx[inside], weight[inside], len(_U))
    total = np.bincount(idx[inside], (weight * evidence)[inside], len(_U))
    ok = total_w > 1e-3 * total_w.max()
    mean = np.interp(_U, _U[ok], total[ok] / total_w[ok])
    if derivative:
        density = np.where(np.abs(_U) < _DENSITY_REACH, np.clip(mean, 0.0, None), 0.0)
        cumulative = np.cumsum(density)
        table = cumulative / max(float(cumulative[-1]), 1e-12)
    else:
        table = _monotone(mean)
    return _normalised(table, delta, width)


def _binned(values, flat, n_rows, n_d, sigma_rows, count=None, closed=True):
    """Sums of `values` per (row, d) bin smoothed along the rows (wrapping on a closed
    contour, with zeros beyond an open piece's ends), divided by the smoothed counts; and
    those counts."""
    from scipy.ndimage import gaussian_filter1d

    mode = "wrap" if closed else "constant"
    if count is None:
        count = np.bincount(flat, None, n_rows * n_d).reshape(n_rows, n_d).astype(np.float64)
        count = gaussian_filter1d(count, sigma_rows, axis=0, mode=mode)
    total = np.bincount(flat, values, n_rows * n_d).reshape(n_rows, n_d)
    total = gaussian_filter1d(total, sigma_rows, axis=0, mode=mode)
    return total / np.maximum(count, 1e-12), count


def _central_differences(values: np.ndarray, ys: np.ndarray, xs: np.ndarray):
    """``cv2.Sobel(values, cv2.CV_32F, 1, 0, ksize=1)`` and its ``(0, 1)`` twin (float32
    values: the same numbers) at the pixels ``(ys, xs)`` only: the difference of the two
    neighbours, reflected (101) at the frame's border, where it is 0."""
    h, w = values.shape
    right, left = np.where(xs + 1 < w, xs + 1, w - 2), np.where(xs > 0, xs - 1, 1)
    below, above = np.where(ys + 1 < h, ys + 1, h - 2), np.where(ys > 0, ys - 1, 1)
    return values[ys, right] - values[ys, left], values[below, xs] - values[above, xs]


def _one_pass(image, distance, usable, gain, offset, band_px, along_px, delta_along_px, table):
    """One estimate around the zero level of `distance`: ``(matte, table, widths, contours,
    new_distance)``, or None when there is no contour long enough."""
    core = distance < 0
    coords = _contour_coordinates(core, 4 * along_px)
    if coords is None:
        return None
    contour_id, arc, lengths, closed = coords
    band = (np.abs(distance) <= band_px) & (contour_id >= 0)
    base = core.astype(np.float32)
    corrected = apply_correction(image, base, gain, offset)
    light = _smooth_light(corrected, usable & ~band, band_px)
    transmission = 1.0 / gain
    depth = (1.0 - transmission) * light + offset / gain
    ok = band & usable & (depth > 1.0)
    ys, xs = np.nonzero(ok)
    if len(ys) == 0:
        return None
    depth_ok = depth[ys, xs]
    matte_evidence = (light[ys, xs] - image[ys, xs]) / depth_ok
    # the derivative across the edge (towards the light) of the observed image
    gx, gy = _central_differences(image, ys, xs)
    nx, ny = _central_differences(distance, ys, xs)
    norm = np.maximum(np.hypot(nx, ny), 1e-6)
    slope_evidence = 0.5 * (gx * nx + gy * ny) / norm / depth_ok

    n_d = int(np.ceil(2 * band_px / _D_BIN_PX)) + 1
    d_centres = np.arange(n_d) * _D_BIN_PX - band_px
    d_index = np.clip(np.rint((distance[ys, xs] + band_px) / _D_BIN_PX), 0, n_d - 1)
    ids, arcs = contour_id[ys, xs], arc[ys, xs]
    # one row per S bin of every contour, stacked (the smoothing wraps within a contour)
    pieces = []
    for k, length in enumerate(lengths):
        n_s = max(1, int(np.ceil(length / _S_BIN_PX)))
        on = ids == k
        s_index = np.minimum((arcs[on] / _S_BIN_PX).astype(np.int64), n_s - 1)
        flat = s_index * n_d + d_index[on].astype(np.int64)
        pieces.append((on, flat, n_s, closed[k]))
    a_typical = float(np.median(transmission[ys, xs]))

    def evidence(sigma_px):
        m_rows, g_rows, c_rows = [], [], []
        for on, flat, n_s, is_closed in pieces:
            m, c = _binned(matte_evidence[on], flat, n_s, n_d, sigma_px / _S_BIN_PX,
                           closed=is_closed)
            g, _ = _binned(slope_evidence[on], flat, n_s, n_d, sigma_px / _S_BIN_PX, c,
                           closed=is_closed)
            m_rows.append(m)
            g_rows.append(g)
            c_rows.append(c)
        return np.vstack(m_rows), np.vstack(g_rows), np.vstack(c_rows)

    def weights(count, delta, width):
        # the texture's error is dimmed by the shadow: shadowed pixels weigh more
        m = np.interp((delta[:, None] - d_centres[None, :]) / width[:, None], _U, table)
        return count / (1.0 - (1.0 - a_typical) * m) ** 2

    m_ev, g_ev, count = evidence(along_px)
    n_rows = m_ev.shape[0]
    delta = np.zeros(n_rows)
    width = np.full(n_rows, 8.0)
    for r in range(_ROUNDS):
        derivative = r >= _ROUNDS // 2
        ev = g_ev if derivative else m_ev
        w8 = weights(count, delta, width)
        delta, width = _gauss_newton(ev, w8, d_centres, table, delta, width, band_px,
                                     derivative=derivative)
        if not derivative or r > _ROUNDS // 2:
            table, delta, width = _profile_table(ev, w8, d_centres, delta, width,
                                                 derivative=derivative)
    if delta_along_px:
        _, g_short, c_short = evidence(delta_along_px)
        delta, _ = _gauss_newton(g_short, weights(c_short, delta, width), d_centres, table,
                                 delta, width, band_px, derivative=True, delta_only=True)

    # render: delta and w interpolated along each contour, the profile at each pixel
    near = (np.abs(distance) <= 2 * band_px) & (contour_id >= 0)
    by, bx = np.nonzero(near)
    ids_b, arcs_b, d_b = contour_id[by, bx], arc[by, bx], distance[by, bx]
    values = np.empty(len(by), np.float64)
    shifts = np.empty(len(by), np.float64)
    start = 0
    for k, (_, _, n_s, is_closed) in enumerate(pieces):
        on = ids_b == k
        s_pos = arcs_b[on] / _S_BIN_PX - 0.5
        s0 = np.floor(s_pos).astype(np.int64)
        fs = s_pos - s0
        if is_closed:
            sa, sb = s0 % n_s, (s0 + 1) % n_s
        else:
            sa, sb = np.clip(s0, 0, n_s - 1), np.clip(s0 + 1, 0, n_s - 1)
        dk, wk = delta[start:start + n_s], width[start:start + n_s]
        edge = (1 - fs) * dk[sa] + fs * dk[sb]
        w_px = (1 - fs) * wk[sa] + fs * wk[sb]
        values[on] = np.interp((edge - d_b[on]) / w_px, _U, table)
        shifts[on] = edge
        start += n_s
    matte = base.copy()
    inband = band[by, bx]
    matte[by[inband], bx[inband]] = values[inband]
    new_distance = distance.copy()
    new_distance[by, bx] = d_b - shifts
    return matte, table, width, len(lengths), new_distance


def _grow(mask: np.ndarray, radius: float) -> np.ndarray:
    """Pixels within `radius` of `mask` (dilation by a disk; OpenCV's 5x5 chamfer
    distance, within ~2 %)."""
    if mask.all():
        return mask.copy()
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    return distance <= radius


def _extrapolated_to_border(distance: np.ndarray, margin: int, base: int = 4) -> np.ndarray:
    """`distance` in the outer `margin` rows and columns extrapolated linearly from the ones
    inside (its slope over `base` px): the labelling has no evidence by the frame's border
    and bends its edge there, where the shadow's edge goes straight on out of the frame."""
    h, w = distance.shape
    if min(h, w) <= 2 * (margin + base):
        return distance
    d = distance.copy()
    steps = np.arange(margin, 0, -1, dtype=np.float32)[:, None]  # rows 0 .. margin-1
    for view in (d, d.T):  # top and bottom rows, then left and right columns
        inner, deeper = view[margin], view[margin + base]
        view[:margin] = inner + steps * (inner - deeper) / base
        inner, deeper = view[-margin - 1], view[-margin - 1 - base]
        view[-margin:] = inner + steps[::-1] * (inner - deeper) / base
    return d


def _open_close(mask: np.ndarray, radius: float) -> np.ndarray:
    """Opening then closing by a disk of `radius`: protrusions and gaps narrower than the
    disk removed, straight edges left where they are."""
    opened = _grow(~_grow(~mask, radius), radius)  # erode, then dilate
    return ~_grow(~_grow(opened, radius), radius)  # dilate, then erode


def estimate_band_matte(
    image: np.ndarray,
    mask: np.ndarray,
    gain,
    offset,
    *,
    valid: np.ndarray | None = None,
    band_px: float = 32.0,
    along_px: float = 128.0,
    delta_along_px: float = 16.0,
    contour_smoothing_px: float = 2.0,
    passes: int = 2,
    open_close_px: float = 6.0,
    distance_smoothing_px: float = 4.0,
    border_px: float = 8.0,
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
        error (its edge may be fitted up to 0.75 of this away from the labelling's).
    along_px : float
        Gaussian smoothing along the edge (px) of the penumbra's width and position.
    delta_along_px : float
        The shorter smoothing of the position refitted last (0: none).
    contour_smoothing_px : float
        The labelling is smoothed this much (Gaussian sigma) before its contour is taken.
    passes : int
        Estimates, each around the previous one's edge (its distance field shifted by the
        fitted position).
    open_close_px : float
        The labelling is first opened and closed by a disk of this radius: the cut's lobes
        and bays narrower than the disk (dark grains joined to the shadow, bright ones cut
        out of it) go, straight edges stay.
    distance_smoothing_px : float
        The signed distance to the labelling is smoothed this much (Gaussian sigma): the
        pixel staircase of the cut's boundary becomes a sub-pixel edge.

    Returns
    -------
    BandMatte

    Examples
    --------
    >>> import numpy as np
    >>> from mitk_ops.simulate_shadow import apply_shadow, cast_shadow_matte, textured_scene
    >>> truth = cast_shadow_matte((256, 256), 0.3, 8.0, seed=1)
    >>> image = apply_shadow(textured_scene((256, 256), 2000.0, 100.0, seed=2), truth, 0.3)
    >>> est = estimate_band_matte(image, truth >= 0.5, 1 / 0.3, 0.0, along_px=48.0)
    >>> bool(np.abs(est.matte - truth).mean() < 0.01)
    True
    """
    from scipy.special import ndtr

    image = np.asarray(image, np.float32)
    core = np.asarray(mask, bool)
    usable = np.ones(image.shape, bool) if valid is None else np.asarray(valid, bool)
    gain = np.broadcast_to(np.asarray(gain, np.float32), image.shape)
    offset = np.broadcast_to(np.asarray(offset, np.float32), image.shape)
    table = ndtr(_U * _PENUMBRA_PER_SIGMA)  # the first guess: a blurred step
    matte = core.astype(np.float32)
    widths, contours = np.zeros(1), 0
    if open_close_px:
        core = _open_close(core, open_close_px)
    if contour_smoothing_px:
        core = cv2.GaussianBlur(core.astype(np.float32), (0, 0), contour_smoothing_px) >= 0.5
    if core.all() or not core.any():
        passes = 0
    distance = signed_distance(core, precise=False) if passes else None
    if passes and border_px:
        distance = _extrapolated_to_border(distance, int(border_px))
    if distance_smoothing_px and passes:
        # padded by point reflection (a straight edge goes on straight), not mirrored,
        # which would turn the edge parallel to the frame's border where it leaves it
        pad = int(np.ceil(3 * distance_smoothing_px))
        padded = np.pad(distance, pad, mode="reflect", reflect_type="odd")
        distance = cv2.GaussianBlur(padded, (0, 0), distance_smoothing_px)[pad:-pad, pad:-pad]
    for _ in range(max(0, passes)):
        estimate = _one_pass(image, distance, usable, gain, offset, float(band_px),
                             float(along_px), float(delta_along_px), table)
        if estimate is None:
            break
        matte, table, widths, contours, distance = estimate
    w = np.percentile(widths, [10, 50, 90])
    return BandMatte(
        matte.astype(np.float32),
        float(band_px),
        float(along_px),
        int(contours),
        (float(w[0]), float(w[1]), float(w[2])),
        np.asarray(table, np.float64),
    )

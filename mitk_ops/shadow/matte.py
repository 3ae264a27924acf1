"""Stage 4: the soft matte across the penumbra.

`estimate_matte` fits the labelled outline edge by edge as straight lines (the polygonal
fit); `mitk_ops.shadow.outline.refine_outline` fits the whole outline at once.
`estimate_band_matte` (`mitk_ops.shadow.band_matte`) estimates the matte per pixel without
assuming an outline shape or a profile."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.shadow.labelling import FULL_FRAME_PX, signed_distance
from mitk_ops.shadow.model import apply_correction
from mitk_ops.shadow.outline import (
    Line,
    blur_coverage,
    intersect_lines,
    project_onto_line,
    refine_outline,
    render_matte,
    strip_pixels,
)

# 10-90 % rise distance of a Gaussian-blurred step, in sigmas
_PENUMBRA_PER_SIGMA = 2.0 * 1.2815516
# the matte is within 1 % of 0 or 1 beyond this many sigmas from the edge
_BAND_SIGMAS = 2.33
# penumbrae at least this wide (Gaussian sigma) are fitted on binned pixels
_BINNED_OUTLINE_SIGMA_PX = 2.0
# on full frames (`FULL_FRAME_PX`) the outline is fitted on pixels binned twice as much
# first, then for at most this many steps at the fit's own binning
_FINE_ITERATIONS = 6
# outlines of more lines than this per 512 px of frame side, or with fewer than this share
# of them fitted as lines, are curved: not refined as a whole
_MAX_OUTLINE_LINES = 48
_MIN_FITTED_SHARE = 0.25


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
    # SciPy only when a shadow is being matted (not for the shadow check of every stack)
    from scipy.special import ndtr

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
    strip = strip_pixels(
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
    line = Line(point, new_direction, new_normal, "fitted")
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


def _vertex(a: Line, b: Line, corner, reach: float):
    """Where consecutive boundary lines meet, near the contour's corner point."""
    if a.kind == "border" and b.kind == "border":
        return corner
    if "border" in (a.kind, b.kind):
        free, wall = (b, a) if a.kind == "border" else (a, b)
        x, sin_angle = intersect_lines(free, wall)
        return x if x is not None and sin_angle > 1e-3 else project_onto_line(free, corner)
    x, sin_angle = intersect_lines(a, b)
    if x is not None and sin_angle > np.sin(np.radians(10.0)) and np.hypot(*(x - corner)) < reach:
        return x
    return 0.5 * (project_onto_line(a, corner) + project_onto_line(b, corner))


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
            edges.append((i0, Line(p0, direction, normal, "border")))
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
            edges.append((i0, Line(p0 + (centre_px + 0.5) * normal, direction, normal, "cut")))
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
    matte, fit, _polygons = estimate_outline(image, mask, valid, window_px)
    return matte, fit


def _refinable(polygons, shape) -> bool:
    """Whether `refine_outline_matte` fits this outline as a whole: a curved one (many short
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


def estimate_outline(image, mask, valid, window_px, refined_next: bool = False):
    """`estimate_matte`, and the outline's polygons it rendered (empty if none).

    With `refined_next` the edges are not fitted a second time with the re-fitted width when
    the outline will be fitted as a whole next (`refine_outline_matte`), which fits both again.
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


def refine_outline_matte(image, matte, matte_fit, polygons, gain_map, offset_map, usable, distance):
    """The outline fitted as a whole (`refine_outline`) against the corrected scene.

    `distance` is the signed distance to ``matte >= 0.5``. The scene without the shadow is
    known outside the penumbra band (the correction) and interpolated across it (normalised
    Gaussian convolution at the band's scale); the fit is kept when the image prefers it.
    The interpolation is used on both sides of the band's edge too, not the corrected image
    itself: the misfit is then the texture the smooth scene leaves out everywhere, which is
    what its spread model describes, instead of texture in the band and almost nothing
    beyond it (that step in the misfit biases the edges, docs/shadow.md).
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
        min(image.shape) >= FULL_FRAME_PX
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

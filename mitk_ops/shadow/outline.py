"""The shadow's outline as straight lines, rendered as a soft matte and fitted jointly.

`mitk_ops.shadow.estimate_matte` finds the outline edge by edge: each straight piece of the
labelled boundary is fitted on its own, in windows along it. That leaves the outline's
geometry short of what the image says in three places: short pieces (concave junctions, the
rounded corners of the labelling) are not fitted at all, a straight edge that the labelling
bent is fitted as two lines, each from half the pixels, and corners are wherever the two
neighbours happen to meet. `refine_outline` fits all lines of the outline at once, each
from all of its pixels, with corners where the lines meet, against a model of the image:

    observed = lit - depth * matte(lines, sigma)

``lit`` is the scene without the shadow (outside the band known from the correction, inside
it interpolated), ``depth`` the light the full shadow takes away there. Because the rock's
texture has a power spectrum falling about as 1/f**2 (what it leaves of ``lit`` unexplained
is mostly coarse), the misfit is taken on neighbour differences, where that texture is about
white. Its spread is modelled per pair: the unexplained texture is dimmed with the light
the matte leaves, the sensor's noise is not; the loss is a Cauchy density's negative log in
those units (a composite likelihood), because a fit with one spread everywhere prefers the
bigger shadow that dims the misfit. Short lines the image does not need (the labelling's
wiggles and chamfers) are pruned after the fit. The matte is the outline's
sub-pixel coverage blurred by the penumbra; its derivative along a line's normal is, to first
order, the Gaussian integrated along the segment (closed form), so each Gauss-Newton step
needs one render.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

# SciPy is imported by the functions that fit an outline: the shadow check of a shadow-free
# image (every `mitk merge`) does without it
if TYPE_CHECKING:
    import scipy.sparse as sp

# Cauchy loss scale, in standard deviations of the misfit
_CAUCHY_C = 2.0
# E[x rho'(x)] of that loss for standard normal x: the weight of the variance's log that
# keeps the fit unbiased where the misfit's spread depends on the matte (composite likelihood)
_KAPPA = 0.31423
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
# consecutive lines closer than this to parallel do not define a corner
_MIN_CORNER_SIN = np.sin(np.radians(3.0))


@dataclass(frozen=True)
class Line:
    """A straight piece of the shadow boundary (the matte's 0.5 level)."""

    point: np.ndarray  # (x, y) on the line
    direction: np.ndarray  # unit vector along it
    normal: np.ndarray  # unit vector towards the light
    kind: str  # "fitted" (to the image), "cut" (labelling + global offset), "border"


def strip_pixels(p0, direction, normal, u_range, half_width, shape, window=None):
    """Pixels of the rectangle ``u in u_range, |v| <= half_width`` in the frame of a line
    through `p0`: ``(ys, xs, u, v)`` or None. `window` ``(y0, y1, x0, x1)`` (end excluded)
    limits them to a part of the frame."""
    wy0, wy1, wx0, wx1 = (0, shape[0], 0, shape[1]) if window is None else window
    p0, direction, normal = (np.asarray(a, np.float64) for a in (p0, direction, normal))
    # the rectangle's four corners, vectorised
    along = np.repeat(np.asarray(u_range, np.float64), 2)[:, None] * direction
    across = np.array([-1.0, 1.0, -1.0, 1.0])[:, None] * (half_width * normal)
    corners = p0 + along + across
    x0, y0 = np.floor(corners.min(axis=0)).astype(int)
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
    x0, y0 = max(x0, wx0), max(y0, wy0)
    x1, y1 = min(x1, wx1 - 1), min(y1, wy1 - 1)
    if x1 < x0 or y1 < y0:
        return None
    ys = np.arange(y0, y1 + 1)[:, None]
    xs = np.arange(x0, x1 + 1)[None, :]
    rx, ry = xs - p0[0], ys - p0[1]
    u = rx * direction[0] + ry * direction[1]
    v = rx * normal[0] + ry * normal[1]
    keep = (u >= u_range[0]) & (u <= u_range[1]) & (np.abs(v) <= half_width)
    ky, kx = np.nonzero(keep)
    return ky + y0, kx + x0, u[keep], v[keep]


def _edge_pixels(p0, direction, normal, u_end, window, chunk_px: float = 8.0):
    """The pixels within 1 px of many segments at once, in no order and possibly repeated:
    ``(ys, xs, segment, v)`` (v: signed distance along the segment's normal).

    Segment ``j`` runs from ``p0[j] - 0.5 direction[j]`` to ``p0[j] + u_end[j] direction[j]``
    (`strip_pixels`' rectangle with ``u_range = (-0.5, u_end)``, ``half_width = 1``). Each is
    cut into pieces `chunk_px` long, each looked for in a small box of its own rather than
    in the segment's bounding box, most of which a slanted segment misses.
    """
    wy0, wy1, wx0, wx1 = window
    u0 = -0.5
    counts = np.maximum(np.ceil((u_end - u0) / chunk_px).astype(int), 1)
    line = np.repeat(np.arange(len(p0)), counts)
    piece = np.arange(len(line)) - np.repeat(np.cumsum(counts) - counts, counts)
    d, n, p = direction[line], normal[line], p0[line]
    centres = p + (u0 + chunk_px * (piece + 0.5))[:, None] * d
    half = 0.5 * chunk_px * np.abs(d) + np.abs(n)
    size_x, size_y = (int(np.ceil(2.0 * half[:, k].max())) + 2 for k in (0, 1))
    xs = np.floor(centres[:, 0] - half[:, 0]).astype(int)[:, None, None] + np.arange(size_x)
    ys = np.floor(centres[:, 1] - half[:, 1]).astype(int)[:, None, None] + np.arange(size_y)[
        :, None
    ]
    xs, ys = np.broadcast_arrays(xs, ys)
    rx = xs - p[:, 0, None, None]
    ry = ys - p[:, 1, None, None]
    u = rx * d[:, 0, None, None] + ry * d[:, 1, None, None]
    v = rx * n[:, 0, None, None] + ry * n[:, 1, None, None]
    keep = (u >= u0) & (u <= u_end[line][:, None, None]) & (np.abs(v) <= 1.0)
    keep &= (xs >= wx0) & (xs < wx1) & (ys >= wy0) & (ys < wy1)
    return ys[keep], xs[keep], np.broadcast_to(line[:, None, None], keep.shape)[keep], v[keep]


def _render_coverage(polygons, shape, window=None) -> np.ndarray:
    """Shadow coverage (float32 0..1) of the polygons, anti-aliased along their edges.

    `polygons` are ``(vertices, lines, sign, is_hole, area)``; line ``i`` runs from vertex
    ``i`` to vertex ``i + 1``. `window` ``(y0, y1, x0, x1)``: only that part of the frame
    (the same values as there in the whole frame's coverage).
    """
    wy0, wy1, wx0, wx1 = (0, shape[0], 0, shape[1]) if window is None else window
    cover = np.zeros((wy1 - wy0, wx1 - wx0), np.uint8)
    scale = 1 << 4
    # the window's origin, in the fixed-point coordinates cv2.fillPoly takes (an integer
    # shift: the rasterisation is the whole frame's)
    origin = np.array([wx0, wy0], np.int32) * scale
    # outer boundaries and holes, largest first, so that nested regions come out right
    for vertices, _lines, _sign, is_hole, _area in sorted(polygons, key=lambda p: -p[4]):
        cv2.fillPoly(
            cover,
            [np.round(vertices * scale).astype(np.int32) - origin],
            0 if is_hole else 1,
            cv2.LINE_8,
            4,
        )
    coverage = cover.astype(np.float32)
    # within a pixel of an edge, the covered fraction of the pixel is ~ 0.5 - v (v: signed
    # distance towards the light); cv2.fillPoly alone would round it to 0 or 1
    starts, directions, normals, ends = [], [], [], []
    for vertices, lines, sign, _is_hole, _area in polygons:
        p0 = np.asarray(vertices, np.float64)
        chord = np.roll(p0, -1, axis=0) - p0
        length = np.hypot(chord[:, 0], chord[:, 1])
        drawn = (length >= 1e-6) & np.array([line.kind != "border" for line in lines])
        direction = chord[drawn] / length[drawn, None]
        starts.append(p0[drawn])
        directions.append(direction)
        normals.append(sign * np.stack([-direction[:, 1], direction[:, 0]], axis=1))
        ends.append(length[drawn] + 0.5)
    starts = np.concatenate(starts) if starts else np.zeros((0, 2))
    if not len(starts):
        return coverage
    ys, xs, line, v = _edge_pixels(
        starts, np.concatenate(directions), np.concatenate(normals), np.concatenate(ends),
        (wy0, wy1, wx0, wx1),
    )
    # each pixel takes the nearest line's fraction (the first of equally near ones)
    pixel = (ys - wy0) * cover.shape[1] + (xs - wx0)
    order = np.lexsort((line, np.abs(v), pixel))
    pixel, v = pixel[order], v[order]
    first = np.ones(len(pixel), bool)
    first[1:] = pixel[1:] != pixel[:-1]
    coverage.ravel()[pixel[first]] = np.clip(0.5 - v[first], 0.0, 1.0)
    return coverage



def render_matte(polygons, shape, sigma_px: float) -> np.ndarray:
    """The matte of an outline: its coverage blurred by a penumbra of Gaussian `sigma_px`.

    `sigma_px` is the width of the observed edge profile, which includes each pixel's own
    1 px footprint (variance 1/12) that the coverage already has.

    Returns
    -------
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    """
    return blur_coverage(_render_coverage(polygons, shape), sigma_px)


def _blur_reach(sigma_px: float) -> int:
    """Pixels from which `blur_coverage`'s kernel reaches a pixel (OpenCV's float kernel
    spans 4 sigma each side)."""
    return int(np.ceil(4.0 * _render_sigma(sigma_px))) + 1


def render_matte_near(polygons, shape, sigma_px: float, boxes) -> np.ndarray:
    """`render_matte`, computed only around `boxes` ``(y0, y1, x0, x1)`` each (end excluded).

    Returns
    -------
    matte : (H, W) float32 ndarray
        `render_matte`'s values (up to float rounding) within the boxes and up to 1 px around
        them (enough for a 3 x 3 derivative there); zero elsewhere.
    """
    h, w = shape
    boxes = np.asarray(boxes)
    reach = _blur_reach(sigma_px) + 1

    def grown(box, by):
        return (max(box[0] - by, 0), min(box[1] + by, h), max(box[2] - by, 0), min(box[3] + by, w))

    # the coverage once, on the boxes' bounding box and what the blur reaches from it
    oy, y1, ox, x1 = grown((boxes[:, 0].min(), boxes[:, 1].max(), boxes[:, 2].min(),
                            boxes[:, 3].max()), reach)
    coverage = _render_coverage(polygons, shape, (oy, y1, ox, x1))
    matte = np.zeros(shape, np.float32)
    # blurred box by box (the outline's band is thin: its bounding box is mostly far from it)
    for box in boxes:
        wy0, wy1, wx0, wx1 = grown(box, reach)
        blurred = blur_coverage(coverage[wy0 - oy : wy1 - oy, wx0 - ox : wx1 - ox], sigma_px)
        iy0, iy1, ix0, ix1 = grown(box, 1)
        matte[iy0:iy1, ix0:ix1] = blurred[iy0 - wy0 : iy1 - wy0, ix0 - wx0 : ix1 - wx0]
    return matte


def _row_boxes(ys: np.ndarray, xs: np.ndarray, rows_px: int = 32) -> np.ndarray:
    """Bounding boxes ``(y0, y1, x0, x1)`` (end excluded) of the pixels ``(ys, xs)`` (sorted
    by row) in bands of `rows_px` rows."""
    band = ys // rows_px
    starts = np.flatnonzero(np.r_[True, band[1:] != band[:-1]])
    return np.stack([
        np.minimum.reduceat(ys, starts),
        np.maximum.reduceat(ys, starts) + 1,
        np.minimum.reduceat(xs, starts),
        np.maximum.reduceat(xs, starts) + 1,
    ], axis=1)


def _render_sigma(sigma_px: float) -> float:
    """The blur that turns the coverage into a matte whose observed profile has Gaussian
    width `sigma_px`: the pixels' own footprint (a 1 px box, variance 1/12) taken out."""
    return float(np.sqrt(max(sigma_px**2 - 1.0 / 12.0, 0.09)))


def blur_coverage(coverage: np.ndarray, sigma_px: float) -> np.ndarray:
    """A shadow's sub-pixel coverage (float 0..1) blurred into a matte by a penumbra whose
    observed edge profile has Gaussian width `sigma_px` (see `render_matte`)."""
    # the profile's width includes the pixels' own footprint, which the coverage already has
    render_sigma = _render_sigma(sigma_px)
    matte = cv2.GaussianBlur(
        np.asarray(coverage, np.float32), (0, 0), render_sigma, borderType=cv2.BORDER_REFLECT
    )
    return np.clip(matte, 0.0, 1.0, out=matte)


# --------------------------------------------------------------------------- geometry


def intersect_lines(a: Line, b: Line):
    """``(point, |sin angle|)`` where lines `a` and `b` cross; ``(None, 0)`` if parallel."""
    cross = a.direction[0] * b.direction[1] - a.direction[1] * b.direction[0]
    if abs(cross) < 1e-9:
        return None, 0.0
    diff = b.point - a.point
    s = (diff[0] * b.direction[1] - diff[1] * b.direction[0]) / cross
    return a.point + s * a.direction, abs(cross)


def project_onto_line(line: Line, p):
    """The point of `line` nearest to `p`."""
    return line.point + np.dot(p - line.point, line.direction) * line.direction


def _corner(a: Line, b: Line, previous, max_move_px: float):
    """Where lines `a` and `b` meet, near their `previous` corner."""
    if a.kind == "border" and b.kind == "border":
        return previous
    x, sin_angle = intersect_lines(a, b)
    if x is None or sin_angle < _MIN_CORNER_SIN or np.hypot(*(x - previous)) > max_move_px:
        # (nearly) parallel neighbours: join them where they pass the old corner
        x = 0.5 * (project_onto_line(a, previous) + project_onto_line(b, previous))
    return x


def _corners(lines, previous, max_move_px: float):
    """Vertex ``i`` where lines ``i - 1`` and ``i`` meet (near `previous` vertex ``i``)."""
    return np.array(
        [_corner(lines[i - 1], lines[i], previous[i], max_move_px) for i in range(len(lines))]
    )


def _without_line(vertices, lines, i: int, max_move_px: float):
    """The outline without line `i`: its neighbours meet where its two corners were."""
    lines = lines[:i] + lines[i + 1 :]
    k = len(lines)
    joint = 0.5 * (vertices[i] + vertices[(i + 1) % len(vertices)])
    vertices = np.delete(vertices, i, axis=0)
    i %= k
    vertices[i] = _corner(lines[i - 1], lines[i], joint, max_move_px)
    return vertices, lines


def _drop_collapsed(vertices, lines, max_move_px: float):
    """Remove free lines whose segment has shrunk below half a pixel or turned around: a
    corner cut by the labelling that the fit has pushed out to the real corner."""
    changed = True
    while changed and len(lines) > 3:
        changed = False
        k = len(lines)
        for i in range(k):
            if lines[i].kind == "border":
                continue
            if (vertices[(i + 1) % k] - vertices[i]) @ lines[i].direction < 0.5:
                vertices, lines = _without_line(vertices, lines, i, max_move_px)
                changed = True
                break
    return vertices, lines


def _collinear_pairs(vertices, lines, max_angle_deg: float = 5.0, max_gap_px: float = 1.5):
    """Indices ``i`` of consecutive free lines ``i, i + 1`` that may be one straight edge
    the labelling bent: nearly parallel, each passing near the other's middle."""
    max_cross = np.sin(np.radians(max_angle_deg))
    k = len(lines)
    out = []
    for i in range(k if k > 3 else 0):
        a, b = lines[i], lines[(i + 1) % k]
        if "border" in (a.kind, b.kind):
            continue
        if abs(a.direction[0] * b.direction[1] - a.direction[1] * b.direction[0]) > max_cross:
            continue
        len_a, len_b, mid_a, mid_b = _pair_segments(vertices, i)
        if (
            abs((mid_b - a.point) @ a.normal) > max_gap_px + 0.02 * len_b
            or abs((mid_a - b.point) @ b.normal) > max_gap_px + 0.02 * len_a
        ):
            continue
        out.append(i)
    return out


def _pair_segments(vertices, i: int):
    """``(length, length, middle, middle)`` of the segments of lines ``i`` and ``i + 1``."""
    k = len(vertices)
    v0, v1, v2 = vertices[i], vertices[(i + 1) % k], vertices[(i + 2) % k]
    return (
        float(np.hypot(*(v1 - v0))),
        float(np.hypot(*(v2 - v1))),
        0.5 * (v0 + v1),
        0.5 * (v1 + v2),
    )


def merge_adjacent_lines(vertices, lines, i: int, max_move_px: float):
    """Lines ``i`` and ``i + 1`` replaced by one: their length-weighted mean line."""
    j = (i + 1) % len(lines)
    a, b = lines[i], lines[j]
    len_a, len_b, mid_a, mid_b = _pair_segments(vertices, i)
    direction = len_a * a.direction + len_b * b.direction
    direction /= np.hypot(*direction)
    normal = np.array([-direction[1], direction[0]])
    normal *= np.sign(normal @ a.normal)
    point = (len_a * mid_a + len_b * mid_b) / max(len_a + len_b, 1e-9)
    merged = Line(point, direction, normal, "fitted")
    lines = [merged if n == i else line for n, line in enumerate(lines) if n != j]
    # the joined line ends where `b` ended: that corner is the guess for its new end (the
    # middle of `b`, `_without_line`'s guess, is too far off on a long line)
    vertices = np.delete(np.asarray(vertices, np.float64), j, axis=0)
    return _corners(lines, vertices, max_move_px), lines, min(len_a, len_b)


def lines_through_corners(vertices, lines, tolerance_px: float = 0.05):
    """Each free line that does not pass through its two corners (where a corner could
    not be an intersection: nearly parallel neighbours, or one that would move too far)
    replaced by the chord between them: the matte is rendered from the corners, and a
    line's derivatives must describe the edge that is rendered."""
    k = len(lines)
    out = list(lines)
    for i, line in enumerate(lines):
        if line.kind == "border":
            continue
        p0, p1 = vertices[i], vertices[(i + 1) % k]
        off = max(abs((p0 - line.point) @ line.normal), abs((p1 - line.point) @ line.normal))
        length = float(np.hypot(*(p1 - p0)))
        if off <= tolerance_px or length < 1e-6:
            continue
        direction = (p1 - p0) / length
        if direction @ line.direction < 0:
            direction = -direction
        normal = np.array([-direction[1], direction[0]])
        normal *= np.copysign(1.0, normal @ line.normal)
        out[i] = Line(0.5 * (p0 + p1), direction, normal, line.kind)
    return out


def _tidy(polygons, max_move_px: float):
    """Corners re-intersected, collapsed lines dropped, lines made to pass through their
    corners (`lines_through_corners`)."""
    out = []
    for vertices, lines, sign, is_hole, area in polygons:
        lines = list(lines)
        vertices = _corners(lines, np.asarray(vertices, np.float64), max_move_px)
        vertices, lines = _drop_collapsed(vertices, lines, max_move_px)
        lines = lines_through_corners(vertices, lines)
        out.append((vertices, lines, sign, is_hole, area))
    return out


def _free_segments(polygons):
    """``(polygon, line index, line, u0, u1)`` of every line not on the frame border, with
    its segment's extent along the line."""
    out = []
    for p, (vertices, lines, _sign, _hole, _area) in enumerate(polygons):
        k = len(lines)
        for i, line in enumerate(lines):
            if line.kind == "border":
                continue
            u0 = float((vertices[i] - line.point) @ line.direction)
            u1 = float((vertices[(i + 1) % k] - line.point) @ line.direction)
            out.append((p, i, line, min(u0, u1), max(u0, u1)))
    return out


def _moved(polygons, segments, step, max_move_px: float):
    """The outline after a step of (shift, rotation) per free line."""
    lines = [list(p[1]) for p in polygons]
    for j, (p, i, line, u0, u1) in enumerate(segments):
        shift, rotation = step[2 * j], step[2 * j + 1] / max(0.5 * (u1 - u0), 1.0)
        d, n = line.direction, line.normal
        middle = line.point + 0.5 * (u0 + u1) * d
        lines[p][i] = Line(
            middle + shift * n,
            d * np.cos(rotation) + n * np.sin(rotation),
            n * np.cos(rotation) - d * np.sin(rotation),
            "fitted",
        )
    return _tidy(
        [(p[0], new, p[2], p[3], p[4]) for p, new in zip(polygons, lines, strict=True)],
        max_move_px,
    )


# --------------------------------------------------------------------------- the fit


@dataclass(frozen=True)
class OutlineFit:
    """Result of `refine_outline`.

    Attributes
    ----------
    polygons : list
        The outline, ``(vertices (K, 2) float (x, y), lines, sign, is_hole, area)`` each.
    sigma_px : float
        Fitted width of the edge profile (Gaussian sigma, incl. the pixel footprint).
    matte : (H, W) float32 ndarray
    iterations : int
        Gauss-Newton steps taken.
    misfit_ratio : float
        ``1 - (initial - final + simplification) / |initial|`` of the loss, where
        ``simplification`` is what the accepted merges and prunings of lines cost (each
        within what a line of its length must earn to be kept): below 1 when the refined
        outline is better once every line is charged that price, so a simpler outline may
        be preferred at a slightly higher loss.
    removed_lines : int
        Lines pruned as not needed by the image.
    """

    polygons: list
    sigma_px: float
    matte: np.ndarray
    iterations: int
    misfit_ratio: float
    removed_lines: int = 0


@dataclass
class _State:
    polygons: list
    sigma: float
    matte: np.ndarray
    residual: np.ndarray
    cost: float = np.inf
    simplification: float = 0.0  # loss accepted for fewer lines (merges, prunings)
    spread: tuple | None = None  # `_Problem.variance` of `matte`: (variance, light) per pair

    def simplified(self, previous: _State) -> _State:
        """This state, carrying `previous`'s simplification plus what it cost beyond it."""
        self.simplification = previous.simplification + max(self.cost - previous.cost, 0.0)
        return self


@dataclass
class _Problem:
    """The evidence of a `refine_outline` fit and its misfit."""

    shape: tuple
    ys: np.ndarray
    xs: np.ndarray
    observed: np.ndarray
    lit: np.ndarray
    depth: np.ndarray
    diff: sp.csr_matrix
    fit_sigma: bool
    max_move: float
    half_pairs: sp.csr_matrix | None = None  # (pairs x pixels): a pair's mean
    attenuation: np.ndarray | None = None  # the shadow's dimming 1 - 1/gain, per pixel
    d_light: sp.csr_matrix | None = None  # d (pair's light) / d (pixel's matte)
    texture_var: float = 0.0
    sensor_var: float = 0.0
    # a short line is kept when removing it costs more loss than this per px of its length
    # (chosen on 8 simulated scenes x 3 penumbrae: 0 keeps texture-fitted wiggles, 10 drops
    # real short edges)
    keep_px: float = 5.0
    box: tuple | None = None  # (y0, y1, x0, x1), end excluded: the evidence's bounding box
    boxes: np.ndarray | None = None  # (n, 4): the evidence's, band of rows by band of rows

    @classmethod
    def build(cls, image, matte, sigma, lit_dn, depth_dn, valid, lag_px, fit_sigma, max_move):
        # the evidence: pixels within reach of the penumbra (the lines may move a few px)
        reach = 3.0 * sigma + 4.0
        band = ((matte > 1e-3) & (matte < 1 - 1e-3)).astype(np.uint8)
        size = 2 * int(np.ceil(reach)) + 1
        band = cv2.dilate(band, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))) > 0
        if valid is not None:
            band &= np.asarray(valid, bool)
        ys, xs = np.nonzero(band)
        if len(ys) < 100:
            return None
        shape = image.shape
        diff = _difference_operator(ys, xs, shape, max(int(lag_px), 1))
        problem = cls(
            shape,
            ys,
            xs,
            image[ys, xs].astype(np.float64),
            np.asarray(lit_dn, np.float64)[ys, xs],
            np.asarray(depth_dn, np.float64)[ys, xs],
            diff,
            fit_sigma,
            max_move,
        )
        problem.box = (int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1)
        problem.boxes = _row_boxes(ys, xs)
        residual = problem.residual(matte)
        problem.half_pairs = (abs(diff) * 0.5).tocsr()
        problem.attenuation = np.clip(problem.depth / np.maximum(problem.lit, 1.0), 0.0, 0.95)
        problem.d_light = -(problem.half_pairs.multiply(problem.attenuation[None, :])).tocsr()
        # The misfit is the texture the interpolation cannot know, dimmed by the shadow, plus
        # the sensor's noise: its variance per pair is texture_var * light**2 + sensor_var,
        # both measured on the two sides of the penumbra. Modelled, because a fit with one
        # spread for all prefers the bigger shadow that dims the misfit.
        pair_m = problem.half_pairs @ matte[ys, xs]
        lit_side = (pair_m > 0.003) & (pair_m < 0.1)
        shadow_side = (pair_m > 0.9) & (pair_m < 0.997)
        if lit_side.sum() < 50 or shadow_side.sum() < 50:
            return None
        shadow_light = 1.0 - float(
            np.median((problem.half_pairs @ problem.attenuation)[shadow_side])
        )
        v_lit = (1.4826 * float(np.median(np.abs(residual[lit_side])))) ** 2
        v_shadow = (1.4826 * float(np.median(np.abs(residual[shadow_side])))) ** 2
        problem.texture_var = max((v_lit - v_shadow) / max(1.0 - shadow_light**2, 1e-3), 0.0)
        problem.sensor_var = max(v_lit - problem.texture_var, 0.01 * v_lit, 1e-6)
        return problem

    def variance(self, matte):
        """Per pair: the misfit's variance where the light is what `matte` leaves."""
        m = matte[self.ys, self.xs]
        light = self.half_pairs @ (1.0 - self.attenuation * m)
        return self.texture_var * light**2 + self.sensor_var, light

    def residual(self, matte):
        return self.diff @ (self.observed - self.lit + self.depth * matte[self.ys, self.xs])

    def loss(self, residual, v) -> float:
        """Cauchy loss of the misfit in units of its modelled spread (per pair variance `v`,
        `variance`), plus the spread's log (a scale family's negative log density, weighted
        so that the estimating equation is unbiased for Gaussian misfits): a boulder or a
        saturated patch is an outlier."""
        return float(np.sum(np.log1p(residual**2 / (_CAUCHY_C**2 * v)) + 0.5 * _KAPPA * np.log(v)))

    def state(self, polygons, sigma, matte=None) -> _State:
        """The outline's state: its matte (by default rendered only around the evidence's
        pixels, the only ones looked at), misfit, spread and loss."""
        if matte is None:
            matte = render_matte_near(polygons, self.shape, sigma, self.boxes)
        residual = self.residual(matte)
        spread = self.variance(matte)
        return _State(polygons, sigma, matte, residual, self.loss(residual, spread[0]),
                      spread=spread)

    def jacobian(self, state: _State, segments):
        """``(d matte / d params at the band's pixels (CSR), d residual / d params (CSR and
        CSC))``; the penumbra width's derivative is the last column when it is fitted."""
        import scipy.sparse as sp

        fx, fy = self.xs.astype(np.float64), self.ys.astype(np.float64)
        # column by column (each column's pixels in order): CSC without sorting
        rows, vals_m = [], []
        for _p, _i, line, u0, u1 in segments:
            idx, d_shift, d_rotation = _line_jacobian(line, u0, u1, fx, fy, state.sigma)
            rows += [idx, idx]
            vals_m += [d_shift, d_rotation]
        if self.fit_sigma:
            # a Gaussian blur solves the heat equation: d matte / d sigma = sigma * laplacian
            # (taken on the evidence's box and 1 px around it, where the matte is rendered)
            y0, y1, x0, x1 = self.box
            y0, x0 = max(y0 - 1, 0), max(x0 - 1, 0)
            y1, x1 = min(y1 + 1, self.shape[0]), min(x1 + 1, self.shape[1])
            laplacian = cv2.Laplacian(
                state.matte[y0:y1, x0:x1], cv2.CV_32F, borderType=cv2.BORDER_REFLECT
            )
            d_sigma = state.sigma * laplacian[self.ys - y0, self.xs - x0].astype(np.float64)
            on = np.flatnonzero(d_sigma)
            rows.append(on)
            vals_m.append(d_sigma[on])
        indptr = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
        jac_m = sp.csc_matrix(
            (np.concatenate(vals_m), np.concatenate(rows), indptr),
            shape=(len(self.ys), len(rows)),
        ).tocsr()
        # d observed / d params: the matte's derivative times the light it takes away
        jac = jac_m.copy()
        jac.data *= self.depth[_entry_rows(jac)]
        a = self.diff @ jac
        return jac_m, a, a.tocsc()

    def gauss_newton(self, state: _State, max_iterations: int):
        """Levenberg-Marquardt steps (IRLS weights of the Cauchy loss) from `state`."""
        import scipy.sparse as sp

        damping = 1e-3
        iterations = 0
        for _ in range(max_iterations):
            segments = _free_segments(state.polygons)
            if not segments:
                break
            jac_m, a, a_by_param = self.jacobian(state, segments)
            r = state.residual
            previous, gain = state.cost, 0.0
            v, light = state.spread
            c2v = _CAUCHY_C**2 * v
            # Gauss-Newton on the loss (its IRLS weights), the gradient also through the
            # spread: d loss / d v per pair, d v / d params through the pair's light
            weight = 2.0 / (c2v + r**2)
            n_pairs, n_params = a.shape
            # (params x pairs): each pair's derivatives times its weight
            weighted = sp.csr_matrix(
                (a_by_param.data * weight[a_by_param.indices], a_by_param.indices,
                 a_by_param.indptr),
                shape=(n_params, n_pairs),
            )
            hessian = (weighted @ a).toarray()
            d_v = -(r**2) / (v * (c2v + r**2)) + 0.5 * _KAPPA / v
            dv_dparams = self.d_light @ jac_m
            dv_dparams.data *= (2.0 * self.texture_var * light)[_entry_rows(dv_dparams)]
            gradient = weighted @ r + dv_dparams.T @ d_v
            step = np.zeros(n_params)
            accepted = False
            for _attempt in range(6):
                # Marquardt's scaling, with a floor for parameters the pixels barely see
                # (a line of a few pixels)
                diagonal = np.maximum(np.diag(hessian), 1e-6 * np.diag(hessian).max() + 1e-12)
                step = np.linalg.solve(hessian + damping * np.diag(diagonal), -gradient)
                sigma = state.sigma + (step[-1] if self.fit_sigma else 0.0)
                trial = self.state(
                    _moved(state.polygons, segments, step, self.max_move),
                    float(np.clip(sigma, 0.3, 30.0)),
                )
                if trial.cost < state.cost:
                    gain = state.cost - trial.cost
                    trial.simplification = state.simplification
                    # lines the step has made one are joined: one line from all the
                    # pixels beats two from half each
                    state = self.with_merges(trial)
                    damping = max(damping / 3.0, 1e-6)
                    accepted = True
                    break
                damping *= 4.0
            iterations += int(accepted)
            if not accepted or np.abs(step).max() < 0.01 or gain < 1e-6 * abs(previous):
                break
        return state, iterations

    def with_merges(self, state: _State) -> _State:
        """`state` with consecutive nearly collinear lines joined where the image agrees:
        the joined line costs less than `keep_px` per px of the shorter one (the pruning's
        rule; a real corner of a few degrees between long edges costs far more)."""
        while (merged := self._first_merge(state)) is not None:
            state = merged
        return state

    def _first_merge(self, state: _State) -> _State | None:
        """`state` with the first collinear pair the image agrees to join, joined."""
        for p, (vertices, lines, sign, is_hole, area) in enumerate(state.polygons):
            for i in _collinear_pairs(vertices, lines):
                new_vertices, new_lines, shorter = merge_adjacent_lines(
                    vertices, lines, i, self.max_move
                )
                polygons = list(state.polygons)
                polygons[p] = (new_vertices, new_lines, sign, is_hole, area)
                trial = self.state(polygons, state.sigma)
                if trial.cost - state.cost < self.keep_px * max(shorter, 1.0):
                    return trial.simplified(state)
        return None

    def without_weak_lines(self, state: _State, max_prune_px: float):
        """The outline without the short lines whose removal costs less than the texture's
        misfit along their own length would be: pieces the image does not need (wiggles
        and chamfers of the labelling). Each is tried alone; those that pass and are not
        neighbours are removed together if that costs less than their allowances summed,
        else only the cheapest (one fit after each batch, not after each line). None if
        every line is needed."""
        passed = []  # (increase, polygon, line, allowance, state without it)
        for p, (vertices, lines, sign, is_hole, area) in enumerate(state.polygons):
            if len(lines) <= 3:
                continue
            k = len(lines)
            for i, line in enumerate(lines):
                if line.kind == "border":
                    continue
                length = float(np.hypot(*(vertices[(i + 1) % k] - vertices[i])))
                if length > max_prune_px:
                    continue
                new_vertices, new_lines = _without_line(vertices, lines, i, self.max_move)
                polygons = list(state.polygons)
                polygons[p] = (new_vertices, new_lines, sign, is_hole, area)
                trial = self.state(polygons, state.sigma)
                allowance = self.keep_px * max(length, 1.0)
                if trial.cost - state.cost < allowance:
                    passed.append((trial.cost - state.cost, p, i, allowance, trial))
        if not passed:
            return None
        passed.sort(key=lambda c: c[0])
        chosen: dict[int, list[int]] = {}
        total_allowance = 0.0
        for _increase, p, i, allow, _trial in passed:
            k = len(state.polygons[p][1])
            taken = chosen.setdefault(p, [])
            if any(j in taken for j in ((i - 1) % k, i, (i + 1) % k)) or k - len(taken) <= 3:
                continue
            taken.append(i)
            total_allowance += allow
        if sum(len(t) for t in chosen.values()) > 1:
            polygons = list(state.polygons)
            for p, taken in chosen.items():
                vertices, lines, sign, is_hole, area = polygons[p]
                for i in sorted(taken, reverse=True):
                    vertices, lines = _without_line(vertices, lines, i, self.max_move)
                polygons[p] = (vertices, lines, sign, is_hole, area)
            together = self.state(polygons, state.sigma)
            if together.cost - state.cost < total_allowance:
                return together.simplified(state)
        return passed[0][4].simplified(state)


def _count_lines(polygons) -> int:
    return sum(len(p[1]) for p in polygons)


def _entry_rows(matrix: sp.csr_matrix) -> np.ndarray:
    """The row of each stored entry of a CSR matrix (in storage order), to scale its
    entries row by row in place."""
    return np.repeat(np.arange(matrix.shape[0]), np.diff(matrix.indptr))


def _difference_operator(ys, xs, shape, lag: int) -> sp.csr_matrix:
    """Sparse (pairs x pixels) matrix of right and down neighbour differences inside the
    pixel set ``(ys, xs)``."""
    import scipy.sparse as sp

    lookup = np.full(shape, -1, np.int64)
    lookup[ys, xs] = np.arange(len(ys))
    first, second = [], []
    for dy, dx in ((0, lag), (lag, 0)):
        ok = np.nonzero((ys + dy < shape[0]) & (xs + dx < shape[1]))[0]
        other = lookup[ys[ok] + dy, xs[ok] + dx]
        keep = other >= 0
        first.append(ok[keep])
        second.append(other[keep])
    i, j = np.concatenate(first), np.concatenate(second)
    rows = np.arange(len(i))
    data = np.concatenate([-np.ones(len(i)), np.ones(len(i))])
    return sp.csr_matrix(
        (data, (np.concatenate([rows, rows]), np.concatenate([i, j]))), shape=(len(i), len(ys))
    )


def _line_jacobian(line, u0, u1, xs, ys, sigma):
    """d matte / d (shift, rotation) of one line at the pixels near it: the penumbra's
    Gaussian integrated along the segment (and weighted by the distance from its middle).
    The pixels ``(ys, xs)`` are sorted by row."""
    from scipy.special import ndtr

    reach = 4.0 * sigma + 1.0
    # only the rows the segment's neighbourhood spans are looked at (1 px of slack)
    corners = [line.point[1] + a * line.direction[1] + b * line.normal[1]
               for a in (u0 - reach, u1 + reach) for b in (-reach, reach)]
    lo, hi = np.searchsorted(ys, [min(corners) - 1.0, max(corners) + 1.0])
    rx, ry = xs[lo:hi] - line.point[0], ys[lo:hi] - line.point[1]
    v = rx * line.normal[0] + ry * line.normal[1]
    u = rx * line.direction[0] + ry * line.direction[1]
    near = np.nonzero((np.abs(v) < reach) & (u > u0 - reach) & (u < u1 + reach))[0]
    v, u = v[near], u[near]
    idx = near + lo
    across = np.exp(-0.5 * (v / sigma) ** 2) * (_INV_SQRT_2PI / sigma)
    t0, t1 = (u0 - u) / sigma, (u1 - u) / sigma
    along = ndtr(t1) - ndtr(t0)
    middle, half = 0.5 * (u0 + u1), max(0.5 * (u1 - u0), 1.0)
    moment = (u - middle) * along + sigma * _INV_SQRT_2PI * (
        np.exp(-0.5 * t0**2) - np.exp(-0.5 * t1**2)
    )
    return idx, across * along, across * moment / half


def refine_outline(
    image: np.ndarray,
    polygons: list,
    sigma_px: float,
    lit_dn: np.ndarray,
    depth_dn: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    max_iterations: int = 20,
    lag_px: int = 1,
    fit_sigma: bool = True,
    binning: int = 1,
    prune: bool = True,
) -> OutlineFit:
    """Fit every line of the outline (and the penumbra width) to the image at once.

    Parameters
    ----------
    image : (H, W) array
        Observed DN.
    polygons : list
        Starting outline (see `OutlineFit.polygons`), e.g. from the edge-by-edge fit.
    sigma_px : float
        Starting penumbra width.
    lit_dn, depth_dn : (H, W) arrays
        The scene without the shadow and the light a full shadow takes away (DN), so that
        ``image ~ lit_dn - depth_dn * matte``.
    valid : (H, W) bool array, optional
        Pixels usable as evidence.
    max_iterations : int
        Gauss-Newton (Levenberg-Marquardt damped) steps at most.
    lag_px : int
        Neighbour distance of the differences the misfit is taken on.
    fit_sigma : bool
        Also fit the penumbra width.
    prune : bool
        After the fit, remove lines the image does not need (`_Problem.without_weak_lines`:
        short pieces of the labelling's outline that only fit texture) and fit again.
    binning : int
        Fit on ``binning x binning`` binned pixels (a wide penumbra has its information at
        coarse scales; the fit is that much faster); the matte is rendered at full
        resolution.

    Returns
    -------
    OutlineFit
    """
    if binning > 1:
        return _refine_binned(
            image,
            polygons,
            sigma_px,
            lit_dn,
            depth_dn,
            valid,
            max_iterations,
            lag_px,
            fit_sigma,
            int(binning),
            prune,
        )
    image = np.asarray(image, np.float32)
    shape = image.shape
    max_move = 6.0 * sigma_px + 20.0
    polygons = _tidy(polygons, max_move)
    sigma = float(sigma_px)
    matte = render_matte(polygons, shape, sigma)
    problem = _Problem.build(
        image, matte, sigma, lit_dn, depth_dn, valid, lag_px, fit_sigma, max_move
    )
    if problem is None:
        return OutlineFit(polygons, sigma, matte, 0, 1.0)
    state = problem.state(polygons, sigma, matte)
    first = state.cost
    state = problem.with_merges(state)
    state, iterations = problem.gauss_newton(state, max_iterations)
    removed = 0
    while prune:
        pruned = problem.without_weak_lines(state, max_prune_px=max(40.0, 8.0 * sigma))
        if pruned is None:
            break
        removed += _count_lines(state.polygons) - _count_lines(pruned.polygons)
        state, more = problem.gauss_newton(pruned, max_iterations)
        iterations += more
    ratio = 1.0 - (first - state.cost + state.simplification) / max(abs(first), 1e-12)
    matte = render_matte(state.polygons, shape, state.sigma)
    return OutlineFit(state.polygons, state.sigma, matte, iterations, ratio, removed)


def _scaled_polygons(polygons, factor: float, shift: float):
    """The outline in pixel coordinates ``x' = factor * x + shift``."""
    out = []
    for vertices, lines, sign, is_hole, area in polygons:
        scaled = [
            Line(line.point * factor + shift, line.direction, line.normal, line.kind)
            for line in lines
        ]
        out.append(
            (np.asarray(vertices) * factor + shift, scaled, sign, is_hole, area * factor * factor)
        )
    return out


def _bin(values: np.ndarray, b: int) -> np.ndarray:
    """Means over ``b x b`` blocks (a partial last row or column of blocks dropped)."""
    h, w = values.shape
    cropped = np.ascontiguousarray(np.asarray(values, np.float32)[: h - h % b, : w - w % b])
    return cv2.resize(cropped, (w // b, h // b), interpolation=cv2.INTER_AREA)


def _refine_binned(
    image, polygons, sigma_px, lit_dn, depth_dn, valid, max_iterations, lag_px, fit_sigma, b, prune
):
    """`refine_outline` on binned pixels. A binned pixel's centre is at ``b x + (b - 1) / 2``
    full-resolution pixels; its footprint (variance b**2 / 12) replaces the pixel's own."""
    shape = np.asarray(image).shape
    shift = (b - 1) / 2.0
    small_valid = None if valid is None else _bin(np.asarray(valid, np.float32), b) > 0.999
    penumbra_var = max(sigma_px**2 - 1.0 / 12.0, 0.01)
    small_sigma = float(np.sqrt((penumbra_var + b * b / 12.0) / (b * b)))
    fit = refine_outline(
        _bin(image, b),
        _scaled_polygons(polygons, 1.0 / b, -shift / b),
        small_sigma,
        _bin(lit_dn, b),
        _bin(depth_dn, b),
        small_valid,
        max_iterations=max_iterations,
        lag_px=lag_px,
        fit_sigma=fit_sigma,
        prune=prune,
    )
    full = _scaled_polygons(fit.polygons, float(b), shift)
    sigma = float(np.sqrt(max(fit.sigma_px**2 * b * b - b * b / 12.0, 0.01) + 1.0 / 12.0))
    return OutlineFit(
        full,
        sigma,
        render_matte(full, shape, sigma),
        fit.iterations,
        fit.misfit_ratio,
        fit.removed_lines,
    )

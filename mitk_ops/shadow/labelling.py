"""Stage 2: MAP labelling of shadow and lit pixels by an exact graph cut (PyMaxflow's grid API),
the mixture's log posterior ratio as data term and a contrast-sensitive Potts prior."""

from __future__ import annotations

import cv2
import maxflow
import numpy as np

from mitk_ops.shadow.mixture import MixtureFit, fit_histogram_mixture

# Data costs are clipped: a single pixel's evidence never outweighs this many nats, so the
# prior can still overrule a hot pixel or an outlier.
_MAX_DATA_COST = 8.0
#: Frames at least this big are full MI frames (1024 px; binned ones and test scenes are
#: not): they are cut on 2 x 2 blocks, and their outline is fitted on coarser pixels first.
FULL_FRAME_PX = 768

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
    """Sums over ``b x b`` blocks (a partial last row or column of blocks dropped), each
    block's rows summed first, then the rows: the order (and rounding) of a reshaped
    ``sum(axis=(1, 3))``, with strided views instead of NumPy's slow reduction over two
    short axes."""
    h, w = values.shape
    v = values[: h // b * b, : w // b * b]
    total = None
    for i in range(b):
        row = v[i::b, 0::b]
        for j in range(1, b):
            row = row + v[i::b, j::b]
        total = row if total is None else total + row
    return total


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

    Examples
    --------
    >>> from mitk_ops.simulate_shadow import shadowed_scene
    >>> scene = shadowed_scene((256, 256), seed=1)
    >>> shadow = label_shadow(scene.observed)  # the pixel cut, before any sub-pixel outline
    >>> float(np.mean(shadow == (scene.matte >= 0.5))) > 0.97
    True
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

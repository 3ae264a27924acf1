"""How visible a corrected shadow's boundary still is, from the corrected image alone.

A correction that leaves a seam leaves it along the whole boundary: averaged along the edge,
the corrected image's profile across it keeps a ridge or a step, where the texture's own
profile averages out. `seam_visibility` compares that averaged profile with the same profile
taken about parallel curves well inside the light and well inside the corrected shadow,
where there is no seam: about 1 means the seam is lost in the texture's own fluctuation.
"""

from __future__ import annotations

import cv2
import numpy as np

from mitk_ops.shadow.labelling import signed_distance

__all__ = ["SEAM_CAUTION", "SEAM_VISIBLE", "seam_visibility"]

# A corrected boundary whose profile residual is over this many times the texture's is a
# seam one can see (`seam_visibility`): `remove_shadow` then tries the band matte. On the
# tuning zoo the outline fit's corrections read 0.8-1.9 on textured backgrounds and 6.4-87
# on faint ones (docs/shadow.md).
SEAM_VISIBLE = 3.0

# A corrected boundary still this many times the texture's fluctuation is cautioned
# (`ShadowResult.caution`): above all the tuning zoo's corrections once the matte was chosen
# (2.1-7.1, the band matte on faint textures, docs/shadow.md).
SEAM_CAUTION = 10.0


def _edge_segments(mask: np.ndarray, block_px: int) -> tuple[np.ndarray, int]:
    """Each pixel's stretch of boundary: the `block_px` block of its nearest boundary pixel,
    so that a profile across the edge is averaged along one stretch of it."""
    # the shadow's own edge pixels only, so that both sides of a stretch share its block
    boundary = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    _, labels = cv2.distanceTransformWithLabels(
        (~boundary).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # labels number the boundary pixels in raster order, from 1
    by, bx = np.nonzero(boundary)
    blocks_x = -(-mask.shape[1] // block_px)
    block_of_boundary = (by // block_px) * blocks_x + bx // block_px
    n_blocks = -(-mask.shape[0] // block_px) * blocks_x
    return block_of_boundary[labels - 1], n_blocks


def _profile_residual(
    image: np.ndarray,
    distance: np.ndarray,
    segment: np.ndarray,
    n_segments: int,
    valid: np.ndarray,
    centre_px: float,
    half_width_px: float,
    bin_px: float,
    n_bins: int,
) -> float:
    """Mean squared residual (DN^2) of profiles across a curve, each profile (the image
    averaged in bins of signed distance about ``distance == centre_px``, along one stretch of
    the edge) less its own straight-line fit; NaN when no stretch has a usable profile."""
    selected = valid & (np.abs(distance - centre_px) < half_width_px)
    ys, xs = np.nonzero(selected)
    bins = np.clip(((distance[ys, xs] - centre_px + half_width_px) / bin_px).astype(np.int64),
                   0, n_bins - 1)
    key = segment[ys, xs].astype(np.int64) * n_bins + bins
    values = image[ys, xs].astype(np.float64)
    size = n_segments * n_bins
    count = np.bincount(key, minlength=size).reshape(n_segments, n_bins).astype(np.float64)
    total = np.bincount(key, values, minlength=size).reshape(n_segments, n_bins)
    # a bin needs a few pixels, a profile three quarters of its bins
    count = np.where(count >= 8, count, 0.0)
    usable = (count > 0).sum(axis=1) >= 0.75 * n_bins
    count, total = count[usable], np.where(count[usable] > 0, total[usable], 0.0)
    if not len(count):
        return float("nan")
    x = (np.arange(n_bins) + 0.5) * bin_px - half_width_px
    mean = total / np.maximum(count, 1.0)
    n = count.sum(axis=1)
    sx, sxx = count @ x, count @ (x * x)
    sy, sxy = total.sum(axis=1), total @ x
    syy = (total * mean).sum(axis=1)
    slope = (n * sxy - sx * sy) / (n * sxx - sx * sx)
    intercept = (sy - slope * sx) / n
    residual = syy - intercept * sy - slope * sxy
    return float(np.maximum(residual, 0.0).sum() / n.sum())


def seam_visibility(
    corrected: np.ndarray,
    mask: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    half_width_px: float = 24.0,
    block_px: int = 64,
    bin_px: float = 2.0,
) -> float:
    """A corrected shadow boundary's profile residual over the texture's own (no truth needed).

    Along every stretch of the boundary of `mask` (its part in one `block_px` tile of the
    frame, with the pixels nearest to it), the corrected image is averaged
    in bins of `bin_px` of signed distance within `half_width_px` of the boundary, and the
    profile's residual about its own straight line (the texture's trend) is taken; its RMS
    over the boundary is divided by the same figure about the curves ``3 * half_width_px``
    inside the light and inside the shadow, where no seam is. Averaging along the edge keeps
    what the correction left along all of it (a ridge, a step, a wrong penumbra) and lets the
    texture average out, so the figure sees seams well below the pixels' noise.

    Parameters
    ----------
    corrected : (H, W) array
        The corrected image, DN.
    mask : (H, W) bool array
        The shadow (True) whose boundary is measured, e.g. ``matte >= 0.5``.
    valid : (H, W) bool array, optional
        Pixels to use (default all).
    half_width_px, block_px, bin_px : float, int, float
        The profile's reach either side (px), the block (px) a profile is averaged over
        along the edge, and the profile's bin (px).

    Returns
    -------
    float
        About 1: the seam is lost in the texture's own profile fluctuation; ``SEAM_VISIBLE``
        and above: a seam one can see. NaN when the boundary or the controls have no usable
        profile (a shadow too small or too close to the frame's edge).

    Examples
    --------
    A boundary left 40 DN short over a few pixels shows; one corrected exactly does not:

    >>> rng = np.random.default_rng(0)
    >>> lit = 1000 + 30 * rng.standard_normal((256, 256))
    >>> mask = np.zeros((256, 256), bool); mask[:, :128] = True
    >>> bool(seam_visibility(lit, mask) < 1.5)
    True
    >>> seamed = lit - 40 * np.exp(-0.5 * ((np.arange(256) - 128) / 3.0) ** 2)
    >>> bool(seam_visibility(seamed, mask) > 3)
    True
    """
    bins_across = 2 * half_width_px / bin_px
    if bins_across < 3 or abs(bins_across - round(bins_across)) > 1e-9:
        raise ValueError(
            f"2 * half_width_px / bin_px must be a whole number of at least 3 bins, got "
            f"{bins_across:g}"
        )
    n_bins = int(round(bins_across))
    corrected = np.asarray(corrected)  # its sampled pixels are taken to float64
    mask = np.asarray(mask, bool)
    valid = np.ones(mask.shape, bool) if valid is None else np.asarray(valid, bool)
    if mask.all() or not mask.any():
        return float("nan")
    distance = signed_distance(mask, precise=False)
    segment, n_segments = _edge_segments(mask, block_px)
    args = (distance, segment, n_segments, valid)
    profile = (half_width_px, bin_px, n_bins)
    seam = _profile_residual(corrected, *args, 0.0, *profile)
    controls = [
        _profile_residual(corrected, *args, side * 3 * half_width_px, *profile)
        for side in (1, -1)
    ]
    controls = [c for c in controls if np.isfinite(c) and c > 0]
    if not np.isfinite(seam) or not controls:
        return float("nan")
    return float(np.sqrt(seam / np.mean(controls)))

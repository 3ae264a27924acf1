"""A stack's frames against each other: a region dimmed in one frame only is a cast shadow.

`detect_shadow` decides on one frame, and must be strict there, because a bimodal texture
can look like a shadow in one frame. Across a focus stack the question is easier: the
target's albedo is the same in every frame once registered, and an arm's shadow moves, or
is absent, from one frame to the next. Averaged over more than a grain (so that focus and
sub-pixel registration errors, which move texture but not its local mean, cancel), every
frame registered on the reference is the same field up to the registration's gain and
offset; a frame whose field is well below the frames' median over a large, thick
region has light missing there.

`mitk_ops.process.process_stack` runs the check after registration on the raw frames: a
region that the frame's own check did not find (or found elsewhere) is corrected from the
region (`remove_shadow` with it as labels); then on the corrected frames, where a region
still dimmed is reported (`mitk_ops.process.StackResult.cautions`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mitk_ops.pyramid import homography_grid

__all__ = ["DimmedRegion", "dimmed_regions", "region_in_image"]


@dataclass(frozen=True)
class DimmedRegion:
    """A region of one frame darker than the same registered region of the others.

    Attributes
    ----------
    fraction : float
        The region's share of the reference pixels the frame sees.
    ratio : float
        The frame's local mean over the median of all frames there (median over the region;
        1 = as bright).
    mask : (h, w) bool ndarray
        The region on the reference grid binned by `binning`.
    compared : (h, w) bool ndarray
        Where the frame was compared (seen by it and another frame, away from the frames'
        borders by twice the smoothing).
    binning : int
    """

    fraction: float
    ratio: float
    mask: np.ndarray
    compared: np.ndarray
    binning: int

    def caution(self) -> str:
        """The sentence a caller reports."""
        return (
            f"possible cast shadow left uncorrected: {self.fraction:.0%} of the compared "
            f"frame is {self.ratio:.2f}x as bright as in the stack's other frames"
        )


def _coarse_homography(homography: np.ndarray, b: int) -> np.ndarray:
    """The reference -> image homography between grids binned ``b x b`` (block centres)."""
    scale = np.array([[b, 0.0, (b - 1) / 2], [0.0, b, (b - 1) / 2], [0.0, 0.0, 1.0]])
    return np.linalg.inv(scale) @ np.asarray(homography, np.float64) @ scale


def _local_means(images, homographies, gains, offsets, b, sigma):
    """Every frame binned, smoothed by `sigma` (binned px) and resampled on the binned
    reference grid in the reference's photometry: (n, h, w) float32, NaN where unseen."""
    shape = (images[0].shape[0] // b, images[0].shape[1] // b)
    out = np.full((len(images), *shape), np.nan, np.float32)
    for k, (image, h, gain, offset) in enumerate(
        zip(images, homographies, gains, offsets, strict=True)
    ):
        rows, cols = (image.shape[0] // b) * b, (image.shape[1] // b) * b
        binned = cv2.resize(
            np.asarray(image[:rows, :cols], np.float32),
            (cols // b, rows // b),
            interpolation=cv2.INTER_AREA,
        )
        smooth = cv2.GaussianBlur(binned, (0, 0), sigma)
        grid = homography_grid(_coarse_homography(h, b), shape)
        sampled = cv2.remap(
            smooth, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan,
        )
        # a margin of the smoothing's reach: the blur there mixes in the frame's border
        margin = 2.0 * sigma
        x, y = grid[..., 0], grid[..., 1]
        inside = (x >= margin) & (y >= margin) & (x <= smooth.shape[1] - 1 - margin) & (
            y <= smooth.shape[0] - 1 - margin
        )
        out[k] = np.where(inside, gain * sampled + offset, np.nan)
    return out


def dimmed_regions(
    images: list[np.ndarray],
    homographies: list[np.ndarray],
    gains: list[float] | None = None,
    offsets: list[float] | None = None,
    *,
    texture_px: float = 24.0,
    coarse_px: int = 128,
    max_ratio: float = 0.8,
    min_region_fraction: float = 0.03,
    thick_px: float = 24.0,
) -> list[DimmedRegion | None]:
    """Per frame of a registered stack, its largest region dimmed against the other frames.

    Parameters
    ----------
    images : list of (H, W) arrays
        DN, each in its own grid (at least two).
    homographies : list of (3, 3) arrays
        Reference -> image (`Registration.homography_ref_to_img`).
    gains, offsets : lists of float, optional
        The registration's photometry, ``I_ref = gain * I_img + offset`` (default 1, 0).
    texture_px : float
        Gaussian sigma (full-resolution px) of the local mean: more than a grain.
    coarse_px : int
        The frames are binned to about this many pixels across.
    max_ratio : float
        A pixel is dimmed where the frame's local mean is below this fraction of the frames'
        median (after the frame's overall ratio is divided out; an arm's shadow leaves
        0.2-0.5 of the light).
    min_region_fraction : float
        Smallest dimmed region reported (share of the seen frame).
    thick_px : float
        A reported region reaches this far (full-resolution px) from its boundary somewhere:
        a shadow, not a thin seam of misregistration along an edge.

    Returns
    -------
    list of DimmedRegion or None
        None where no such region is found.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> scene = 1000 + 300 * rng.random((512, 512)).astype(np.float32)
    >>> shadowed = scene.copy()
    >>> shadowed[:, :200] *= 0.35
    >>> found = dimmed_regions([scene, shadowed, scene], [np.eye(3)] * 3)
    >>> found[0] is None, round(found[1].ratio, 1), found[2] is None
    (True, 0.4, True)
    """
    n = len(images)
    if n < 2:
        return [None] * n
    gains = [1.0] * n if gains is None else list(gains)
    offsets = [0.0] * n if offsets is None else list(offsets)
    b = max(1, min(np.asarray(images[0]).shape) // coarse_px)
    means = _local_means(images, homographies, gains, offsets, b, texture_px / b)
    positive = np.where(means > 0, means, np.nan)
    # the median of all frames where at least two see the pixel: a shadow in a minority of
    # them, or an over-corrected frame, does not move it (of two frames it is their mean: a
    # shadowed one is still well below it, a lit one above). Taken only there, so no all-NaN
    # median warns (a warnings filter is not thread-safe: the pipeline runs stacks in threads)
    compared = np.isfinite(positive).sum(axis=0) >= 2
    reference = np.full(positive.shape[1:], np.nan)
    reference[compared] = np.nanmedian(positive[:, compared], axis=0)
    found: list[DimmedRegion | None] = []
    for k in range(n):
        ratio = positive[k] / reference
        seen = np.isfinite(ratio)
        if seen.sum() < 100:
            found.append(None)
            continue
        # the overall level is the registration's photometry: only a region's departure from
        # it is light missing (the upper quartile is the lit level for shadows up to ~70 %)
        ratio = ratio / np.percentile(ratio[seen], 75)
        found.append(_largest_dimmed(ratio, seen, b, max_ratio, min_region_fraction, thick_px))
    return found


def _largest_dimmed(ratio, seen, b, max_ratio, min_region_fraction, thick_px):
    dim = (seen & (ratio < max_ratio)).astype(np.uint8)
    dim = cv2.morphologyEx(dim, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(dim, connectivity=8)
    if count < 2:
        return None
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = labels == largest
    if region.sum() < min_region_fraction * seen.sum():
        return None
    depth = cv2.distanceTransform(region.astype(np.uint8), cv2.DIST_L2, 5) * b
    if depth.max() < thick_px:
        return None
    level = float(np.median(ratio[region]))
    # the smoothed step's midpoint is the shadow's edge (the threshold above lies outside it)
    _, halves = cv2.connectedComponents((seen & (ratio < (1 + level) / 2)).astype(np.uint8),
                                        connectivity=8)
    region = np.isin(halves, np.unique(halves[region & (halves > 0)]))
    return DimmedRegion(float(region.sum() / seen.sum()), level, region, seen, b)



def region_in_image(
    region: DimmedRegion, homography: np.ndarray, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """A region (and where it was compared) carried into a frame's own grid; beyond the
    compared area the region is extended from its nearest compared pixel.

    Parameters
    ----------
    region : DimmedRegion
        On the binned reference grid.
    homography : (3, 3) array
        Reference -> image.
    shape : (H, W)
        The frame's shape.

    Returns
    -------
    labels, compared : (H, W) bool ndarrays
    """
    from scipy.ndimage import distance_transform_edt

    h, w = shape
    b = region.binning
    # beyond the compared area (the frames' borders) the region goes on as at its nearest
    # compared pixel: an arm's shadow reaches the frame's edge
    _, (rows, cols) = distance_transform_edt(~region.compared, return_indices=True)
    labels = region.mask[rows, cols]

    def carried(values, border):
        up = cv2.resize(values.astype(np.float32), (values.shape[1] * b, values.shape[0] * b),
                        interpolation=cv2.INTER_LINEAR)
        # warpPerspective sends the reference grid's pixel x to H x in the frame
        return cv2.warpPerspective(up, np.asarray(homography, np.float64), (w, h),
                                   flags=cv2.INTER_LINEAR, borderMode=border) >= 0.5

    return carried(labels, cv2.BORDER_REPLICATE), carried(region.compared, cv2.BORDER_CONSTANT)

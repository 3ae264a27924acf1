"""Gaussian image pyramids and moving homographies and correspondence maps between levels.

`cv2.pyrDown` centres output pixel i on input pixel 2i, so a point at x on level l is at
x / 2 on level l + 1: the level change is the plain scaling ``diag(1/2, 1/2, 1)``.
"""

from __future__ import annotations

import cv2
import numpy as np


def n_levels_for(shape: tuple[int, int], coarsest_min_side: int = 96) -> int:
    """Number of pyramid levels whose coarsest has its shorter side >= `coarsest_min_side`."""
    side = min(shape)
    levels = 1
    while side // 2 >= coarsest_min_side:
        side //= 2
        levels += 1
    return levels


def gaussian_pyramid(image: np.ndarray, n_levels: int) -> list[np.ndarray]:
    """Levels 0 (the image itself, as float32) to ``n_levels - 1``, each half the previous size.

    Examples
    --------
    >>> [level.shape for level in gaussian_pyramid(np.zeros((64, 64), np.float32), 3)]
    [(64, 64), (32, 32), (16, 16)]
    """
    levels = [np.ascontiguousarray(image, dtype=np.float32)]
    for _ in range(n_levels - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def level_scaling(levels_down: int) -> np.ndarray:
    """3x3 matrix taking level-0 pixel coordinates to coordinates `levels_down` levels coarser."""
    factor = 0.5**levels_down
    return np.diag([factor, factor, 1.0])


def homography_to_level(homography: np.ndarray, levels_down: int) -> np.ndarray:
    """Express a level-0 homography (ref -> img) on a coarser level: ``S H S^-1``.

    Examples
    --------
    A shift of (4, -2) px on a level is a shift of (2, -1) px one level down:

    >>> shift = np.array([[1.0, 0, 4], [0, 1, -2], [0, 0, 1]])
    >>> homography_to_level(shift, 1)[:2, 2]
    array([ 2., -1.])
    """
    scaling = level_scaling(levels_down)
    h = scaling @ homography @ np.linalg.inv(scaling)
    return h / h[2, 2]


def homography_from_level(homography: np.ndarray, levels_down: int) -> np.ndarray:
    """Inverse of `homography_to_level`."""
    scaling = level_scaling(levels_down)
    h = np.linalg.inv(scaling) @ homography @ scaling
    return h / h[2, 2]


def homography_grid(homography: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Where `homography` sends every pixel of a grid of `shape`.

    Returns
    -------
    points : (rows, cols, 2) float32
        ``(x, y)`` image coordinates of each reference pixel.

    Examples
    --------
    >>> shift = np.array([[1.0, 0, 4], [0, 1, -2], [0, 0, 1]])
    >>> grid = homography_grid(shift, (2, 3))
    >>> grid.shape, grid[1, 2]  # (x, y) of reference pixel row 1, column 2
    ((2, 3, 2), array([ 6., -1.], dtype=float32))
    """
    rows, cols = shape
    xs = np.arange(cols, dtype=np.float64)
    ys = np.arange(rows, dtype=np.float64)
    h = homography
    # separable evaluation: each numerator and the denominator are affine in x and y; float64
    # arithmetic, written straight into the float32 output (no stacked float64 copy), a band
    # of rows at a time (its float64 temporaries stay in the cache)
    points = np.empty((rows, cols, 2), np.float32)
    x_terms = [h[c, 0] * xs[None, :] for c in range(3)]
    y_terms = [h[c, 1] * ys + h[c, 2] for c in range(3)]
    band = max(1, 65536 // max(cols, 1))
    for start in range(0, rows, band):
        stop = min(rows, start + band)
        den = x_terms[2] + y_terms[2][start:stop, None]
        for c in range(2):
            numerator = x_terms[c] + y_terms[c][start:stop, None]
            np.divide(numerator, den, out=numerator)
            points[start:stop, :, c] = numerator
    return points


def outside_image(correspondence_map: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: where a map points outside an image of `shape` (beyond its pixel edges,
    i.e. half a pixel past the outer pixel centres)."""
    rows, cols = shape
    x, y = correspondence_map[..., 0], correspondence_map[..., 1]
    return (x < -0.5) | (x > cols - 0.5) | (y < -0.5) | (y > rows - 0.5)


def sample_through_map(
    image: np.ndarray,
    correspondence_map: np.ndarray,
    interpolation: int = cv2.INTER_LINEAR,
    unseen: float = np.nan,
) -> np.ndarray:
    """``image(M(x))`` for every reference pixel x of a correspondence map.

    Parameters
    ----------
    image : (h, w) array
        Any per-pixel quantity in the image's own grid (DN, sharpness, weights).
    correspondence_map : (H, W, 2) float32
        Reference pixel -> (x, y) in `image`; NaN where the image does not see it.
    interpolation : int
        OpenCV flag (bilinear by default).
    unseen : float
        Value where the map is NaN.

    Returns
    -------
    sampled : (H, W) float32
    """
    seen = np.isfinite(correspondence_map[..., 0])
    map_x = np.where(seen, correspondence_map[..., 0], -1e4).astype(np.float32)
    map_y = np.where(seen, correspondence_map[..., 1], -1e4).astype(np.float32)
    values = cv2.remap(
        np.asarray(image, np.float32),
        map_x,
        map_y,
        interpolation,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.where(seen, values, np.float32(unseen)).astype(np.float32)

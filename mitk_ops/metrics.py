"""Scores of a result against ground truth, for the tests, the benches and the planner.

Every figure the project reports against truth is computed here: one definition each.
"""

from __future__ import annotations

import numpy as np

from mitk_ops.mi import MI_MAX_DN
from mitk_ops.shadow import signed_distance

__all__ = ["homography_error_rms", "psnr", "boundary_bands", "boundary_error_ratio"]


def homography_error_rms(
    homography_est: np.ndarray, homography_true: np.ndarray, shape: tuple[int, int]
) -> float:
    """RMS distance between where two homographies send every pixel of an image.

    Parameters
    ----------
    homography_est, homography_true : (3, 3) arrays
        Both in the same direction (e.g. reference -> image, docs/design.md).
    shape : (int, int)
        (rows, columns) of the image whose pixels are mapped.

    Returns
    -------
    float
        px.

    Examples
    --------
    >>> shifted = np.array([[1.0, 0, 0.3], [0, 1, -0.4], [0, 0, 1]])
    >>> round(homography_error_rms(shifted, np.eye(3), (64, 64)), 6)
    0.5
    """
    rows, cols = shape
    ys, xs = np.mgrid[0:rows, 0:cols]
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]).astype(np.float64)
    a = homography_est @ pts
    b = homography_true @ pts
    d = a[:2] / a[2] - b[:2] / b[2]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=0))))


def psnr(image: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio against `truth`, with the MI's 12-bit peak as the signal.

    Parameters
    ----------
    image, truth : (H, W) arrays
        DN.
    mask : (H, W) bool array, optional
        Only these pixels count.

    Returns
    -------
    float
        dB: 10 log10(4095^2 / mean squared error).

    Examples
    --------
    >>> truth = np.full((8, 8), 1000.0)
    >>> round(psnr(truth + 40.95, truth), 3)
    40.0
    """
    diff = np.asarray(image, np.float64) - np.asarray(truth, np.float64)
    if mask is not None:
        diff = diff[mask]
    mse = float(np.mean(diff**2))
    return float(10 * np.log10(MI_MAX_DN**2 / max(mse, 1e-12)))


def boundary_bands(matte_true: np.ndarray, penumbra_px: float):
    """The pixels near a shadow's edge and those far from it, for `boundary_error_ratio`.

    Parameters
    ----------
    matte_true : (H, W) array
        True shadow fraction, 0..1 (>= 0.5 is shadow).
    penumbra_px : float
        Half-width of the band.

    Returns
    -------
    band, far : (H, W) bool arrays
        Within `penumbra_px` of the edge; beyond ``2 penumbra_px + 8`` px of it.

    Examples
    --------
    >>> matte = np.zeros((40, 40)); matte[:, :20] = 1.0
    >>> band, far = boundary_bands(matte, 3.0)
    >>> int(band[0].sum()), int(far[0].sum())
    (6, 12)
    """
    distance = signed_distance(np.asarray(matte_true) >= 0.5)
    return np.abs(distance) <= penumbra_px, np.abs(distance) > 2 * penumbra_px + 8


def boundary_error_ratio(
    matte_true: np.ndarray, lit: np.ndarray, corrected: np.ndarray, penumbra_px: float
) -> float:
    """RMS error of a shadow correction in the penumbra band over the RMS error far from the
    edge, side by side: 1 means no boundary artifact at all.

    Each side's constant misfit far from the edge (a gain/offset error, not a boundary
    artifact, and shared by the band) is removed first, and the far error is taken with the
    band's own mix of shadowed and lit pixels.

    Parameters
    ----------
    matte_true, lit : (H, W) arrays
        Ground truth (`ShadowScene`).
    corrected : (H, W) array
        The corrected image, DN.
    penumbra_px : float
        The band's half-width (`boundary_bands`).

    Returns
    -------
    float
        Band RMS error / far RMS error.

    Examples
    --------
    A correction that leaves noise alone everywhere has no boundary artifact; one that misses
    the penumbra by 100 DN has a large one:

    >>> rng = np.random.default_rng(0)
    >>> matte = np.zeros((64, 64)); matte[:, :32] = 1.0
    >>> lit = np.full((64, 64), 2000.0)
    >>> noisy = lit + rng.normal(0, 10, lit.shape)
    >>> round(boundary_error_ratio(matte, lit, noisy, 4.0), 1)
    1.0
    >>> seam = noisy.copy(); seam[:, 30:34] += 100
    >>> boundary_error_ratio(matte, lit, seam, 4.0) > 5
    True
    """
    band, far = boundary_bands(matte_true, penumbra_px)
    err = np.asarray(corrected, np.float64) - lit
    shadowed = np.asarray(matte_true) >= 0.5
    for side in (shadowed, ~shadowed):
        err[side] -= err[far & side].mean()
    share = (band & shadowed).sum() / band.sum()
    far_ms = share * np.mean(err[far & shadowed] ** 2) + (1 - share) * np.mean(
        err[far & ~shadowed] ** 2
    )
    return float(np.sqrt(np.mean(err[band] ** 2) / far_ms))

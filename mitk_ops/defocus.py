"""Defocus equalisation: blur the sharper of two aligned images to the other's defocus.

The images of a focus stack are compared with the reference by window correlation
(`mitk_ops.parallax`), but on a rough target each is sharp where the other is not. Between
two differently blurred copies of one texture the windowed SSD is biased: with
``r = f + (v_r / 2) lap f`` and ``w = f + (v_w / 2) lap f`` (Gaussian blurs of variance
``v``, to first order) the cost's slope at the true shift is a sum of ``(r - w) grad w``
over the window, i.e. of ``(v_r - v_w) lap f grad f``, which integrates to the squared
gradient's difference between the window's edges. A strong edge at one side of the window
and none at the other then pulls the minimum by a few hundredths of a pixel, the same way
at every iteration: the iteration cannot remove it (at the MI's full resolution, 0.02-0.07 px
on high-relief stacks, out of the 0.05 px spec on tiles and mosaics).

With the blurs equal the difference is noise and the bias is gone. The relative blur is
estimated from the images themselves: ``r - w`` regressed on the Laplacian over a
neighbourhood much wider than the window gives ``(v_r - v_w) / 2``; the sharper side is
blurred by the difference (interpolated between a few precomputed Gaussian blurs), and the
estimate is refined on the equalised pair until it stops changing, as the correlation
itself iterates.

References
----------
.. [1] Flusser, J. and Suk, T. (1998). Degraded image analysis: an invariant approach.
       IEEE Trans. PAMI 20(6), 590-603 (registration invariant to symmetric blur).
"""

from __future__ import annotations

import threading
from contextlib import nullcontext

import cv2
import numpy as np

from mitk_ops.robust import median

# Gaussian blur variances (px^2) the equalisation interpolates between; the largest bounds
# the relative blur it corrects (sigma 4 px: beyond it the sharper image has nothing the
# other still shows finely enough to bias a window).
BLUR_VARIANCES_PX2 = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


def blur_stack(
    image: np.ndarray, *, max_variance_px2: float = BLUR_VARIANCES_PX2[-1]
) -> list[np.ndarray]:
    """`image` blurred by each of `BLUR_VARIANCES_PX2` up to the first >= `max_variance_px2`.

    Each level is the previous one blurred by the variance between them (variances add), so
    every blur is a short kernel.

    Parameters
    ----------
    image : (H, W) float32
    max_variance_px2 : float
        Levels beyond the first at or above it are not needed.

    Returns
    -------
    list of (H, W) float32
        Level k has variance ``BLUR_VARIANCES_PX2[k]``; level 0 is `image` itself.

    Examples
    --------
    >>> len(blur_stack(np.zeros((8, 8), np.float32), max_variance_px2=1.5))
    4
    """
    return extend_blur_stack([np.asarray(image, np.float32)], max_variance_px2)


def extend_blur_stack(
    stack: list[np.ndarray],
    max_variance_px2: float = BLUR_VARIANCES_PX2[-1],
    *,
    lock: threading.Lock | None = None,
) -> list[np.ndarray]:
    """Append to a `blur_stack` the levels up to the first >= `max_variance_px2`, in place.

    A stack cut short where only small blurs were needed grows into the one `blur_stack`
    would have made with the larger bound, level for level.

    Parameters
    ----------
    stack : list of (H, W) float32
        From `blur_stack`.
    max_variance_px2 : float
    lock : threading.Lock, optional
        Held while `stack` grows, when threads share it (one reference's stack for every
        image of a focus stack): each level is then appended once.

    Returns
    -------
    list of (H, W) float32
        `stack` itself.
    """
    with nullcontext() if lock is None else lock:
        for level in range(len(stack), len(BLUR_VARIANCES_PX2)):
            previous = BLUR_VARIANCES_PX2[level - 1]
            if previous >= max_variance_px2:
                break
            sigma = float(np.sqrt(BLUR_VARIANCES_PX2[level] - previous))
            stack.append(
                cv2.GaussianBlur(stack[-1], (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
            )
    return stack


def blur_by_variance(
    stack: list[np.ndarray], variance_px2: np.ndarray, *, grid_px: int = 4
) -> np.ndarray:
    """Per-pixel Gaussian blur of variance `variance_px2`, interpolated in a `blur_stack`.

    Parameters
    ----------
    stack : list of (H, W) float32
        From `blur_stack`.
    variance_px2 : (H, W) float array
        >= 0, smooth over `grid_px` (`refine_relative_blur`'s is); clipped to the stack's
        largest level.
    grid_px : int
        The interpolation weights are computed every `grid_px` pixels and upsampled.

    Returns
    -------
    (H, W) float32
        Linear interpolation between the two levels whose variances bracket each pixel's.
    """
    levels = np.asarray(BLUR_VARIANCES_PX2[: len(stack)], np.float32)
    rows, cols = stack[0].shape
    coarse = cv2.resize(
        np.asarray(variance_px2, np.float32),
        (max(1, cols // grid_px), max(1, rows // grid_px)),
        interpolation=cv2.INTER_AREA,
    )
    # the fractional level index: its hat functions interpolate linearly in the variance
    index = np.interp(np.clip(coarse, 0.0, levels[-1]), levels, np.arange(len(levels)))
    out = None
    for k in range(int(np.floor(index.min())), int(np.ceil(index.max())) + 1):
        weight = np.maximum(1.0 - np.abs(index - k), 0.0).astype(np.float32)
        if not weight.any():
            continue
        weight = cv2.resize(weight, (cols, rows), interpolation=cv2.INTER_LINEAR)
        if out is None:  # the first level's share starts the sum
            out = cv2.multiply(weight, stack[k])
        else:
            cv2.accumulateProduct(weight, stack[k], out)
    return np.zeros_like(stack[0]) if out is None else out


def refine_relative_blur(
    reference: np.ndarray,
    warped: np.ndarray,
    valid: np.ndarray,
    relative_blur_px2: np.ndarray,
    *,
    sigma_px: float = 12.0,
) -> np.ndarray:
    """One update of the relative blur ``v_warped - v_reference`` (px^2) of an aligned pair.

    Parameters
    ----------
    reference, warped : (H, W) float32
        The pair as the correlation compares it, *after* equalisation by the current
        `relative_blur_px2` (`equalise_defocus`).
    valid : (H, W) bool
        Pixels with data in `warped`.
    relative_blur_px2 : (H, W) float32
        The current estimate (zeros to start).
    sigma_px : float
        Neighbourhood of the regression (Gaussian sigma): wider than the correlation window,
        since the defocus changes with the relief, smoothly.

    Returns
    -------
    (H, W) float32
        The updated estimate, within +-`BLUR_VARIANCES_PX2[-1]`: positive where `warped` is
        the blurrier (the reference the sharper).
    """
    # the Laplacian of the pair's mean (it is linear: one filter for both)
    laplacian = cv2.Laplacian(reference + warped, cv2.CV_32F, scale=0.5)
    laplacian[~valid] = 0.0
    # r - w = (v_r - v_w) / 2 lap = -(relative / 2) lap, by least squares over the neighbourhood
    # (on a 4x smaller grid: the estimate is smooth over sigma_px)
    difference = reference - warped
    difference *= laplacian
    planes = [difference, laplacian * laplacian]
    for _ in range(2):
        planes = [cv2.pyrDown(p) for p in planes]
    numerator, energy = (cv2.GaussianBlur(p, (0, 0), sigma_px / 4) for p in planes)
    # a flat neighbourhood (energy ~ 0) keeps its estimate
    increment = -2.0 * numerator / (energy + 1e-3 * median(energy) + 1e-6)
    increment = cv2.resize(
        increment, (reference.shape[1], reference.shape[0]), interpolation=cv2.INTER_LINEAR
    )
    limit = BLUR_VARIANCES_PX2[-1]
    np.add(relative_blur_px2, increment, out=increment)
    return np.clip(increment, -limit, limit, out=increment).astype(np.float32, copy=False)


def equalise_defocus(
    reference_stack: list[np.ndarray], warped_stack: list[np.ndarray], relative_blur_px2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The pair with the sharper side blurred by the relative blur.

    Parameters
    ----------
    reference_stack, warped_stack : list of (H, W) float32
        `blur_stack` of each image (the reference's can be kept over iterations; it does not
        move).
    relative_blur_px2 : (H, W) float32
        ``v_warped - v_reference`` (`refine_relative_blur`).

    Returns
    -------
    reference, warped : (H, W) float32
    """
    reference = blur_by_variance(reference_stack, np.maximum(relative_blur_px2, 0.0))
    warped = blur_by_variance(warped_stack, np.maximum(-relative_blur_px2, 0.0))
    return reference, warped

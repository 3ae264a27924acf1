"""A plain focus-stacking baseline for comparison: OpenCV ECC homography + max Laplacian energy.

This is what a scientist gets from the usual focus-stacking recipe: align every image to the
reference with `cv2.findTransformECC` (MOTION_HOMOGRAPHY, coarse to fine), then per pixel take
the image whose smoothed Laplacian energy is largest. No photometric correction, no parallax.
"""

from __future__ import annotations

import cv2
import numpy as np


def ecc_homography(reference: np.ndarray, image: np.ndarray, levels: int = 4) -> np.ndarray:
    """Homography ref -> image by OpenCV's ECC, coarse to fine (returns identity if ECC fails)."""
    warp = np.eye(3, dtype=np.float32)  # ECC: template(x) ~ image(W x), i.e. ref -> image
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    ref = reference.astype(np.float32)
    img = image.astype(np.float32)
    pyramid = [(ref, img)]
    for _ in range(levels - 1):
        pyramid.append((cv2.pyrDown(pyramid[-1][0]), cv2.pyrDown(pyramid[-1][1])))
    # x_fine = 2 x_coarse (pyrDown), so H_fine = S H_coarse S^-1 with S = diag(2, 2, 1)
    scale_up = np.diag([2.0, 2.0, 1.0]).astype(np.float32)
    for level in range(levels - 1, -1, -1):
        r, i = pyramid[level]
        try:
            _, warp = cv2.findTransformECC(r, i, warp, cv2.MOTION_HOMOGRAPHY, criteria, None, 5)
        except cv2.error:
            pass
        if level > 0:
            warp = (scale_up @ warp @ np.linalg.inv(scale_up)).astype(np.float32)
    return (warp / warp[2, 2]).astype(np.float64)


def laplacian_energy_merge(reference: np.ndarray, images: list[np.ndarray]) -> np.ndarray:
    """ECC-align `images` to `reference` and keep, per pixel, the max smoothed Laplacian energy."""
    rows, cols = reference.shape
    aligned = []
    for image in images:
        homography = ecc_homography(reference, image)
        aligned.append(
            cv2.warpPerspective(
                image.astype(np.float32),
                homography,
                (cols, rows),
                flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
        )
    stack = np.stack(aligned)
    energy = np.stack(
        [cv2.GaussianBlur(cv2.Laplacian(a, cv2.CV_32F, ksize=3) ** 2, (0, 0), 2.0) for a in aligned]
    )
    index = np.argmax(energy, axis=0)
    return np.take_along_axis(stack, index[None], axis=0)[0]

"""Focus measure of the focal section merge (the paper's equation 10).

Sharpness is the Gaussian-weighted local variation of intensity around a pixel,
``S(x) = sum_w G_sigma(w) (I(x + w) - mean_G I(x))^2``, i.e. a local variance with Gaussian
weights. For the merge it is evaluated on each *original* image (where the pixels are
unresampled) and then looked up at the location the correspondence map gives for every
reference pixel, because resampling low-passes an image by an amount that depends on the
sub-pixel position and would bias the contest.
"""

from __future__ import annotations

import cv2
import numpy as np

from mitk_ops.pyramid import sample_through_map


def local_variation(image: np.ndarray, sigma_px: float = 1.5) -> np.ndarray:
    """Gaussian-weighted local variance of `image` (DN^2), same shape, float32.

    Parameters
    ----------
    image : (H, W) array
        DN image.
    sigma_px : float
        Standard deviation of the Gaussian weights (px).
    """
    image = np.asarray(image, np.float32)
    # centre first: E[I^2] - E[I]^2 in float32 cancels catastrophically on a bright base
    image = image - np.float32(np.mean(image))
    mean = cv2.GaussianBlur(image, (0, 0), sigma_px)
    mean_sq = cv2.GaussianBlur(image * image, (0, 0), sigma_px)
    return np.maximum(mean_sq - mean * mean, 0.0)


def map_scale(correspondence_map: np.ndarray) -> float:
    """Median linear magnification of a map: image pixels per reference pixel.

    ``sqrt(|det dM/dx|)`` on a coarse grid of seen pixels; 1 for the identity.
    """
    sub = correspondence_map[::8, ::8]
    dmx_dx = np.gradient(sub[..., 0], axis=1) / 8
    dmx_dy = np.gradient(sub[..., 0], axis=0) / 8
    dmy_dx = np.gradient(sub[..., 1], axis=1) / 8
    dmy_dy = np.gradient(sub[..., 1], axis=0) / 8
    det = np.abs(dmx_dx * dmy_dy - dmx_dy * dmy_dx)
    det = det[np.isfinite(det)]
    return float(np.sqrt(np.median(det))) if det.size else 1.0


def sharpness_in_reference(
    image: np.ndarray,
    correspondence_map: np.ndarray,
    gain: float = 1.0,
    sigma_px: float = 1.5,
    *,
    ceiling_dn: float | None = None,
) -> np.ndarray:
    """Sharpness of `image` at every reference pixel, computed on the original image.

    The window is `sigma_px` *reference* pixels: in an image magnified by s (a nearer camera)
    it spans s * sigma_px of its own pixels, so that every image measures detail over the same
    patch of rock. A fixed window in each image's own pixels would favour the farther, less
    magnified images.

    Parameters
    ----------
    image : (H, W) array
        Original (unresampled) DN image of the stack.
    correspondence_map : (H, W, 2) float32
        Reference pixel -> (x, y) in `image` (NaN where unseen).
    gain : float
        Photometric gain to the reference; sharpness scales with gain^2 so that images of
        different exposure compete in the reference's units.
    sigma_px : float
        Gaussian weight of the local variation, in reference pixels.

    ceiling_dn : float, optional
        Intensities are capped at this (this image's DN) before the variation is measured:
        a glint's defocused halo is a broad ramp of thousands of DN whose variation would
        outbid the sharp texture around it in every blurred image.

    Returns
    -------
    sharpness : (H, W) float32
        DN^2 in reference units; -1 where the image does not see the reference pixel.
    """
    own_sigma = sigma_px * map_scale(correspondence_map)
    if ceiling_dn is not None:
        image = np.minimum(np.asarray(image, np.float32), np.float32(ceiling_dn))
    variation = local_variation(image, own_sigma) * np.float32(gain * gain)
    return sample_through_map(variation, correspondence_map, unseen=-1.0)


def log_contrast(
    sharpness: np.ndarray,
    resampled: np.ndarray,
    *,
    mean_sigma_px: float = 3.0,
    floor_dn: float = 1.0,
    floor_dn2: float = 1.0,
) -> np.ndarray:
    """Log of the sharpness over the squared local mean brightness: a focus measure blind to
    how brightly a point is lit.

    A shadow, vignetting or an exposure change scales the signal by a factor ``a``: the local
    variation (`sharpness_in_reference`) then scales by ``a^2`` and so does the squared local
    mean, so their ratio is the texture's local contrast, which only the focus changes. The
    plain sharpness of a point that one image sees in shadow or in a vignetted corner is a
    fraction of its neighbours' in the stack whatever the focus; its ratio is not.

    Parameters
    ----------
    sharpness : (H, W) float32
        `sharpness_in_reference` of one image (DN^2, reference units; < 0 where unseen).
    resampled : (H, W) float32
        The same image in the reference grid and photometry (DN; NaN where unseen).
    mean_sigma_px : float
        Gaussian sigma (reference pixels) of the local mean brightness.
    floor_dn : float
        Smallest mean brightness used (DN), so that a black pixel does not divide by zero.
    floor_dn2 : float
        Added to the sharpness (DN^2; about the quantisation and read noise's variance): a
        featureless patch has no contrast in any image, not one that differs by orders of
        magnitude between images.

    Returns
    -------
    log_contrast : (H, W) float32
        ``log((S + floor_dn2) / mean^2)``; -inf where the image does not see the pixel.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> image = rng.normal(2000, 100, (64, 64)).astype(np.float32)
    >>> dim = 0.3 * image
    >>> a = log_contrast(local_variation(image), image)
    >>> b = log_contrast(local_variation(dim), dim)
    >>> bool(np.allclose(a[8:-8, 8:-8], b[8:-8, 8:-8], atol=0.01))
    True
    """
    seen = (sharpness >= 0) & np.isfinite(resampled)
    weight = cv2.GaussianBlur(seen.astype(np.float32), (0, 0), mean_sigma_px)
    mean = cv2.GaussianBlur(np.where(seen, resampled, 0).astype(np.float32), (0, 0), mean_sigma_px)
    mean = np.maximum(mean / np.maximum(weight, 1e-6), np.float32(floor_dn))
    ratio = np.log((np.maximum(sharpness, 0) + np.float32(floor_dn2)) / (mean * mean))
    return np.where(seen, ratio, -np.inf).astype(np.float32)

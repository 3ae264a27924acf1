"""The band matte refined by closed-form matting of the shadow's ratio image.

`mitk_ops.shadow.band_matte` places the edge from a model of the penumbra pooled along the
edge; where the scene has little texture at the penumbra's scale, the image itself says
more, pixel by pixel. Dividing the observed image by a smooth estimate of the light (the
corrected image, blurred) leaves the shadow's transmission times the texture's relative
contrast; where that contrast is small the ratio is locally a linear function of the matte,
the local model of closed-form matting [1]_. The matte is solved as the minimiser of the
matting Laplacian's energy (computed here for a grey image) in the penumbra (the band
matte's 0.02-0.98 part, dilated), with the band matte's sure-lit and sure-shadow pixels
beyond it as constraints.

On a textured scene (grains, rock of high contrast) the ratio's texture is not the matte's
and matting follows it: the refinement is made only where the ratio's fine-scale texture,
in units of the shadow's step, is below `texture_limit`.

References
----------
.. [1] Levin, A., Lischinski, D., Weiss, Y. "A closed-form solution to natural image
   matting", IEEE TPAMI 30(2), 2008.
"""

from __future__ import annotations

import cv2
import numpy as np

from mitk_ops.shadow.model import apply_correction

__all__ = ["FAINT_TEXTURE", "fine_texture_contrast", "matting_refinement"]

# Fine-scale texture (`fine_texture_contrast`) below which the scene counts as faint: matting
# is made there, and `remove_shadow` goes to the band matte directly. On the tuning zoo
# matting's statistic (the ratio image) 0.004-0.007 on the 1/f^2 rock, 0.10-0.44 on the rock,
# bricks and grains backgrounds; `remove_shadow`'s (the image beside the cut's edge)
# 0.004-0.007 and 0.096-0.55.
FAINT_TEXTURE = 0.03

_TAIL = 0.02  # the band matte's tails below this count as known
_MARGIN_PX = 4  # the unknown region reaches this far beyond the band matte's penumbra
_CROP_PAD_PX = 8


def _ratio_image(image, matte, gain_map, offset_map, light_px, crop):
    """The observed image over the blurred corrected image, in `crop` (computed on the crop
    padded by the blur's reach, so that the light is the whole frame's there)."""
    h, w = matte.shape
    pad = int(np.ceil(3.0 * light_px))
    (ys, xs) = crop
    outer = (slice(max(ys.start - pad, 0), min(ys.stop + pad, h)),
             slice(max(xs.start - pad, 0), min(xs.stop + pad, w)))
    corrected = apply_correction(
        image[outer], matte[outer], gain_map[outer], offset_map[outer]
    ).astype(np.float64)
    light = cv2.GaussianBlur(corrected, (0, 0), light_px, borderType=cv2.BORDER_REFLECT)
    inner = (slice(ys.start - outer[0].start, ys.stop - outer[0].start),
             slice(xs.start - outer[1].start, xs.stop - outer[1].start))
    return image[crop].astype(np.float64) / np.maximum(light[inner], 1.0)


def _matting_system(values, unknown, known_alpha, epsilon):
    """The rows of Levin et al.'s matting Laplacian of a grey image (3x3 windows) at the
    `unknown` pixels: ``(system, rhs)``, the unknown pixels' block (CSR, in raster order)
    and minus the known pixels' part times their `known_alpha`.

    Per window ``k``, with ``c`` the pixels' values less the window's mean and ``V`` the
    sum of ``c**2``: ``L_ij += delta_ij - (1 + 9 c_i c_j / (V + epsilon / 3)) / 9``, the
    grey image's value three colour channels of it would give. A pixel's row has at most
    25 entries (the 5 x 5 pixels its nine windows span), summed here window position by
    window position, without assembling the whole Laplacian.
    """
    # SciPy only where a matte is refined: the shadow check of every `mitk merge` does without
    import scipy.sparse as sparse
    h, w = values.shape
    box = cv2.boxFilter(values, -1, (3, 3), normalize=False, borderType=cv2.BORDER_REFLECT)
    box2 = cv2.boxFilter(values * values, -1, (3, 3), normalize=False,
                         borderType=cv2.BORDER_REFLECT)
    mean = box / 9.0
    spread = np.maximum(box2 - 9.0 * mean * mean, 0.0)
    scale = 9.0 / (spread + epsilon / 3.0)
    # the windows that hold an unknown pixel, centred inside the frame
    inside = np.zeros((h, w), bool)
    inside[1:-1, 1:-1] = True
    uy, ux = np.nonzero(unknown)
    by, bx = np.divmod(np.arange(9), 3)
    by, bx = by - 1, bx - 1  # a window's nine positions
    entries = np.zeros((len(uy), 25))  # (unknown pixel, 5 x 5 neighbour)
    flat = values.ravel()
    for a, (ay, ax) in enumerate(zip(by, bx, strict=True)):
        # the window centred at (uy - ay, ux - ax) holds the pixel at its position (ay, ax)
        cy, cx = uy - ay, ux - ax
        ok = inside[np.clip(cy, 0, h - 1), np.clip(cx, 0, w - 1)]
        cy, cx = np.where(ok, cy, 1), np.where(ok, cx, 1)
        centre_mean, centre_scale = mean[cy, cx], scale[cy, cx]
        c_i = values[uy, ux] - centre_mean
        c_j = flat[(cy + by[:, None]).T * w + (cx + bx[:, None]).T] - centre_mean[:, None]
        pair = -(1.0 + c_i[:, None] * c_j * centre_scale[:, None]) / 9.0
        pair[:, a] += 1.0
        entries[:, (by - ay + 2) * 5 + (bx - ax + 2)] += np.where(ok[:, None], pair, 0.0)
    # the 25 neighbours in raster order: column indices ascending within each row
    dy, dx = np.divmod(np.arange(25), 5)
    ny, nx = uy[:, None] + dy - 2, ux[:, None] + dx - 2
    within = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w) & (entries != 0)
    ny, nx = np.clip(ny, 0, h - 1), np.clip(nx, 0, w - 1)
    column = np.full((h, w), -1, np.int64)
    column[uy, ux] = np.arange(len(uy))
    target = column[ny, nx]
    in_system = within & (target >= 0)
    rhs = -np.where(within & (target < 0), entries * known_alpha[ny, nx], 0.0).sum(axis=1)
    counts = in_system.sum(axis=1)
    system = sparse.csr_matrix(
        (entries[in_system], target[in_system], np.concatenate([[0], np.cumsum(counts)])),
        shape=(len(uy), len(uy)),
    )
    return system, rhs


def _conjugate_gradient(system, rhs, start, *, rtol, max_iterations):
    """Jacobi-preconditioned conjugate gradient (element-wise sums: no BLAS threads)."""
    diagonal = system.diagonal()
    inverse_diagonal = 1.0 / np.where(diagonal > 0, diagonal, 1.0)
    x = start.copy()
    r = rhs - system @ x
    z = inverse_diagonal * r
    p = z.copy()
    rz = float(np.sum(r * z))
    limit = rtol * float(np.sqrt(np.sum(rhs * rhs)))
    for _ in range(max_iterations):
        if float(np.sqrt(np.sum(r * r))) <= limit:
            break
        q = system @ p
        step = rz / float(np.sum(p * q))
        x += step * p
        r -= step * q
        z = inverse_diagonal * r
        rz_next = float(np.sum(r * z))
        p = z + (rz_next / rz) * p
        rz = rz_next
    return x


def fine_texture_contrast(image: np.ndarray, lit: np.ndarray, shadow: np.ndarray) -> float:
    """The lit side's fine-scale texture in units of the shadow's step.

    The standard deviation of the image's 2 px high-pass (the image less its Gaussian blur
    of sigma 2 px) over the `lit` pixels, divided by the difference of the `lit` and
    `shadow` pixels' medians: small where the scene has little texture at the penumbra's
    scale next to the shadow's step (`FAINT_TEXTURE`).

    Parameters
    ----------
    image : (H, W) array
        The observed image (or its shadow ratio), any units.
    lit, shadow : (H, W) bool arrays
        Pixels surely lit and surely in shadow.

    Returns
    -------
    float
        Infinite when the shadow is not darker than the light.
    """
    image = np.asarray(image)
    if image.dtype != np.float64:
        image = image.astype(np.float32)
    step = float(np.median(image[lit]) - np.median(image[shadow]))
    fine = image - cv2.GaussianBlur(image, (0, 0), 2.0, borderType=cv2.BORDER_REFLECT)
    return float(np.std(fine[lit]) / step) if step > 0 else float("inf")


def matting_refinement(
    image: np.ndarray,
    matte: np.ndarray,
    gain_map: np.ndarray,
    offset_map: np.ndarray,
    *,
    epsilon: float = 1e-5,
    light_px: float = 16.0,
    texture_limit: float = FAINT_TEXTURE,
    rtol: float = 1e-4,
) -> tuple[np.ndarray, dict]:
    """Refine a soft shadow matte by closed-form matting where the texture allows it.

    Parameters
    ----------
    image : (H, W) ndarray
        The observed image.
    matte : (H, W) float ndarray
        The matte to refine (0 lit .. 1 full shadow), e.g. the band matte.
    gain_map, offset_map : (H, W) ndarray
        The correction of fully shadowed pixels (`mitk_ops.shadow.correct_shadow`).
    epsilon : float
        The matting Laplacian's regulariser, on the ratio image scaled to 0..1 over the crop.
    light_px : float
        Smoothing of the corrected image that gives the light estimate.
    texture_limit : float
        Largest fine-scale texture of the ratio (RMS of its 2 px high-pass on the known lit
        pixels, over the step between the lit and shadowed medians) matting is made on.
    rtol : float
        Relative tolerance of the conjugate-gradient solve (started from `matte`).

    Returns
    -------
    matte : (H, W) float32 ndarray
        The refined matte, or `matte` itself where no refinement was made.
    info : dict
        ``used`` (bool), ``texture`` (the measured statistic), ``unknown_px``.
    """
    matte = np.asarray(matte, np.float32)
    unknown = (matte > _TAIL) & (matte < 1.0 - _TAIL)
    if not unknown.any():
        return matte, {"used": False, "texture": None, "unknown_px": 0}
    side = 2 * _MARGIN_PX + 1
    unknown = cv2.dilate(unknown.astype(np.uint8), np.ones((side, side), np.uint8)) > 0
    ys, xs = np.nonzero(unknown)
    h, w = matte.shape
    crop = (
        slice(max(int(ys.min()) - _CROP_PAD_PX, 0), min(int(ys.max()) + _CROP_PAD_PX + 1, h)),
        slice(max(int(xs.min()) - _CROP_PAD_PX, 0), min(int(xs.max()) + _CROP_PAD_PX + 1, w)),
    )
    ratio = _ratio_image(image, matte, gain_map, offset_map, light_px, crop)
    lo, hi = float(ratio.min()), float(ratio.max())
    values = (ratio - lo) / max(hi - lo, 1e-12)
    unknown_c, matte_c = unknown[crop], matte[crop]
    lit = ~unknown_c & (matte_c < 0.5)
    shadow = ~unknown_c & (matte_c >= 0.5)
    info = {"used": False, "texture": None, "unknown_px": int(unknown_c.sum())}
    if lit.sum() < 100 or shadow.sum() < 100:
        return matte, info
    texture = fine_texture_contrast(values, lit, shadow)
    info["texture"] = round(texture, 4)
    if not texture < texture_limit:
        return matte, info

    system, rhs = _matting_system(values, unknown_c, (matte_c >= 0.5).astype(np.float64),
                                  epsilon)
    start = matte_c[unknown_c].astype(np.float64)
    solution = _conjugate_gradient(system, rhs, start, rtol=rtol, max_iterations=500)
    refined = matte.copy()
    block = refined[crop]
    block[unknown_c] = np.clip(solution, 0.0, 1.0)
    refined[crop] = block
    info["used"] = True
    return refined, info

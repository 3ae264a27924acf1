"""Stage 5: the photometric correction ``lit = gain * observed + offset`` in full shadow,
fitted on the image, applied through the matte; and the weights that ignore the edge."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.shadow.band_matte import BandMatte, estimate_band_matte
from mitk_ops.shadow.labelling import signed_distance
from mitk_ops.shadow.matte import MatteFit, estimate_outline, refine_outline_matte
from mitk_ops.shadow.matting import matting_refinement
from mitk_ops.shadow.model import apply_correction

# --------------------------------------------------------------------------- correction


@dataclass(frozen=True)
class ShadowCorrection:
    """A shadow correction: ``lit = gain * observed + offset`` in full shadow, through a matte.

    Attributes
    ----------
    corrected : (H, W) float32 ndarray
        DN; lit pixels unchanged.
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    gain, offset : float
        The linear correction of fully shadowed pixels fitted on the whole boundary
        (offset in DN).
    gain_map, offset_map : (H, W) float32 ndarray
        The correction actually applied: fitted in windows along the boundary and
        interpolated smoothly, because the light in a shadow (sky, rover, arm) varies across
        the frame; equal to `gain`, `offset` far from any boundary.
    transmission, shadow_offset_dn : float
        `gain`, `offset` as a shadow model, ``observed = lit * t + o`` (``t = 1 / gain``,
        ``o = -offset / gain``).
    band_px : float
        Half-width of the penumbra band (matte strictly between 0.01 and 0.99).
    local_windows : int
        Boundary windows that contributed to the maps.
    matte_fit : MatteFit or BandMatte
        The polygonal outline's fit, or the band matte's estimate (`MATTE_METHODS`).
    matting : dict or None
        With the band matte: whether closed-form matting refined it and the texture
        statistic that decided (`mitk_ops.shadow.matting.matting_refinement`).
    """

    corrected: np.ndarray
    matte: np.ndarray
    gain: float
    offset: float
    gain_map: np.ndarray
    offset_map: np.ndarray
    transmission: float
    shadow_offset_dn: float
    band_px: float
    local_windows: int
    matte_fit: MatteFit | BandMatte
    matting: dict | None = None

    def to_dict(self) -> dict:
        return {
            "gain": self.gain,
            "offset_dn": self.offset,
            "transmission": self.transmission,
            "shadow_offset_dn": self.shadow_offset_dn,
            "band_px": self.band_px,
            "local_windows": self.local_windows,
            "gain_map_range": [float(self.gain_map.min()), float(self.gain_map.max())],
            "offset_map_range_dn": [float(self.offset_map.min()), float(self.offset_map.max())],
            "model": "lit = (gain * observed + m * offset) / (gain - m * (gain - 1))",
            "matte": self.matte_fit.to_dict(),
            **({"matting": self.matting} if self.matting is not None else {}),
        }


#: How `correct_shadow` finds the matte: "outline" renders a polygonal outline blurred by a
#: Gaussian penumbra, fitted to the image (`mitk_ops.shadow.matte`); "band" estimates it
#: with no outline or profile model (`mitk_ops.shadow.band_matte`).
MATTE_METHODS = ("outline", "band")
# the band matte's half-width: the widest penumbra's half-width and the cut's error
_BAND_MATTE_PX = 32.0


def _tile_sums(values: np.ndarray, block: int) -> np.ndarray:
    """Sums over ``block x block`` tiles (the image padded with zeros to whole tiles)."""
    h, w = values.shape
    ny, nx = -(-h // block), -(-w // block)
    padded = np.zeros((ny * block, nx * block), np.float32)
    padded[:h, :w] = values
    means = cv2.resize(padded, (nx, ny), interpolation=cv2.INTER_AREA)
    return means.astype(np.float64) * (block * block)


def _ring_statistics(image, fine, ring, block, reach_blocks):
    """Per tile: pixel count, mean of `image` and variance of `fine` over the ring pixels
    within `reach_blocks` tiles (a square neighbourhood)."""
    ring_f = ring.astype(np.float32)
    sums = [
        _tile_sums(x, block) for x in (ring_f, image * ring_f, fine * ring_f, fine * fine * ring_f)
    ]
    size = 2 * reach_blocks + 1
    sums = [
        cv2.boxFilter(x, -1, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT)
        for x in sums
    ]
    n, s_img, s_fine, s_fine2 = sums
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s_img / n
        var = s_fine2 / n - (s_fine / n) ** 2
    return n, mean, var


def _upsample(grid: np.ndarray, block: int, shape) -> np.ndarray:
    """Bilinear interpolation of tile-centre values to every pixel."""
    ny, nx = grid.shape
    full = cv2.resize(
        grid.astype(np.float32), (nx * block, ny * block), interpolation=cv2.INTER_LINEAR
    )
    return full[: shape[0], : shape[1]]


def _trimmed_stats(values: np.ndarray, trim: float = 1.0) -> tuple[float, float]:
    lo, hi = np.percentile(values, [trim, 100.0 - trim])
    kept = values[(values >= lo) & (values <= hi)]
    return float(kept.mean()), float(kept.std())


def correct_shadow(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    ring_px: float = 48.0,
    contrast_scale_px: float = 4.0,
    local_px: float | None = 128.0,
    window_px: float = 32.0,
    refine_outline_fit: bool = True,
    matte_method: str = "outline",
) -> ShadowCorrection:
    """Fit and apply the shadow correction, soft across the penumbra.

    The correction ``lit = gain * observed + offset`` is fitted to make the two sides of the
    boundary alike, in rings of `ring_px` just beyond the penumbra on either side: the gain
    is the ratio of their fine-scale contrast (the image minus its Gaussian blur at
    `contrast_scale_px`; at fine scales the texture is statistically the same on both sides,
    coarse albedo patches are not), and the offset then matches their means. Two parameters,
    because sunlight adds shading and micro-shadows to the texture that skylight does not:
    the shadow is not just a dimmer copy. The fit is done on the whole boundary and, with
    `local_px`, in overlapping windows of that size along it, smoothly interpolated, because
    the light reaching a shadow varies across the frame.

    Parameters
    ----------
    image : (H, W) array
        DN.
    mask : (H, W) bool array
        Labelled shadow (True), with both labels.
    valid : (H, W) bool array, optional
        Pixels usable for fitting.
    ring_px, contrast_scale_px : float
        See above.
    local_px : float or None
        Size of the local fitting windows (px); None: one correction for the frame.
    window_px : float
        See `estimate_matte`.
    refine_outline_fit : bool
        Fit the whole outline jointly once the correction is known
        (`mitk_ops.shadow.outline.refine_outline`), starting from `estimate_matte`'s
        ("outline" only).
    matte_method : str
        One of `MATTE_METHODS`. With "band" the correction is fitted on rings beyond the
        band matte's band, then the matte estimated with it.

    Returns
    -------
    ShadowCorrection

    Raises
    ------
    BadInputError
        No step at the boundary, too few pixels beside it, or no darker texture inside.

    Examples
    --------
    The simulated shadow lets 35 % of the light through:

    >>> from mitk_ops.simulate_shadow import shadowed_scene
    >>> scene = shadowed_scene((256, 256), transmission=0.35, seed=1)
    >>> correction = correct_shadow(scene.observed, scene.matte >= 0.5)
    >>> round(correction.transmission, 2)
    0.35
    """
    if matte_method not in MATTE_METHODS:
        raise ValueError(f"unknown matte method {matte_method!r}; choose one of {MATTE_METHODS}")
    image = np.asarray(image, np.float32)
    mask = np.asarray(mask, bool)
    if matte_method == "band":
        if mask.all() or not mask.any():
            raise BadInputError("the shadow mask has a single label: no boundary to fit")
        matte, matte_fit, polygons = mask.astype(np.float32), None, []
        band = _BAND_MATTE_PX
    else:
        matte, matte_fit, polygons = estimate_outline(
            image, mask, valid, window_px, refined_next=refine_outline_fit
        )
        band = matte_fit.band_px
    distance = signed_distance(matte >= 0.5, precise=False)
    usable = np.ones(image.shape, bool) if valid is None else np.asarray(valid, bool)
    # the rings start where neither the penumbra nor the high-pass filter's response to the
    # edge reaches
    start = band + 3.0 * contrast_scale_px
    lit_ring = usable & (distance > start) & (distance <= start + ring_px)
    shadow_ring = usable & (distance < -start) & (distance >= -start - ring_px)
    if lit_ring.sum() < 200 or shadow_ring.sum() < 200:
        raise BadInputError(
            f"too few pixels beside the shadow edge to fit the correction "
            f"({int(lit_ring.sum())} lit, {int(shadow_ring.sum())} shadowed)"
        )
    fine = image - cv2.GaussianBlur(image, (0, 0), contrast_scale_px, borderType=cv2.BORDER_REFLECT)
    mean_lit, _ = _trimmed_stats(image[lit_ring])
    mean_shadow, _ = _trimmed_stats(image[shadow_ring])
    _, contrast_lit = _trimmed_stats(fine[lit_ring])
    _, contrast_shadow = _trimmed_stats(fine[shadow_ring])
    if not (contrast_shadow > 0 and contrast_lit > contrast_shadow):
        raise BadInputError(
            "the shadowed side has no less texture contrast than the lit side "
            f"({contrast_shadow:.1f} vs {contrast_lit:.1f} DN)"
        )
    gain = contrast_lit / contrast_shadow
    offset = mean_lit - gain * mean_shadow

    gain_map = np.full(image.shape, gain, np.float32)
    offset_map = np.full(image.shape, offset, np.float32)
    n_windows = 0
    matting = None
    if local_px:
        block = max(8, int(local_px) // 4)
        reach = 2  # a window is 5 x 5 tiles, ~1.25 local_px across
        n_l, mean_l, var_l = _ring_statistics(image, fine, lit_ring, block, reach)
        n_s, mean_s, var_s = _ring_statistics(image, fine, shadow_ring, block, reach)
        count = np.minimum(n_l, n_s)
        ok = (count >= 200) & (var_s > 0) & (var_l > var_s)
        n_windows = int(ok.sum())
        if n_windows:
            g_local = np.where(ok, np.sqrt(np.where(ok, var_l / np.where(ok, var_s, 1), 1)), 0)
            o_local = np.where(ok, mean_l - g_local * mean_s, 0)
            weight = np.where(ok, count, 0.0)
            # smooth over about one window; far from the boundary the global fit takes over
            sigma_blocks = local_px / block
            prior = 0.05 * float(weight[ok].mean())
            w_s = cv2.GaussianBlur(weight, (0, 0), sigma_blocks) + prior
            g_s = (cv2.GaussianBlur(weight * g_local, (0, 0), sigma_blocks) + prior * gain) / w_s
            o_s = (cv2.GaussianBlur(weight * o_local, (0, 0), sigma_blocks) + prior * offset) / w_s
            gain_map = _upsample(g_s, block, image.shape)
            offset_map = _upsample(o_s, block, image.shape)
    if matte_method == "band":
        matte_fit = estimate_band_matte(
            image, mask, gain_map, offset_map, valid=usable, band_px=_BAND_MATTE_PX
        )
        matte, matting = matting_refinement(image, matte_fit.matte, gain_map, offset_map)
    elif refine_outline_fit:
        matte, matte_fit = refine_outline_matte(
            image, matte, matte_fit, polygons, gain_map, offset_map, usable, distance
        )
        band = matte_fit.band_px
    corrected = apply_correction(image, matte, gain_map, offset_map)
    return ShadowCorrection(
        corrected=corrected,
        matte=matte,
        gain=float(gain),
        offset=float(offset),
        gain_map=gain_map,
        offset_map=offset_map,
        transmission=float(1.0 / gain),
        shadow_offset_dn=float(-offset / gain),
        band_px=float(band),
        local_windows=n_windows,
        matte_fit=matte_fit,
        matting=matting,
    )


# --------------------------------------------------------------------------- weights


def boundary_weights(
    matte_or_mask: np.ndarray, band_px: float | None = None, *, ramp_px: float = 0.0
) -> np.ndarray:
    """Per-pixel weights that ignore the shadow edge: 0 on the edge band, 1 elsewhere.

    For registration (so the shadowed/lit edge does not drag the homography) and merging
    (so it does not win the sharpness contest).

    Parameters
    ----------
    matte_or_mask : (H, W) array
        A float matte (0 lit .. 1 shadow) or a bool mask (True = shadow).
    band_px : float, optional
        Half-width of the zero band around the boundary (the matte's 0.5 level). Defaults: 2
        px beyond the penumbra for a matte (whose penumbra, ``0.01 < m < 0.99``, is always
        zero), 8 px for a mask.
    ramp_px : float
        Beyond the zero band, weights rise linearly to 1 over this many pixels (0: a step).

    Returns
    -------
    weights : (H, W) float32 ndarray
        0..1; all ones when there is no boundary.
    """
    values = np.asarray(matte_or_mask)
    is_mask = values.dtype == bool
    core = values if is_mask else values >= 0.5
    zero = np.zeros(values.shape, bool) if is_mask else (values > 0.01) & (values < 0.99)
    if core.any() and not core.all():
        if band_px is None:
            band_px = 8.0 if is_mask else 2.0
        zero |= np.abs(signed_distance(core)) <= band_px
    if not zero.any():
        return np.ones(values.shape, np.float32)
    if ramp_px <= 0:
        return (~zero).astype(np.float32)
    beyond = cv2.distanceTransform((~zero).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.clip(beyond / ramp_px, 0.0, 1.0).astype(np.float32)

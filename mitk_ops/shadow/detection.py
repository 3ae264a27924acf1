"""Stage 3: is the dark population a cast shadow, or a texture that happens to be bimodal?

A histogram with two modes is not yet a shadow: light grains in a dark matrix, bricks and
their joints, veins, dust patches on darker rock all have one. A cast shadow is different in
three ways this stage measures, on the frame binned to about 256 px (so the check costs a
small, fixed fraction of the correction):

1. **Shape.** It is a few large, thick regions whose boundary is a few frame sides long, not
   a network of thin joints or a field of grains (boundary length, share of the dark area
   more than `thick_px` from the boundary).
2. **Less contrast inside.** Shadow dims the texture: the dark side's fine-scale contrast is
   lower than the lit side's, by the transmission. A darker material (rock under bright dust)
   usually has as much texture or more.
3. **The same texture, dimmed.** Inside is the outside's texture times one gain: the
   contrast ratio between the two sides is the same for quiet and busy parts of the texture
   (the 25th, 50th and 75th percentiles of the local band-pass energy give one ratio) at
   every fine scale. Two different materials give ratios that disagree.

When the two modes are the texture's (light grains in a dark matrix: once grain-sized
regions are absorbed nothing is left, or the regions are a network or thin) or there are
none, the frame is looked at again smoothed at texture scales: averaged over more than a
grain, the texture's local mean is about constant and a cast shadow's dimming remains. Each
such look must pass every test, with a stronger dimming of the contrast than the first
look's (the smooth shading of relief also splits a frame that smooth into two regions).

A scene that fails any test is reported with ``has_shadow=False`` and the reason, with the
measured statistics, so that a caller (and the product's JSON) can see why.

References
----------
.. [1] Finlayson, G. D., Hordley, S. D., Drew, M. S. "Removing shadows from images",
   ECCV 2002 (shadow edges are where illumination, not reflectance, changes).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mitk_ops.shadow.labelling import absorb_small_regions, label_shadow
from mitk_ops.shadow.mixture import MixtureFit, fit_histogram_mixture

__all__ = ["ShadowDetection", "detect_shadow"]

# a cast shadow's boundary, summed over its regions, is at most this many frame sides long
_MAX_BOUNDARY_SIDES = 10.0
# at least this share of the shadowed (and of the lit) area is deeper than `thick_px` inside
_MIN_THICK_SHARE = 0.15
# the dark side's median fine-scale contrast over the lit side's stays below this
_MAX_CONTRAST_RATIO = 0.95
# the contrast ratios of the texture's quiet, median and busy parts agree within this factor
_MAX_RATIO_SPREAD = 1.4
# band-pass scales (px) of the texture tests: fine enough to be texture, not shading or
# relief (coarser bands mix in the shading, which a shadow need not dim alike)
_SCALES_PX = (1.0,)
_QUANTILES = (25.0, 50.0, 75.0)
# first-look verdicts that say the two modes may be the texture's, not the light's: worth a
# look at texture scale (a contrast verdict is about two materials and stays final)
_TEXTURE_REASONS = ("histogram:", "no lit region", "no dark region", "texture, not")
# at texture scale the dark side's contrast ratio stays below this: an arm's shadow leaves
# 0.2-0.6 of the light, while the smooth shading of relief, which a frame smoothed that much
# also splits into two regions, dims by far less
_MAX_TEXTURE_LOOK_RATIO = 0.7


@dataclass(frozen=True)
class ShadowDetection:
    """Outcome of `detect_shadow`.

    Attributes
    ----------
    has_shadow : bool
    reason : str
        Why not (empty when a shadow was found).
    mixture : MixtureFit or None
        The two-population fit on the binned frame.
    coarse_mask : (h, w) bool ndarray or None
        The labelling on the binned frame (True = shadow), when it got that far.
    binning : int
        The binning of `coarse_mask`.
    evidence : dict
        The measured statistics (JSON-serialisable).
    """

    has_shadow: bool
    reason: str
    mixture: MixtureFit | None
    coarse_mask: np.ndarray | None
    binning: int
    evidence: dict

    def to_dict(self) -> dict:
        return {
            "has_shadow": self.has_shadow,
            "reason": self.reason,
            "binning": self.binning,
            **self.evidence,
        }


def _bin(values: np.ndarray, b: int) -> np.ndarray:
    """Block means over ``b x b`` blocks (the frame cropped to whole blocks), float32."""
    h, w = (values.shape[0] // b) * b, (values.shape[1] // b) * b
    values = np.asarray(values[:h, :w], np.float32)
    if b == 1:
        return values
    return cv2.resize(values, (w // b, h // b), interpolation=cv2.INTER_AREA)


def _boundary_sides(mask: np.ndarray, b: int, side_px: int) -> float:
    """Length of the label boundary (4-neighbour changes, full-resolution px) in frame sides."""
    changes = np.count_nonzero(mask[1:] != mask[:-1]) + np.count_nonzero(
        mask[:, 1:] != mask[:, :-1]
    )
    return float(changes * b / side_px)


def _contrast_ratios(image, b, shadow_ring, lit_ring) -> list[list[float]]:
    """Per band-pass scale ``s`` (``G_s - G_2s``, Gaussian blurs), the dark over the lit
    ring's local contrast at `_QUANTILES` of the local band-pass energy (``b x b`` blocks)."""
    ratios = []
    scales = sorted({*_SCALES_PX, *(2 * s for s in _SCALES_PX)})
    blurred = {s: cv2.GaussianBlur(image, (0, 0), s) for s in scales}
    for scale in _SCALES_PX:
        band = blurred[scale] - blurred[2 * scale]
        energy = _bin(band * band, b)
        dark = np.percentile(energy[shadow_ring], _QUANTILES)
        lit = np.percentile(energy[lit_ring], _QUANTILES)
        ratios.append([float(np.sqrt(d / max(l_, 1e-12))) for d, l_ in zip(dark, lit, strict=True)])
    return ratios


def detect_shadow(
    image: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
    smoothness: float = 16.0,
    min_region_fraction: float = 0.01,
    coarse_px: int = 256,
    thick_px: float = 12.0,
    ring_px: tuple[float, float] = (24.0, 80.0),
    smoothing_px: float = 8.0,
    texture_px: tuple[float, ...] = (16.0, 24.0, 32.0),
) -> ShadowDetection:
    """Tell a cast shadow from a bimodal texture (see the module docstring for the tests).

    Parameters
    ----------
    image : (H, W) array
        DN.
    valid, saturated : (H, W) bool arrays, optional
        Pixels usable as evidence; clipped pixels (counted as lit).
    smoothness : float
        `label_shadow`'s prior strength on the binned frame.
    min_region_fraction : float
        Regions smaller than this share of the frame are texture, not shadow.
    coarse_px : int
        The frame is binned to about this many pixels across.
    thick_px : float
        Depth (full-resolution px) that a cast shadow's interior mostly exceeds.
    ring_px : (float, float)
        The rings either side of the boundary whose texture is compared (px from it).
    smoothing_px : float
        Gaussian sigma (full-resolution px) of the second look at a histogram that is not
        bimodal on the binned frame (0: no second look).
    texture_px : tuple of float
        Gaussian sigmas (full-resolution px) of the looks at texture scale, in turn, when the
        first look's modes are the texture's (bimodal grains: no region left once grains are
        absorbed, a boundary too long, thin regions) or there are none; the first that passes
        every test is the verdict, and its sigma is ``evidence["texture_px"]`` (empty: no
        such look).

    Returns
    -------
    ShadowDetection

    Examples
    --------
    >>> from mitk_ops.simulate_shadow import bimodal_scene
    >>> detect_shadow(bimodal_scene(1, (256, 256)).observed).has_shadow
    False
    """
    image = np.asarray(image, np.float32)
    b = max(1, min(image.shape) // coarse_px)
    binned = coarse = _bin(image, b)
    coarse_valid = None if valid is None else _bin(valid, b) >= 1.0
    coarse_saturated = None if saturated is None else _bin(saturated, b) > 0.5
    options = dict(
        image=image, b=b, valid=coarse_valid, saturated=coarse_saturated,
        smoothness=smoothness, min_region_fraction=min_region_fraction, thick_px=thick_px,
        ring_px=ring_px,
    )
    evidence: dict = {}
    fit = fit_histogram_mixture(coarse, coarse_valid)
    if not fit.is_bimodal and smoothing_px > 0:
        # texture as coarse as the binned pixels can hide a weak or small shadow's two modes:
        # the binned frame smoothed a little more is asked again
        coarse = cv2.GaussianBlur(coarse, (0, 0), smoothing_px / b)
        fit = fit_histogram_mixture(coarse, coarse_valid)
        evidence["smoothed_px"] = smoothing_px
    reason, mask, stats = (
        _look(coarse, fit, **options) if fit.is_bimodal else (f"histogram: {fit.reason}", None, {})
    )
    evidence.update(stats)
    if not reason or not reason.startswith(_TEXTURE_REASONS):
        return ShadowDetection(not reason, reason, fit, mask, b, evidence)
    # The two modes (or none) were the texture's: grains or joints as large as the binned
    # pixels. Averaged over more than a grain, a texture's local mean is about constant and a
    # cast shadow's dimming is what remains, so the frame is looked at again smoothed at
    # texture scales, coarsest last; each look passes every test above on its own labelling.
    looks = []
    for sigma in texture_px:
        smoothed = cv2.GaussianBlur(binned, (0, 0), sigma / b)
        look_fit = fit_histogram_mixture(smoothed, coarse_valid)
        if not look_fit.is_bimodal:
            looks.append({"texture_px": sigma, "reason": f"histogram: {look_fit.reason}"})
            continue
        look_reason, look_mask, look_stats = _look(
            smoothed, look_fit, **options, max_contrast_ratio=_MAX_TEXTURE_LOOK_RATIO
        )
        looks.append({"texture_px": sigma, "reason": look_reason, **look_stats})
        if not look_reason:
            first = {"reason": reason, **{k: evidence.pop(k) for k in stats}}
            evidence.update(first_look=first, texture_looks=looks, **look_stats)
            evidence["texture_px"] = sigma
            return ShadowDetection(True, "", look_fit, look_mask, b, evidence)
    evidence["texture_looks"] = looks
    return ShadowDetection(False, reason, fit, mask, b, evidence)


def _look(coarse, fit, *, image, b, valid, saturated, smoothness, min_region_fraction,
          thick_px, ring_px, max_contrast_ratio=_MAX_CONTRAST_RATIO):
    """The tests of the module docstring on one binned (and maybe smoothed) frame whose
    histogram is bimodal: (reason or "", the labelling or None, the measured statistics)."""
    evidence: dict = {}
    mask = label_shadow(coarse, fit, smoothness, valid=valid, saturated=saturated, binning=1)
    min_area = int(min_region_fraction * mask.size)
    mask = absorb_small_regions(mask, min_area)
    fraction = float(mask.mean())
    evidence["dark_fraction"] = round(fraction, 4)
    if fraction * mask.size < min_area or (1 - fraction) * mask.size < min_area:
        side = "lit" if fraction > 0.5 else "dark"
        return (
            f"no {side} region of at least {min_region_fraction:.0%} of the frame "
            "once grain-sized regions are absorbed",
            mask,
            evidence,
        )

    sides = _boundary_sides(mask, b, max(image.shape))
    depth_in = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5) * b
    depth_out = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5) * b
    thick = min(
        float((depth_in[mask] >= thick_px).mean()), float((depth_out[~mask] >= thick_px).mean())
    )
    evidence.update(boundary_frame_sides=round(sides, 2), thick_share=round(thick, 3))
    if sides > _MAX_BOUNDARY_SIDES:
        return (
            f"texture, not a cast shadow: the dark regions' boundary is {sides:.1f} "
            f"frame sides long (a cast shadow's is at most {_MAX_BOUNDARY_SIDES:g})",
            mask,
            evidence,
        )
    if thick < _MIN_THICK_SHARE:
        return (
            f"texture, not a cast shadow: only {thick:.0%} of the dark or lit area "
            f"is more than {thick_px:g} px from the boundary (thin joints, grains, "
            "veins)",
            mask,
            evidence,
        )

    usable = np.ones(mask.shape, bool) if valid is None else valid
    shadow_ring = usable & mask & (depth_in >= ring_px[0]) & (depth_in <= ring_px[1])
    lit_ring = usable & ~mask & (depth_out >= ring_px[0]) & (depth_out <= ring_px[1])
    if min(shadow_ring.sum(), lit_ring.sum()) < 50:
        return (
            "too little texture beside the boundary to tell a shadow from a texture",
            mask,
            evidence,
        )
    ratios = _contrast_ratios(image, b, shadow_ring, lit_ring)
    median_ratio = max(r[1] for r in ratios)
    spread = max(max(r) / max(min(r), 1e-12) for r in ratios)
    evidence.update(
        contrast_ratios=[[round(x, 3) for x in r] for r in ratios],
        contrast_ratio=round(median_ratio, 3),
        ratio_spread=round(spread, 3),
    )
    if median_ratio >= max_contrast_ratio:
        return (
            f"a darker material, not a shadow: the dark side has {median_ratio:.2f}x "
            f"the lit side's texture contrast (a shadow dims it below {max_contrast_ratio:g}x)",
            mask,
            evidence,
        )
    if spread > _MAX_RATIO_SPREAD:
        return (
            f"a different texture, not a shadow: the dark side's contrast ratio "
            f"varies {spread:.2f}x between quiet and busy texture (a shadow dims "
            "all of it alike)",
            mask,
            evidence,
        )
    return "", mask, evidence

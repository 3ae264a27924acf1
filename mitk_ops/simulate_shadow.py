"""Simulated cast shadows with soft edges, for tests, benchmarks and the stack simulator.

The shadow model (the one `mitk_ops.shadow` inverts) is a two-source illumination: a lit
pixel of radiance ``L`` receives direct sunlight plus diffuse skylight; in the shadow the
direct part is blocked and only the diffuse part, a fraction ``gain`` of the total, remains.
Light scattered into the shadow by the occluder and the optics adds a constant ``offset``.
With the matte ``m`` (0 = lit .. 1 = full shadow; fractional in the penumbra, where part of
the sun's disc is hidden)::

    shadowed = L * (1 - m * (1 - gain)) + m * offset

Its exact inverse is `mitk_ops.shadow.apply_correction` with ``gain = 1 / gain`` and
``offset = -offset / gain`` (the correction's convention, ``lit = gain * observed + offset``).

The penumbra of a cast shadow is the occluder's edge blurred by the sun's angular size times
the occluder-to-ground distance; we model it as a Gaussian blur of the sharp silhouette's
sub-pixel coverage, and state its width as the 10-90 % rise distance of the edge
(``penumbra_px``). The occluder is arm-like: a bar entering the frame from one side, ending
in a wider box (the instrument turret).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# A Gaussian-blurred step rises from 10 % to 90 % over 2 * 1.2816 sigma.
PENUMBRA_10_90_PER_SIGMA = 2.0 * 1.2815516

_SUBPIXEL_BITS = 4  # cv2.fillPoly fixed-point vertices: 1/16 px
_SUPERSAMPLE = 4  # the occluder's silhouette is rendered as area coverage at 1/4 px


def penumbra_sigma(penumbra_px: float) -> float:
    """Gaussian sigma (px) of an edge whose 10-90 % rise distance is `penumbra_px`."""
    return float(penumbra_px) / PENUMBRA_10_90_PER_SIGMA


def _arm_polygons(shape: tuple[int, int], rng: np.random.Generator, width_scale: float):
    """Polygons of an arm-like occluder: a bar entering from one image edge, ending in a
    wider box (the instrument turret), both in image pixel coordinates ``(x, y)``."""
    h, w = shape
    size = float(min(h, w))
    # entry point on a random edge, aimed across the image with some wobble
    side = rng.integers(4)
    t = rng.uniform(0.25, 0.75)
    entry = {
        0: (t * w, -0.1 * h),
        1: (1.1 * w, t * h),
        2: (t * w, 1.1 * h),
        3: (-0.1 * w, t * h),
    }[int(side)]
    centre = np.array([w / 2.0, h / 2.0])
    direction = centre - np.array(entry)
    angle = np.arctan2(direction[1], direction[0]) + rng.uniform(-0.35, 0.35)
    along = np.array([np.cos(angle), np.sin(angle)])
    across = np.array([-along[1], along[0]])
    length = rng.uniform(0.55, 0.75) * size + 0.1 * size
    tip = np.array(entry) + length * along
    half_bar = 0.06 * size * width_scale
    bar = np.array(
        [
            entry + half_bar * across,
            tip + half_bar * across,
            tip - half_bar * across,
            entry - half_bar * across,
        ]
    )
    # turret: a box wider than the bar, slightly rotated, centred on the tip
    turn = rng.uniform(-0.5, 0.5)
    t_along = np.array([np.cos(angle + turn), np.sin(angle + turn)])
    t_across = np.array([-t_along[1], t_along[0]])
    half_len = 0.12 * size * width_scale
    half_wid = 0.10 * size * width_scale
    turret = np.array(
        [
            tip + half_len * t_along + half_wid * t_across,
            tip + half_len * t_along - half_wid * t_across,
            tip - half_len * t_along - half_wid * t_across,
            tip - half_len * t_along + half_wid * t_across,
        ]
    )
    return [bar, turret]


def _raster(shape: tuple[int, int], polygons) -> np.ndarray:
    """Whole-pixel raster of the union of `polygons` (uint8 0/1)."""
    canvas = np.zeros(shape, np.uint8)
    scale = 1 << _SUBPIXEL_BITS
    for polygon in polygons:
        cv2.fillPoly(
            canvas, [np.round(polygon * scale).astype(np.int32)], 1, cv2.LINE_8, _SUBPIXEL_BITS
        )
    return canvas


def _coverage(shape: tuple[int, int], polygons) -> np.ndarray:
    """Fraction of each pixel covered by the union of `polygons` (float32, 0..1).

    Rendered on a grid `_SUPERSAMPLE` times finer and averaged: the silhouette of a real
    occluder is continuous, not a staircase of whole pixels.
    """
    k = _SUPERSAMPLE
    canvas = np.zeros((shape[0] * k, shape[1] * k), np.uint8)
    scale = 1 << _SUBPIXEL_BITS
    for polygon in polygons:
        # pixel centre (x, y) is at fine-grid centre (k x + (k - 1) / 2, ...); cv2 fills the
        # fine pixels whose centres are within about half a fine pixel of the polygon, so the
        # polygon is drawn as it is, at k times the scale
        fine = (polygon * k + (k - 1) / 2.0) * scale
        # one call per polygon: a single fillPoly call would leave their overlap unfilled
        cv2.fillPoly(canvas, [np.round(fine).astype(np.int32)], 1, cv2.LINE_8, _SUBPIXEL_BITS)
    return cv2.resize(canvas.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def cast_shadow_matte(
    shape: tuple[int, int],
    coverage: float = 0.2,
    penumbra_px: float = 8.0,
    seed: int = 0,
    *,
    coverage_tolerance: float = 0.005,
) -> np.ndarray:
    """Matte of an arm-like cast shadow with a soft edge.

    Parameters
    ----------
    shape : (H, W) tuple of int
        Image shape in pixels.
    coverage : float
        Wanted fraction of the image in shadow (matte >= 0.5), in (0, 0.8].
    penumbra_px : float
        10-90 % width of the shadow edge in pixels (0 gives a hard edge).
    seed : int
        Seed of the random occluder pose.
    coverage_tolerance : float
        Accepted absolute error of the achieved coverage.

    Returns
    -------
    matte : (H, W) float32 ndarray
        0 = lit .. 1 = full shadow. ``matte >= 0.5`` is the true shadow mask.
    """
    if not 0.0 < coverage <= 0.8:
        raise ValueError(f"coverage must be in (0, 0.8], got {coverage}")
    shape = (int(shape[0]), int(shape[1]))
    # the pose is drawn once; the arm's thickness is then scaled to reach the coverage
    # (bisection on a whole-pixel raster, then the silhouette rendered with sub-pixel coverage)
    pose_seed = np.random.SeedSequence(seed)
    lo, hi = 0.05, 8.0
    scale = 1.0
    for _ in range(40):
        scale = 0.5 * (lo + hi)
        polygons = _arm_polygons(shape, np.random.default_rng(pose_seed), scale)
        achieved = float(_raster(shape, polygons).mean())
        if abs(achieved - coverage) <= coverage_tolerance:
            break
        if achieved < coverage:
            lo = scale
        else:
            hi = scale
    matte = _coverage(shape, _arm_polygons(shape, np.random.default_rng(pose_seed), scale))
    if penumbra_px > 0:
        sigma = penumbra_sigma(penumbra_px)
        # reflect at the border so the shadow continues beyond the frame as a real one would
        matte = cv2.GaussianBlur(matte, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return np.clip(matte, 0.0, 1.0).astype(np.float32)


def apply_shadow(
    image: np.ndarray, matte: np.ndarray, gain: float = 0.35, offset: float = 0.0
) -> np.ndarray:
    """Cast a shadow on a lit image: ``image * (1 - matte * (1 - gain)) + matte * offset``.

    Parameters
    ----------
    image : (H, W) array
        Lit radiance in DN.
    matte : (H, W) array
        0 = lit .. 1 = full shadow.
    gain : float
        Fraction of the illumination left in full shadow (diffuse skylight), in (0, 1].
    offset : float
        Additive light in full shadow, DN (scattered light; may be negative for a bias).

    Returns
    -------
    shadowed : (H, W) float32 ndarray
        DN, same units as `image`.
    """
    if not 0.0 < gain <= 1.0:
        raise ValueError(f"gain must be in (0, 1], got {gain}")
    image = np.asarray(image, np.float32)
    matte = np.asarray(matte, np.float32)
    if image.shape != matte.shape:
        raise ValueError(f"image {image.shape} and matte {matte.shape} differ in shape")
    return (image * (1.0 - matte * (1.0 - gain)) + matte * offset).astype(np.float32)


def textured_scene(
    shape: tuple[int, int],
    mean_dn: float = 2000.0,
    std_dn: float = 300.0,
    seed: int = 0,
    *,
    scales_px: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
) -> np.ndarray:
    """A lit rock-like texture: equal-contrast octaves of smoothed white noise.

    The defaults reproduce the lit part of the real MI frame 1M581290805 (Opportunity, sol
    5104): about 60-70 DN of contrast in each octave from 1 to 32 px at ~2000 DN, i.e. a
    texture whose power falls as 1/f**2.

    Parameters
    ----------
    shape : (H, W) tuple of int
        Image shape.
    mean_dn, std_dn : float
        Mean and standard deviation of the result, DN.
    seed : int
        Random seed.
    scales_px : tuple of float
        Gaussian scales of the octaves.

    Returns
    -------
    scene : (H, W) float32 ndarray
        DN, at least 1 everywhere.
    """
    rng = np.random.default_rng(seed)
    acc = np.zeros(shape, np.float32)
    for s in scales_px:
        octave = cv2.GaussianBlur(
            rng.standard_normal(shape).astype(np.float32), (0, 0), s, borderType=cv2.BORDER_REFLECT
        )
        acc += octave / (octave.std() + 1e-12)
    acc = (acc - acc.mean()) / (acc.std() + 1e-12)
    return np.maximum(mean_dn + std_dn * acc, 1.0).astype(np.float32)


@dataclass(frozen=True)
class ShadowScene:
    """A simulated cast shadow with its ground truth.

    Attributes
    ----------
    matte : (H, W) float32 ndarray
        True matte, 0 lit .. 1 full shadow.
    lit : (H, W) float32 ndarray
        The scene without the shadow, DN (noise-free).
    observed : (H, W) float32 ndarray
        What the MI records: shadowed, with shot, read and quantisation noise, DN.
    """

    matte: np.ndarray
    lit: np.ndarray
    observed: np.ndarray


def shadowed_scene(
    shape: tuple[int, int] = (512, 512),
    penumbra_px: float = 8.0,
    seed: int = 0,
    *,
    coverage: float = 0.25,
    transmission: float = 0.35,
    offset_dn: float = 40.0,
    texture_dn: float = 300.0,
) -> ShadowScene:
    """An arm's cast shadow on an MI-like textured scene, with the MI's noise.

    The scene of the shadow tests and benchmarks: `cast_shadow_matte` (seed `seed`) over
    `textured_scene` (2000 DN, seed ``seed + 10``), `apply_shadow`, then
    `mitk_ops.simulate.add_sensor_noise` (seed `seed`).
    """
    from mitk_ops.simulate import add_sensor_noise

    matte = cast_shadow_matte(shape, coverage=coverage, penumbra_px=penumbra_px, seed=seed)
    lit = textured_scene(shape, 2000.0, texture_dn, seed=seed + 10)
    shadowed = apply_shadow(lit, matte, transmission, offset_dn)
    observed = add_sensor_noise(shadowed, np.random.default_rng(seed)).astype(np.float32)
    return ShadowScene(matte, lit, observed)


def boundary_bands(matte_true: np.ndarray, penumbra_px: float):
    """``(band, far)`` masks: within `penumbra_px` of the true shadow's edge, and beyond
    ``2 penumbra_px + 8`` px of it."""
    from mitk_ops.shadow import signed_distance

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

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

from mitk_ops.simulate_sensor import add_sensor_noise
from mitk_ops.textures import make_height_field, make_named_texture, smooth_noise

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

    matte = cast_shadow_matte(shape, coverage=coverage, penumbra_px=penumbra_px, seed=seed)
    lit = textured_scene(shape, 2000.0, texture_dn, seed=seed + 10)
    shadowed = apply_shadow(lit, matte, transmission, offset_dn)
    observed = add_sensor_noise(shadowed, np.random.default_rng(seed)).astype(np.float32)
    return ShadowScene(matte, lit, observed)


# --------------------------------------------------------------------------- the scene zoo
#
# Scenes the correction was not designed on: outlines that are not the arm's polygons,
# penumbra profiles that are not a Gaussian of one width, skylight and spatially varying
# transmission, relief shading, and shadow-free scenes of bimodal textures. The albedo comes
# from `mitk_ops.textures` (the simulator's texture zoo).

#: Outline families of `zoo_shadow_scene`.
OUTLINE_KINDS = ("smooth", "polygon", "arm")
#: Penumbra profiles of `penumbra_profile`.
PROFILE_KINDS = ("gaussian", "disk", "linear", "asymmetric")
#: Shadow-free bimodal textures of `bimodal_scene` ("veins" are coarse laminae and woven
#: strands; "dust_on_rock" is bright dust patches on dark rock).
BIMODAL_KINDS = ("grains", "bricks", "tiles", "veins", "woven", "dust_on_rock", "mosaic")

_ZOO_SUPERSAMPLE = 2  # outlines are rasterised and their distance taken at 1/2 px


def _disk_covered(u: np.ndarray) -> np.ndarray:
    """Fraction of a unit disk beyond a chord at signed distance `u` (radii) from its centre
    towards the covered side: 0 at ``u = -1``, 1/2 at 0, 1 at 1."""
    u = np.clip(u, -1.0, 1.0)
    return 1.0 - (np.arccos(u) - u * np.sqrt(1.0 - u * u)) / np.pi


# 10-90 % rise distance of `_disk_covered`, in disk radii (solved once)
_DISK_10_90 = float(
    2 * np.interp(0.9, _disk_covered(np.linspace(-1, 1, 20001)), np.linspace(-1, 1, 20001))
)


def penumbra_profile(t: np.ndarray, kind: str) -> np.ndarray:
    """A shadow edge's matte across the edge, as a function of ``t = d / width``.

    Parameters
    ----------
    t : ndarray
        Signed distance from the occluder's sharp silhouette (positive into the shadow) over
        the penumbra's 10-90 % width.
    kind : str
        One of `PROFILE_KINDS`: "gaussian" (a blurred step), "disk" (the sun's disk
        partly hidden by a straight edge), "linear" (a ramp), "asymmetric" (a step blurred
        0.6x as wide on the lit side as on the shadowed side, 10-90 % width still 1).

    Returns
    -------
    matte : ndarray
        0 lit .. 1 full shadow, float32, same shape as `t`.

    Examples
    --------
    >>> import numpy as np
    >>> m = penumbra_profile(np.array([-0.5, 0.0, 0.5]), "linear")
    >>> [round(float(v), 2) for v in m]
    [0.1, 0.5, 0.9]
    """
    from scipy.special import ndtr

    t = np.asarray(t, np.float64)
    if kind == "gaussian":
        m = ndtr(t * PENUMBRA_10_90_PER_SIGMA)
    elif kind == "disk":
        m = _disk_covered(t * _DISK_10_90)
    elif kind == "linear":
        m = np.clip(0.5 + 0.8 * t, 0.0, 1.0)
    elif kind == "asymmetric":
        # two half-Gaussians, sigmas 0.6 s and 1.4 s... scaled so that the 10-90 % width is 1
        scale = np.where(t < 0, 0.6, 1.4) / (0.6 + 1.4) * 2.0
        m = ndtr(t * PENUMBRA_10_90_PER_SIGMA / scale)
    else:
        raise ValueError(f"unknown penumbra profile {kind!r}; choose one of {PROFILE_KINDS}")
    return m.astype(np.float32)


def _smooth_field(shape, rng, scale_px: float) -> np.ndarray:
    """Smooth random field in 0..1 (correlation length `scale_px`)."""

    field = smooth_noise(shape, scale_px, rng)
    return ((field - field.min()) / (np.ptp(field) + 1e-12)).astype(np.float32)


def _within(mask: np.ndarray, radius: float) -> np.ndarray:
    """Pixels within `radius` of a nonzero pixel of `mask` (a dilation by a disk, uint8)."""
    distance = cv2.distanceTransform((mask == 0).astype(np.uint8), cv2.DIST_L2, 5)
    return (distance <= radius).astype(np.uint8)


def _opening(mask: np.ndarray, radius: float) -> np.ndarray:
    """Morphological opening by a disk of `radius` px: convex corners rounded to it."""
    return _within(1 - _within(1 - mask, radius), radius)


def _closing(mask: np.ndarray, radius: float) -> np.ndarray:
    """Morphological closing by a disk of `radius` px: concave corners rounded to it."""
    return 1 - _opening(1 - mask, radius)


def _smooth_outline(fine_shape, rng, k: int) -> np.ndarray:
    """A random smooth closed curve (radial Fourier series), filled, on the fine grid."""
    h, w = fine_shape
    size = min(h, w)
    centre = rng.uniform(0.2, 0.8, 2) * (w, h)
    radius = rng.uniform(0.18, 0.35) * size
    theta = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    r = np.ones_like(theta)
    for order in range(2, 7):
        r += rng.uniform(0, 0.5 / order) * np.cos(order * theta + rng.uniform(0, 2 * np.pi))
    xy = centre + radius * r[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
    canvas = np.zeros(fine_shape, np.uint8)
    cv2.fillPoly(canvas, [np.round(xy * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    return canvas


def _rounded_polygon(fine_shape, rng, k: int) -> np.ndarray:
    """A random star-shaped polygon, some corners rounded (radius 10-60 px), some sharp."""
    h, w = fine_shape
    size = min(h, w)
    n = int(rng.integers(4, 8))
    centre = rng.uniform(0.25, 0.75, 2) * (w, h)
    theta = np.sort(rng.uniform(0, 2 * np.pi, n))
    radius = rng.uniform(0.2, 0.42, n) * size
    xy = centre + radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
    sharp = np.zeros(fine_shape, np.uint8)
    cv2.fillPoly(sharp, [np.round(xy * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    r_round = int(rng.uniform(10, 60) * k)
    rounded = _closing(_opening(sharp, r_round), r_round)
    # corners chosen to stay sharp keep the sharp outline within 3 rounding radii of them
    keep = np.zeros(fine_shape, np.uint8)
    for x, y in xy[rng.random(n) < 0.5]:
        cv2.circle(keep, (int(x), int(y)), 3 * r_round, 1, -1)
    return np.where(keep > 0, sharp, rounded).astype(np.uint8)


def _arm_silhouette(fine_shape, rng, k: int) -> np.ndarray:
    """An arm: two or three tapered segments with rounded joints from outside the frame,
    ending in a turret (an ellipse or a rounded box)."""
    h, w = fine_shape
    size = min(h, w)
    side = int(rng.integers(4))
    t = rng.uniform(0.2, 0.8)
    point = np.array(
        {0: (t * w, -0.15 * h), 1: (1.15 * w, t * h), 2: (t * w, 1.15 * h), 3: (-0.15 * w, t * h)}[
            side
        ]
    )
    aim = np.array([w, h]) * rng.uniform(0.35, 0.65, 2) - point
    angle = np.arctan2(aim[1], aim[0])
    canvas = np.zeros(fine_shape, np.uint8)
    half = rng.uniform(0.04, 0.08) * size
    for _ in range(int(rng.integers(2, 4))):
        length = rng.uniform(0.25, 0.45) * size
        end = point + length * np.array([np.cos(angle), np.sin(angle)])
        # taper: a chain of short thick lines whose width shrinks along the segment
        for s0, s1 in zip(np.linspace(0, 1, 12)[:-1], np.linspace(0, 1, 12)[1:], strict=True):
            a, b = point + s0 * (end - point), point + s1 * (end - point)
            width = int(2 * half * (1 - 0.25 * s0))
            cv2.line(
                canvas,
                tuple(np.round(a).astype(int)),
                tuple(np.round(b).astype(int)),
                1,
                max(width, 2),
                cv2.LINE_8,
            )
        cv2.circle(canvas, tuple(np.round(end).astype(int)), int(half * 0.8), 1, -1)
        point, half = end, half * 0.85
        angle += rng.uniform(-0.9, 0.9)
    axes = (int(rng.uniform(0.08, 0.16) * size), int(rng.uniform(0.06, 0.12) * size))
    if rng.random() < 0.5:
        cv2.ellipse(
            canvas,
            tuple(np.round(point).astype(int)),
            axes,
            float(np.degrees(angle)),
            0,
            360,
            1,
            -1,
        )
    else:
        box = cv2.boxPoints(
            (
                (float(point[0]), float(point[1])),
                (2.0 * axes[0], 2.0 * axes[1]),
                float(np.degrees(angle)),
            )
        )
        box_mask = np.zeros(fine_shape, np.uint8)
        cv2.fillPoly(box_mask, [np.round(box).astype(np.int32)], 1)
        canvas |= _opening(box_mask, max(1, int(0.2 * min(axes))))
    return canvas


_OUTLINES = {"smooth": _smooth_outline, "polygon": _rounded_polygon, "arm": _arm_silhouette}


def zoo_matte(
    shape: tuple[int, int],
    rng: np.random.Generator,
    *,
    outline: str,
    profile: str,
    width_px: tuple[float, float] = (2.0, 20.0),
) -> np.ndarray:
    """Matte of a cast shadow of a random occluder, its penumbra's width varying along the edge.

    Parameters
    ----------
    shape : (H, W) tuple of int
    rng : numpy.random.Generator
    outline : str
        One of `OUTLINE_KINDS`.
    profile : str
        One of `PROFILE_KINDS` (`penumbra_profile`).
    width_px : (float, float)
        Range of the 10-90 % width: a smooth field over the frame (correlation ~1/4 frame),
        so the width changes along the edge as the occluder's distance would.

    Returns
    -------
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow; ``matte >= 0.5`` is the silhouette.
    """
    if outline not in _OUTLINES:
        raise ValueError(f"unknown outline {outline!r}; choose one of {OUTLINE_KINDS}")
    k = _ZOO_SUPERSAMPLE
    fine_shape = (shape[0] * k, shape[1] * k)
    for _ in range(50):  # a shadow of 8-60 % of the frame
        silhouette = _OUTLINES[outline](fine_shape, rng, k)
        if 0.08 <= float(silhouette.mean()) <= 0.6:
            break
    inside = cv2.distanceTransform(silhouette, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform(1 - silhouette, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # signed distance to the silhouette's edge, positive inside, in coarse pixels
    signed = (np.where(silhouette > 0, inside - 0.5, 0.5 - outside) / k).astype(np.float32)
    width = width_px[0] + (width_px[1] - width_px[0]) * _smooth_field(shape, rng, min(shape) / 4)
    width = cv2.resize(width, (fine_shape[1], fine_shape[0]), interpolation=cv2.INTER_LINEAR)
    fine = penumbra_profile(signed / width, profile)
    return cv2.resize(fine, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def _shading(shape, rng, relief: float) -> np.ndarray:
    """Lambertian shading of a random relief under an oblique sun (mean 1)."""

    height = make_height_field(shape, rng, 0.03, 1.0) / 0.03  # px units, ~33 px of relief
    gy, gx = np.gradient(cv2.GaussianBlur(height, (0, 0), 2.0) * relief)
    azimuth = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(azimuth) * 0.6, np.sin(azimuth) * 0.6, 0.8])
    shade = (-gx * sun[0] - gy * sun[1] + sun[2]) / np.sqrt(gx * gx + gy * gy + 1)
    shade = np.clip(shade, 0.05, None)
    return (shade / shade.mean()).astype(np.float32)


def _albedo(name: str, shape, rng, options=None) -> np.ndarray:

    return make_named_texture(name, shape, rng, texel_mm=0.03, pixel_mm=0.03, options=options)


@dataclass(frozen=True)
class ZooScene:
    """A simulated scene of the zoo with its ground truth.

    Attributes
    ----------
    observed : (H, W) float32 ndarray
        DN, with the MI's noise (12-bit).
    lit : (H, W) float32 ndarray
        The scene without the shadow, DN (noise-free).
    matte : (H, W) float32 ndarray
        True matte (all 0 for shadow-free scenes).
    description : dict
        Outline, profile, texture, photometry (JSON-serialisable).
    """

    observed: np.ndarray
    lit: np.ndarray
    matte: np.ndarray
    description: dict


def zoo_shadow_scene(seed: int, shape: tuple[int, int] = (1024, 1024)) -> ZooScene:
    """A cast shadow of a random occluder on a textured relief, photometry ``a lit + b``.

    Everything derives from `seed`: outline (`OUTLINE_KINDS`, in turn by seed), penumbra
    profile (`PROFILE_KINDS`, in turn) with a 10-90 % width varying along the edge within
    2-20 px (a random sub-range at least 6 px wide), a background (rock, the 1/f^2 rock of
    `textured_scene`, or, one scene in six, bricks or grains) under relief shading, a
    transmission ``a`` of 0.2-0.5 varying by up to +-20 % across the frame, skylight ``b`` of
    0-15 % of the mean lit level, and the MI's shot and read noise. The shadow covers 8-60 %
    of the frame.

    Shadowed pixels are ``lit * (1 - (1 - a) m) + b m``.

    Examples
    --------
    >>> scene = zoo_shadow_scene(3, (128, 128))
    >>> scene.observed.shape, scene.description["outline"] in OUTLINE_KINDS
    ((128, 128), True)
    """

    rng = np.random.default_rng(np.random.SeedSequence([seed, 7001]))
    outline = OUTLINE_KINDS[seed % len(OUTLINE_KINDS)]
    profile = PROFILE_KINDS[(seed // len(OUTLINE_KINDS)) % len(PROFILE_KINDS)]
    w_lo = rng.uniform(2.0, 14.0)
    w_hi = rng.uniform(w_lo + 6.0, 20.0)
    matte = zoo_matte(shape, rng, outline=outline, profile=profile, width_px=(w_lo, w_hi))
    choice = int(rng.integers(6))
    if choice < 3:
        background = "rock"
        albedo = _albedo("rock", shape, rng)
    elif choice < 5:
        background = "rock_1/f^2"
        albedo = textured_scene(shape, 0.5, 0.08, seed=int(rng.integers(1 << 30)))
    else:
        background = str(rng.choice(["bricks", "grains"]))
        albedo = _albedo(background, shape, rng, {"period_px": float(rng.uniform(30, 90))})
    relief = float(rng.uniform(0.0, 1.5))
    illumination = float(rng.uniform(2500, 4000))
    lit = (illumination * albedo * _shading(shape, rng, relief)).astype(np.float32)
    a0 = float(rng.uniform(0.2, 0.5))
    a = a0 * (1.0 + rng.uniform(0.0, 0.2) * (2.0 * _smooth_field(shape, rng, min(shape) / 3) - 1.0))
    b = float(rng.uniform(0.0, 0.15)) * float(lit.mean())
    shadowed = lit * (1.0 - (1.0 - a) * matte) + b * matte
    observed = add_sensor_noise(shadowed, rng).astype(np.float32)
    description = {
        "seed": seed,
        "outline": outline,
        "profile": profile,
        "width_px": [round(w_lo, 2), round(w_hi, 2)],
        "background": background,
        "relief": round(relief, 3),
        "transmission": round(a0, 3),
        "skylight_dn": round(b, 1),
        "shadow_fraction": round(float((matte >= 0.5).mean()), 4),
    }
    return ZooScene(observed, lit, matte.astype(np.float32), description)


def bimodal_scene(seed: int, shape: tuple[int, int] = (1024, 1024)) -> ZooScene:
    """A shadow-free scene whose histogram has two modes (`BIMODAL_KINDS`, in turn by seed).

    Textures from `mitk_ops.textures` with random periods, under relief shading and the
    MI's noise; "dust_on_rock" blends bright dust over dark rock through a smooth random
    mask (blobby patches with soft edges, the case most like a shadow in shape).
    """

    rng = np.random.default_rng(np.random.SeedSequence([seed, 7002]))
    kind = BIMODAL_KINDS[seed % len(BIMODAL_KINDS)]
    period = float(rng.uniform(25, 120))
    if kind == "veins":
        name = str(rng.choice(["laminated", "woven"]))
        albedo = _albedo(name, shape, rng, {"period_px": period})
    elif kind == "dust_on_rock":
        rock = 0.45 * _albedo("rock", shape, rng)
        dust = 0.3 + _albedo("dust", shape, rng)
        patches = smooth_noise(shape, rng.uniform(20, 80), rng)
        weight = ndtr_field(patches - rng.uniform(-0.5, 0.8), rng.uniform(0.05, 0.3))
        albedo = rock + weight * (dust - rock)
    else:
        albedo = _albedo(kind, shape, rng, {"period_px": period})
    relief = float(rng.uniform(0.0, 1.5))
    lit = float(rng.uniform(2500, 4000)) * albedo * _shading(shape, rng, relief)
    lit = lit.astype(np.float32)
    observed = add_sensor_noise(lit, rng).astype(np.float32)
    description = {
        "seed": seed,
        "texture": kind,
        "period_px": round(period, 1),
        "relief": round(relief, 3),
    }
    return ZooScene(observed, lit, np.zeros(shape, np.float32), description)


def ndtr_field(values: np.ndarray, softness: float) -> np.ndarray:
    """Soft threshold of a unit-variance field at 0: ``Phi(values / softness)`` (float32)."""
    from scipy.special import ndtr

    return ndtr(np.asarray(values, np.float64) / softness).astype(np.float32)

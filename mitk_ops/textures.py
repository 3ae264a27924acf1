"""Albedo textures and relief for the simulator: the default rock, a zoo of textures it never
made, and the random height field (`make_height_field`) of every simulated target.

Registration and shadow detection tuned on one texture fail on others: periodic patterns
(many near-equal correlation peaks), bimodal grains (a histogram that looks like a shadow),
featureless dust, scenes whose quadrants differ. Every texture here is an albedo map in
0.05..0.95 (specular spots may exceed 1 so that they clip), sampled on a texel grid of
``texel_mm``; feature sizes are given in MI reference pixels (``pixel_mm`` each on the rock) so
that "a 40 px brick" means the same whatever the texel size.

`TEXTURES` maps each name to its maker; `make_named_texture` is the one entry point.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

TextureMaker = Callable[[tuple[int, int], np.random.Generator, float, float, dict], np.ndarray]


def smooth_noise(
    shape: tuple[int, int], sigma_texels: float, rng: np.random.Generator
) -> np.ndarray:
    """Unit-variance Gaussian-filtered white noise of correlation length `sigma_texels`.

    Wide filters run on a coarser grid and are resized up: the result is the same band-limited
    noise at a fraction of the cost of a 1000-tap kernel.

    Parameters
    ----------
    shape : (int, int)
        Output shape (rows, cols).
    sigma_texels : float
        Gaussian filter standard deviation in texels.
    rng : numpy.random.Generator

    Returns
    -------
    noise : (rows, cols) float32
        Zero mean, unit standard deviation.
    """
    factor = max(1, int(sigma_texels // 3))
    coarse_shape = (shape[0] // factor + 2, shape[1] // factor + 2)
    noise = rng.standard_normal(coarse_shape).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), sigma_texels / factor)
    if factor > 1:
        noise = cv2.resize(
            noise,
            (coarse_shape[1] * factor, coarse_shape[0] * factor),
            interpolation=cv2.INTER_CUBIC,
        )
    noise = noise[: shape[0], : shape[1]]
    return (noise - noise.mean()) / (noise.std() + 1e-12)


def _standardise(field_map: np.ndarray) -> np.ndarray:
    return (field_map - field_map.mean()) / (field_map.std() + 1e-12)


def _rotated_coords(
    shape: tuple[int, int], angle_rad: float, origin: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Texel coordinates rotated by `angle_rad` about the texture centre and shifted."""
    rows, cols = shape
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float32)
    xs -= cols / 2
    ys -= rows / 2
    c, s = np.float32(np.cos(angle_rad)), np.float32(np.sin(angle_rad))
    return c * xs + s * ys + origin[0], -s * xs + c * ys + origin[1]


def _scatter_disks(
    shape: tuple[int, int],
    rng: np.random.Generator,
    n: int,
    radius_range_mm: tuple[float, float],
    texel_mm: float,
    value_range: tuple[float, float],
    signed: bool = False,
) -> np.ndarray:
    """`n` antialiased filled disks at random places (later disks paint over earlier ones)."""
    disks = np.zeros(shape, np.float32)
    centres = rng.integers(0, [shape[1], shape[0]], size=(n, 2))
    radii = rng.uniform(*radius_range_mm, n) / texel_mm
    signs = rng.choice([-1.0, 1.0], n) if signed else np.ones(n)
    values = signs * rng.uniform(*value_range, n)
    for (cx, cy), radius, value in zip(centres, radii, values, strict=True):
        cv2.circle(
            disks, (int(cx), int(cy)), max(1, int(round(radius))), float(value), -1, cv2.LINE_AA
        )
    return disks


def rock_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Rock-like albedo: multi-scale noise from sand grains to mottling, plus scattered grains.

    The simulator's default texture (grains 0.1-0.6 mm, ~1.7 per mm^2).
    """
    albedo = np.zeros(shape, np.float32)
    for scale_mm, amplitude in ((0.03, 0.35), (0.08, 0.5), (0.25, 0.6), (0.8, 0.6), (2.5, 0.4)):
        albedo += amplitude * smooth_noise(shape, max(scale_mm / texel_mm, 0.5), rng)
    n_grains = int(shape[0] * shape[1] * texel_mm**2 / 0.6)
    grains = _scatter_disks(shape, rng, n_grains, (0.05, 0.3), texel_mm, (0.8, 1.6), signed=True)
    albedo += cv2.GaussianBlur(grains, (0, 0), 0.7)
    return np.clip(0.5 + 0.14 * _standardise(albedo), 0.1, 0.95).astype(np.float32)


def _block_pattern(
    shape,
    rng,
    texel_mm,
    pixel_mm,
    *,
    period_px: float,
    aspect: float,
    stagger: bool,
    joint_fraction: float,
) -> np.ndarray:
    """Blocks (bricks or tiles) of height ``period_px`` separated by dark joints.

    The pattern is rotated by a random angle; every block has its own albedo and fine grain, so
    that the lattice is strongly periodic but not perfectly so, as on real laminated rock or
    regularly jointed surfaces.
    """
    period = period_px * pixel_mm / texel_mm
    width = aspect * period
    u, v = _rotated_coords(shape, rng.uniform(0, np.pi), tuple(rng.uniform(0, width, 2)))
    row = np.floor(v / period)
    u_shift = u + (0.5 * width * (row % 2) if stagger else 0.0)
    col = np.floor(u_shift / width)
    fu = u_shift / width - col
    fv = v / period - row
    joint = joint_fraction / 2
    joint_u = joint_fraction * period / width / 2  # joints as wide across as along
    in_joint = (fv < joint) | (fv > 1 - joint) | (fu < joint_u) | (fu > 1 - joint_u)
    # per-block albedo from a hash of the block index: deterministic, no lookup table
    block_id = (row * 7919 + col * 104729).astype(np.int64)
    block_values = rng.uniform(0.55, 0.85, 4096).astype(np.float32)
    albedo = block_values[block_id % 4096]
    albedo = albedo + 0.04 * smooth_noise(shape, max(0.04 / texel_mm, 0.5), rng)
    albedo = np.where(in_joint, 0.18 + 0.03 * smooth_noise(shape, 1.0, rng), albedo)
    return np.clip(cv2.GaussianBlur(albedo, (0, 0), 0.8), 0.05, 0.95).astype(np.float32)


def brick_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Staggered bricks (2:1), light blocks and dark joints; period ``options['period_px']``."""
    return _block_pattern(
        shape,
        rng,
        texel_mm,
        pixel_mm,
        period_px=float(options.get("period_px", 40.0)),
        aspect=2.0,
        stagger=True,
        joint_fraction=0.15,
    )


def tile_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Square tiles on a regular grid; period ``options['period_px']``."""
    return _block_pattern(
        shape,
        rng,
        texel_mm,
        pixel_mm,
        period_px=float(options.get("period_px", 40.0)),
        aspect=1.0,
        stagger=False,
        joint_fraction=0.12,
    )


def laminated_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Fine parallel laminae of nearly constant spacing (a 1-D periodic pattern)."""
    period = float(options.get("period_px", 30.0)) * pixel_mm / texel_mm
    u, v = _rotated_coords(shape, rng.uniform(0, np.pi), (0.0, 0.0))
    # spacing wanders by a few percent: real laminae are not a perfect grating
    wander = 0.3 * period * smooth_noise(shape, 20 * period, rng)
    phase = 2 * np.pi * (v + wander) / period
    layers = np.sin(phase) + 0.35 * np.sin(2 * phase + 1.0)
    fine = 0.25 * smooth_noise(shape, max(0.03 / texel_mm, 0.5), rng)
    return np.clip(0.5 + 0.18 * _standardise(layers + fine), 0.05, 0.95).astype(np.float32)


def woven_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Cross-hatched / woven: two families of bright strands crossing at an angle."""
    period = float(options.get("period_px", 24.0)) * pixel_mm / texel_mm
    angle = rng.uniform(0, np.pi)
    cross = rng.uniform(np.deg2rad(60), np.deg2rad(90))
    u1, _ = _rotated_coords(shape, angle, (0.0, 0.0))
    u2, v1 = _rotated_coords(shape, angle + cross, (0.0, 0.0))
    a = np.cos(2 * np.pi * u1 / period)
    b = np.cos(2 * np.pi * u2 / period)
    # over-under: which strand is on top alternates along the other strand
    over = np.sign(np.sin(np.pi * v1 / period))
    woven = np.maximum(a, b) + 0.3 * over * (a - b)
    fine = 0.2 * smooth_noise(shape, max(0.03 / texel_mm, 0.5), rng)
    return np.clip(0.5 + 0.17 * _standardise(woven + fine), 0.05, 0.95).astype(np.float32)


def grain_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Bimodal, high contrast: light grains packed in a dark matrix (histogram with two modes)."""
    matrix = 0.2 + 0.02 * smooth_noise(shape, max(0.05 / texel_mm, 0.5), rng)
    n_grains = int(shape[0] * shape[1] * texel_mm**2 * 1.2)  # ~1.2 grains per mm^2
    grains = _scatter_disks(shape, rng, n_grains, (0.08, 0.35), texel_mm, (0.65, 0.85))
    albedo = np.where(grains > 0.3, grains, matrix)
    albedo = albedo + 0.02 * smooth_noise(shape, 0.7, rng)
    return np.clip(cv2.GaussianBlur(albedo, (0, 0), 0.8), 0.05, 0.95).astype(np.float32)


def dust_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Low texture: a faint, smooth dust coat with few, sparse small features."""
    albedo = 0.5 + 0.02 * smooth_noise(shape, max(1.5 / texel_mm, 0.5), rng)
    albedo += 0.006 * smooth_noise(shape, max(0.05 / texel_mm, 0.5), rng)
    n_specks = int(shape[0] * shape[1] * texel_mm**2 * 0.02)  # one per 50 mm^2
    specks = _scatter_disks(shape, rng, n_specks, (0.04, 0.12), texel_mm, (0.05, 0.15), signed=True)
    albedo += cv2.GaussianBlur(specks, (0, 0), 0.7)
    return np.clip(albedo, 0.05, 0.95).astype(np.float32)


def mosaic_texture(shape, rng, texel_mm, pixel_mm, options) -> np.ndarray:
    """Four quadrants of four different textures (rock, bricks, grains, laminae)."""
    rows, cols = shape
    quadrants = [
        rock_texture(shape, rng, texel_mm, pixel_mm, options),
        brick_texture(shape, rng, texel_mm, pixel_mm, {"period_px": 50.0}),
        grain_texture(shape, rng, texel_mm, pixel_mm, options),
        laminated_texture(shape, rng, texel_mm, pixel_mm, {"period_px": 30.0}),
    ]
    order = rng.permutation(4)
    out = np.empty(shape, np.float32)
    halves = (
        (slice(0, rows // 2), slice(0, cols // 2)),
        (slice(0, rows // 2), slice(cols // 2, None)),
        (slice(rows // 2, None), slice(0, cols // 2)),
        (slice(rows // 2, None), slice(cols // 2, None)),
    )
    for k, (r, c) in zip(order, halves, strict=True):
        out[r, c] = quadrants[k][r, c]
    return out


def add_specular_spots(
    albedo: np.ndarray, rng: np.random.Generator, texel_mm: float, *, density_per_mm2: float = 0.4
) -> np.ndarray:
    """Glints: small spots bright enough to clip at any exposure (albedo up to ~1.6)."""
    n_spots = int(albedo.size * texel_mm**2 * density_per_mm2)
    spots = _scatter_disks(albedo.shape, rng, n_spots, (0.03, 0.12), texel_mm, (0.8, 1.1))
    return np.maximum(albedo, cv2.GaussianBlur(spots, (0, 0), 0.7) * 1.6).astype(np.float32)


TEXTURES: dict[str, TextureMaker] = {
    "rock": rock_texture,
    "bricks": brick_texture,
    "tiles": tile_texture,
    "laminated": laminated_texture,
    "woven": woven_texture,
    "grains": grain_texture,
    "dust": dust_texture,
    "mosaic": mosaic_texture,
}


def make_named_texture(
    name: str,
    shape: tuple[int, int],
    rng: np.random.Generator,
    *,
    texel_mm: float,
    pixel_mm: float,
    options: dict | None = None,
) -> np.ndarray:
    """Albedo map of texture `name` (one of `TEXTURES`).

    Parameters
    ----------
    name : str
        Texture name.
    shape : (int, int)
        Texture size in texels.
    rng : numpy.random.Generator
    texel_mm : float
        Size of one texel on the rock (mm).
    pixel_mm : float
        Size of one reference image pixel on the rock (mm): periods are given in pixels.
    options : dict, optional
        Texture parameters, e.g. ``{"period_px": 60}`` for the periodic ones.

    Returns
    -------
    albedo : (rows, cols) float32
        In 0.05..0.95.

    Examples
    --------
    >>> import numpy as np
    >>> albedo = make_named_texture("bricks", (64, 64), np.random.default_rng(0),
    ...                             texel_mm=0.012, pixel_mm=0.03, options={"period_px": 8})
    >>> albedo.shape, bool(0.05 <= albedo.min() and albedo.max() <= 0.95)
    ((64, 64), True)
    """
    if name not in TEXTURES:
        raise ValueError(f"unknown texture {name!r}; choose one of {', '.join(TEXTURES)}")
    return TEXTURES[name](shape, rng, texel_mm, pixel_mm, dict(options or {}))


def make_height_field(
    shape: tuple[int, int], rng: np.random.Generator, texel_mm: float, relief_mm: float
) -> np.ndarray:
    """Smooth random relief (mm), minimum 0 and peak-to-valley ``relief_mm``.

    Features are 3-10 mm wide (cobbles, rinds, vugs) so that slopes stay moderate and the
    surface seen by the MI is a single-valued height field without occlusions.

    Examples
    --------
    >>> heights = make_height_field((64, 64), np.random.default_rng(0), texel_mm=0.03,
    ...                             relief_mm=5.0)
    >>> heights.shape, float(heights.min()), float(heights.max())
    ((64, 64), 0.0, 5.0)
    """
    if relief_mm <= 0:
        return np.zeros(shape, np.float32)
    height = np.zeros(shape, np.float32)
    for scale_mm, amplitude in ((6.0, 1.0), (2.5, 0.35)):
        height += amplitude * smooth_noise(shape, scale_mm / texel_mm, rng)
    height -= height.min()
    height *= relief_mm / (height.max() + 1e-12)
    return height.astype(np.float32)

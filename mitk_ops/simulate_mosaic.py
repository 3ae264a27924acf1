"""Simulated mosaics of MI stereo meshes with ground truth: 2 x 2 grids and 10-mesh loops.

Each mesh is what one MI stereo pair gives (`mitk_ops.simulate_stereo`): the surface patch
seen by the pair, about 15 x 31 mm, sampled on a grid, with depth noise along the camera's
rays, and placed in the site frame by the arm's *reported* camera pose. The arm is wrong by
`arm_error_mm` in a random direction and `arm_rotation_error_deg` about a random axis through
the camera centre (and, for a baseline-length error, by a scale about the camera), so the
meshes misfit where they overlap. The truth transform of each mesh maps its coordinates to the
true site frame: what `mitk_ops.mosaic` must recover. The world frame is the stereo
simulator's (cameras at ``Z = 0`` looking along +Z, the rock at ``Z ~ 70 mm``), metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mitk_ops.mesh import grid_triangles, pixels_to_uv
from mitk_ops.mosaic import apply_transform
from mitk_ops.simulate import MICamera, rotation_from_rotvec, sample_field
from mitk_ops.simulate_stereo import MM
from mitk_ops.textures import make_height_field, make_named_texture, smooth_noise

# Ground footprint of one MI stereo mesh (the overlap of a pair with a 15 mm baseline), mm.
MESH_FOOTPRINT_MM = (15.0, 31.0)
LAYOUTS = ("2x2", "loop")
GRAIN_MM = 0.4  # correlation length of the grain-scale relief
ALBEDO_SEED = 7  # the albedo draws from (seed, ALBEDO_SEED): the geometry stays as it was
TEXTURE_SEED = 8  # the texture images' noise draws from (seed, TEXTURE_SEED): colours unchanged
TEXTURE_MARGIN_PX = 8  # texture pixels beyond the mesh footprint on each side


@dataclass
class SimulatedMosaic:
    """MI meshes of one target and their ground truth.

    Attributes
    ----------
    meshes : list of (vertices (N, 3) float64, faces (M, 3) int64)
        Each mesh in its own (arm-reported) coordinates, metres, with depth noise.
    clean_vertices : list of (N, 3) float64
        The same vertices without noise (mesh coordinates), to measure errors.
    true_transforms : list of (4, 4) float64
        Mesh coordinates -> true site frame.
    neighbours : list of (int, int)
        Pairs of meshes whose footprints overlap by at least a tenth of a side.
    height : (H, W) float32
        The relief (mm) the meshes sample; `origin_mm` and `texel_mm` place it.
    colors : list of (N,) float64
        Each mesh's per-vertex albedo (0..1): the rock's albedo (fixed to the surface, on the
        grid of `height`) at the vertex's true surface point, with the image's noise.
    textures : list of (image (H, W) float32, uv (N, 2) float64)
        Each mesh's texture as a stereo product carries it: the image of its (left) camera,
        cropped to the mesh, the rock's albedo seen through the camera's projection at about
        30 µm per pixel with the image's noise, and each vertex's texture coordinates (glTF's:
        ``u`` along the columns, ``v`` up from the bottom row, both 0..1), the projection of
        its true surface point (depth noise along the ray does not move it). Empty when not
        simulated (``textures=False``).
    origin_mm : (float, float)
    texel_mm : float
    base_distance_mm : float
    parameters : dict
    """

    meshes: list
    clean_vertices: list
    true_transforms: list
    neighbours: list
    height: np.ndarray
    origin_mm: tuple
    texel_mm: float
    base_distance_mm: float
    colors: list = field(default_factory=list)
    textures: list = field(default_factory=list)
    parameters: dict = field(default_factory=dict)

    def surface_points(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """True surface points ``(N, 3)`` (m, site frame) above site ``(x, y)`` in metres."""
        return _surface(self.height, self.origin_mm, self.texel_mm, self.base_distance_mm,
                        np.asarray(x_m) / MM, np.asarray(y_m) / MM) * MM


def _surface(height, origin_mm, texel_mm, base_mm, x_mm, y_mm) -> np.ndarray:
    u = ((np.ravel(x_mm) - origin_mm[0]) / texel_mm).astype(np.float32)
    v = ((np.ravel(y_mm) - origin_mm[1]) / texel_mm).astype(np.float32)
    # cv2.remap takes maps below 32767 rows: sample in chunks
    z = np.concatenate([sample_field(height, u[k:k + 30000, None], v[k:k + 30000, None]).ravel()
                        for k in range(0, len(u), 30000)]).astype(np.float64)
    return np.column_stack([np.ravel(x_mm), np.ravel(y_mm), base_mm - z])


def render_texture(
    albedo: np.ndarray, height: np.ndarray, origin_mm: tuple[float, float], texel_mm: float,
    base_mm: float,
    camera_mm: np.ndarray, footprint_lo_mm: np.ndarray, footprint_hi_mm: np.ndarray,
    rng: np.random.Generator, noise: float, iterations: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """The image a camera at `camera_mm` (looking along +Z, the MI's focal length and pixel)
    takes of the rock, cropped to a footprint, and the pinhole projection it was taken with.

    Each pixel's ray is intersected with the height field (fixed-point iteration on the ray's
    depth: the slopes are small against the inverse of the ray angles) and takes the albedo
    there (bilinear on the albedo grid) plus Gaussian noise of standard deviation `noise`.

    Parameters
    ----------
    albedo, height : (H, W) float32
        The rock's albedo and relief (mm) on one grid.
    origin_mm : (float, float)
        Site ``(x, y)`` of the grids' first texel, mm.
    texel_mm : float
        The grids' texel, mm.
    base_mm : float
        Depth (mm) of the relief's zero.
    camera_mm : (3,) float array
        The camera centre (site frame, mm; at ``Z = 0``).
    footprint_lo_mm, footprint_hi_mm : (2,) float arrays
        Corners of the site region the crop must cover, mm.
    rng : numpy.random.Generator
        For the noise.
    noise : float
        Standard deviation of each pixel's noise, albedo units.
    iterations : int
        Fixed-point iterations of the ray-surface intersection.

    Returns
    -------
    image : (H, W) float32
        Albedo, 0..1.
    projection : (3,) float64
        ``(focal_px, x0_px, y0_px)``: a point ``(X, Y, Z)`` (mm, site frame) is at pixel
        ``x = x0 + focal (X - cx) / Z``, ``y = y0 + focal (Y - cy) / Z`` (pixel centres at
        integers), ``(cx, cy)`` the camera's site position.
    """
    camera = MICamera()
    focal = 0.5 * (camera.fx + camera.fy)
    depth = base_mm - float(height.mean())
    # the crop: the footprint's corners at the rock's nearest and farthest depths, plus a
    # margin
    corners = np.array([focal * (corner - camera_mm[:2]) / z_mm
                        for corner in (footprint_lo_mm, footprint_hi_mm)
                        for z_mm in (base_mm - float(height.max()), base_mm)])
    corner_lo, corner_hi = corners.min(axis=0), corners.max(axis=0)
    x0, y0 = -np.floor(corner_lo) + TEXTURE_MARGIN_PX
    cols = int(np.ceil(corner_hi[0] - corner_lo[0])) + 2 * TEXTURE_MARGIN_PX + 1
    rows = int(np.ceil(corner_hi[1] - corner_lo[1])) + 2 * TEXTURE_MARGIN_PX + 1
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float64)
    slope_x, slope_y = (xs - x0) / focal, (ys - y0) / focal  # ray direction per unit depth

    def texels(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The grids' texel coordinates where each pixel's ray is at depth `z`."""
        u = (camera_mm[0] + slope_x * z - origin_mm[0]) / texel_mm
        v = (camera_mm[1] + slope_y * z - origin_mm[1]) / texel_mm
        return u.astype(np.float32), v.astype(np.float32)

    z = np.full(xs.shape, depth)
    for _ in range(iterations):
        z = base_mm - sample_field(height, *texels(z)).astype(np.float64)
    image = sample_field(albedo, *texels(z)).astype(np.float64)
    image = image + noise * rng.standard_normal(image.shape)
    return np.clip(image, 0.0, 1.0).astype(np.float32), np.array([focal, x0, y0])


def layout_centres(layout: str, overlap: float) -> np.ndarray:
    """Footprint centres ``(n, 2)`` (mm) of a mosaic layout whose neighbours overlap by the
    fraction `overlap` of the footprint side.

    ``"2x2"``: a 2 x 2 grid. ``"loop"``: the ten tiles round the border of a 4 x 3 grid, in
    order round the ring, so the last overlaps the first.
    """
    step_x = (1.0 - overlap) * MESH_FOOTPRINT_MM[0]
    step_y = (1.0 - overlap) * MESH_FOOTPRINT_MM[1]
    if layout == "2x2":
        cells = [(0, 0), (1, 0), (0, 1), (1, 1)]
    elif layout == "loop":
        cells = [(0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (3, 2), (2, 2), (1, 2), (0, 2), (0, 1)]
    else:
        raise ValueError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    return np.array([(i * step_x, j * step_y) for i, j in cells], np.float64)


def arm_error_transform(
    rng: np.random.Generator, centre_m: np.ndarray, arm_error_mm: float,
    arm_rotation_error_deg: float, scale_error: float = 0.0,
) -> np.ndarray:
    """4x4 map true site -> arm-reported coordinates of a camera at `centre_m`.

    A rotation of `arm_rotation_error_deg` about a random axis through the camera centre, a
    scale ``1 + scale_error`` about it and a shift of `arm_error_mm` in a random direction.
    """
    axis = rng.normal(size=3)
    rotation = rotation_from_rotvec(np.deg2rad(arm_rotation_error_deg) * axis
                                    / np.linalg.norm(axis))
    direction = rng.normal(size=3)
    shift = arm_error_mm * MM * direction / np.linalg.norm(direction)
    transform = np.eye(4)
    transform[:3, :3] = (1.0 + scale_error) * rotation
    transform[:3, 3] = centre_m - transform[:3, :3] @ centre_m + shift
    return transform


def simulate_mesh_mosaic(
    seed: int = 0,
    layout: str = "2x2",
    overlap: float = 0.25,
    vertices_per_mesh: int = 20_000,
    noise_um: float = 8.0,
    arm_error_mm: float = 1.0,
    arm_rotation_error_deg: float = 2.0,
    scale_error: float = 0.0,
    relief_mm: float | None = None,
    grain_relief_mm: float = 0.0,
    albedo_noise: float = 0.01,
    textures: bool = True,
) -> SimulatedMosaic:
    """Simulate a mosaic of MI stereo meshes of one rock, with the truth.

    Parameters
    ----------
    seed : int
        Everything random derives from it.
    layout : {"2x2", "loop"}
        See `layout_centres`.
    overlap : float
        Overlap of neighbouring footprints, fraction of the side.
    vertices_per_mesh : int
        About this many vertices per mesh (a regular grid over the footprint).
    noise_um : float
        Standard deviation of the depth noise along each camera ray, µm.
    arm_error_mm, arm_rotation_error_deg : float
        Size of each mesh's arm position and attitude error (random direction and axis).
    scale_error : float
        Standard deviation of each mesh's relative scale error (baseline length), e.g. 0.01.
    relief_mm : float, optional
        Peak-to-valley relief of the rock; default drawn in 2..5 mm from the seed.
    grain_relief_mm : float
        Standard deviation of a grain-scale relief (features about 0.4 mm wide: grains,
        pits) added to the cobble-scale relief of `make_height_field`; 0 for a smooth rock.
        The grains are what fixes a narrow overlap along itself.
    albedo_noise : float
        Standard deviation of the per-vertex albedo noise (image noise), albedo units; the
        texture images' per-pixel noise too.
    textures : bool
        Also render each mesh's texture image and vertex UVs (`render_texture`;
        ``SimulatedMosaic.textures``).

    Returns
    -------
    SimulatedMosaic

    Examples
    --------
    >>> sim = simulate_mesh_mosaic(seed=1, vertices_per_mesh=2000)
    >>> len(sim.meshes), sorted(sim.neighbours)[:2]
    (4, [(0, 1), (0, 2)])
    """
    rng = np.random.default_rng(seed)
    if relief_mm is None:
        relief_mm = float(rng.uniform(2.0, 5.0))
    centres = layout_centres(layout, overlap)
    half = 0.5 * np.array(MESH_FOOTPRINT_MM)
    margin_mm = 5.0
    lo = centres.min(axis=0) - half - margin_mm
    hi = centres.max(axis=0) + half + margin_mm
    texel_mm = 0.05
    shape = (int(np.ceil((hi[1] - lo[1]) / texel_mm)), int(np.ceil((hi[0] - lo[0]) / texel_mm)))
    height = make_height_field(shape, rng, texel_mm, relief_mm)
    if grain_relief_mm > 0:
        height = height + grain_relief_mm * smooth_noise(shape, GRAIN_MM / texel_mm, rng)
    base_mm = MICamera().focus_distance_mm + 0.5 * relief_mm
    # the albedo has its own generator so that adding it left every seed's geometry as it was
    albedo_rng = np.random.default_rng([seed, ALBEDO_SEED])
    albedo = make_named_texture("rock", shape, albedo_rng, texel_mm=texel_mm,
                                pixel_mm=texel_mm)
    spacing_mm = float(np.sqrt(MESH_FOOTPRINT_MM[0] * MESH_FOOTPRINT_MM[1] / vertices_per_mesh))
    cols = int(round(MESH_FOOTPRINT_MM[0] / spacing_mm)) + 1
    rows = int(round(MESH_FOOTPRINT_MM[1] / spacing_mm)) + 1

    texture_rng = np.random.default_rng([seed, TEXTURE_SEED])
    meshes, clean, truths, colors, mesh_textures = [], [], [], [], []
    for centre in centres:
        xs = np.linspace(centre[0] - half[0], centre[0] + half[0], cols)
        ys = np.linspace(centre[1] - half[1], centre[1] + half[1], rows)
        gx, gy = np.meshgrid(xs, ys)
        points = _surface(height, tuple(lo), texel_mm, base_mm, gx, gy) * MM
        camera = np.array([centre[0] * MM, centre[1] * MM, 0.0])
        rays = points - camera
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        noisy = points + rays * (noise_um * 1e-6 * rng.standard_normal((len(points), 1)))
        scale = float(rng.normal(0.0, scale_error)) if scale_error > 0 else 0.0
        reported = arm_error_transform(rng, camera, arm_error_mm, arm_rotation_error_deg, scale)
        vertices, faces, _ = grid_triangles(apply_transform(reported, noisy).reshape(rows, cols, 3))
        meshes.append((vertices, faces))
        clean.append(apply_transform(reported, points))
        truths.append(np.linalg.inv(reported))
        u = ((gx.ravel() - lo[0]) / texel_mm).astype(np.float32)
        v = ((gy.ravel() - lo[1]) / texel_mm).astype(np.float32)
        seen = np.concatenate([sample_field(albedo, u[k:k + 30000, None],
                                            v[k:k + 30000, None]).ravel()
                               for k in range(0, len(u), 30000)]).astype(np.float64)
        seen = seen + albedo_noise * albedo_rng.standard_normal(len(seen))
        colors.append(np.clip(seen, 0.0, 1.0))
        if textures:
            camera_mm = np.array([centre[0], centre[1], 0.0])
            image, (focal, x0, y0) = render_texture(
                albedo, height, tuple(lo), texel_mm, base_mm, camera_mm, centre - half,
                centre + half, texture_rng, albedo_noise)
            true_mm = points / MM
            x = x0 + focal * (true_mm[:, 0] - camera_mm[0]) / true_mm[:, 2]
            y = y0 + focal * (true_mm[:, 1] - camera_mm[1]) / true_mm[:, 2]
            uv = pixels_to_uv(np.column_stack([x, y]), image.shape)
            mesh_textures.append((image, uv))
    neighbours = [
        (i, j) for i in range(len(centres)) for j in range(i + 1, len(centres))
        if np.all(np.abs(centres[i] - centres[j]) < (1.0 - 0.1) * np.array(MESH_FOOTPRINT_MM))
    ]
    parameters = dict(seed=seed, layout=layout, overlap=overlap,
                      vertices_per_mesh=vertices_per_mesh, noise_um=noise_um,
                      arm_error_mm=arm_error_mm, arm_rotation_error_deg=arm_rotation_error_deg,
                      scale_error=scale_error, relief_mm=relief_mm,
                      grain_relief_mm=grain_relief_mm, albedo_noise=albedo_noise,
                      textures=textures)
    return SimulatedMosaic(meshes=meshes, clean_vertices=clean, true_transforms=truths,
                           neighbours=neighbours, height=height, origin_mm=tuple(lo),
                           texel_mm=texel_mm, base_distance_mm=base_mm, colors=colors,
                           textures=mesh_textures, parameters=parameters)


def terrain_mesh(
    sim: SimulatedMosaic, spacing_mm: float = 0.5, noise_um: float = 50.0, seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A coarse terrain mesh (Pancam/Navcam-like) of the mosaic's rock in the true site frame.

    Parameters
    ----------
    sim : SimulatedMosaic
    spacing_mm : float
        Vertex spacing (a Navcam pixel at 1.5 m is about 1.2 mm).
    noise_um : float
        Depth noise, µm.
    seed : int

    Returns
    -------
    vertices : (N, 3) float64, m
    faces : (M, 3) int64
    """
    rng = np.random.default_rng(seed)
    lo = np.array(sim.origin_mm) + 2.0
    hi = lo + np.array(sim.height.shape[::-1]) * sim.texel_mm - 4.0
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], spacing_mm), np.arange(lo[1], hi[1], spacing_mm))
    points = sim.surface_points(gx.ravel() * MM, gy.ravel() * MM)
    points[:, 2] += noise_um * 1e-6 * rng.standard_normal(len(points))
    vertices, faces, _ = grid_triangles(points.reshape(gx.shape + (3,)))
    return vertices, faces


def vertex_rms_error(
    transform: np.ndarray, truth: np.ndarray, clean_vertices: np.ndarray,
    gauge: np.ndarray | None = None,
) -> float:
    """RMS distance (m) between a mesh's clean vertices placed by `transform` and by `truth`.

    `gauge` (4x4) maps the true site frame to the estimate's frame (the fixed mesh's own arm
    error, which no registration can know); identity by default.
    """
    gauge = np.eye(4) if gauge is None else gauge
    placed = apply_transform(transform, clean_vertices)
    true = apply_transform(gauge @ truth, clean_vertices)
    return float(np.sqrt(np.mean(np.sum((placed - true) ** 2, axis=1))))

"""A simulated terrain with a known texture, where a real MI camera model looks, and MI images
of it rendered through CAHVOR models: the ground truth for `mitk_ops.drape`.

The terrain is a gently rolling ground with a spherical boulder on it, a height field on
a regular grid in the camera model's frame (Z down as in the MER rover frame, "up" is toward
the camera), centred where the MI's axis meets the ground at `standoff_mm`. Its albedo is a
function of the ground position (x, y), so the true DN of any point is known. The MI images
are the real model plus copies moved by the arm (`mitk_ops.stereo.moved_model`): different
standoffs (ground resolutions), one tilted so the boulder hides part of the ground from it.
Each image is rendered by casting every pixel's ray (the model's own backprojection, lens
distortion included) onto the terrain mesh. The boulder is also known analytically, so which
vertices each camera cannot see is known without the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.camera import CAHV
from mitk_ops.drape import sample_bilinear, terrain_scene
from mitk_ops.mesh import grid_triangles
from mitk_ops.mi import MI_MAX_DN
from mitk_ops.simulate import rotation_from_rotvec
from mitk_ops.simulate_sensor import add_sensor_noise
from mitk_ops.simulate_stereo import MM
from mitk_ops.stereo import moved_model
from mitk_ops.textures import make_named_texture, smooth_noise

# (shift along the model's horizontal, vertical image axes in mm, extra standoff in mm,
# tilt in degrees about the horizontal axis) of the simulated arm positions
ARM_POSITIONS = ((0.0, 0.0, 0.0, 0.0), (14.0, 4.0, 12.0, 0.0), (-6.0, 14.0, 30.0, 0.0),
                 (4.0, -16.0, 6.0, 28.0))


@dataclass
class SimulatedDrape:
    """A terrain mesh, its true texture and MI images of it.

    Attributes
    ----------
    vertices : (N, 3) float64
        m, the camera models' frame.
    faces : (M, 3) int64
    true_dn : (N,) float32
        The DN an ideal image would record at each vertex.
    images : list of (H, W) uint16
    cameras : list of CAHVOR
    boulder_centre : (3,) float64
        m; the sphere's centre (a radius above the ground).
    boulder_radius_m : float
    up : (3,) float64
        Unit vector from the ground toward the cameras.
    dn_range : float
        Max - min of `true_dn`.
    parameters : dict
    """

    vertices: np.ndarray
    faces: np.ndarray
    true_dn: np.ndarray
    images: list
    cameras: list
    boulder_centre: np.ndarray
    boulder_radius_m: float
    up: np.ndarray
    dn_range: float
    parameters: dict = field(default_factory=dict)

    def occluded_by_boulder(self, camera: CAHV, margin_m: float) -> np.ndarray:
        """Vertices whose line of sight to `camera` passes through the boulder deeper than
        `margin_m` (analytic; for vertices horizontally clear of its foot by 2 margins)."""
        direction = camera.C - self.vertices
        length = np.linalg.norm(direction, axis=1)
        direction /= length[:, None]
        to_centre = self.boulder_centre - self.vertices
        along = np.einsum("ij,ij->i", to_centre, direction)
        closest = np.linalg.norm(to_centre - along[:, None] * direction, axis=1)
        # off the boulder's foot by 2 margins: there the mesh's cliff (a grid) and the sphere
        # part by up to a vertex spacing
        flat = to_centre - np.outer(to_centre @ self.up, self.up)
        outside = np.linalg.norm(flat, axis=1) > self.boulder_radius_m + 2 * margin_m
        return outside & (along > 0) & (closest < self.boulder_radius_m - margin_m)

    def clear_of_boulder(self, camera: CAHV, margin_m: float) -> np.ndarray:
        """Vertices whose line of sight to `camera` misses the boulder by more than
        `margin_m`, and that are off it."""
        direction = camera.C - self.vertices
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        to_centre = self.boulder_centre - self.vertices
        along = np.einsum("ij,ij->i", to_centre, direction)
        closest = np.linalg.norm(to_centre - along[:, None] * direction, axis=1)
        # off the boulder's cliff too: horizontally clear of its foot by 2 margins
        flat = to_centre - np.outer(to_centre @ self.up, self.up)
        outside = np.linalg.norm(flat, axis=1) > self.boulder_radius_m + 2 * margin_m
        return outside & ((along <= 0) | (closest > self.boulder_radius_m + margin_m))


def _ground_frame(camera: CAHV, standoff_m: float):
    """Origin on the ground below the camera and orthonormal (east, north, up) axes."""
    up = -camera.A / np.linalg.norm(camera.A)
    east = np.cross(camera.V, camera.A)
    east -= up * (east @ up)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    return camera.C + camera.A * standoff_m, east, north, up


def arm_cameras(camera: CAHV, standoff_mm: float) -> list[CAHV]:
    """The real model and copies moved as in `ARM_POSITIONS` (same intrinsics, distortion)."""
    rotation, _ = camera.opencv_extrinsics()
    out = []
    for dx, dy, dz, tilt in ARM_POSITIONS:
        turn = rotation_from_rotvec(np.deg2rad(tilt) * rotation[0])  # about image x
        new_rotation = rotation @ turn.T
        axis = new_rotation[2]
        # keep looking at the ground point below the moved camera's footprint centre
        target = (camera.C + camera.A * standoff_mm * MM + rotation[0] * dx * MM
                  + rotation[1] * dy * MM)
        centre = target - axis * (standoff_mm + dz) * MM
        out.append(moved_model(camera, new_rotation, centre))
    return out


def render(vertices: np.ndarray, faces: np.ndarray, albedo_at, camera: CAHV, shape,
           rng: np.random.Generator, illumination_dn: float, offset_dn: float,
           noise: bool) -> np.ndarray:
    """An image of the terrain through `camera`: each pixel's ray cast on the mesh."""
    scene = terrain_scene(vertices, faces, [camera])
    rows, cols = shape
    ys, xs = np.mgrid[0:rows, 0:cols]
    origins, rays = camera.backproject(np.column_stack([xs.ravel(), ys.ravel()]))
    hit, _ = scene.cast(origins, rays)
    points = origins + rays * np.where(np.isfinite(hit), hit, 0.0)[:, None]
    dn = offset_dn + illumination_dn * albedo_at(points)
    dn = np.where(np.isfinite(hit), dn, offset_dn).reshape(shape).astype(np.float32)
    if noise:
        return add_sensor_noise(dn, rng)
    return np.clip(np.rint(dn), 0, MI_MAX_DN).astype(np.uint16)


def simulate_drape(
    camera: CAHV,
    seed: int = 0,
    standoff_mm: float = 70.0,
    size_mm: float = 80.0,
    spacing_mm: float = 0.5,
    boulder_radius_mm: float = 5.0,
    image_shape: tuple[int, int] = (1024, 1024),
    illumination_dn: float = 3400.0,
    offset_dn: float = 120.0,
    noise: bool = True,
) -> SimulatedDrape:
    """Simulate a terrain patch where `camera` looks and four MI images of it.

    Parameters
    ----------
    camera : CAHV family
        A real MI model (from a label); its frame is the terrain's.
    seed : int
    standoff_mm : float
        Distance along the camera axis to the ground.
    size_mm : float
        Side of the square terrain patch.
    spacing_mm : float
        Terrain vertex spacing. The real Pancam and Navcam models of tests/data/mer/ are
        1.56 and 1.50 m from this MI target: 0.43 and 1.22 mm per pixel (their frames in
        those files point elsewhere, so only the MI model is used to place the terrain).
    boulder_radius_mm : float
        Radius of the boulder, placed in the tilted camera's view.
    image_shape : (int, int)
        Rows, columns of the rendered images (the model's pixel grid).
    illumination_dn, offset_dn : float
        DN = offset + illumination * albedo.
    noise : bool
        Shot and read noise and 12-bit quantisation.

    Returns
    -------
    SimulatedDrape
    """
    rng = np.random.default_rng(seed)
    origin, east, north, up = _ground_frame(camera, standoff_mm * MM)
    cameras = arm_cameras(camera, standoff_mm)
    n = int(round(size_mm / spacing_mm)) + 1
    grid_mm = np.linspace(-size_mm / 2, size_mm / 2, n)
    ge, gn = np.meshgrid(grid_mm, grid_mm)
    texel_mm = 0.04
    tex_n = int(np.ceil(size_mm / texel_mm)) + 8
    albedo = make_named_texture("rock", (tex_n, tex_n), rng, texel_mm=texel_mm, pixel_mm=0.03)
    # band-limit the texture to the coarsest view's pixel so that a pixel's mean is the
    # texture's value at its centre
    albedo = cv2.GaussianBlur(albedo, (0, 0), 0.12 / texel_mm)
    ground = 0.8 * smooth_noise((n, n), 12.0 / spacing_mm, rng)  # mm, gentle
    # the boulder sits in the tilted camera's view, between it and the ground it looks at
    tilted = cameras[-1]
    foot = tilted.C + tilted.A * ((origin - tilted.C) @ up / (tilted.A @ up))
    boulder_en = np.array([(foot - origin) @ east, (foot - origin) @ north]) / MM
    radius = boulder_radius_mm
    d2 = (ge - boulder_en[0]) ** 2 + (gn - boulder_en[1]) ** 2
    nearest = np.unravel_index(np.argmin(d2), d2.shape)
    # a boulder resting on the ground: a sphere touching it there (the height field keeps its
    # upper half, standing on a cliff down to the ground)
    base = float(ground[nearest]) + radius
    cap = np.where(d2 < radius ** 2, base + np.sqrt(np.clip(radius ** 2 - d2, 0.0, None)),
                   -np.inf)
    height = np.maximum(ground, cap)
    points = (origin + ge[..., None] * MM * east + gn[..., None] * MM * north
              + height[..., None] * MM * up)
    vertices, faces, _ = grid_triangles(points)
    half = size_mm / 2

    def albedo_at(p: np.ndarray) -> np.ndarray:
        rel = p - origin
        u = (rel @ east / MM + half) / texel_mm + 4
        v = (rel @ north / MM + half) / texel_mm + 4
        return sample_bilinear(albedo, np.column_stack([u, v]))

    images = [render(vertices, faces, albedo_at, cam, image_shape, rng, illumination_dn,
                     offset_dn, noise) for cam in cameras]
    true_dn = (offset_dn + illumination_dn * albedo_at(vertices)).astype(np.float32)
    centre = (origin + boulder_en[0] * MM * east + boulder_en[1] * MM * north
              + base * MM * up)
    parameters = dict(seed=seed, standoff_mm=standoff_mm, size_mm=size_mm,
                      spacing_mm=spacing_mm, boulder_radius_mm=boulder_radius_mm,
                      noise=noise)
    return SimulatedDrape(vertices=vertices, faces=faces, true_dn=true_dn, images=images,
                          cameras=cameras, boulder_centre=centre,
                          boulder_radius_m=radius * MM, up=up,
                          dn_range=float(true_dn.max() - true_dn.min()), parameters=parameters)

"""Simulated MI stereo pairs with ground truth: the arm moves the MI sideways, no toe-in.

Reuses the focus-stack simulator's scene (`mitk_ops.simulate`: texture, relief, ray casting,
defocus, sensor noise) and camera. The world frame (the "site" frame of the camera models) has
the left camera at the origin looking along +Z, X to the right, Y down, so the base plane is
``Z = base_distance`` and the surface ``Z = base_distance - height(X, Y)``; camera models are
in metres as on MER labels. The arm reports the right camera's position with an error of
`arm_error_mm` in a random direction (and optionally its attitude with `arm_rotation_error_deg`):
the images are rendered from the true cameras, `right_model_arm` is what a label would say.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.camera import CAHV
from mitk_ops.simulate import (
    MI_MAX_DN,
    MICamera,
    Scene,
    apply_defocus,
    cast_rays,
    rotation_from_rotvec,
    sample_field,
    texel_coords,
)
from mitk_ops.simulate_sensor import add_sensor_noise
from mitk_ops.textures import make_height_field, make_named_texture

MM = 1e-3  # metres per millimetre


@dataclass
class SimulatedStereoPair:
    """An MI stereo pair and its ground truth.

    Attributes
    ----------
    left, right : (H, W) uint16
        12-bit DN images.
    left_model, right_model : CAHV
        The true camera models (world frame, metres).
    right_model_arm : CAHV
        The right camera as the arm reports it (position off by `arm_error_mm`).
    xyz : (H, W, 3) float32
        True surface point seen by each LEFT pixel, metres, world frame.
    overlap : (H, W) bool
        Left pixels whose surface point the right camera also sees.
    height_mm : (H, W) float32
        True height above the base plane of each left pixel's point, mm.
    base_distance_mm : float
        Distance of the base plane from the cameras along +Z.
    parameters : dict
        The arguments the pair was made with.
    """

    left: np.ndarray
    right: np.ndarray
    left_model: CAHV
    right_model: CAHV
    right_model_arm: CAHV
    xyz: np.ndarray
    overlap: np.ndarray
    height_mm: np.ndarray
    base_distance_mm: float
    parameters: dict = field(default_factory=dict)


def _model(camera: MICamera, rotation: np.ndarray, centre_mm: np.ndarray) -> CAHV:
    """CAHV model (metres) of a simulator camera with world-to-camera `rotation`."""
    return CAHV.from_pinhole(
        np.asarray(centre_mm) * MM, rotation, camera.fx, camera.fy, camera.cx, camera.cy
    )


def _render(scene: Scene, camera: MICamera, rotation: np.ndarray, centre_mm: np.ndarray,
            rng: np.random.Generator, illumination_dn: float, offset_dn: float, noise: bool,
            defocus: bool = True):
    """Image of the scene from one camera, and the world points its pixels see (mm)."""
    x_mm, y_mm, depth = cast_rays(scene, camera, rotation, centre_mm)
    u, v = texel_coords(scene, x_mm, y_mm)
    radiance = illumination_dn * sample_field(scene.albedo, u, v)
    dn = (apply_defocus(radiance, camera.blur_sigma_px(depth)) if defocus else radiance)
    dn = dn + offset_dn
    image = add_sensor_noise(dn, rng) if noise else np.clip(dn, 0, MI_MAX_DN).astype(np.float32)
    z_mm = scene.base_distance_mm - sample_field(scene.height, u, v).astype(np.float64)
    return image, np.stack([x_mm, y_mm, z_mm], axis=-1)


def _make_scene(camera: MICamera, rng: np.random.Generator, relief_mm: float,
                baseline_mm: float, binning: int, extra_mm: tuple[float, float] = (0.0, 0.0),
                ) -> Scene:
    """A rock (texture and relief) wide enough for both cameras (and cameras up to
    `extra_mm` (x, y) further on), base plane half the relief beyond the focus distance."""
    base_distance_mm = camera.focus_distance_mm + 0.5 * relief_mm
    texel_mm = 0.012 * binning
    half_field_mm = 0.5 * base_distance_mm * (max(camera.shape) / camera.fx)
    margin_mm = 3.0
    x0, x1 = -half_field_mm - margin_mm, baseline_mm + extra_mm[0] + half_field_mm + margin_mm
    y0, y1 = -half_field_mm - margin_mm, extra_mm[1] + half_field_mm + margin_mm
    shape = (int(np.ceil((y1 - y0) / texel_mm)), int(np.ceil((x1 - x0) / texel_mm)))
    scene = Scene(
        albedo=make_named_texture("rock", shape, rng, texel_mm=texel_mm, pixel_mm=texel_mm),
        height=make_height_field(shape, rng, texel_mm, relief_mm),
        origin_mm=(x0, y0),
        texel_mm=texel_mm,
        base_distance_mm=base_distance_mm,
    )
    # the in-focus PSF on the rock, as in simulate_stack (band-limited like real images)
    footprint_mm = base_distance_mm / camera.fx
    scene.albedo = cv2.GaussianBlur(scene.albedo, (0, 0), 0.6 * footprint_mm / texel_mm)
    return scene


def simulate_stereo_pair(
    seed: int = 0,
    relief_mm: float | None = None,
    baseline_mm: float = 15.0,
    arm_error_mm: float = 1.0,
    arm_rotation_error_deg: float = 0.0,
    binning: int = 1,
    illumination_dn: float = 3400.0,
    offset_dn: float = 120.0,
    noise: bool = True,
) -> SimulatedStereoPair:
    """Simulate an MI stereo pair of a textured rock and return it with its ground truth.

    Parameters
    ----------
    seed : int
        Everything random derives from it: same seed, same pair.
    relief_mm : float, optional
        Peak-to-valley relief; default drawn uniformly in 2..5 mm from the seed.
    baseline_mm : float
        Sideways arm move from the left to the right image (along +X).
    arm_error_mm : float
        Length of the error of the right camera's reported position, random direction.
    arm_rotation_error_deg : float
        Size of the error of its reported attitude, random axis.
    binning : int
        1 = full 1024 x 1024 MI frame.
    illumination_dn, offset_dn : float
        Radiance of albedo 1 and the electronic offset, DN.
    noise : bool
        False gives noise-free float images.

    Returns
    -------
    SimulatedStereoPair

    Examples
    --------
    >>> pair = simulate_stereo_pair(seed=1, binning=4)
    >>> pair.left.shape, round(float(np.linalg.norm(pair.right_model.C - pair.left_model.C)), 3)
    ((256, 256), 0.015)
    """
    return _pair_and_scene(seed, relief_mm, baseline_mm, arm_error_mm, arm_rotation_error_deg,
                           binning, illumination_dn, offset_dn, noise)[0]


def _pair_and_scene(seed, relief_mm, baseline_mm, arm_error_mm, arm_rotation_error_deg,
                    binning, illumination_dn, offset_dn, noise):
    """`simulate_stereo_pair`, and the scene it rendered."""
    rng = np.random.default_rng(seed)
    if relief_mm is None:
        relief_mm = float(rng.uniform(2.0, 5.0))
    camera = MICamera().binned(binning)
    scene = _make_scene(camera, rng, relief_mm, baseline_mm, binning)
    base_distance_mm = scene.base_distance_mm

    identity = np.eye(3)
    left_centre = np.zeros(3)
    right_centre = np.array([baseline_mm, 0.0, 0.0])
    left, left_points = _render(scene, camera, identity, left_centre, rng, illumination_dn,
                                offset_dn, noise)
    right, _ = _render(scene, camera, identity, right_centre, rng, illumination_dn, offset_dn,
                       noise)
    left_model = _model(camera, identity, left_centre)
    right_model = _model(camera, identity, right_centre)
    direction = rng.normal(size=3)
    arm_centre = right_centre + arm_error_mm * direction / np.linalg.norm(direction)
    axis = rng.normal(size=3)
    arm_rotation = rotation_from_rotvec(
        np.deg2rad(arm_rotation_error_deg) * axis / np.linalg.norm(axis)
    )
    right_model_arm = _model(camera, arm_rotation, arm_centre)

    xyz_m = left_points * MM
    seen = right_model.project(xyz_m.reshape(-1, 3)).reshape(camera.shape + (2,))
    rows, cols = camera.shape
    overlap = (
        (seen[..., 0] >= 0) & (seen[..., 0] <= cols - 1)
        & (seen[..., 1] >= 0) & (seen[..., 1] <= rows - 1)
    )
    parameters = dict(seed=seed, relief_mm=relief_mm, baseline_mm=baseline_mm,
                      arm_error_mm=arm_error_mm, arm_rotation_error_deg=arm_rotation_error_deg,
                      binning=binning, noise=noise)
    pair = SimulatedStereoPair(
        left=left,
        right=right,
        left_model=left_model,
        right_model=right_model,
        right_model_arm=right_model_arm,
        xyz=xyz_m.astype(np.float32),
        overlap=overlap,
        height_mm=(base_distance_mm - left_points[..., 2]).astype(np.float32),
        base_distance_mm=base_distance_mm,
        parameters=parameters,
    )
    return pair, scene


@dataclass
class SimulatedStereoStack:
    """A focus stack at the left station of an MI stereo pair, with ground truth.

    Attributes
    ----------
    pair : SimulatedStereoPair
        The stereo pair; its left image is member `left_index` of `stack`.
    stack : list of (H, W) uint16
        The left station's focus stack, far to near (member 0 the reference).
    stack_models : list of CAHV
        Their camera models (the camera moved along its axis).
    left_index : int
        The member of `stack` that is the pair's left image.
    all_in_focus : (H, W) float32
        The left image without defocus and noise: the truth of a texture on its grid, DN.
    """

    pair: SimulatedStereoPair
    stack: list
    stack_models: list
    left_index: int
    all_in_focus: np.ndarray


def simulate_stereo_stack(
    seed: int = 0,
    n_images: int = 5,
    relief_mm: float | None = None,
    baseline_mm: float = 15.0,
    binning: int = 2,
    noise: bool = True,
) -> SimulatedStereoStack:
    """A stereo pair whose left image is the middle member of a focus stack.

    The left station's camera steps along its axis over the relief (far to near; the middle
    member is the pair's left image, at the pair's left camera), the right camera is
    `baseline_mm` to the side with a 1 mm arm error as in `simulate_stereo_pair`. With
    several millimetres of relief and the MI's sub-millimetre depth of field, any single
    image is partly out of focus; the stack's merge is not.

    Parameters
    ----------
    seed : int
    n_images : int
        Stack size, odd (so that the middle member is at the pair's left camera).
    relief_mm : float, optional
        Default drawn in 2..5 mm from the seed.
    baseline_mm : float
    binning : int
    noise : bool

    Returns
    -------
    SimulatedStereoStack

    Examples
    --------
    >>> sim = simulate_stereo_stack(seed=3, n_images=3, binning=4)
    >>> len(sim.stack), sim.left_index, sim.all_in_focus.shape
    (3, 1, (256, 256))
    """
    if n_images < 1 or n_images % 2 == 0:
        raise ValueError(f"n_images must be odd, not {n_images}")
    illumination_dn, offset_dn = 3400.0, 120.0
    pair, scene = _pair_and_scene(seed, relief_mm, baseline_mm, 1.0, 0.0, binning,
                                  illumination_dn, offset_dn, noise)
    rng = np.random.default_rng([seed, 1])
    camera = MICamera().binned(binning)
    relief = pair.parameters["relief_mm"]
    middle = n_images // 2
    # camera positions along +Z (toward the rock) from far to near, the middle one at 0
    offsets = np.linspace(-0.5 * relief, 0.5 * relief, n_images) if n_images > 1 else [0.0]
    identity = np.eye(3)
    stack, models = [], []
    for k, dz in enumerate(offsets):
        centre = np.array([0.0, 0.0, float(dz)])
        if k == middle:
            image = pair.left
        else:
            image, _ = _render(scene, camera, identity, centre, rng, illumination_dn,
                               offset_dn, noise)
        stack.append(image)
        models.append(_model(camera, identity, centre))
    sharp, _ = _render(scene, camera, identity, np.zeros(3), rng, illumination_dn, offset_dn,
                       False, defocus=False)
    return SimulatedStereoStack(pair=pair, stack=stack, stack_models=models, left_index=middle,
                                all_in_focus=sharp.astype(np.float32))


@dataclass
class SimulatedStereoMosaic:
    """A 2 x 2 mosaic of MI stereo pairs of one rock, with the truth of every station's pose.

    Attributes
    ----------
    pairs : list of (left, right) pairs of (H, W) uint16
        The images of each station, in station order (row by row).
    true_models : list of (CAHV, CAHV)
        The true left and right cameras (world frame, metres).
    reported_models : list of (CAHV, CAHV)
        What the labels say: each station's arm pose error applied to both cameras.
    arm_transforms : list of (4, 4) float64
        Per station, true world -> arm-reported coordinates: a mesh made from the reported
        models is this transform of the true surface, so ``inv(arm_transforms[k])`` is mesh
        k's true pose (`mitk_ops.simulate_mosaic.vertex_rms_error`).
    mesh_footprint_mm : (float, float)
        Width (x) and height (y) of the surface both cameras of a pair see, at the base plane.
    steps_mm : (float, float)
        Station spacing along x (columns) and y (rows).
    parameters : dict
    """

    pairs: list
    true_models: list
    reported_models: list
    arm_transforms: list
    mesh_footprint_mm: tuple
    steps_mm: tuple
    parameters: dict = field(default_factory=dict)


def simulate_stereo_mosaic(
    seed: int = 0,
    overlap: tuple[float, float] = (0.5, 0.25),
    relief_mm: float | None = None,
    baseline_mm: float = 15.0,
    arm_error_mm: float = 1.0,
    arm_rotation_error_deg: float = 2.0,
    binning: int = 4,
    noise: bool = True,
) -> SimulatedStereoMosaic:
    """Simulate a 2 x 2 mosaic of MI stereo pairs: four stations, each a sideways pair.

    The stations' left cameras lie on a grid (columns along +X, rows along +Y, all looking
    along +Z); each pair's right camera is `baseline_mm` along +X. Each station's arm pose is
    wrong by `arm_error_mm` in a random direction and `arm_rotation_error_deg` about a random
    axis through its left camera (`mitk_ops.simulate_mosaic.arm_error_transform`), the same
    for both cameras of the station (the arm's error over a pair's short move is left out).

    Parameters
    ----------
    seed : int
    overlap : (float, float)
        Overlap of neighbouring pairs' meshes across columns (x) and rows (y), fractions of
        the mesh footprint's side. Across columns the cameras of neighbouring stations
        interleave (a mesh is ~16 mm wide, the baseline 15 mm): below ~0.5 a station's left
        camera comes within 0.1 field of its neighbour's right one once the arm errors are
        added, and the sorter takes the two for a focus station.
    relief_mm : float, optional
        Default drawn in 2..5 mm from the seed.
    baseline_mm : float
    arm_error_mm, arm_rotation_error_deg : float
    binning : int
        4: 256 x 256 images (fast, for flow tests).
    noise : bool

    Returns
    -------
    SimulatedStereoMosaic

    Examples
    --------
    >>> sim = simulate_stereo_mosaic(seed=1, binning=8)
    >>> len(sim.pairs), sim.pairs[0][0].shape
    (4, (128, 128))
    """
    from mitk_ops.simulate_mosaic import arm_error_transform

    rng = np.random.default_rng(seed)
    if relief_mm is None:
        relief_mm = float(rng.uniform(2.0, 5.0))
    camera = MICamera().binned(binning)
    base_distance_mm = camera.focus_distance_mm + 0.5 * relief_mm
    field_mm = base_distance_mm * (max(camera.shape) / camera.fx)
    footprint = (field_mm - baseline_mm, field_mm)
    steps = ((1.0 - overlap[0]) * footprint[0], (1.0 - overlap[1]) * footprint[1])
    scene = _make_scene(camera, rng, relief_mm, baseline_mm, binning, extra_mm=steps)
    identity = np.eye(3)
    pairs, true_models, reported, transforms = [], [], [], []
    for row in range(2):
        for col in range(2):
            left_c = np.array([col * steps[0], row * steps[1], 0.0])
            right_c = left_c + np.array([baseline_mm, 0.0, 0.0])
            images = tuple(_render(scene, camera, identity, c, rng, 3400.0, 120.0, noise)[0]
                           for c in (left_c, right_c))
            models = tuple(_model(camera, identity, c) for c in (left_c, right_c))
            arm = arm_error_transform(rng, left_c * MM, arm_error_mm, arm_rotation_error_deg)
            rotation = arm[:3, :3]
            moved = tuple(CAHV(arm[:3, :3] @ m.C + arm[:3, 3], rotation @ m.A, rotation @ m.H,
                               rotation @ m.V) for m in models)
            pairs.append(images)
            true_models.append(models)
            reported.append(moved)
            transforms.append(arm)
    parameters = dict(seed=seed, overlap=tuple(overlap), relief_mm=relief_mm,
                      baseline_mm=baseline_mm, arm_error_mm=arm_error_mm,
                      arm_rotation_error_deg=arm_rotation_error_deg, binning=binning,
                      noise=noise)
    return SimulatedStereoMosaic(pairs=pairs, true_models=true_models,
                                 reported_models=reported, arm_transforms=transforms,
                                 mesh_footprint_mm=footprint, steps_mm=steps,
                                 parameters=parameters)

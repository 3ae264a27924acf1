"""Physically based simulator of MI focus stacks, with ground truth.

The scene is a textured height field over a base plane; the camera is a pinhole (the real MI
frame's CAHVOR model reduced to its linear part) with a thin lens at f/15 focused at a fixed
distance. The arm steps the camera along the surface normal, far to near, with lateral and
rotational placement error. Each image gets depth-dependent defocus blur, its own exposure
(gain and offset), shot and read noise and 12-bit quantisation, and optionally a cast shadow.

World frame (mm): the reference camera (image 0, the farthest) sits at the origin looking along
+Z, X to the right, Y down, so a reference pixel's ray is ``(x - cx) / fx, (y - cy) / fy, 1``.
The base plane is ``Z = base_distance_mm``; the surface is ``Z = base_distance_mm - height(X, Y)``
with ``height >= 0`` (mm above the base plane, towards the camera).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mitk_ops.mi import (
    MI_CENTER_X_PX,
    MI_CENTER_Y_PX,
    MI_F_NUMBER,
    MI_FOCAL_X_PX,
    MI_FOCAL_Y_PX,
    MI_LENS_FOCAL_MM,
    MI_MAX_DN,
    MI_PIXEL_PITCH_MM,
    MI_SHAPE,
)
from mitk_ops.pyramid import outside_image
from mitk_ops.simulate_sensor import add_sensor_noise
from mitk_ops.textures import (
    TEXTURES,
    add_specular_spots,
    make_height_field,
    make_named_texture,
)


@dataclass(frozen=True)
class MICamera:
    """Pinhole + thin-lens model of the MI.

    Attributes
    ----------
    fx, fy, cx, cy : float
        Intrinsics in pixels (OpenCV convention, pixel centres at integers).
    shape : (int, int)
        Image shape (rows, cols).
    lens_focal_mm, f_number, pixel_pitch_mm : float
        Thin-lens parameters used for the defocus blur.
    """

    fx: float = MI_FOCAL_X_PX
    fy: float = MI_FOCAL_Y_PX
    cx: float = MI_CENTER_X_PX
    cy: float = MI_CENTER_Y_PX
    shape: tuple[int, int] = MI_SHAPE
    lens_focal_mm: float = MI_LENS_FOCAL_MM
    f_number: float = MI_F_NUMBER
    pixel_pitch_mm: float = MI_PIXEL_PITCH_MM

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        """3x3 float64 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def image_distance_mm(self) -> float:
        """Lens-to-sensor distance: the pinhole focal length in mm."""
        return 0.5 * (self.fx + self.fy) * self.pixel_pitch_mm

    @property
    def focus_distance_mm(self) -> float:
        """Object distance in best focus (thin lens: 1/f = 1/z + 1/v)."""
        f, v = self.lens_focal_mm, self.image_distance_mm
        return f * v / (v - f)

    def binned(self, factor: int) -> MICamera:
        """The same optics read out with ``factor`` x ``factor`` binning (smaller, faster images).

        Pixel-centre convention: binned pixel i covers original pixels ``factor*i .. factor*i +
        factor - 1``, so its centre is at ``factor*i + (factor-1)/2``.
        """
        if factor == 1:
            return self
        half = (factor - 1) / 2.0
        return MICamera(
            fx=self.fx / factor,
            fy=self.fy / factor,
            cx=(self.cx - half) / factor,
            cy=(self.cy - half) / factor,
            shape=(self.shape[0] // factor, self.shape[1] // factor),
            lens_focal_mm=self.lens_focal_mm,
            f_number=self.f_number,
            pixel_pitch_mm=self.pixel_pitch_mm * factor,
        )

    def blur_diameter_px(self, depth_mm: np.ndarray) -> np.ndarray:
        """Diameter (this camera's pixels) of the defocus blur circle at axis depth ``depth_mm``.

        Thin lens: a point at depth z focuses at v' = f z / (z - f); on the sensor at v its
        blur circle has diameter ``D |v - v'| / v'`` with aperture ``D = f / N``.

        Returns
        -------
        diameter_px : float64 array of the shape of `depth_mm`
        """
        f = self.lens_focal_mm
        v = self.image_distance_mm
        z = np.asarray(depth_mm, dtype=np.float64)
        v_point = f * z / (z - f)
        diameter_mm = (f / self.f_number) * np.abs(v - v_point) / v_point
        return diameter_mm / self.pixel_pitch_mm

    def blur_sigma_px(self, depth_mm: np.ndarray) -> np.ndarray:
        """Gaussian-equivalent defocus blur (pixels) of points at camera-axis depth ``depth_mm``.

        A uniform disk of radius R (`blur_diameter_px` / 2) has a standard deviation of R / 2
        along each axis.
        """
        return (self.blur_diameter_px(depth_mm) / 4.0).astype(np.float32)

    def in_focus_depths_mm(self, max_blur_diameter_px: float) -> tuple[float, float]:
        """Nearest and farthest axis depths (mm) whose blur circle is at most the given diameter.

        The inverse of `blur_diameter_px`: the blur is ``c = D |v / v' - 1|`` (in mm on the
        sensor), so ``v' = v / (1 +- c / D)`` and ``z = f v' / (v' - f)``. The far side is a
        little deeper than the near side is shallow.

        Parameters
        ----------
        max_blur_diameter_px : float
            Largest blur circle (this camera's pixels) that still counts as in focus.

        Returns
        -------
        near_mm, far_mm : float
        """
        f, v = self.lens_focal_mm, self.image_distance_mm
        ratio = max_blur_diameter_px * self.pixel_pitch_mm / (f / self.f_number)
        if not 0 <= ratio < 1:
            raise ValueError(f"blur diameter {max_blur_diameter_px} px is not a usable limit")
        v_near, v_far = v / (1.0 - ratio), v / (1.0 + ratio)  # near points focus behind v

        def depth(v_point: float) -> float:
            return f * v_point / (v_point - f)

        return depth(v_near), depth(v_far)


@dataclass
class SimulatedStack:
    """A simulated focus stack and its ground truth. All images are in stack order, far to near.

    Attributes
    ----------
    images : list of (H, W) uint16
        The stack in 12-bit DN; ``images[0]`` is the reference (farthest).
    sharp_reference : (H, W) float32
        The all-in-focus scene seen by the reference camera in the reference's photometry
        (DN), noise free: what a perfect merge returns.
    homographies_ref_to_img : list of (3, 3) float64
        Homography of the mean surface plane, reference pixel -> image pixel (docs/design.md).
    correspondence_maps : list of (H, W, 2) float32
        True (x, y) location in image i of each reference pixel's surface point; NaN outside.
    depth_mm : (H, W) float32
        Reference-camera axis depth of the surface point seen by each reference pixel.
    blur_sigma_ref : list of (H, W) float32
        Blur (Gaussian sigma, in reference pixels) that image i has at the point seen by each
        reference pixel: defocus plus the in-focus PSF.
    gains, offsets : list of float
        True photometry relating image i to the reference: ``I_ref = gain * I_i + offset``.
    camera_distances_mm : list of float
        Distance of each camera centre to the base plane along the normal.
    camera_centres_mm : list of (3,) float64
        Camera centres in the world frame.
    rotations : list of (3, 3) float64
        World-to-camera rotations.
    shadow_mattes : list of (H, W) float32 or None
        Per image shadow strength (0 lit .. 1 full shadow) in that image's own pixel grid.
    camera : MICamera
        Camera model used.
    parameters : dict
        The arguments the stack was made with (for provenance).
    """

    images: list[np.ndarray]
    sharp_reference: np.ndarray
    homographies_ref_to_img: list[np.ndarray]
    correspondence_maps: list[np.ndarray]
    depth_mm: np.ndarray
    blur_sigma_ref: list[np.ndarray]
    gains: list[float]
    offsets: list[float]
    camera_distances_mm: list[float]
    camera_centres_mm: list[np.ndarray]
    rotations: list[np.ndarray]
    shadow_mattes: list[np.ndarray | None]
    camera: MICamera
    parameters: dict = field(default_factory=dict)

    @property
    def focus_distance_mm(self) -> float:
        return self.camera.focus_distance_mm


def rotation_from_rotvec(rotvec_rad: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a rotation vector (axis * angle, radians)."""
    rotation, _ = cv2.Rodrigues(np.asarray(rotvec_rad, dtype=np.float64).reshape(3, 1))
    return rotation


def plane_homography(
    camera: MICamera, rotation: np.ndarray, centre_mm: np.ndarray, plane_distance_mm: float
) -> np.ndarray:
    """Homography reference pixel -> image pixel induced by the plane ``Z = plane_distance_mm``.

    For P on the plane (n = (0, 0, 1), n.P = d): ``R (P - C) = (R - R C n^T / d) P``.
    """
    normal = np.array([0.0, 0.0, 1.0])
    K = camera.K
    H = (
        K
        @ (rotation - np.outer(rotation @ centre_mm, normal) / plane_distance_mm)
        @ np.linalg.inv(K)
    )
    return H / H[2, 2]


@dataclass
class Scene:
    """A simulated target: albedo and height (mm above the base plane) on one texel grid.

    The base plane is ``Z = base_distance_mm`` in the world frame (mm); texel ``(0, 0)`` lies
    at world ``(X, Y) = origin_mm`` and texels are ``texel_mm`` apart.
    """

    albedo: np.ndarray
    height: np.ndarray
    origin_mm: tuple[float, float]  # world (X, Y) of texel (0, 0)
    texel_mm: float
    base_distance_mm: float


def texel_coords(
    scene: Scene, x_mm: np.ndarray, y_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The texel coordinates (u, v), float32, of world positions (mm) on `scene`'s grid."""
    return (
        ((x_mm - scene.origin_mm[0]) / scene.texel_mm).astype(np.float32),
        ((y_mm - scene.origin_mm[1]) / scene.texel_mm).astype(np.float32),
    )


def sample_field(field_map: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a texel field at float32 texel coordinates (reflected borders)."""
    return cv2.remap(field_map, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def cast_rays(
    scene: Scene,
    camera: MICamera,
    rotation: np.ndarray,
    centre_mm: np.ndarray,
    iterations: int = 25,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersect every pixel's ray with the height field.

    Returns world X, Y (mm) of the surface point and its camera-axis depth z (mm), each (H, W).
    The fixed-point iteration on the ray parameter converges because the surface slopes are
    small compared with the ray angles' inverse (the MI sees at most ~12 degrees off axis).
    """
    rows, cols = camera.shape
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float64)
    dirs_cam = np.stack(
        [(xs - camera.cx) / camera.fx, (ys - camera.cy) / camera.fy, np.ones_like(xs)]
    )
    dirs_world = np.tensordot(rotation.T, dirs_cam, axes=1)  # (3, H, W); camera z = 1 per unit t
    t = (scene.base_distance_mm - float(scene.height.mean()) - centre_mm[2]) / dirs_world[2]
    for _ in range(iterations):
        x_mm = centre_mm[0] + t * dirs_world[0]
        y_mm = centre_mm[1] + t * dirs_world[1]
        u, v = texel_coords(scene, x_mm, y_mm)
        height = sample_field(scene.height, u, v).astype(np.float64)
        t_new = (scene.base_distance_mm - height - centre_mm[2]) / dirs_world[2]
        if np.array_equal(t_new, t):  # a fixed point to the last bit: nothing more to do
            break
        # damped update: stable also on the steeper flanks
        t = 0.5 * t + 0.5 * t_new if _ < iterations // 2 else t_new
    x_mm = centre_mm[0] + t * dirs_world[0]
    y_mm = centre_mm[1] + t * dirs_world[1]
    return x_mm, y_mm, t  # t is the camera-axis depth because the camera-frame ray has z = 1


def _project(camera: MICamera, rotation: np.ndarray, centre_mm: np.ndarray, points: np.ndarray):
    """Project world points (3, ...) into a camera; returns x, y (px) and axis depth (mm)."""
    shape = points.shape[1:]
    cam = rotation @ (points.reshape(3, -1) - centre_mm.reshape(3, 1))
    x = camera.fx * cam[0] / cam[2] + camera.cx
    y = camera.fy * cam[1] / cam[2] + camera.cy
    return x.reshape(shape), y.reshape(shape), cam[2].reshape(shape)


def vignetting_field(shape: tuple[int, int], strength: float) -> np.ndarray:
    """Transmission of the optics over the frame: ``1 - strength * (r / r_corner)^2``.

    Parameters
    ----------
    shape : (int, int)
        Frame shape (rows, cols).
    strength : float
        Fall-off at the corners (0 = none).

    Returns
    -------
    transmission : (rows, cols) float32
        1 at the centre.
    """
    rows, cols = shape
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float32)
    r2 = ((xs - (cols - 1) / 2) ** 2 + (ys - (rows - 1) / 2) ** 2) / (
        ((cols - 1) / 2) ** 2 + ((rows - 1) / 2) ** 2
    )
    return (1.0 - strength * r2).astype(np.float32)


def apply_defocus(sharp: np.ndarray, sigma_px: np.ndarray, n_levels: int = 12) -> np.ndarray:
    """Spatially varying Gaussian blur by interpolating between pre-blurred layers.

    Parameters
    ----------
    sharp : (H, W) float32
    sigma_px : (H, W) float32
        Blur standard deviation per pixel.

    Returns
    -------
    blurred : (H, W) float32
    """
    sigma_px = np.asarray(sigma_px, np.float32)
    top = max(float(sigma_px.max()), 0.3)
    levels = np.linspace(0.0, top, n_levels).astype(np.float32)
    layers = [sharp if s == 0 else cv2.GaussianBlur(sharp, (0, 0), float(s)) for s in levels]
    position = np.clip(sigma_px / (levels[1] - levels[0]), 0, n_levels - 1 - 1e-6)
    lower = np.floor(position).astype(np.int32)
    frac = (position - lower).astype(np.float32)
    stacked = np.stack(layers)  # (L, H, W)
    rows, cols = np.indices(sharp.shape)
    below = stacked[lower, rows, cols]
    above = stacked[np.minimum(lower + 1, n_levels - 1), rows, cols]
    return (below * (1 - frac) + above * frac).astype(np.float32)


def simulate_stack(
    n_images: int = 5,
    relief_mm: float = 10.0,
    step_mm: float | None = None,
    binning: int = 1,
    seed: int = 0,
    lateral_error_mm: float = 0.5,
    rotation_error_deg: float = 2.0,
    gain_range: float = 0.15,
    offset_range_dn: float = 60.0,
    illumination_dn: float = 3400.0,
    base_offset_dn: float = 120.0,
    electrons_per_dn: float = 30.0,
    read_noise_dn: float = 0.8,
    shadow_images: tuple[int, ...] = (),
    shadow_coverage: float = 0.2,
    shadow_penumbra_px: float = 8.0,
    noise: bool = True,
    texture: str = "rock",
    texture_options: dict | None = None,
    vignetting: float = 0.0,
    specular: bool = False,
    first_focus_depth_mm: float | None = None,
    step_error_mm: float = 0.0,
    placement_error_mm: float = 0.0,
) -> SimulatedStack:
    """Simulate an MI focus stack of a textured rock and return it with its ground truth.

    Parameters
    ----------
    n_images : int
        Stack size (>= 1). Image 0 is the farthest and the reference.
    relief_mm : float
        Peak-to-valley surface relief; 0 gives a flat target.
    step_mm : float, optional
        Arm step along the surface normal between images; default spreads the focus plane
        over the relief plus one depth of field.
    binning : int
        Read out with binning (1 = full 1024x1024 MI frame; 2 or 4 for fast tests).
    seed : int
        Everything random derives from it: same seed, same stack.
    lateral_error_mm, rotation_error_deg : float
        Arm placement error per image (uniform in +-value laterally; rotation about the optical
        axis up to the value and tilts up to a quarter of it).
    gain_range, offset_range_dn : float
        Exposure of image i is ``gain_i * radiance + offset_i`` with gain in 1 +- gain_range and
        offset in ``base_offset_dn`` +- offset_range_dn; the reference has gain 1.
    illumination_dn : float
        Radiance of albedo 1 in DN.
    electrons_per_dn, read_noise_dn : float
        Sensor model for shot and read noise.
    shadow_images : tuple of int
        Images that get a cast shadow (the arm's) covering ``shadow_coverage`` of the frame.
    noise : bool
        False gives noise-free float images (still clipped to 12 bits) for oracle tests.
    texture : str
        Albedo texture, one of `mitk_ops.textures.TEXTURES` ("rock" by default; "bricks",
        "tiles", "laminated", "woven", "grains", "dust", "mosaic").
    texture_options : dict, optional
        Texture parameters, e.g. ``{"period_px": 60}`` (in this stack's image pixels).
    vignetting : float
        Fractional fall-off of the optics' transmission at the frame corners (0 = none,
        0.4 = strong), fixed to the camera: it moves over the scene from image to image.
    specular : bool
        Add glints bright enough to clip at 4095 DN.
    first_focus_depth_mm : float, optional
        Place the stack as a plan says: the reference's plane of best focus this far below the
        target's highest point (mm; negative = above it). Default: the focus planes spread
        from the highest points to the base plane as described under `step_mm`.
    step_error_mm, placement_error_mm : float
        Arm positioning error along the normal (RMS, mm, Gaussian): `step_error_mm` for each
        image independently, `placement_error_mm` once for the whole stack. The true camera
        distances (``camera_distances_mm``) include them; ``step_mm`` stays the commanded
        step. Drawn from their own random stream, so 0 leaves every other draw unchanged.

    Returns
    -------
    SimulatedStack

    Examples
    --------
    >>> stack = simulate_stack(n_images=3, relief_mm=4.0, binning=8, seed=1)
    >>> len(stack.images), stack.images[0].shape, len(stack.homographies_ref_to_img)
    (3, (128, 128), 3)
    >>> bool(np.allclose(stack.homographies_ref_to_img[0], np.eye(3)))  # image 0: the reference
    True
    """
    if n_images < 1:
        raise ValueError(f"n_images must be >= 1, got {n_images}")
    if texture not in TEXTURES:
        raise ValueError(f"unknown texture {texture!r}; choose one of {', '.join(TEXTURES)}")
    rng = np.random.default_rng(seed)
    camera = MICamera().binned(binning)
    focus_mm = camera.focus_distance_mm
    depth_of_field_mm = 3.0
    if step_mm is None:
        step_mm = (relief_mm + depth_of_field_mm) / max(n_images - 1, 1) if n_images > 1 else 0.0
    if first_focus_depth_mm is None:
        # The reference focuses on the highest points; each step towards the rock moves the
        # focus plane deeper, so the last image is sharp on the base plane.
        base_distance_mm = focus_mm + relief_mm + 0.5 * depth_of_field_mm - 0.5 * step_mm
        base_distance_mm = max(base_distance_mm, focus_mm + relief_mm)
    else:
        # the highest point (height = relief) is first_focus_depth_mm nearer than best focus
        base_distance_mm = focus_mm + relief_mm - first_focus_depth_mm
    camera_distances = [
        base_distance_mm - k * step_mm + error
        for k, error in enumerate(_normal_errors(n_images, seed, step_error_mm, placement_error_mm))
    ]
    base_distance_mm = camera_distances[0]  # the reference camera is the world origin

    texel_mm = 0.012 * binning  # finer than a pixel's footprint (~0.03 mm at 70 mm)
    half_extent_mm = 0.5 * base_distance_mm * (max(camera.shape) / camera.fx) + 3.0
    n_texels = int(np.ceil(2 * half_extent_mm / texel_mm))
    footprint_mm = base_distance_mm / camera.fx  # object-side pixel size at the base plane
    scene = Scene(
        albedo=make_named_texture(
            texture,
            (n_texels, n_texels),
            rng,
            texel_mm=texel_mm,
            pixel_mm=footprint_mm,
            options=texture_options,
        ),
        height=make_height_field((n_texels, n_texels), rng, texel_mm, relief_mm),
        origin_mm=(-half_extent_mm, -half_extent_mm),
        texel_mm=texel_mm,
        base_distance_mm=base_distance_mm,
    )
    mean_plane_mm = base_distance_mm - float(scene.height.mean())
    # In-focus PSF (diffraction at f/15 ~ 0.3 px, pixel area ~ 0.3 px, aberrations) applied to
    # the radiance before sampling, as the optics and pixel integration do: images are band
    # limited like real ones instead of aliasing sub-pixel texture differently in every image.
    psf_sigma_px = 0.6
    if specular:
        scene.albedo = add_specular_spots(scene.albedo, rng, texel_mm)
    scene.albedo = cv2.GaussianBlur(scene.albedo, (0, 0), psf_sigma_px * footprint_mm / texel_mm)

    rotations, centres, gains_abs, offsets_abs = [], [], [], []
    for k in range(n_images):
        if k == 0:
            rotations.append(np.eye(3))
            centres.append(np.zeros(3))
            gains_abs.append(1.0)
            offsets_abs.append(base_offset_dn)
            continue
        roll = rng.uniform(-1, 1) * rotation_error_deg
        tilt = rng.uniform(-1, 1, 2) * rotation_error_deg / 4
        rotations.append(rotation_from_rotvec(np.deg2rad([tilt[0], tilt[1], roll])))
        lateral = rng.uniform(-1, 1, 2) * lateral_error_mm
        centres.append(np.array([lateral[0], lateral[1], base_distance_mm - camera_distances[k]]))
        gains_abs.append(1.0 + rng.uniform(-1, 1) * gain_range)
        offsets_abs.append(base_offset_dn + rng.uniform(-1, 1) * offset_range_dn)

    transmission = vignetting_field(camera.shape, vignetting)
    # Reference rays: the surface point behind every reference pixel and its depth.
    ref_x_mm, ref_y_mm, ref_depth = cast_rays(scene, camera, rotations[0], centres[0])
    ref_points = np.stack([ref_x_mm, ref_y_mm, ref_depth])  # reference camera = world frame

    images, maps, blur_ref, mattes, homographies = [], [], [], [], []
    for k in range(n_images):
        x_mm, y_mm, depth = cast_rays(scene, camera, rotations[k], centres[k])
        u, v = texel_coords(scene, x_mm, y_mm)
        radiance = illumination_dn * sample_field(scene.albedo, u, v)
        radiance = apply_defocus(radiance, camera.blur_sigma_px(depth)) * transmission
        dn = gains_abs[k] * radiance + offsets_abs[k]
        matte = None
        if k in shadow_images:
            from mitk_ops.simulate_shadow import apply_shadow, cast_shadow_matte

            matte = cast_shadow_matte(
                camera.shape,
                coverage=shadow_coverage,
                penumbra_px=shadow_penumbra_px,
                seed=seed * 1000 + k,
            )
            # the shadow dims radiance, not the electronic offset
            dn = apply_shadow(dn - offsets_abs[k], matte) + offsets_abs[k]
        if noise:
            image = add_sensor_noise(dn, rng, electrons_per_dn, read_noise_dn)
        else:
            image = np.clip(dn, 0, MI_MAX_DN).astype(np.float32)
        images.append(image)
        mattes.append(matte)

        map_x, map_y, depth_k = _project(camera, rotations[k], centres[k], ref_points)
        corr = np.stack([map_x, map_y], axis=-1).astype(np.float32)
        corr[outside_image(corr, camera.shape)] = np.nan
        maps.append(corr)
        # in reference pixels: image k's own-pixel defocus shrinks by its magnification
        # (ref_depth / depth_k); the in-focus PSF lives on the rock (0.6 px at the base plane)
        defocus_ref_px = camera.blur_sigma_px(depth_k) * depth_k / ref_depth
        psf_ref_px = psf_sigma_px * base_distance_mm / ref_depth
        blur_ref.append(np.hypot(defocus_ref_px, psf_ref_px).astype(np.float32))
        homographies.append(plane_homography(camera, rotations[k], centres[k], mean_plane_mm))

    u, v = texel_coords(scene, ref_x_mm, ref_y_mm)
    radiance_ref = illumination_dn * sample_field(scene.albedo, u, v) * transmission
    sharp = np.minimum(gains_abs[0] * radiance_ref + offsets_abs[0], MI_MAX_DN)
    # I_ref = gain_i * I_i + offset_i with I_i = a_i R + b_i and I_ref = a_0 R + b_0
    gains = [gains_abs[0] / a for a in gains_abs]
    offsets = [offsets_abs[0] - g * b for g, b in zip(gains, offsets_abs, strict=True)]
    parameters = dict(
        n_images=n_images,
        relief_mm=relief_mm,
        step_mm=step_mm,
        binning=binning,
        seed=seed,
        lateral_error_mm=lateral_error_mm,
        rotation_error_deg=rotation_error_deg,
        gain_range=gain_range,
        offset_range_dn=offset_range_dn,
        shadow_images=list(shadow_images),
        shadow_coverage=shadow_coverage,
        shadow_penumbra_px=shadow_penumbra_px,
        noise=noise,
        texture=texture,
        texture_options=dict(texture_options or {}),
        vignetting=vignetting,
        specular=specular,
        first_focus_depth_mm=first_focus_depth_mm,
        step_error_mm=step_error_mm,
        placement_error_mm=placement_error_mm,
    )
    return SimulatedStack(
        images=images,
        sharp_reference=sharp.astype(np.float32),
        homographies_ref_to_img=homographies,
        correspondence_maps=maps,
        depth_mm=ref_depth.astype(np.float32),
        blur_sigma_ref=blur_ref,
        gains=gains,
        offsets=offsets,
        camera_distances_mm=camera_distances,
        camera_centres_mm=centres,
        rotations=rotations,
        shadow_mattes=mattes,
        camera=camera,
        parameters=parameters,
    )


def _normal_errors(
    n_images: int, seed: int, step_error_mm: float, placement_error_mm: float
) -> np.ndarray:
    """Arm positioning errors along the normal (mm, + = farther), one per image."""
    if step_error_mm == 0 and placement_error_mm == 0:
        return np.zeros(n_images)
    rng = np.random.default_rng([seed, 0x4E4F524D])  # a stream of its own ("NORM")
    return placement_error_mm * rng.standard_normal() + step_error_mm * rng.standard_normal(
        n_images
    )


def surface_depths_mm(stack: SimulatedStack) -> list[np.ndarray]:
    """Axis depth (mm) in image i of the surface point behind every reference pixel.

    What decides whether that point is in focus in image i (`MICamera.blur_diameter_px`).

    Returns
    -------
    list of (H, W) float32, in stack order; NaN where image i does not see the point.
    """
    camera = stack.camera
    rows, cols = camera.shape
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float64)
    depth = stack.depth_mm.astype(np.float64)
    # reference camera = world frame: its pixel rays have z = 1
    points = np.stack(
        [(xs - camera.cx) / camera.fx * depth, (ys - camera.cy) / camera.fy * depth, depth]
    )
    depths = []
    for rotation, centre, cmap in zip(
        stack.rotations, stack.camera_centres_mm, stack.correspondence_maps, strict=True
    ):
        depth_k = _project(camera, rotation, centre, points)[2].astype(np.float32)
        depth_k[~np.isfinite(cmap[..., 0])] = np.nan
        depths.append(depth_k)
    return depths


def oracle_merge(stack: SimulatedStack) -> tuple[np.ndarray, np.ndarray]:
    """The best merge the stack allows: true maps, true photometry, truly least blurred image.

    Returns
    -------
    merged : (H, W) float32
        Reference photometry (DN).
    index : (H, W) uint8
        Least-blurred image per reference pixel.
    """
    from mitk_ops.merge import resample_to_reference  # the same resampler as the real merge

    blur = np.stack(
        [
            np.where(np.isfinite(m[..., 0]), b, np.inf)
            for m, b in zip(stack.correspondence_maps, stack.blur_sigma_ref, strict=True)
        ]
    )
    index = np.argmin(blur, axis=0).astype(np.uint8)
    merged = np.zeros(index.shape, np.float32)
    for i, image in enumerate(stack.images):
        values = resample_to_reference(
            image, stack.correspondence_maps[i], stack.gains[i], stack.offsets[i]
        )
        merged = np.where(index == i, values, merged)
    return merged, index



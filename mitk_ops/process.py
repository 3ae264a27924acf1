"""The whole 2-D path on one stack, as a library call: register, remove parallax, merge.

The Prefect pipeline runs the same steps as separate cached tasks; this function is for
scripts, notebooks and the ``mitk merge`` command.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mitk_ops.merge import MergeResult, focal_section_merge, resample_to_reference
from mitk_ops.parallax import ParallaxResult, estimate_stack_parallax
from mitk_ops.pyramid import homography_grid, outside_image, sample_through_map
from mitk_ops.register import Registration, check_stack, register_stack

SHADOWED_PIXEL_DISCOUNT = 0.8


@dataclass
class ShadowCompensation:
    """Cast shadows found in a stack and what the rest of the path uses instead.

    Attributes
    ----------
    images : list of (H, W) float32
        Shadow-corrected images (the originals where no shadow was found).
    weights : list of (H, W) float32 or None
        Per image, in its own grid: 0 on the shadow boundary band (so the boundary neither
        drags the homography nor wins the sharpness contest), 0.2 in full shadow, 1 lit
        (None: no shadow).
    results : list of ShadowResult
    """

    images: list[np.ndarray]
    weights: list[np.ndarray | None]
    results: list

    @property
    def any(self) -> bool:
        return any(r.has_shadow for r in self.results)


def compensate_shadows(images: list[np.ndarray]) -> ShadowCompensation:
    """Detect, label and correct cast shadows in every image (`mitk_ops.shadow`)."""
    from mitk_ops.shadow import boundary_weights, remove_shadow

    results = [remove_shadow(image) for image in images]
    corrected = [
        np.asarray(r.corrected if r.has_shadow else image, np.float32)
        for r, image in zip(results, images, strict=True)
    ]
    # Corrected shadow pixels carry amplified noise (which looks like sharpness) and the
    # correction's residual error: they compete with a fifth of their weight, so a lit image
    # of the same point wins unless the shadowed one is much sharper.
    weights = [
        boundary_weights(r.matte) * (1.0 - SHADOWED_PIXEL_DISCOUNT * r.matte)
        if r.has_shadow
        else None
        for r in results
    ]
    return ShadowCompensation(corrected, weights, results)


def weights_in_reference(weights: np.ndarray | None, correspondence_map: np.ndarray):
    """An image's own-grid weights looked up for every reference pixel (None stays None)."""
    if weights is None:
        return None
    # where the image does not see the pixel it has no say anyway: full trust keeps it neutral
    return sample_through_map(weights, correspondence_map, unseen=1.0)


@dataclass
class StackResult:
    """Products of `process_stack` (all in the reference frame).

    Attributes
    ----------
    registrations : list of Registration
    correspondence_maps : list of (H, W, 2) float32
        Homography + parallax maps (or homography only with ``parallax=False``).
    parallax : list of ParallaxResult or None
    merge : MergeResult
    shadows : ShadowCompensation or None
        When shadow handling ran: what was found (the merge is then shadow-corrected).
    """

    registrations: list[Registration]
    correspondence_maps: list[np.ndarray]
    parallax: list[ParallaxResult] | None
    merge: MergeResult
    shadows: ShadowCompensation | None = None


def homography_maps(registrations: list[Registration], shape: tuple[int, int]) -> list[np.ndarray]:
    """Correspondence maps of the homographies alone (NaN where an image does not reach)."""
    maps = []
    for reg in registrations:
        grid = homography_grid(reg.homography_ref_to_img, shape)
        grid[outside_image(grid, shape)] = np.nan
        maps.append(grid)
    return maps


def process_stack(
    images: list[np.ndarray],
    reference_index: int = 0,
    *,
    parallax: bool = True,
    shadow: bool = True,
    camera_distances_mm: list[float] | None = None,
    focus_distance_mm: float | None = None,
    names: list[str] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> StackResult:
    """Register, de-parallax and merge a focus stack.

    Parameters
    ----------
    images : list of (H, W) arrays
        DN images of one target, any order; `reference_index` names the reference.
    reference_index : int
    parallax : bool
        False stops at the homography (a flat target, or for comparison).
    shadow : bool
        Detect cast shadows; where found, the images are shadow-corrected and the shadow
        boundaries get zero weight in registration, in the parallax correlation (the
        reference's boundary) and in the sharpness contest.
    camera_distances_mm, focus_distance_mm : optional
        Enable the depth-from-focus map (see `focal_section_merge`).
    names : list of str, optional
        File names for error messages.
    progress : callable(stage, done, total), optional

    Returns
    -------
    StackResult
    """

    def report(stage):
        return None if progress is None else (lambda d, t: progress(stage, d, t))

    # refuse unusable images (one image, wrong sizes, flat, NaN) by name before any work
    names = check_stack(images, reference_index, names)
    shadows = None
    weights: list[np.ndarray | None] = [None] * len(images)
    if shadow:
        shadows = compensate_shadows(images)
        if progress is not None:
            progress("shadows checked", len(images), len(images))
        if shadows.any:
            images, weights = shadows.images, shadows.weights
    shape = np.asarray(images[reference_index]).shape
    registrations = register_stack(
        images, reference_index, weights=weights, names=names, progress=report("registered")
    )
    parallax_results = None
    if parallax:
        parallax_results = estimate_stack_parallax(
            images,
            registrations,
            reference_index,
            weights_ref=weights[reference_index],
            progress=report("parallax removed"),
        )
        maps = [p.correspondence_map for p in parallax_results]
    else:
        maps = homography_maps(registrations, shape)
    merge = focal_section_merge(
        images,
        maps,
        [r.gain for r in registrations],
        [r.offset for r in registrations],
        reference_index,
        camera_distances_mm=camera_distances_mm,
        focus_distance_mm=focus_distance_mm,
        weights_ref=[weights_in_reference(w, m) for w, m in zip(weights, maps, strict=True)],
    )
    if progress is not None:
        progress("merged", 1, 1)
    return StackResult(registrations, maps, parallax_results, merge, shadows)


def registered_images(
    images: list[np.ndarray], registrations: list[Registration], maps: list[np.ndarray]
) -> list[np.ndarray]:
    """Every image resampled in the reference frame and photometry (NaN where unseen)."""
    return [
        resample_to_reference(image, cmap, reg.gain, reg.offset)
        for image, reg, cmap in zip(images, registrations, maps, strict=True)
    ]

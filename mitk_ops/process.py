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
from mitk_ops.pyramid import homography_grid
from mitk_ops.register import Registration, register_stack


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
    """

    registrations: list[Registration]
    correspondence_maps: list[np.ndarray]
    parallax: list[ParallaxResult] | None
    merge: MergeResult


def homography_maps(registrations: list[Registration], shape: tuple[int, int]) -> list[np.ndarray]:
    """Correspondence maps of the homographies alone (NaN where an image does not reach)."""
    rows, cols = shape
    maps = []
    for reg in registrations:
        grid = homography_grid(reg.homography_ref_to_img, shape)
        outside = (
            (grid[..., 0] < -0.5)
            | (grid[..., 0] > cols - 0.5)
            | (grid[..., 1] < -0.5)
            | (grid[..., 1] > rows - 0.5)
        )
        grid[outside] = np.nan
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
        Detect cast shadows and keep their boundaries out of registration and merge.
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

    registrations = register_stack(
        images, reference_index, names=names, progress=report("registered")
    )
    shape = np.asarray(images[reference_index]).shape
    parallax_results = None
    if parallax:
        parallax_results = estimate_stack_parallax(
            images, registrations, reference_index, progress=report("parallax removed")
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
    )
    if progress is not None:
        progress("merged", 1, 1)
    return StackResult(registrations, maps, parallax_results, merge)


def registered_images(
    images: list[np.ndarray], registrations: list[Registration], maps: list[np.ndarray]
) -> list[np.ndarray]:
    """Every image resampled in the reference frame and photometry (NaN where unseen)."""
    return [
        resample_to_reference(image, cmap, reg.gain, reg.offset)
        for image, reg, cmap in zip(images, registrations, maps, strict=True)
    ]

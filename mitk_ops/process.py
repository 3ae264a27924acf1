"""The whole 2-D path on one stack, as a library call: register, remove parallax, merge.

The Prefect pipeline runs the same steps as separate cached tasks; this function is for
scripts, notebooks and the ``mitk merge`` command.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mitk_ops.imageio import snap_correspondence_map
from mitk_ops.merge import MergeResult, focal_section_merge, resample_to_reference
from mitk_ops.parallax import ParallaxResult, estimate_stack_parallax
from mitk_ops.parallel import map_in_threads
from mitk_ops.pyramid import homography_grid, outside_image, sample_through_map
from mitk_ops.register import Registration, check_stack, register_stack, trusted_indices

SHADOWED_PIXEL_DISCOUNT = 0.8
# a frame's own shadow mask and the region its stack shows dimmed overlap at least this much
# (IoU), or the frame is corrected again from the stack's region (which is binned and
# smoothed, so a few px off along its edge even where it is right)
MIN_STACK_AGREEMENT = 0.7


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

    @classmethod
    def of(cls, checked: list[tuple]) -> ShadowCompensation:
        """From every image's `compensate_shadow` (image, weights, result), in stack order."""
        return cls([c[0] for c in checked], [c[1] for c in checked], [c[2] for c in checked])


def compensate_shadows(images: list[np.ndarray], *, workers: int | None = 1) -> ShadowCompensation:
    """Detect, label and correct cast shadows in every image (`mitk_ops.shadow`).

    `workers` threads check images at once: one by default (a caller with its own thread
    budget, such as a pipeline task, keeps it); None for one per core.
    """
    found = map_in_threads(
        lambda i: compensate_shadow(images[i]), list(range(len(images))), workers=workers
    )
    return ShadowCompensation.of([found[i] for i in range(len(images))])


def compensate_shadow(image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, object]:
    """One image's shadow check (`mitk_ops.shadow.remove_shadow`): the image the rest of the
    path uses (float32: corrected where a shadow was found), its weights (`shadow_weights`)
    and the `ShadowResult`."""
    from mitk_ops.shadow import remove_shadow

    result = remove_shadow(image)
    corrected = np.asarray(result.corrected if result.has_shadow else image, np.float32)
    return corrected, shadow_weights(result), result


def shadow_weights(result) -> np.ndarray | None:
    """The trust registration and merge give a `ShadowResult`'s pixels (None: no shadow)."""
    from mitk_ops.shadow import boundary_weights

    if not result.has_shadow:
        return None
    # Corrected shadow pixels carry amplified noise (which looks like sharpness) and the
    # correction's residual error: they compete with a fifth of their weight, so a lit image
    # of the same point wins unless the shadowed one is much sharper.
    return boundary_weights(result.matte) * (1.0 - SHADOWED_PIXEL_DISCOUNT * result.matte)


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
        Of the trusted images only; its ``index`` counts in the input order.
    shadows : ShadowCompensation or None
        When shadow handling ran: what was found (the merge is then shadow-corrected).
    used : list of int
        The images the merge used (trusted registrations); the others have NaN maps and
        their reasons in ``registrations[i].flags``.
    shadow_cautions : dict of int to str
        Images of the merge with a region still dimmed against the stack's other frames once
        corrected (`shadows_across_frames`): a cast shadow left in the merge, with the
        measured figures.
    """

    registrations: list[Registration]
    correspondence_maps: list[np.ndarray]
    parallax: list[ParallaxResult | None] | None
    merge: MergeResult
    shadows: ShadowCompensation | None = None
    used: list[int] | None = None
    shadow_cautions: dict[int, str] = field(default_factory=dict)

    @property
    def excluded(self) -> list[int]:
        """Images left out of the merge (see `reasons`)."""
        used = set(self.used if self.used is not None else range(len(self.registrations)))
        return [i for i in range(len(self.registrations)) if i not in used]

    def reasons(self) -> dict[int, str]:
        """Why each left-out image was left out (registration and parallax flags)."""
        out = {}
        for i in self.excluded:
            flags = list(self.registrations[i].flags)
            if self.parallax is not None and self.parallax[i] is not None:
                flags += self.parallax[i].flags
            out[i] = "; ".join(flags) or "doubtful"
        return out

    def cautions(self) -> dict[int, str]:
        """Images in the merge whose registration still carries a flag (e.g. a predicted
        error above the precision target), or with a dimmed region the shadow check left
        (`shadow_cautions`): index -> the flags."""
        excluded = set(self.excluded)
        out = {}
        for i, reg in enumerate(self.registrations):
            flags = [*reg.flags, *([self.shadow_cautions[i]] if i in self.shadow_cautions
                                   else [])]
            if i not in excluded and flags:
                out[i] = "; ".join(flags)
        return out


def homography_maps(
    registrations: list[Registration],
    shape: tuple[int, int],
    used: list[int] | None = None,
) -> list[np.ndarray]:
    """Correspondence maps of the homographies alone (NaN where an image does not reach).

    Images not in `used` (default: all but failed registrations) get all-NaN maps: they see
    nothing the products may use.
    """
    maps = []
    for i, reg in enumerate(registrations):
        grid = homography_grid(reg.homography_ref_to_img, shape)
        excluded = reg.is_failed if used is None else i not in used
        grid[excluded | outside_image(grid, shape)] = np.nan
        maps.append(grid)
    return maps


def parallax_of_trusted(
    images: list[np.ndarray],
    registrations: list[Registration],
    reference_index: int,
    used: list[int],
    **options,
) -> list[ParallaxResult | None]:
    """`estimate_stack_parallax` on the images in `used` only; None for the others.

    Parameters
    ----------
    images, registrations : lists in stack order
    reference_index : int
    used : list of int
        Trusted images (`mitk_ops.register.trusted_indices`), the reference among them.
    **options
        Passed to `estimate_stack_parallax` (``weights_ref``, ``progress``, ``workers``).

    Returns
    -------
    list of ParallaxResult or None, in stack order
        Each map is snapped to the store's precision (`mitk_ops.imageio.snap_correspondence_map`,
        1/256 px of parallax): the maps in memory are the stored ones, number for number, so
        a product made from either is the same.
    """
    results = estimate_stack_parallax(
        [images[i] for i in used],
        [registrations[i] for i in used],
        used.index(reference_index),
        **options,
    )
    # per image and independent: on the threads, like the estimation itself
    snapped = map_in_threads(
        lambda k: _snapped(results[k], registrations[used[k]].homography_ref_to_img),
        list(range(len(used))),
        workers=options.get("workers"),
    )
    full: list[ParallaxResult | None] = [None] * len(images)
    for k, i in enumerate(used):
        full[i] = snapped[k]
    return full


def _snapped(result: ParallaxResult, homography: np.ndarray) -> ParallaxResult:
    # the homography's grid once, for the snapping and for the field
    shape = result.correspondence_map.shape[:2]
    prediction = homography_grid(np.asarray(homography, np.float64), shape)
    cmap = snap_correspondence_map(result.correspondence_map, homography, prediction=prediction)
    result.correspondence_map = cmap
    result.parallax = np.subtract(cmap, prediction, out=prediction)
    return result


def parallax_magnitude(
    correspondence_maps: list[np.ndarray],
    registrations: list[Registration],
    reference_index: int,
) -> np.ndarray:
    """Largest parallax over a stack per reference pixel: ``|map - homography's prediction|``.

    Parameters
    ----------
    correspondence_maps : list of (H, W, 2) float32
        In stack order, NaN where unseen.
    registrations : list of Registration
        Their homographies (reference -> image).
    reference_index : int
        Left out (its parallax is zero by definition).

    Returns
    -------
    (H, W) float32 ndarray
        px; NaN where no other image sees the pixel.

    Examples
    --------
    >>> from mitk_ops.register import Registration
    >>> eye = Registration.identity()
    >>> grid = homography_grid(np.eye(3), (16, 16))
    >>> magnitude = parallax_magnitude([grid, grid + np.float32(0.5)], [eye, eye], 0)
    >>> round(float(magnitude.max()), 4)
    0.7071
    """
    shape = correspondence_maps[reference_index].shape[:2]
    largest = np.full(shape, np.nan, np.float32)
    for i, (cmap, reg) in enumerate(zip(correspondence_maps, registrations, strict=True)):
        if i == reference_index:
            continue
        field = cmap - homography_grid(reg.homography_ref_to_img, shape)
        largest = np.fmax(largest, np.hypot(field[..., 0], field[..., 1]))
    return largest


def merge_trusted(
    images: list[np.ndarray],
    correspondence_maps: list[np.ndarray],
    registrations: list[Registration],
    reference_index: int,
    used: list[int],
    *,
    camera_distances_mm: list[float] | None = None,
    focus_distance_mm: float | None = None,
    weights_ref: list[np.ndarray | None] | None = None,
) -> MergeResult:
    """`focal_section_merge` of the images in `used`; the winner index counts in stack order.

    Parameters
    ----------
    images, correspondence_maps, registrations : lists in stack order
    reference_index : int
    used : list of int
        Trusted images, the reference among them.
    camera_distances_mm, focus_distance_mm, weights_ref : optional
        As in `focal_section_merge` (lists in stack order).

    Returns
    -------
    MergeResult
    """

    def subset(values):
        return None if values is None else [values[i] for i in used]

    weights = subset(weights_ref)
    merge = focal_section_merge(
        subset(images),
        subset(correspondence_maps),
        [registrations[i].gain for i in used],
        [registrations[i].offset for i in used],
        used.index(reference_index),
        camera_distances_mm=subset(camera_distances_mm),
        focus_distance_mm=focus_distance_mm,
        weights_ref=weights
        if weights is not None and any(w is not None for w in weights)
        else None,
    )
    merge.index = np.asarray(used, np.uint8)[merge.index]
    return merge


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

    Examples
    --------
    The merge of a simulated rough rock is sharper than any of its images against the oracle
    (the scene rendered all in focus):

    >>> from mitk_ops.metrics import psnr
    >>> from mitk_ops.simulate import oracle_merge, simulate_stack
    >>> stack = simulate_stack(n_images=3, relief_mm=8.0, binning=4, seed=1)
    >>> result = process_stack(stack.images, 0)
    >>> oracle, _ = oracle_merge(stack)
    >>> best_single = max(psnr(image, oracle) for image in stack.images)
    >>> bool(psnr(result.merge.merged, oracle) > best_single + 2)
    True
    """

    def report(stage):
        return None if progress is None else (lambda d, t: progress(stage, d, t))

    # refuse unusable images (one image, wrong sizes, flat, NaN) by name before any work
    names = check_stack(images, reference_index, names)
    shadows = None
    raw = images
    weights: list[np.ndarray | None] = [None] * len(images)
    checked: dict[int, tuple] = {}
    reporting = threading.Lock()  # the checks finish on the registration's threads

    def check_shadow(i: int) -> tuple[np.ndarray, np.ndarray | None]:
        found = compensate_shadow(raw[i])
        with reporting:
            checked[i] = found
            if progress is not None:
                progress("shadows checked", len(checked), len(raw))
        return found[:2]

    shape = np.asarray(images[reference_index]).shape
    # each image's shadow check runs on the registration's thread just before the image is
    # registered (the reference's first): the check is mostly the GIL-bound EM, so it overlaps
    # with the other thread's registration instead of preceding every registration
    registrations = register_stack(
        images,
        reference_index,
        weights=weights,
        names=names,
        camera_distances_mm=camera_distances_mm,
        progress=report("registered"),
        prepare=check_shadow if shadow else None,
    )
    if shadow:
        shadows = ShadowCompensation.of([checked[i] for i in range(len(raw))])
        if shadows.any:
            images, weights = shadows.images, shadows.weights
    # only trusted registrations go on; an untrustworthy stack stops here with the reasons
    used = trusted_indices(registrations, reference_index, names)
    shadow_cautions = {}
    if shadow:
        # the frames against each other: shadows the per-image check missed or mislabelled
        # are corrected from the stack's view, and what is still dimmed is a caution
        shadow_cautions = shadows_across_frames(raw, shadows, registrations, used)
        if shadows.any:
            images, weights = shadows.images, shadows.weights
    parallax_results = None
    if parallax:
        parallax_results = parallax_of_trusted(
            images,
            registrations,
            reference_index,
            used,
            weights_ref=weights[reference_index],
            progress=report("parallax removed"),
        )
        unseen = np.full((*shape, 2), np.nan, np.float32)
        maps = [unseen if p is None else p.correspondence_map for p in parallax_results]
        # a flagged map gets no say in the merge (its image is left out, its reason kept)
        used = [i for i in used if parallax_results[i].trusted]
    else:
        maps = homography_maps(registrations, shape, used)
    merge = merge_trusted(
        images,
        maps,
        registrations,
        reference_index,
        used,
        camera_distances_mm=camera_distances_mm,
        focus_distance_mm=focus_distance_mm,
        weights_ref=[weights_in_reference(w, m) for w, m in zip(weights, maps, strict=True)],
    )
    if progress is not None:
        progress("merged", 1, 1)
    return StackResult(
        registrations, maps, parallax_results, merge, shadows, used, shadow_cautions
    )


def shadows_across_frames(
    raw: list[np.ndarray],
    shadows: ShadowCompensation,
    registrations: list[Registration],
    used: list[int],
) -> dict[int, str]:
    """Cast shadows seen against the stack's other frames (`mitk_ops.shadow.stack_check`).

    The trusted raw frames are compared after registration. A frame with a dimmed region
    whose per-image check found no shadow, or a shadow that overlaps the region by less than
    `MIN_STACK_AGREEMENT` (IoU, where compared), is corrected again from the region
    (`remove_shadow` with the region as its labels; `shadows` is updated in place). The
    corrected frames are then compared again: a region still dimmed is a caution.

    Parameters
    ----------
    raw : list of (H, W) arrays
        The stack's images as given, in stack order.
    shadows : ShadowCompensation
        The per-image check's outcome (updated in place).
    registrations : list of Registration
    used : list of int
        The trusted images; only they are compared.

    Returns
    -------
    dict of int to str
        Image index -> the caution (`DimmedRegion.caution`, and the correction's own,
        `ShadowResult.caution`, where its boundary still shows).
    """
    from mitk_ops.shadow import remove_shadow
    from mitk_ops.shadow.stack_check import region_in_image

    for i, region in zip(used, _dimmed(raw, registrations, used), strict=True):
        if region is None:
            continue
        homography = registrations[i].homography_ref_to_img
        image = np.asarray(raw[i], np.float32)
        labels, compared = region_in_image(region, homography, image.shape)
        result = shadows.results[i]
        agreement = _overlap(result.mask & compared, labels & compared)
        if result.has_shadow and agreement >= MIN_STACK_AGREEMENT:
            continue
        redone = remove_shadow(image, labels=labels, labels_from=(
            f"stack: {region.fraction:.0%} of the compared frame {region.ratio:.2f}x as "
            f"bright as the other frames; the image's own check: "
            + (f"a shadow overlapping it by IoU {agreement:.2f}" if result.has_shadow
               else result.params.get("reason", "no shadow"))
        ))
        if not redone.has_shadow:
            continue
        shadows.results[i] = redone
        shadows.images[i] = np.asarray(redone.corrected, np.float32)
        shadows.weights[i] = shadow_weights(redone)
    cautions = shadow_cautions(shadows.images, registrations, used)
    for i in used:
        add_caution(cautions, i, shadows.results[i].caution)
    return cautions


def add_caution(cautions: dict[int, str], index: int, caution: str | None) -> None:
    """Add `caution` (if any) to image `index`'s in `cautions`, after what it already has."""
    if caution:
        cautions[index] = "; ".join(filter(None, [cautions.get(index), caution]))


def shadow_cautions(
    images: list[np.ndarray], registrations: list[Registration], used: list[int]
) -> dict[int, str]:
    """Frames of a registered stack with a region still dimmed against its other frames.

    Parameters
    ----------
    images : list of (H, W) arrays
        The images as registered (shadow-corrected where a shadow was found), stack order.
    registrations : list of Registration
    used : list of int
        The trusted images; only they are compared.

    Returns
    -------
    dict of int to str
        Image index -> the caution (`mitk_ops.shadow.stack_check.DimmedRegion.caution`).
    """
    if len(used) < 2:
        return {}
    regions = _dimmed(images, registrations, used)
    return {i: region.caution() for i, region in zip(used, regions, strict=True) if region}


def _dimmed(images: list[np.ndarray], registrations: list[Registration], used: list[int]):
    """`mitk_ops.shadow.stack_check.dimmed_regions` of the `used` images, in their order."""
    from mitk_ops.shadow.stack_check import dimmed_regions

    return dimmed_regions([images[i] for i in used],
                          [registrations[i].homography_ref_to_img for i in used],
                          [registrations[i].gain for i in used],
                          [registrations[i].offset for i in used])


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def registered_images(
    images: list[np.ndarray], registrations: list[Registration], maps: list[np.ndarray]
) -> list[np.ndarray]:
    """Every image resampled in the reference frame and photometry (NaN where unseen)."""
    return [
        resample_to_reference(image, cmap, reg.gain, reg.offset)
        for image, reg, cmap in zip(images, registrations, maps, strict=True)
    ]

"""Focal section merge: one all-in-focus image in the reference frame and photometry.

For every reference pixel each image's sharpness (`mitk_ops.sharpness`, computed on the
original image at the mapped location) is compared and the sharpest image wins. The winner map
is then cleaned and the images are blended across winner boundaries with narrow smooth
weights, which removes the seams of a hard per-pixel switch without giving up sharpness
(the blend band is narrower than the blur it could bring in).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.imageio import saturation_level
from mitk_ops.parallel import map_in_threads
from mitk_ops.pyramid import sample_through_map
from mitk_ops.robust import mad_sigma
from mitk_ops.sharpness import log_contrast, sharpness_in_reference

# Bump when the results change for the same inputs: the pipeline's caches and the
# catalog's "stale" status key on it.
ALGORITHM_VERSION = "merge-1.5"

# Photometry through the correspondence maps (`photometry_through_map`): the low-pass scale
# (reference pixels), well past the largest defocus of a stack, and the factor the images are
# reduced by before it (the fit needs only the low-passed values).
PHOTOMETRY_SIGMA_PX = 32.0
PHOTOMETRY_REDUCTION = 8
# Prior spread of the fitted gain around the registration's (which defocus biases by ~1 %), and
# of the gain field's coefficients around zero: where the low-passed scene has too little
# contrast to separate gain from offset, the registration's gain stays and the offset fits the
# mean brightness.
PHOTOMETRY_GAIN_PRIOR = 0.01
PHOTOMETRY_FIELD_PRIOR = 0.1
# A refit that moves the image's brightness from the registration's photometry by more than
# this fraction of the reference's mean (mean absolute change over the fitted samples) is not
# an exposure correction (defocus bias: ~0.2 %, vignetting: 1-3 %) but a scene difference,
# e.g. an undetected shadow over much of one image: the registration's photometry stays.
PHOTOMETRY_MAX_CHANGE = 0.05

# A pixel whose merge weight is below this has no say in the depth: the shadow boundary band
# (weight 0) always, a corrected shadow (amplified noise, residual error) while at least
# DEPTH_MIN_IMAGES other images see the pixel lit.
DEPTH_BAND_WEIGHT = 0.1
DEPTH_LIT_WEIGHT = 0.9
DEPTH_MIN_IMAGES = 3
# Depth from focus fits its focus curve to every image whose camera is within this distance
# (mm) of the best image's: the log contrast still changes measurably with the focus that far
# out (the MI's depth of field is +-3 mm), and more images average the curve's noise. The best
# image's two neighbours alone leave the vertex to the noise of three samples where the stack
# steps well inside the depth of field (speckle). Chosen on the zoo's tuning split among 5, 6,
# 8 and 10 mm (docs/merge.md).
DEPTH_FIT_REACH_MM = 8.0
# ... and whose focus measure is within this (log units) of the best image's: the top of the
# curve, where a Gaussian focus curve is a parabola in log; a steep curve's tails are not
# (nor an image whose measure a photometric error left in it moved): they keep out.
DEPTH_FIT_DROP_LOG = 1.0


@dataclass
class MergeResult:
    """Output of `focal_section_merge`.

    Attributes
    ----------
    merged : (H, W) float32
        All-in-focus image, reference frame and photometry (DN).
    index : (H, W) uint8
        Winning image per pixel (stack index).
    depth_mm : (H, W) float32 or None
        Depth from focus: distance from the reference camera along its axis (mm), when camera
        distances and the focus distance are known.
    sharpness_gain : float
        Mean sharpness of the merge over the mean sharpness of the reference image alone.
    depth_confidence : (H, W) float32 or None
        0..1 beside `depth_mm` (`depth_from_focus`): how decided the focus contest is there.
    photometry : list of Photometry or None
        The photometry each image was merged with (`photometry_through_map`), stack order.
    """

    merged: np.ndarray
    index: np.ndarray
    depth_mm: np.ndarray | None
    sharpness_gain: float
    depth_confidence: np.ndarray | None = None
    photometry: list[Photometry] | None = None


@dataclass
class Photometry:
    """``I_ref(x) = gain(x) * I_img(M(x)) + offset`` of one image of a merge.

    Attributes
    ----------
    gain : float
        At the frame's centre.
    offset : float
        DN.
    field : (5,) float64 or None
        The gain's quadratic terms over the frame (`gain_over_frame`), None for one gain.
    """

    gain: float
    offset: float
    field: np.ndarray | None = None

    def gain_over_frame(self, shape: tuple[int, int]) -> np.ndarray | float:
        """The gain at every pixel of a frame of `shape` (the scalar when there is no field)."""
        if self.field is None:
            return self.gain
        rows, cols = shape
        xn = ((np.arange(cols, dtype=np.float32) - (cols - 1) / 2) / (cols / 2))[None, :]
        yn = ((np.arange(rows, dtype=np.float32) - (rows - 1) / 2) / (rows / 2))[:, None]
        a, b, c, d, e = (np.float32(v) for v in self.field)
        return (np.float32(self.gain) + a * xn + b * yn + c * xn * xn + d * xn * yn
                + e * yn * yn).astype(np.float32)


def photometry_through_map(
    reference: np.ndarray,
    values: np.ndarray,
    *,
    gain: float = 1.0,
    offset: float = 0.0,
    trust: np.ndarray | None = None,
    saturation_dn: float | None = None,
    sigma_px: float = PHOTOMETRY_SIGMA_PX,
) -> Photometry:
    """The exposure of an image relative to the reference, fitted through its map.

    The registration fits the gain and offset through the homography, on images that differ
    in defocus and, on rough targets, in parallax: both attenuate the texture one image
    explains of the other, and the fitted gain comes out low by up to ~1 % (the offset
    compensating at the mean), which on bright texture costs more than the noise. Through the
    correspondence map, on both images low-passed by `sigma_px` (well past the defocus, which
    preserves the local mean), only the exposure remains. Where the local gain still varies
    over the frame by more than `mitk_ops.register.EXPOSURE_FIELD_TOLERANCE` (vignetting fixed
    to the camera: ``T(x) / T(M(x))``), it is a quadratic field over the frame, as in the
    registration. A Cauchy IRLS with a weak prior at the registration's gain (and zero field)
    keeps the fit well posed on scenes with little brightness variation at that scale.

    Parameters
    ----------
    reference : (H, W) array
        The reference image (DN).
    values : (H, W) float32
        The image sampled through its map on the reference grid, in its own DN (NaN unseen).
    gain, offset : float
        The registration's photometry: the start and the prior.
    trust : (H, W) array, optional
        Per-pixel trust in the reference grid (only pixels above 0.9 are fitted).
    saturation_dn : float, optional
        Pixels at or above it in either image are left out (clipped glints).
    sigma_px : float
        Low-pass scale, reference pixels.

    Returns
    -------
    Photometry
        The registration's own when fewer than 64 low-passed samples are usable, or when the
        fit would change the image's brightness by more than `PHOTOMETRY_MAX_CHANGE` of the
        reference's mean (a scene difference, not an exposure one).
    """
    from mitk_ops.register import CAUCHY_C, EXPOSURE_FIELD_TOLERANCE

    reference = np.asarray(reference, np.float32)
    valid = np.isfinite(values) & np.isfinite(reference)
    if saturation_dn is not None:
        valid &= (reference < saturation_dn) & (values < saturation_dn)
    if trust is not None:
        valid &= np.asarray(trust) > 0.9
    mask = valid.astype(np.float32)
    factor = PHOTOMETRY_REDUCTION

    def reduced(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, None, fx=1 / factor, fy=1 / factor, interpolation=cv2.INTER_AREA)

    sigma = sigma_px / factor
    weight = cv2.GaussianBlur(reduced(mask), (0, 0), sigma)
    ok = weight > 0.5
    if ok.sum() < 64:
        return Photometry(gain, offset)

    def low_passed(a: np.ndarray) -> np.ndarray:
        blurred = cv2.GaussianBlur(reduced(np.where(valid, a, 0).astype(np.float32)), (0, 0), sigma)
        return blurred[ok] / weight[ok]

    ref_lp, img_lp = low_passed(reference), low_passed(values)
    rows, cols = reference.shape
    ys, xs = np.nonzero(ok)
    # a reduced pixel j covers full pixels factor*j .. factor*j + factor - 1
    xn = (factor * xs + (factor - 1) / 2 - (cols - 1) / 2) / (cols / 2)
    yn = (factor * ys + (factor - 1) / 2 - (rows - 1) / 2) / (rows / 2)
    x, y = img_lp.astype(np.float64), ref_lp.astype(np.float64)
    correlated = 4 * np.pi * sigma**2

    def solve(columns: list[np.ndarray], prior: np.ndarray, spread: np.ndarray):
        design = np.stack(columns, 1)
        theta = prior.copy()
        for _ in range(8):
            residual = y - design @ theta
            scale = max(mad_sigma(residual), 0.25)
            w = 1.0 / (1.0 + (residual / (CAUCHY_C * scale)) ** 2)
            # MAP: the prior weighs as much as its spread says against the residual scale,
            # the samples counted by the independent ones among them (the low-pass
            # correlates ~4 pi sigma^2 neighbours)
            ridge = np.where(np.isfinite(spread), correlated * (scale / spread) ** 2, 0.0)
            normal = (design * w[:, None]).T @ design + np.diag(ridge)
            theta = np.linalg.solve(normal, (design * w[:, None]).T @ y + ridge * prior)
        return theta, y - design @ theta

    prior = np.array([gain, offset])
    spreads = np.array([PHOTOMETRY_GAIN_PRIOR, np.inf])
    theta, residual = solve([x, np.ones_like(x)], prior, spreads)
    registration = Photometry(gain, offset)

    def plausible(model: np.ndarray) -> bool:
        change = float(np.mean(np.abs(model - (gain * x + offset))))
        return change <= PHOTOMETRY_MAX_CHANGE * max(float(np.mean(np.abs(y))), 1e-6)

    if not plausible(theta[0] * x + theta[1]):
        return registration
    scalar = Photometry(float(theta[0]), float(theta[1]))

    def departure(model: np.ndarray) -> float:
        # the local gain's departure from the model, as in the registration's check
        return float(np.percentile(np.abs(y / np.maximum(model, 1e-6) - 1.0), 95))

    before = departure(theta[0] * x + theta[1])
    if before < EXPOSURE_FIELD_TOLERANCE:
        return scalar
    basis = [xn, yn, xn * xn, xn * yn, yn * yn]
    columns = [x, np.ones_like(x)] + [x * b for b in basis]
    theta, _ = solve(
        columns,
        np.concatenate([theta, np.zeros(5)]),
        np.concatenate([spreads, np.full(5, PHOTOMETRY_FIELD_PRIOR)]),
    )
    # vignetting is smooth: a field that leaves the local gain as uneven as it was is
    # something else (an undetected shadow's edge, a changed scene), and the one gain stays
    model = np.stack(columns, 1) @ theta
    if departure(model) > 0.5 * before or not plausible(model):
        return scalar
    return Photometry(float(theta[0]), float(theta[1]), theta[2:].astype(np.float64))


def resample_to_reference(
    image: np.ndarray,
    correspondence_map: np.ndarray,
    gain: float = 1.0,
    offset: float = 0.0,
) -> np.ndarray:
    """Image i resampled on the reference grid in the reference's photometry.

    Parameters
    ----------
    image : (H, W) array
        Original DN image.
    correspondence_map : (H, W, 2) float32
        Reference pixel -> (x, y) in `image`; NaN where unseen.
    gain, offset : float
        ``I_ref = gain * I_img + offset``.

    Returns
    -------
    resampled : (H, W) float32
        DN; NaN where the image does not see the reference pixel.
    """
    # bicubic: keeps the fine detail that the merge is for (bilinear would low-pass it)
    values = sample_through_map(image, correspondence_map, cv2.INTER_CUBIC)
    return (gain * values + offset).astype(np.float32)


def _check_inputs(images, maps, gains, offsets, reference_index) -> None:
    n = len(images)
    if n < 1:
        raise BadInputError("nothing to merge: no images")
    if not (len(maps) == len(gains) == len(offsets) == n):
        raise BadInputError("images, maps, gains and offsets must have the same length")
    if not 0 <= reference_index < n:
        raise BadInputError(f"reference index {reference_index} out of range 0..{n - 1}")
    shape = np.asarray(images[reference_index]).shape
    for i, (image, cmap) in enumerate(zip(images, maps, strict=True)):
        if np.asarray(image).shape != shape:
            raise BadInputError(f"image {i} has shape {np.asarray(image).shape}, reference {shape}")
        if cmap.shape != shape + (2,):
            raise BadInputError(f"map {i} has shape {cmap.shape}, expected {shape + (2,)}")
    if n > 255:
        raise BadInputError(f"at most 255 images can be merged, got {n}")


def focal_section_merge(
    images: list[np.ndarray],
    correspondence_maps: list[np.ndarray],
    gains: list[float],
    offsets: list[float],
    reference_index: int = 0,
    *,
    sharpness_sigma_px: float = 1.5,
    decision_sigma_px: float = 2.0,
    wide_sigma_px: float | None = 4.0,
    wide_tolerance: float = 0.1,
    blend_sigma_px: float = 1.0,
    camera_distances_mm: list[float] | None = None,
    focus_distance_mm: float | None = None,
    weights_ref: list[np.ndarray | None] | None = None,
    highlight_percentile: float | None = 99.5,
    refit_photometry: bool = True,
) -> MergeResult:
    """Merge a registered stack into one all-in-focus image.

    Parameters
    ----------
    images : list of (H, W) arrays
        Original DN images, stack order.
    correspondence_maps : list of (H, W, 2) float32
        Reference pixel -> location in image i (the reference's is the identity grid).
    gains, offsets : list of float
        Photometry of image i relative to the reference.
    reference_index : int
    sharpness_sigma_px : float
        Gaussian weight of the local variation (equation 10).
    decision_sigma_px : float
        The log-sharpness maps are smoothed with this before the per-pixel contest, so that
        one noisy pixel does not flip the winner.
    wide_sigma_px : float or None
        A second, wider window (reference pixels, Gaussian sigma) over which the sharpness is
        averaged, wider than the defocus halo of an edge: an image whose log of it is more
        than `wide_tolerance` below the best image's may not win the pixel (None: no such
        check).
    wide_tolerance : float
        Log units.
    blend_sigma_px : float
        Width of the soft transition between winners.
    camera_distances_mm : list of float, optional
        Camera distance to the target for each image (same axis); with `focus_distance_mm`
        gives the depth-from-focus map.
    focus_distance_mm : float, optional
        Object distance in best focus.
    weights_ref : list of (H, W) arrays in 0..1 or None, optional
        Per-image trust in the reference grid (e.g. 0 on that image's shadow boundary); a
        pixel's sharpness is multiplied by it.
    highlight_percentile : float or None
        The contest is blind above this percentile of the reference's intensity.
    refit_photometry : bool
        Fit each image's exposure again through its correspondence map
        (`photometry_through_map`), started from and held near `gains`, `offsets`; False
        merges with `gains`, `offsets` as given.

    Returns
    -------
    MergeResult
    """
    _check_inputs(images, correspondence_maps, gains, offsets, reference_index)
    n = len(images)
    shape = np.asarray(images[reference_index]).shape
    log_sharpness = np.empty((n,) + shape, np.float32)
    # half precision is plenty for a comparison at `wide_tolerance` (log units ~0..20)
    wide_sharpness = np.empty((n,) + shape, np.float16) if wide_sigma_px else None
    resampled = np.empty((n,) + shape, np.float32)

    ceiling = _highlight_ceiling(images[reference_index], highlight_percentile)
    with_depth = camera_distances_mm is not None and focus_distance_mm is not None
    contrast = np.empty((n,) + shape, np.float32) if with_depth else None
    shadowed = np.zeros((n,) + shape, bool) if with_depth and weights_ref is not None else None

    photometry = [Photometry(float(g), float(o)) for g, o in zip(gains, offsets, strict=True)]
    reference = gains[reference_index] * np.asarray(images[reference_index], np.float32) + (
        offsets[reference_index]
    )
    reference_trust = None if weights_ref is None else weights_ref[reference_index]

    def contest_entry(i: int) -> None:
        weights = None if weights_ref is None else weights_ref[i]
        # bicubic: keeps the fine detail that the merge is for (bilinear would low-pass it)
        values = sample_through_map(images[i], correspondence_maps[i], cv2.INTER_CUBIC)
        if refit_photometry and i != reference_index:
            trust = [w for w in (weights, reference_trust) if w is not None]
            photometry[i] = photometry_through_map(
                reference,
                values,
                gain=gains[i],
                offset=offsets[i],
                trust=np.minimum(*trust) if len(trust) == 2 else (trust[0] if trust else None),
                saturation_dn=saturation_level(
                    "auto", images[i], images[reference_index]
                ),
            )
        gain, offset = photometry[i].gain, photometry[i].offset
        gain_field = photometry[i].gain_over_frame(shape)
        resampled[i] = (gain_field * values + offset).astype(np.float32)

        sharp = sharpness_in_reference(
            images[i],
            correspondence_maps[i],
            gain,
            sharpness_sigma_px,
            # the same ceiling on the rock for every image: in its own photometry
            ceiling_dn=None if ceiling is None else (ceiling - offset) / gain,
        )
        if photometry[i].field is not None:  # sharpness scales with the local gain squared
            relative = np.square(gain_field / np.float32(gain))
            sharp = np.where(sharp >= 0, sharp * relative, sharp)
        if contrast is not None:
            # depth: the focus alone decides, not the light (the merge's shadow discount is
            # not applied; shadowed pixels are left out by `_leave_out_shadowed`). In the
            # reference's photometry, where every image has the reference's black level (in
            # their own, the offsets differ by as much as the focus changes S)
            contrast[i] = log_contrast(sharp, resampled[i])
            if weights is not None:
                contrast[i][weights < DEPTH_BAND_WEIGHT] = -np.inf
                shadowed[i] = weights < DEPTH_LIT_WEIGHT
        if weights is not None:
            sharp = np.where(sharp >= 0, sharp * weights, sharp)
        seen = sharp >= 0
        energy = np.maximum(sharp, 0)
        smoothed = cv2.GaussianBlur(_log_one_plus(energy), (0, 0), decision_sigma_px)
        log_sharpness[i] = np.where(seen, smoothed, -np.inf)
        if wide_sharpness is not None:
            # the variation over the wide window: the narrow one's mean over the rest of it
            # (normalised where the image does not see every pixel)
            spread = float(np.sqrt(max(wide_sigma_px**2 - sharpness_sigma_px**2, 0.25)))
            wide = cv2.GaussianBlur(energy, (0, 0), spread)
            if not seen.all():
                wide /= np.maximum(cv2.GaussianBlur(seen.astype(np.float32), (0, 0), spread), 1e-6)
            wide_sharpness[i] = np.where(seen, _log_one_plus(wide), -np.inf)

    map_in_threads(contest_entry, list(range(n)))

    def depth_map() -> tuple[np.ndarray | None, np.ndarray | None]:
        if contrast is None:
            return None, None
        if shadowed is not None:
            _leave_out_shadowed(contrast, shadowed)
        return depth_from_focus(contrast, camera_distances_mm, focus_distance_mm, reference_index)

    # the depth needs only the focus measures: it is computed beside the contest's decision
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mitk-depth") as pool:
        depth_job = pool.submit(depth_map)
        merged, index = _decide_and_blend(
            log_sharpness, wide_sharpness, wide_tolerance, resampled, camera_distances_mm,
            blend_sigma_px, reference_index,
        )
        depth, depth_confidence = depth_job.result()
    gain = float(
        np.mean(cv2.GaussianBlur(_variation_of(merged), (0, 0), 1.0))
        / max(float(np.mean(_variation_of(resampled[reference_index]))), 1e-12)
    )
    return MergeResult(
        merged=merged,
        index=index,
        depth_mm=depth,
        sharpness_gain=gain,
        depth_confidence=depth_confidence,
        photometry=photometry,
    )


def _decide_and_blend(
    log_sharpness: np.ndarray,
    wide_sharpness: np.ndarray | None,
    wide_tolerance: float,
    resampled: np.ndarray,
    camera_distances_mm: list[float] | None,
    blend_sigma_px: float,
    reference_index: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The contest's winner per pixel (cleaned) and the merged image blended from it."""
    n = log_sharpness.shape[0]
    if wide_sharpness is not None:
        # Off a strong edge a defocused image's ramp raises its variance in a small window
        # where the sharp images see a flat patch: it would win a band along every edge (a
        # halo of the edge's blur). Summed over a window wider than the defocus, which holds
        # the edge itself, blur only lowers the variation: an image that is not among the
        # sharpest there may not win.
        _drop_below_best(log_sharpness, wide_sharpness, wide_tolerance)
    # pixels the reference alone sees keep the reference
    index = _argmax_over_images(log_sharpness)
    # A median over focus *ranks* drops isolated winners (noise) and keeps boundaries; ranks,
    # not input positions, so that an unsorted stack is cleaned the same way. A winner that
    # does not see the pixel is not accepted from the median.
    order = (
        np.argsort(camera_distances_mm)[::-1] if camera_distances_mm is not None else np.arange(n)
    )
    rank_of = np.empty(n, np.uint8)
    rank_of[order] = np.arange(n, dtype=np.uint8)
    cleaned = order[cv2.medianBlur(rank_of[index], 5)].astype(np.uint8)
    cleaned_seen = np.take_along_axis(log_sharpness, cleaned[None].astype(np.intp), 0)[0]
    index = np.where(np.isfinite(cleaned_seen), cleaned, index).astype(np.uint8)
    return _blend(resampled, index, blend_sigma_px, reference_index), index


def _drop_below_best(values: np.ndarray, wide: np.ndarray, tolerance: float) -> None:
    """``values[wide < max(wide) - tolerance] = -inf`` (in place) for an (N, H, W) float16
    `wide`, exactly as in float16 arithmetic (numpy computes it through float32 and rounds
    the difference to float16), but one image plane at a time in float32: float16 array
    arithmetic and reductions over the outer axis are several times slower."""
    best = wide[0].astype(np.float32)
    scratch = np.empty_like(best)  # one buffer for every conversion: no new pages per plane
    for plane in wide[1:]:
        np.copyto(scratch, plane)
        np.maximum(best, scratch, out=best)
    best -= np.float32(np.float16(tolerance))
    threshold = best  # rounded to float16, as float16 arithmetic would
    np.copyto(threshold, best.astype(np.float16))
    below = np.empty(best.shape, bool)
    for value, plane in zip(values, wide, strict=True):
        np.copyto(scratch, plane)
        np.less(scratch, threshold, out=below)
        np.copyto(value, np.float32(-np.inf), where=below)


def _log_one_plus(values: np.ndarray) -> np.ndarray:
    """``log(1 + values)`` in float32 for values >= 0 (sharpness, DN^2): numpy's float32
    `np.log1p` has no vectorised path and costs ten times its `np.log`; the precision it
    keeps for values far below 1 does not matter to a contest between images."""
    out = np.add(values, np.float32(1.0), dtype=np.float32)
    return np.log(out, out=out)


def _leave_out_shadowed(contrast: np.ndarray, shadowed: np.ndarray) -> None:
    """Set the focus measure of shadowed pixels to -inf (in place) where at least
    `DEPTH_MIN_IMAGES` images see the pixel lit; elsewhere (a shadow in most of the stack)
    the shadowed images keep their say: the measure is blind to the light, only noisier."""
    lit = np.isfinite(contrast) & ~shadowed
    enough = np.count_nonzero(lit, axis=0) >= min(DEPTH_MIN_IMAGES, contrast.shape[0])
    for i in range(contrast.shape[0]):
        contrast[i][shadowed[i] & enough] = -np.inf


def _highlight_ceiling(reference: np.ndarray, percentile: float | None) -> float | None:
    """The reference's `percentile` of intensity (DN), above which the contest is blind."""
    if percentile is None:
        return None
    sample = np.asarray(reference)[::4, ::4]
    return float(np.percentile(sample[np.isfinite(sample)], percentile))


def _argmax_over_images(values: np.ndarray) -> np.ndarray:
    """``np.argmax(values, axis=0)`` as uint8 for an (N, H, W) stack without NaN (the first
    maximum wins), one image plane at a time: numpy's reduction over the outer axis of a
    C-ordered stack is several times slower."""
    best = values[0].copy()
    index = np.zeros(best.shape, np.uint8)
    for i in range(1, values.shape[0]):
        better = values[i] > best
        index[better] = i
        np.maximum(best, values[i], out=best)
    return index


def _focus_peak(
    curves: np.ndarray, k: np.ndarray, distances: np.ndarray, reach_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Camera distance of best focus per pixel and how sharply it is decided.

    Least squares of ``y = c0 + c1 x + c2 x^2`` with ``x`` the camera distance from the best
    image's (in mean stack steps) and ``y`` the focus measure, over the images within
    `reach_mm` of the best that see the pixel and whose measure is within
    `DEPTH_FIT_DROP_LOG` of its (the curve's top), always its stack neighbours; where that
    fit is not concave (a flat-topped curve), over the best
    image's stack neighbours alone. The vertex is kept within the
    fitted images. Where the best image ends the stack the peak is undecided (it may lie beyond
    the stack).

    Parameters
    ----------
    curves : (N, H, W) float32
        Smoothed log focus measure, far to near; -inf where unseen or without a say.
    k : (H, W) intp
        Index of the largest of `curves` per pixel.
    distances : (N,) float64
        Camera distances (mm), decreasing.
    reach_mm : float

    Returns
    -------
    camera_distance : (H, W) float64
        mm.
    strength : (H, W) float32
        ``-2 c2`` (log units per step^2); 0 where undecided.
    """
    n = curves.shape[0]
    # x in units of the mean step: the curvature then does not depend on the step's size
    step = float(np.mean(np.abs(np.diff(distances))))
    best = np.take_along_axis(curves, k[None], 0)[0].astype(np.float64)
    x = ((distances[:, None, None] - distances[k][None]) / step).astype(np.float32)
    neighbours = np.abs(np.arange(n)[:, None, None] - k[None]) <= 1
    near_top = (np.abs(x) <= reach_mm / step) & (curves >= best - DEPTH_FIT_DROP_LOG)
    wide_vertex, wide_c2 = _parabola_through(curves, best, x, near_top | neighbours)
    narrow_vertex, narrow_c2 = _parabola_through(curves, best, x, neighbours)
    wide = wide_c2 < 0
    vertex = np.where(wide, wide_vertex, narrow_vertex)
    c2 = np.where(wide, wide_c2, narrow_c2)
    # an end image's lead over its neighbour says the peak may lie beyond the stack, not
    # where: undecided, so that it takes its decided neighbourhood's depth (or none)
    decided = (c2 < 0) & (k > 0) & (k < n - 1)
    strength = np.where(decided, -2 * c2, 0.0)
    vertex = np.where(decided, vertex, 0.0)
    return distances[k] + step * vertex, strength.astype(np.float32)


def _parabola_through(
    curves: np.ndarray, best: np.ndarray, x: np.ndarray, include: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares parabola of `_focus_peak` through the images that `include` (N, H, W)
    selects and that see the pixel, `x` (N, H, W) their distance from the best image (steps).

    Returns
    -------
    vertex : (H, W) float64
        Kept within the fitted x; 0 where not concave.
    c2 : (H, W) float64
        0 where fewer than three images take part.
    """
    vertex = np.empty(best.shape)
    c2 = np.empty(best.shape)
    # per pixel, in bands of rows: the eight float64 sums of a band stay in the cache instead
    # of streaming through memory once per image and power
    rows = max(1, _PARABOLA_BAND_PIXELS // max(best.shape[1], 1))
    for top in range(0, best.shape[0], rows):
        band = slice(top, top + rows)
        vertex[band], c2[band] = _band_parabola(curves[:, band], best[band], x[:, band],
                                                include[:, band])
    return vertex, c2


# pixels per band of `_parabola_through` (its float64 sums: 8 x 8 bytes a pixel)
_PARABOLA_BAND_PIXELS = 1 << 14


def _band_parabola(
    curves: np.ndarray, best: np.ndarray, x: np.ndarray, include: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`_parabola_through` on one band of rows."""
    sums = np.zeros((5,) + best.shape)  # sum of x^p, p = 0..4
    moments = np.zeros((3,) + best.shape)  # sum of x^p y, p = 0..2
    low = np.zeros(best.shape)
    high = np.zeros(best.shape)
    for j in range(curves.shape[0]):
        use = include[j] & np.isfinite(curves[j])
        xj = np.where(use, x[j], 0.0)
        with np.errstate(invalid="ignore"):  # -inf - -inf where no image sees the pixel
            y = np.where(use, curves[j] - best, 0.0)
        power = use.astype(np.float64)
        for p in range(5):
            sums[p] += power
            if p < 3:
                moments[p] += power * y
            power = power * xj
        low = np.minimum(low, xj)
        high = np.maximum(high, xj)
    c1, c2 = _solve_parabola(sums, moments)
    c2 = np.where(sums[0] >= 3, c2, 0.0)
    concave = c2 < 0
    vertex = np.clip(np.where(concave, -c1 / np.where(concave, 2 * c2, -1.0), 0.0), low, high)
    return vertex, c2


def _solve_parabola(sums: np.ndarray, moments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(c1, c2)`` of the normal equations [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]] c = t per
    pixel, by Cramer's rule; zeros where they are singular (the intercept c0 is not needed:
    the vertex and the curvature are the fit's answer)."""
    s0, s1, s2, s3, s4 = sums
    t0, t1, t2 = moments
    # the cofactors of the first row, each computed once for the determinant and its column
    minor_0 = s2 * s4 - s3 * s3
    minor_1 = s1 * s4 - s3 * s2
    minor_2 = s1 * s3 - s2 * s2
    det = s0 * minor_0 - s1 * minor_1 + s2 * minor_2
    solvable = np.abs(det) > 1e-12
    det = np.where(solvable, det, 1.0)
    c1 = (s0 * (t1 * s4 - s3 * t2) - t0 * minor_1 + s2 * (s1 * t2 - t1 * s2)) / det
    c2 = (s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * minor_2) / det
    return tuple(np.where(solvable, c, 0.0) for c in (c1, c2))


def _variation_of(image: np.ndarray) -> np.ndarray:
    from mitk_ops.sharpness import local_variation

    return local_variation(np.nan_to_num(image), 1.5)


def _blend(resampled: np.ndarray, index: np.ndarray, sigma_px: float, reference_index: int):
    """Soft one-hot blend of the winners: weights are the winner masks smoothed by `sigma_px`.

    Images that do not see a pixel get no weight there; the reference always sees its own grid.
    """
    n = resampled.shape[0]
    total = np.zeros(index.shape, np.float32)
    weight_sum = np.zeros(index.shape, np.float32)
    for i in range(n):
        mask = (index == i).astype(np.float32)
        if not mask.any():
            continue
        weight = cv2.GaussianBlur(mask, (0, 0), sigma_px) if sigma_px > 0 else mask
        seen = np.isfinite(resampled[i])
        weight = np.where(seen, weight, 0.0)
        total += weight * np.nan_to_num(resampled[i])
        weight_sum += weight
    fallback = np.nan_to_num(resampled[reference_index])
    return np.where(weight_sum > 1e-6, total / np.maximum(weight_sum, 1e-6), fallback).astype(
        np.float32
    )


def depth_from_focus(
    focus_measure: np.ndarray,
    camera_distances_mm: list[float],
    focus_distance_mm: float,
    reference_index: int = 0,
    *,
    focus_sigma_px: float = 6.0,
    regularise_sigma_px: float = 10.0,
    min_contrast: float = 0.05,
    min_reach: float = 0.1,
    fit_reach_mm: float = DEPTH_FIT_REACH_MM,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (mm from the reference camera along its axis) of the sharpest focus per pixel.

    A surface point in focus in image k lies `focus_distance_mm` from camera k, i.e. at
    ``d_ref - d_k + focus_distance_mm`` from the reference camera. Per pixel:

    1. each image's focus measure (a log contrast, `mitk_ops.sharpness.log_contrast`: blind
       to the light, so that a shadow, vignetting or an exposure change that dims one image
       of a point does not move its depth) is averaged over `focus_sigma_px` (the focus
       curve of one pixel is noise; the relief is smooth on that scale);
    2. a parabola in camera distance, least-squares through the focus measure of every image
       within `fit_reach_mm` of the best one (at least its stack neighbours), gives the
       distance of best focus (a Gaussian focus curve is a parabola in log), its curvature
       the confidence: how sharply the contest is decided. An image without a say at the
       pixel (unseen, in shadow) leaves a gap the fit spans;
    3. positions are averaged over `regularise_sigma_px` with that confidence as weight
       (`mitk_ops.parallax.smooth_by_confidence`), so flat contests (low texture, a step
       well inside the depth of field) take their decided neighbourhood's depth instead of
       salt-and-pepper;
    4. NaN where no image is sharper than another by `min_contrast` (log units) within
       reach, or where the decided contests within reach weigh less than `min_reach`:
       nothing there to tell the depth by.

    Parameters
    ----------
    focus_measure : (N, H, W) float32
        Log focus measure per image, e.g. `mitk_ops.sharpness.log_contrast` (-inf where
        unseen or not to be used).
    camera_distances_mm : list of float, length N
    focus_distance_mm : float
    reference_index : int
    focus_sigma_px, regularise_sigma_px : float
        Gaussian sigmas (reference pixels) of steps 1 and 3.
    min_contrast : float
        Step 4's threshold on the spread of the focus measure over the stack.
    min_reach : float
        Step 4's threshold on the Gaussian-weighted confidence around a pixel.
    fit_reach_mm : float
        Step 2's reach along the axis from the best image (mm).

    Returns
    -------
    depth : (H, W) float32
        mm; NaN where undecided.
    confidence : (H, W) float32
        0..1: the local weight of decided contests (1 = as decided as the median pixel).
    """
    from mitk_ops.parallax import smooth_by_confidence

    n = focus_measure.shape[0]
    distances = np.asarray(camera_distances_mm, np.float64)
    if distances.shape != (n,):
        raise BadInputError(f"need {n} camera distances, got {distances.shape}")
    reference_distance = distances[reference_index]
    # neighbours in focus are neighbours in distance: work far to near whatever the input order
    order = np.argsort(distances)[::-1]
    distances = distances[order]
    curves = np.empty(focus_measure.shape, np.float32)
    for j, i in enumerate(order):
        seen = np.isfinite(focus_measure[i]).astype(np.float32)
        values = np.where(seen > 0, focus_measure[i], 0.0).astype(np.float32)
        weight = cv2.GaussianBlur(seen, (0, 0), focus_sigma_px)
        mean = cv2.GaussianBlur(values, (0, 0), focus_sigma_px) / np.maximum(weight, 1e-6)
        curves[j] = np.where(seen > 0, mean, -np.inf)
    k = _argmax_over_images(curves).astype(np.intp)
    if n >= 3:
        camera_distance, strength = _focus_peak(curves, k, distances, fit_reach_mm)
    else:
        camera_distance = distances[k]
        with np.errstate(invalid="ignore"):
            spread = np.nan_to_num(
                curves.max(axis=0) - curves.min(axis=0), posinf=0.0, neginf=0.0
            )
        strength = spread if n == 2 else np.ones(k.shape, np.float32)
    strength = np.clip(np.nan_to_num(strength, nan=0.0), 0.0, None).astype(np.float32)
    typical = float(np.median(strength[strength > 0])) if np.any(strength > 0) else 1.0
    confidence = np.clip(strength / max(typical, 1e-12), 0.0, 1.0).astype(np.float32)
    # relative to the reference camera, so that float32 keeps the distances' fine digits
    relative = (camera_distance - reference_distance).astype(np.float32)
    smoothed = smooth_by_confidence(relative[..., None], confidence, regularise_sigma_px)[..., 0]
    with np.errstate(invalid="ignore"):
        spread = np.nan_to_num(
            np.max(curves, axis=0) - np.min(np.where(np.isfinite(curves), curves, np.inf), axis=0),
            nan=0.0,
            posinf=0.0,
            neginf=0.0,  # no image sees the pixel (or may say): no spread, not -3e38
        )
    reach = cv2.GaussianBlur(confidence, (0, 0), regularise_sigma_px)
    spread_near = cv2.GaussianBlur(spread.astype(np.float32), (0, 0), regularise_sigma_px)
    # nothing decided within reach (a featureless patch), or no image sharper than another
    # anywhere near (a stack stepping well inside its depth of field)
    undecided = (reach < min_reach) | (spread_near < min_contrast)
    depth = focus_distance_mm - np.clip(smoothed, distances[-1] - reference_distance,
                                        distances[0] - reference_distance)
    depth = np.where(undecided, np.nan, depth)
    return depth.astype(np.float32), np.where(undecided, 0.0, np.clip(reach, 0, 1)).astype(
        np.float32
    )

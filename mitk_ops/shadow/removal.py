"""All stages at once: `remove_shadow`."""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.imageio import saturation_level
from mitk_ops.shadow.correction import ShadowCorrection, correct_shadow
from mitk_ops.shadow.detection import detect_shadow
from mitk_ops.shadow.labelling import FULL_FRAME_PX, absorb_small_regions, label_shadow
from mitk_ops.shadow.matting import FAINT_TEXTURE, fine_texture_contrast
from mitk_ops.shadow.mixture import MixtureFit, fit_histogram_mixture
from mitk_ops.shadow.seam import SEAM_CAUTION, SEAM_VISIBLE, seam_visibility

# --------------------------------------------------------------------------- all of it


@dataclass(frozen=True)
class ShadowResult:
    """Outcome of `remove_shadow`.

    Attributes
    ----------
    has_shadow : bool
        False for images without a detectable cast shadow (then `mask` is all False,
        `matte` all 0 and `corrected` the input); `params["reason"]` says why.
    mask : (H, W) bool ndarray
        True = shadow (the matte's 0.5 level).
    matte : (H, W) float32 ndarray
        0 lit .. 1 full shadow.
    corrected : (H, W) float32 ndarray
        DN.
    params : dict
        JSON-serialisable: mixture, labelling, correction, the seam's visibility
        (``params["seam"]``), pixel classes, timings.
    caution : str or None
        Set when the corrected boundary still shows (`seam_visibility` above
        `SEAM_CAUTION`): the correction is kept, with this said about it.
    """

    has_shadow: bool
    mask: np.ndarray
    matte: np.ndarray
    corrected: np.ndarray
    params: dict
    caution: str | None = None


# matte methods of `remove_shadow`: "auto" is the band matte on a faint texture, else the
# outline fit, or the band matte where the outline fit's corrected boundary shows
REMOVAL_MATTE_METHODS = ("auto", "outline", "band")


# the fitted matte's shadow overlaps the cut it was fitted from by at least this much (IoU);
# below it, the outline fit is checked against the band matte
MIN_CUT_AGREEMENT = 0.8


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks (1 for two empty masks)."""
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def default_label_binning(shape) -> int:
    """`remove_shadow`'s default `label_shadow` binning for a frame of `shape`: 2 for a full
    MI frame (768 px and more), 1 below."""
    return 2 if min(shape) >= FULL_FRAME_PX else 1


def remove_shadow(
    image: np.ndarray,
    *,
    smoothness: float = 16.0,
    saturation_dn: float | str | None = "auto",
    missing_dn: float | None = 0.0,
    border_px: int = 4,
    min_region_fraction: float = 0.01,
    window_px: float = 32.0,
    label_binning: int | None = None,
    matte_method: str = "auto",
    labels: np.ndarray | None = None,
    labels_from: str = "",
) -> ShadowResult:
    """Detect the cast shadow, label it and correct it (all steps of this module).

    Parameters
    ----------
    image : (H, W) array
        DN (any real dtype).
    smoothness : float
        Prior strength of `label_shadow`.
    saturation_dn : float, "auto" or None
        Pixels at or above this level are clipped: lit, and not used in fits (see
        `mitk_ops.imageio.saturation_level`; "auto": the plateau a clipped sensor leaves).
    missing_dn : float or None
        Value of missing pixels (MI products use 0): no evidence, left unchanged.
    border_px : int
        Outer rows and columns not used as evidence (the MI's edge columns are artefacts).
    min_region_fraction : float
        Regions smaller than this fraction of the frame are not cast shadow (or cast light).
    window_px : float
        See `estimate_matte`.
    label_binning : int, optional
        `label_shadow`'s binning; by default 2 for frames of 768 px and more (a full MI
        frame), 1 below. The cut only seeds the boundary, which is refitted to sub-pixel
        precision on the full-resolution image.
    matte_method : str
        One of `REMOVAL_MATTE_METHODS`. "outline": a polygonal outline and a Gaussian
        penumbra, fitted (best on the arm's straight edges); "band": no outline or profile
        model (better on curved outlines and penumbrae of other shapes or varying width,
        docs/shadow.md); "auto" (default): the outline fit, and the band matte instead where
        the outline fit's corrected boundary still shows (`seam_visibility` above
        `SEAM_VISIBLE`) and the band matte's shows less; on a faint texture
        (`mitk_ops.shadow.matting.FAINT_TEXTURE`) the band matte directly (the outline fit
        where the band matte cannot be fitted). Where the seam cannot be measured (NaN: a
        shadow too small or too close to the frame's edge for its profiles) the first
        choice stands, uncautioned.
    labels : (H, W) bool array, optional
        The shadow already labelled (True), e.g. from the stack's other frames
        (`mitk_ops.process.process_stack`): detection and labelling are skipped, and the
        correction and matte are fitted from these labels.
    labels_from : str
        Where `labels` came from (kept in ``params["detection"]["labels_from"]``).

    Returns
    -------
    ShadowResult
        ``has_shadow=False`` with a reason for flat, unimodal (including fully shadowed)
        images, bimodal textures (`detect_shadow`: grains, joints, veins, darker materials),
        or when the labelling finds no region big enough: no invented shadow.

    Raises
    ------
    BadInputError
        Not a 2-D array, or non-finite pixels.

    Examples
    --------
    >>> from mitk_ops.simulate_shadow import shadowed_scene
    >>> scene = shadowed_scene((256, 256), seed=1)
    >>> result = remove_shadow(scene.observed)
    >>> result.has_shadow, float(np.mean(result.mask == (scene.matte >= 0.5))) > 0.99
    (True, True)
    >>> before = np.abs(scene.observed - scene.lit).mean()
    >>> bool(np.abs(result.corrected - scene.lit).mean() < 0.25 * before)
    True
    """
    t_start = time.perf_counter()
    if matte_method not in REMOVAL_MATTE_METHODS:
        raise ValueError(
            f"unknown matte method {matte_method!r}; choose one of {REMOVAL_MATTE_METHODS}"
        )
    image = np.asarray(image)
    if image.ndim != 2:
        raise BadInputError(f"expected a 2-D image, got shape {image.shape}")
    image = image.astype(np.float32)
    if not np.isfinite(image).all():
        raise BadInputError(f"{int((~np.isfinite(image)).sum())} pixels are NaN or infinite")
    timings: dict[str, float] = {}

    valid = np.ones(image.shape, bool)
    missing = (image == np.float32(missing_dn)) if missing_dn is not None else np.zeros_like(valid)
    level = saturation_level(saturation_dn, image[~missing] if missing.any() else image)
    saturated = (image >= np.float32(level)) if level is not None else np.zeros_like(valid)
    valid &= ~missing & ~saturated
    if border_px > 0 and min(image.shape) > 4 * border_px:
        border = np.ones(image.shape, bool)
        border[border_px:-border_px, border_px:-border_px] = False
        valid &= ~border
    params: dict = {
        "pixels": {
            "total": int(image.size),
            "saturated": int(saturated.sum()),
            "saturation_dn": level,
            "missing": int(missing.sum()),
            "border_px": int(border_px),
        },
        "parameters": {
            "smoothness": smoothness,
            "saturation_dn": saturation_dn,
            "missing_dn": missing_dn,
            "border_px": border_px,
            "min_region_fraction": min_region_fraction,
            "window_px": window_px,
            "label_binning": label_binning,
            "matte_method": matte_method,
        },
    }

    def no_shadow(reason: str, fit: MixtureFit | None = None) -> ShadowResult:
        timings["total"] = time.perf_counter() - t_start
        params.update(
            has_shadow=False,
            reason=reason,
            shadow_fraction=0.0,
            mixture=None if fit is None else fit.to_dict(),
            correction=None,
            timings_s={k: round(v, 4) for k, v in timings.items()},
        )
        return ShadowResult(
            has_shadow=False,
            mask=np.zeros(image.shape, bool),
            matte=np.zeros(image.shape, np.float32),
            corrected=image.copy(),
            params=params,
        )

    fit = None
    if labels is None:
        t0 = time.perf_counter()
        detection = detect_shadow(
            image,
            valid=valid,
            saturated=saturated,
            smoothness=smoothness,
            min_region_fraction=min_region_fraction,
        )
        timings["detection"] = time.perf_counter() - t0
        params["detection"] = detection.to_dict()
        if not detection.has_shadow:
            return no_shadow(f"no shadow: {detection.reason}", detection.mixture)

        t0 = time.perf_counter()
        evidence_image = image
        fit = fit_histogram_mixture(image, valid)
        if "texture_px" in detection.evidence:
            # the shadow was told from a bimodal texture only with the texture averaged out: the
            # labelling sees the same smoothed frame (its modes are the light's, not the grains')
            evidence_image = cv2.GaussianBlur(image, (0, 0), detection.evidence["texture_px"])
            fit = fit_histogram_mixture(evidence_image, valid)
        elif not fit.is_bimodal and "smoothed_px" in detection.evidence:
            # the detection needed a smoothed frame to see the two modes: so does the labelling
            # (the cut only seeds the boundary; the matte is fitted on the image itself)
            evidence_image = cv2.GaussianBlur(image, (0, 0), detection.evidence["smoothed_px"])
            fit = fit_histogram_mixture(evidence_image, valid)
        timings["mixture"] = time.perf_counter() - t0
        if not fit.is_bimodal:
            return no_shadow(f"no shadow: {fit.reason}", fit)

        t0 = time.perf_counter()
        if label_binning is None:
            label_binning = default_label_binning(image.shape)
        params["parameters"]["label_binning"] = label_binning
        labels = label_shadow(
            evidence_image, fit, smoothness, valid=valid, saturated=saturated, binning=label_binning
        )
        min_area = int(min_region_fraction * image.size)
        labels = absorb_small_regions(labels, min_area)
        timings["labelling"] = time.perf_counter() - t0
    else:
        # labelled elsewhere (the stack's other frames): only the correction is fitted here
        labels = np.asarray(labels, bool)
        if labels.shape != image.shape:
            raise BadInputError(f"labels {labels.shape} and image {image.shape} differ in shape")
        min_area = int(min_region_fraction * image.size)
        params["detection"] = {"has_shadow": True, "reason": "", "labels_from": labels_from}
        params["parameters"]["label_binning"] = None
    shadow_fraction = float(labels.mean())
    params["labelling"] = {
        "smoothness": smoothness,
        "binning": params["parameters"]["label_binning"],
        "cut_shadow_fraction": shadow_fraction,
        "min_region_px": min_area,
    }
    if shadow_fraction * image.size < min_area or (1 - shadow_fraction) * image.size < min_area:
        side = "lit" if shadow_fraction > 0.5 else "shadowed"
        return no_shadow(f"no shadow: no {side} region of at least {min_area} px", fit)

    t0 = time.perf_counter()
    method = matte_method
    texture = None
    if matte_method == "auto":
        # on a faint texture the outline fit's seam showed on every tuning scene and the band
        # matte's less (docs/shadow.md): it is not tried there
        texture = _texture_beside_the_edge(image, labels, valid)
        method = "band" if texture < FAINT_TEXTURE else "outline"

    def band_matte() -> ShadowCorrection | None:
        # a try of the band matte beside another: its rings start beyond its wider band, and
        # a small or cornered shadow can leave too few pixels there
        try:
            return correct_shadow(image, labels, valid=valid, window_px=window_px,
                                  matte_method="band")
        except BadInputError:
            return None

    try:
        band = correction = None
        if matte_method == "auto" and method == "band":
            band = correction = band_matte()
            if correction is None:
                method = "outline"
        if correction is None:
            correction = correct_shadow(
                image, labels, valid=valid, window_px=window_px, matte_method=method
            )
        agreement = _overlap(correction.matte >= 0.5, labels)
        if method == "outline" and agreement < MIN_CUT_AGREEMENT:
            # the outline fit left the cut it started from: on a high-contrast texture (bimodal
            # grains) its lines can follow the texture's edges; the band matte, which keeps
            # the cut's shape, is taken instead when it stays closer to the cut
            band = band_matte()
            band_agreement = _overlap(band.matte >= 0.5, labels) if band else 0.0
            params["matte_fallback"] = {
                "outline_cut_iou": round(agreement, 4),
                "band_cut_iou": round(band_agreement, 4) if band else None,
                "used": "band" if band_agreement > agreement else "outline",
            }
            if band_agreement > agreement:
                correction, agreement, method = band, band_agreement, "band"
        visibility = seam_visibility(correction.corrected, correction.matte >= 0.5, valid=valid)
        seam = {"matte": method, "visibility": _rounded(visibility)}
        if texture is not None:
            seam["texture"] = _rounded(texture)
        if matte_method == "auto" and method == "outline" and visibility > SEAM_VISIBLE:
            # the polygon and its Gaussian penumbra do not fit this edge: the band matte,
            # which assumes neither, is tried (or the cut check's reused), and the boundary
            # that shows less is kept
            band = band or band_matte()
            band_visibility = (seam_visibility(band.corrected, band.matte >= 0.5, valid=valid)
                               if band else float("nan"))
            seam.update(outline_visibility=_rounded(visibility),
                        band_visibility=_rounded(band_visibility))
            if band_visibility < visibility:
                correction, visibility, method = band, band_visibility, "band"
                agreement = _overlap(correction.matte >= 0.5, labels)
                if "matte_fallback" in params:
                    params["matte_fallback"]["used"] = "band"
            seam.update(matte=method, visibility=_rounded(visibility))
        params["seam"] = seam
        params["labelling"]["matte_cut_iou"] = round(agreement, 4)
    except BadInputError as exc:
        return no_shadow(f"no shadow: {exc.problem}", fit)
    timings["correction"] = time.perf_counter() - t0
    caution = None
    if visibility > SEAM_CAUTION:
        caution = (
            f"the corrected shadow boundary still shows: its profile residual is "
            f"{visibility:.1f}x the texture's own ({method} matte; caution above "
            f"{SEAM_CAUTION:g}x)"
        )
        params["seam"]["caution"] = caution

    corrected = correction.corrected
    if missing.any():
        corrected[missing] = image[missing]  # missing data stays missing
    timings["total"] = time.perf_counter() - t_start
    mask = correction.matte >= 0.5
    params.update(
        has_shadow=True,
        reason="",
        shadow_fraction=float(mask.mean()),
        mixture=None if fit is None else fit.to_dict(),
        correction=correction.to_dict(),
        timings_s={k: round(v, 4) for k, v in timings.items()},
    )
    return ShadowResult(
        has_shadow=True, mask=mask, matte=correction.matte, corrected=corrected, params=params,
        caution=caution,
    )


def _texture_beside_the_edge(image: np.ndarray, labels: np.ndarray, valid: np.ndarray) -> float:
    """`fine_texture_contrast` of the pixels 16-64 px either side of the cut's boundary."""
    lit, shadow = (~labels).astype(np.uint8), labels.astype(np.uint8)
    from_shadow = cv2.distanceTransform(lit, cv2.DIST_L2, 3)
    from_light = cv2.distanceTransform(shadow, cv2.DIST_L2, 3)
    lit_side = (from_shadow > 16) & (from_shadow <= 64) & valid
    shadow_side = (from_light > 16) & (from_light <= 64) & valid
    if lit_side.sum() < 100 or shadow_side.sum() < 100:
        return float("inf")
    return fine_texture_contrast(image, lit_side, shadow_side)


def _rounded(value: float) -> float | None:
    """A figure for the JSON record: 3 decimals, None for NaN (no usable profile)."""
    return round(float(value), 3) if np.isfinite(value) else None

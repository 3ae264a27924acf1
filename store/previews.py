"""8-bit browser previews of a stack's products, with the stretch stated (docs/design.md).

The publish step calls `publish_previews` once per stack; the browser only reads what it wrote.
All frames of a stack (original, registered, parallax removed, merged) share *one* stretch, so
flipping between them in the browser compares like with like: a brighter frame is brighter
data, not a different stretch.

Layout of ``<stack>/previews/``::

    original_<i>.png, registered_<i>.png, parallax_<i>.png    i = 0..n-1, stack order
    merged.png, thumbnail.png, parallax_magnitude.png, depth_index.png
    depth_mm.png, shadow_mask.png                              (when given)
    previews.json   {"n_images", "stretch": {group: {...}}, "files": {name: {path, sha256, kind}}}

Previews with the same bytes (the reference's original, registered and parallax-removed frames;
a merge no larger than its thumbnail) are one file under several names (hard links).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from schemas.provenance import Provenance
from schemas.store import PreviewFile, PreviewIndex
from store.atomic import encode_png, sha256_bytes, write_bytes_atomic, write_json_atomic
from store.layout import StackPaths

if TYPE_CHECKING:
    from store.catalog import Catalog

__all__ = [
    "PREVIEWS_JSON",
    "THUMBNAIL_SIZE",
    "compute_stretch",
    "apply_stretch",
    "make_preview",
    "publish_previews",
    "write_stack_previews",
    "read_previews",
]

PREVIEWS_JSON = "previews.json"
THUMBNAIL_SIZE = 256  # longest side of thumbnail.png, px (sol pages show dozens of them)

StretchSource = Literal["merged", "reference", "all"]


def compute_stretch(
    array: np.ndarray,
    low_pct: float = 0.5,
    high_pct: float = 99.5,
    *,
    units: str = "DN",
    low: float | None = None,
) -> dict[str, Any]:
    """Percentile stretch limits of an image, as a JSON-ready record.

    Parameters
    ----------
    array : ndarray
        Image values; NaN and infinities are ignored.
    low_pct, high_pct : float
        Percentiles mapped to 0 and 255.
    units : str
        Units of `array` (stated in the record).
    low : float, optional
        Fixed lower limit instead of the `low_pct` percentile (e.g. 0 for magnitudes).

    Returns
    -------
    stretch : dict
        ``{"method": "percentile", "low_pct", "high_pct", "low", "high", "units",
        "nan_value": 0}``; 8-bit value = round(255 * clip((v - low) / (high - low), 0, 1)).
    """
    if not 0 <= low_pct < high_pct <= 100:
        raise BadInputError(f"need 0 <= low_pct < high_pct <= 100, got {low_pct}, {high_pct}")
    values = np.asarray(array, dtype=np.float64)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        lo, hi = 0.0, 1.0
    else:
        lo_p, hi_p = np.percentile(finite, [low_pct, high_pct])
        lo = float(lo_p) if low is None else float(low)
        hi = float(hi_p)
    if not hi > lo:
        hi = lo + 1.0  # a flat image: show it black rather than divide by zero
    return {
        "method": "percentile",
        "low_pct": float(low_pct) if low is None else None,
        "high_pct": float(high_pct),
        "low": lo,
        "high": hi,
        "units": units,
        "nan_value": 0,
    }


def apply_stretch(array: np.ndarray, stretch: dict[str, Any]) -> np.ndarray:
    """Map `array` to uint8 with a stretch record's ``low``/``high`` (NaN -> ``nan_value``)."""
    values = np.asarray(array, dtype=np.float32)
    lo, hi = float(stretch["low"]), float(stretch["high"])
    scaled = (values - lo) * (255.0 / (hi - lo))
    out = np.rint(np.clip(scaled, 0.0, 255.0))
    out[~np.isfinite(values)] = stretch.get("nan_value", 0)
    return out.astype(np.uint8)


def make_preview(
    array: np.ndarray, low_pct: float = 0.5, high_pct: float = 99.5
) -> tuple[np.ndarray, dict[str, Any]]:
    """8-bit percentile-stretched preview of an image.

    Parameters
    ----------
    array : (H, W) ndarray
        Image in its own units (DN for MI frames).
    low_pct, high_pct : float
        Percentiles of the finite values mapped to 0 and 255.

    Returns
    -------
    preview : (H, W) uint8 ndarray
        NaN pixels are 0.
    stretch : dict
        The stretch used (see `compute_stretch`).

    Examples
    --------
    >>> img = np.linspace(0, 4095, 100, dtype=np.float32).reshape(10, 10)
    >>> preview, stretch = make_preview(img, 0, 100)
    >>> int(preview.min()), int(preview.max()), stretch["high"]
    (0, 255, 4095.0)
    """
    stretch = compute_stretch(array, low_pct, high_pct)
    return apply_stretch(array, stretch), stretch


def _linear(low: float, high: float, units: str) -> dict[str, Any]:
    return {"method": "linear", "low": float(low), "high": float(high), "units": units}


def publish_previews(
    stack_paths: StackPaths,
    originals: Sequence[np.ndarray],
    registered: Sequence[np.ndarray],
    deparallaxed: Sequence[np.ndarray],
    merged: np.ndarray,
    parallax_magnitude: np.ndarray,
    depth_index: np.ndarray,
    depth_mm: np.ndarray | None = None,
    shadow_mask: np.ndarray | None = None,
    stretch_from: StretchSource = "merged",
    *,
    low_pct: float = 0.5,
    high_pct: float = 99.5,
    provenance: Provenance | None = None,
    catalog: Catalog | None = None,
) -> PreviewIndex:
    """Write every browser preview of a stack and its ``previews.json``.

    Parameters
    ----------
    stack_paths : StackPaths
        The stack; files go to ``stack_paths.previews``.
    originals, registered, deparallaxed : sequence of (H, W) ndarray
        The n input frames as taken, registered to the reference, and registered with parallax
        removed; stack order (reference first), DN.
    merged : (H, W) ndarray
        The focal section merge, DN.
    parallax_magnitude : (H, W) ndarray
        Parallax magnitude in px (stretched from 0 to its `high_pct` percentile).
    depth_index : (H, W) integer ndarray
        Index of the winning image per pixel (0 -> black, n-1 -> white).
    depth_mm : (H, W) ndarray, optional
        Depth from focus in mm (percentile stretch).
    shadow_mask : (H, W) ndarray, optional
        Non-zero = shadow (written as 255).
    stretch_from : {'merged', 'reference', 'all'}
        Which data set the one stretch shared by all frames: the merge (default), the
        registered reference, or every frame together.
    low_pct, high_pct : float
        Percentiles of the stretch.
    provenance : Provenance, optional
        Passed to the writes (the previews derive from products whose provenance is recorded).
    catalog : Catalog, optional
        When given, every preview is recorded as a product of kind ``preview_<kind>``.

    Returns
    -------
    PreviewIndex
        What was written to ``previews.json``.
    """
    n = len(registered)
    if n == 0 or len(originals) != n or len(deparallaxed) != n:
        raise BadInputError(
            f"need n >= 1 frames of each kind, got {len(originals)} originals, {n} registered, "
            f"{len(deparallaxed)} parallax removed"
        )
    sources = {
        "merged": merged,
        "reference": registered[0],
        "all": np.concatenate([np.ravel(a) for a in (*originals, *registered, *deparallaxed)]),
    }
    if stretch_from not in sources:
        raise BadInputError(
            f"stretch_from must be one of {', '.join(sources)}, got {stretch_from!r}"
        )
    frames = compute_stretch(sources[stretch_from], low_pct, high_pct)
    frames["source"] = stretch_from
    stretch: dict[str, dict[str, Any]] = {
        "frames": frames,
        "parallax_magnitude": compute_stretch(parallax_magnitude, 0, high_pct, units="px", low=0),
        "depth_index": _linear(0, max(n - 1, 1), "index"),
    }

    images: list[tuple[str, str, np.ndarray]] = []  # (name, kind, uint8 pixels)
    for kind, prefix, stack in (
        ("original", "original", originals),
        ("registered", "registered", registered),
        ("deparallaxed", "parallax", deparallaxed),
    ):
        images += [(f"{prefix}_{i}", kind, apply_stretch(a, frames)) for i, a in enumerate(stack)]
    merged8 = apply_stretch(merged, frames)
    images.append(("merged", "merged", merged8))
    images.append(("thumbnail", "thumbnail", _thumbnail(merged8)))
    images.append(
        (
            "parallax_magnitude",
            "parallax_magnitude",
            apply_stretch(parallax_magnitude, stretch["parallax_magnitude"]),
        )
    )
    images.append(
        ("depth_index", "depth_index", apply_stretch(depth_index, stretch["depth_index"]))
    )
    if depth_mm is not None:
        stretch["depth_mm"] = compute_stretch(depth_mm, low_pct, high_pct, units="mm")
        images.append(("depth_mm", "depth_mm", apply_stretch(depth_mm, stretch["depth_mm"])))
    if shadow_mask is not None:
        stretch["shadow_mask"] = {"method": "binary", "shadow_value": 255, "lit_value": 0}
        mask8 = np.where(np.asarray(shadow_mask) > 0, 255, 0).astype(np.uint8)
        images.append(("shadow_mask", "shadow_mask", mask8))

    files: dict[str, PreviewFile] = {}
    first_with: dict[str, Path] = {}  # sha256 -> the first preview written with those bytes
    for name, kind, pixels in images:
        path = stack_paths.previews / f"{name}.png"
        data = encode_png(pixels)
        sha256 = sha256_bytes(data)
        first = first_with.setdefault(sha256, path)
        if first == path or not _linked(first, path, sha256):
            write_bytes_atomic(path, data, provenance=provenance, allow_replace=True)
        files[name] = PreviewFile(path=stack_paths.relative(path), sha256=sha256, kind=kind)
    index = PreviewIndex(n_images=n, stretch=stretch, files=files)
    write_json_atomic(stack_paths.previews / PREVIEWS_JSON, index, allow_replace=True)
    if catalog is not None:
        for entry in files.values():
            catalog.record_product(
                entry.path,
                entry.sha256,
                f"preview_{entry.kind}",
                stack_id=stack_paths.stack_id,
                step="publish",
                provenance=provenance,
            )
    return index


#: The name the pipeline notes use for the same helper.
write_stack_previews = publish_previews


def _linked(source: Path, target: Path, sha256: str) -> bool:
    """Make `target` a hard link of `source` (same bytes: the reference's registered and
    parallax frames are its original, a small merge its own thumbnail), atomically.

    Returns False where the file system has no hard links (the caller writes a copy). A
    `target` already holding these bytes is left alone.
    """
    if target.exists() and sha256_file(target) == sha256:
        return True
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
    try:
        os.link(source, tmp)
    except OSError:
        return False
    try:
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return True


def read_previews(stack_paths: StackPaths) -> PreviewIndex | None:
    """The stack's ``previews.json``, or None if it has no previews (yet)."""
    path = stack_paths.previews / PREVIEWS_JSON
    if not path.is_file():
        return None
    return PreviewIndex.model_validate_json(path.read_bytes())


def _thumbnail(preview: np.ndarray, size: int = THUMBNAIL_SIZE) -> np.ndarray:
    height, width = preview.shape[:2]
    scale = size / max(height, width)
    if scale >= 1:
        return preview
    # INTER_AREA averages the source pixels: no aliasing on the fine MI texture.
    new_size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(preview, new_size, interpolation=cv2.INTER_AREA)

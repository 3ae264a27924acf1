"""Atomic, content-checked writes of products (docs/design.md: temp file + rename).

A reader (the browser, another worker) never sees a half-written file, and a crash leaves at
most a hidden ``.tmp`` file. An existing product is only replaced when its content differs
*and* the caller passes a provenance record for the new content; the same content is not
rewritten at all (its mtime is left alone), so an idempotent rerun touches nothing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel

from mitk_ops.errors import MitkError
from mitk_ops.files import atomic_write_bytes, sha256_file
from mitk_ops.imageio import encode_tiff
from schemas.provenance import Provenance

__all__ = [
    "ProductConflictError",
    "WriteResult",
    "sha256_bytes",
    "sha256_file",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_tiff_atomic",
    "write_png_atomic",
    "encode_json",
    "encode_tiff",
    "encode_png",
]

#: zlib level of PNG products and previews (see `encode_png`; 1-3 ignore the strategy).
PNG_LEVEL = 4

WriteStatus = Literal["written", "unchanged", "replaced"]


class ProductConflictError(MitkError):
    """An existing product would be overwritten with different content and no new provenance."""


@dataclass(frozen=True)
class WriteResult:
    """Outcome of an atomic write.

    Attributes
    ----------
    path : Path
        The file written (or left alone).
    sha256 : str
        Hex SHA-256 of the file's content after the call.
    status : {'written', 'unchanged', 'replaced'}
        ``written``: the file did not exist; ``unchanged``: it already held these bytes and was
        not touched; ``replaced``: it held other bytes and was replaced (provenance given).
    """

    path: Path
    sha256: str
    status: WriteStatus


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of `data`."""
    return hashlib.sha256(data).hexdigest()


def write_bytes_atomic(
    path: str | Path,
    data: bytes,
    *,
    provenance: Provenance | None = None,
    allow_replace: bool = False,
) -> WriteResult:
    """Write `data` to `path` atomically, never silently changing an existing product.

    Parameters
    ----------
    path : str or Path
        Destination; parent folders are created.
    data : bytes
        The complete new content.
    provenance : Provenance, optional
        The record of how the new content was made. Required to replace a file whose content
        differs; the caller is responsible for storing it (see `store.manifest`).
    allow_replace : bool
        For bookkeeping files that *are* records (``manifest.json``, ``previews.json``):
        replace differing content without a provenance record.

    Returns
    -------
    WriteResult

    Raises
    ------
    ProductConflictError
        If `path` exists with different content and neither `provenance` nor `allow_replace`
        is given.
    """
    path = Path(path)
    new_hash = sha256_bytes(data)
    status: WriteStatus = "written"
    if path.exists():
        if sha256_file(path) == new_hash:
            return WriteResult(path, new_hash, "unchanged")
        if provenance is None and not allow_replace:
            raise ProductConflictError(
                f"{path}: exists with different content; pass a new provenance record to replace it"
            )
        status = "replaced"
    atomic_write_bytes(path, data)
    return WriteResult(path, new_hash, status)


def encode_json(obj: Any) -> bytes:
    """Canonical JSON bytes: sorted keys, 2-space indent, trailing newline.

    Canonical so that the same record always gives the same bytes (and hash). Pydantic models
    are dumped in JSON mode; numpy scalars and arrays become numbers and lists.
    """
    if isinstance(obj, BaseModel):
        obj = obj.model_dump(mode="json")
    text = json.dumps(obj, sort_keys=True, indent=2, default=_json_default, allow_nan=False)
    return (text + "\n").encode()


def _json_default(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return value.as_posix()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json_atomic(
    path: str | Path,
    obj: Any,
    *,
    provenance: Provenance | None = None,
    allow_replace: bool = False,
) -> WriteResult:
    """Write `obj` as canonical JSON (see `encode_json`) with `write_bytes_atomic`."""
    return write_bytes_atomic(
        path, encode_json(obj), provenance=provenance, allow_replace=allow_replace
    )


def write_tiff_atomic(
    path: str | Path, array: np.ndarray, *, provenance: Provenance | None = None
) -> WriteResult:
    """Write a full-precision product as lossless compressed TIFF (`mitk_ops.imageio.encode_tiff`,
    DN units kept) with `write_bytes_atomic`."""
    return write_bytes_atomic(path, encode_tiff(array), provenance=provenance)


def encode_png(array: np.ndarray) -> bytes:
    """PNG bytes of a 2-D (grey) or 3-D (BGR/BGRA, OpenCV order) uint8 or uint16 array.

    zlib level `PNG_LEVEL` with the filtered strategy, lossless like every setting: on MI
    previews 11 % smaller than OpenCV's default for ~40 ms more per megapixel (level 9 saves
    1 % more for three times the time).
    """
    if array.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG needs uint8 or uint16, got {array.dtype}")
    ok, encoded = cv2.imencode(
        ".png",
        np.ascontiguousarray(array),
        [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL,
         cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_FILTERED],
    )
    if not ok:
        raise OSError("PNG encoding failed")
    return encoded.tobytes()


def write_png_atomic(
    path: str | Path,
    array: np.ndarray,
    *,
    provenance: Provenance | None = None,
    allow_replace: bool = False,
) -> WriteResult:
    """Write an 8/16-bit image as PNG with `write_bytes_atomic`.

    Previews pass ``allow_replace=True``: they are derived views of products whose provenance
    is recorded, regenerated whenever those change.
    """
    return write_bytes_atomic(
        path, encode_png(array), provenance=provenance, allow_replace=allow_replace
    )

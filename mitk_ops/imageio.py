"""Reading and writing plain image files (PNG, TIFF) and dispatching PDS3 products.

Every reader returns a 2-D float32 array in DN (no rescaling) and raises
`mitk_ops.errors.BadInputError` naming the file for anything unusable.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import tifffile

from mitk_ops.errors import BadInputError

PDS_SUFFIXES = (".img", ".lbl")  # a detached label stands for its product
TIFF_SUFFIXES = (".tif", ".tiff")
PLAIN_SUFFIXES = (".png", ".pgm", ".jpg", ".jpeg") + TIFF_SUFFIXES


def read_image(path: str | Path) -> np.ndarray:
    """Read one image file as a 2-D float32 array in DN.

    Parameters
    ----------
    path : str or Path
        PNG/PGM/JPEG (8 or 16 bit), TIFF (8/16-bit integer or float) or a PDS3 ``.IMG`` product
        (attached or detached label).

    Returns
    -------
    image : (H, W) float32 ndarray
        Pixel values in the file's own units (DN); never rescaled.

    Raises
    ------
    BadInputError
        Missing or unreadable file, not a single-band image, non-finite pixels.
    """
    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such file", path)
    suffix = path.suffix.lower()
    if suffix in PDS_SUFFIXES:
        from mitk_ops.pds import read_product  # PDS3 reader (ingest issue)

        pixels, _record = read_product(path)
        image = np.asarray(pixels)
    elif suffix in TIFF_SUFFIXES:
        try:
            image = tifffile.imread(path)
        except Exception as exc:  # tifffile raises many types for corrupt files
            raise BadInputError(f"cannot read TIFF ({exc})", path) from exc
    elif suffix in PLAIN_SUFFIXES:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise BadInputError("cannot decode image (corrupt or unsupported format)", path)
    else:
        raise BadInputError(f"unsupported image type {suffix!r} (use .IMG, .png or .tif)", path)
    return _as_single_band_float(image, path)


def _as_single_band_float(image: np.ndarray, path: Path) -> np.ndarray:
    image = np.squeeze(image)
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        # colour files of a grey scene (e.g. exported previews): equal channels are fine
        rgb = image[..., :3]
        if not (
            np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2])
        ):
            raise BadInputError(f"expected a single-band image, got shape {image.shape}", path)
        image = rgb[..., 0]
    if image.ndim != 2:
        raise BadInputError(f"expected a single-band 2-D image, got shape {image.shape}", path)
    if image.dtype.kind not in "uif" and image.dtype != bool:
        raise BadInputError(f"unsupported pixel type {image.dtype}", path)
    out = image.astype(np.float32)
    if not np.isfinite(out).all():
        bad = int((~np.isfinite(out)).sum())
        raise BadInputError(f"{bad} pixels are NaN or infinite", path)
    if min(out.shape) < 16:
        raise BadInputError(f"image too small ({out.shape[1]}x{out.shape[0]} px)", path)
    return out


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's content (read in chunks: products can be large)."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def process_umask() -> int:
    """The process's file-mode creation mask (e.g. ``0o022``), read without changing it.

    Linux reports it in ``/proc/self/status``; elsewhere it is read by setting and restoring
    it (not thread-safe, hence the preference for ``/proc``).
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` via a temporary file in the same folder and a rename.

    A reader never sees a half-written file, and a crash leaves only a ``.tmp`` file behind.
    The file gets the mode an ordinary ``open(path, "w")`` would give it (``0o666`` less the
    process umask, e.g. ``0o644``): `tempfile.mkstemp` alone would leave it private (``0o600``)
    and unreadable to a web server or a colleague.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~process_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_tiff(path: str | Path, image: np.ndarray) -> None:
    """Write a 2-D or 3-D array as an uncompressed TIFF, atomically.

    Parameters
    ----------
    path : str or Path
        Destination; parent folders are created.
    image : ndarray
        uint8/uint16/float32 pixels, written as they are (DN units kept).
    """
    import io

    buf = io.BytesIO()
    tifffile.imwrite(buf, np.ascontiguousarray(image))
    atomic_write_bytes(path, buf.getvalue())


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write a uint8 or uint16 array as PNG, atomically."""
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG needs uint8 or uint16, got {image.dtype}")
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, encoded.tobytes())


def to_uint16_dn(image: np.ndarray, max_dn: int = 4095) -> np.ndarray:
    """Round a float DN image to uint16, clipped to ``0..max_dn`` (12-bit MI data by default)."""
    return np.clip(np.rint(image), 0, max_dn).astype(np.uint16)


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """Write an array as ``.npy``, atomically (e.g. correspondence maps, NaN kept)."""
    import io

    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array))
    atomic_write_bytes(path, buffer.getvalue())

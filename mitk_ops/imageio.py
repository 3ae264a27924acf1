"""Reading and writing plain image files (PNG, TIFF) and dispatching PDS3 products.

Every reader returns a 2-D float32 array in DN (no rescaling) and raises
`mitk_ops.errors.BadInputError` naming the file for anything unusable.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import tifffile

from mitk_ops.errors import BadInputError
from mitk_ops.files import atomic_write_bytes
from mitk_ops.mi import MI_MAX_DN

PDS_SUFFIXES = (".img", ".lbl")  # a detached label stands for its product
TIFF_SUFFIXES = (".tif", ".tiff")
PLAIN_SUFFIXES = (".png", ".pgm", ".jpg", ".jpeg") + TIFF_SUFFIXES

#: How products are encoded (TIFF compression, map quantisation, what is derived on demand);
#: part of every pipeline cache key, so a store written another way is not taken as current.
PRODUCT_FORMAT = "deflate-predictor-1+map-int16-256"
#: Pixel types of TIFF products.
TIFF_DTYPES = (np.uint8, np.uint16, np.int16, np.float32)
#: zlib level of TIFF products: on MI frames 9 saves under 1 % for three times the time.
DEFLATE_LEVEL = 6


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

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> write_tiff(folder / "frame.tif", np.arange(4096, dtype=np.uint16).reshape(64, 64))
    >>> image = read_image(folder / "frame.tif")
    >>> image.dtype, image.shape, float(image[63, 63])
    (dtype('float32'), (64, 64), 4095.0)
    """
    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such file", path)
    suffix = path.suffix.lower()
    if suffix in PDS_SUFFIXES:
        from mitk_ops.pds import read_product  # only when needed: pvl is slow to import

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


def encode_tiff(
    image: np.ndarray, *, compress: bool = True, description: str | None = None
) -> bytes:
    """Lossless TIFF bytes of a 2-D or 3-D uint8, uint16, int16 or float32 array.

    Compressed (the store's products): deflate (zlib level `DEFLATE_LEVEL`) with the TIFF
    predictor suited to the pixels, the horizontal difference predictor for integers, the
    floating-point predictor for float32 (NaN kept). Values are stored as they are, uint16
    stays uint16. tifffile writes no
    timestamp, so equal arrays give equal bytes (and equal hashes). A 3-D array ``(H, W, C)``
    is C samples per pixel (e.g. xyz), not an RGB picture.

    Parameters
    ----------
    image : ndarray
        ``(H, W)`` or ``(H, W, C)`` pixels.
    compress : bool
        False: uncompressed, for files handed to other tools (the command line's outputs,
        ``mitk export --out``), readable by any TIFF reader and written over 10x faster.
    description : str, optional
        Written as the TIFF ImageDescription (e.g. a JSON record); none by default.

    Returns
    -------
    bytes

    References
    ----------
    .. [1] Adobe, "TIFF Technical Note 3: floating point predictor", 2005.

    Examples
    --------
    >>> img = np.arange(64 * 64, dtype=np.uint16).reshape(64, 64) % 4096
    >>> data = encode_tiff(img)
    >>> len(data) < img.nbytes
    True
    >>> bool(np.array_equal(tifffile.imread(io.BytesIO(data)), img))
    True
    """
    image = np.ascontiguousarray(image)
    if image.dtype not in TIFF_DTYPES:
        names = ", ".join(np.dtype(d).name for d in TIFF_DTYPES)
        raise TypeError(f"TIFF products are {names}, got {image.dtype}")
    options: dict = {}
    if compress:
        options = {
            "compression": "zlib",
            "compressionargs": {"level": DEFLATE_LEVEL},
            "predictor": 3 if image.dtype.kind == "f" else 2,
            # strips of 64 rows: the predictor and zlib work on whole rows either way
            "rowsperstrip": 64,
        }
    if image.ndim == 3:
        options.update(photometric="minisblack", planarconfig="contig")
    if description is not None:
        options.update(description=description, metadata=None)
    buf = io.BytesIO()
    tifffile.imwrite(buf, image, **options)
    return buf.getvalue()


def write_tiff(path: str | Path, image: np.ndarray, *, compress: bool = False) -> None:
    """Write a 2-D or 3-D array as TIFF (`encode_tiff`), atomically.

    Parameters
    ----------
    path : str or Path
        Destination; parent folders are created.
    image : ndarray
        uint8/uint16/float32 pixels, written as they are (DN units kept).
    compress : bool
        Deflate + predictor, as the store's products. Default uncompressed: the command
        line's output files are read by every kind of tool.
    """
    atomic_write_bytes(path, encode_tiff(image, compress=compress))


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write a uint8 or uint16 array as PNG, atomically."""
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG needs uint8 or uint16, got {image.dtype}")
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, encoded.tobytes())


def to_uint16_dn(image: np.ndarray, max_dn: float = MI_MAX_DN) -> np.ndarray:
    """Round a float DN image to uint16, clipped to ``0..max_dn`` (12-bit MI data by default).

    Examples
    --------
    >>> to_uint16_dn(np.array([-3.0, 12.4, 5000.0]))
    array([   0,   12, 4095], dtype=uint16)
    """
    return np.clip(np.rint(image), 0, max_dn).astype(np.uint16)


def dn_ceiling(images: list[np.ndarray]) -> float:
    """The largest DN a product made from `images` may hold (for `to_uint16_dn`).

    12-bit data, the MI's, stay within ``0..4095`` (a merge's interpolation may not leave
    the sensor's range); deeper data (16-bit plain images) keep their own maximum.

    Examples
    --------
    >>> dn_ceiling([np.full((4, 4), 4000.0), np.full((4, 4), 12.0)])
    4095.0
    >>> dn_ceiling([np.full((4, 4), 60000.0)])
    60000.0
    """
    return max(float(MI_MAX_DN), max(float(np.max(image)) for image in images))


def saturation_level(saturation_dn: float | str | None, *images: np.ndarray) -> float | None:
    """The DN at and above which pixels of `images` are taken as clipped.

    Parameters
    ----------
    saturation_dn : float, "auto" or None
        A number is the level itself; None: nothing is clipped. "auto" looks for the plateau
        that a clipped sensor leaves at its maximum: the images' largest value when at least
        one pixel in 10 000 (and 16 pixels) hold it but not all do, else None. An unclipped
        image reaches its maximum in a few pixels only.
    *images : array
        The pixels to judge together (e.g. a reference and an image, or a frame's valid
        pixels).

    Returns
    -------
    float or None

    Examples
    --------
    >>> clipped = np.minimum(np.arange(10_000.0).reshape(100, 100), 4095)
    >>> saturation_level("auto", clipped)
    4095.0
    >>> saturation_level("auto", np.arange(10_000.0).reshape(100, 100)) is None
    True
    >>> saturation_level(3000, clipped)
    3000.0
    """
    if saturation_dn is None:
        return None
    if saturation_dn != "auto":
        return float(saturation_dn)
    total = sum(int(np.size(image)) for image in images)
    if total == 0:  # every pixel missing (e.g. an all-zero frame): nothing is clipped
        return None
    top = max(float(np.max(image)) for image in images)
    at_top = sum(int(np.count_nonzero(np.asarray(image) >= top)) for image in images)
    return top if max(16, total // 10_000) <= at_top < total else None


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """Write an array as ``.npy``, atomically (e.g. correspondence maps, NaN kept)."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array))
    atomic_write_bytes(path, buffer.getvalue())


# --------------------------------------------------------------------- correspondence maps
#: Format name in a stored map's TIFF description.
MAP_FORMAT = "mitk-correspondence-map"
#: Parallax quantisation: int16 counts of 1/256 px (range +-127.996 px around the homography).
MAP_COUNTS_PER_PX = 256
#: Largest error of a map read back against the float32 map it was made from, px: half a step,
#: plus float32 rounding of the sum with the homography's prediction (< 1e-4 px on 1024 px).
MAP_PRECISION_PX = 0.5 / MAP_COUNTS_PER_PX + 1e-4
#: int16 code of a reference pixel the image does not see (NaN in the map).
MAP_UNSEEN_CODE = -32768
_MAP_LIMIT = 32767  # largest |count|; a field beyond it is stored exactly, as float32


def _map_prediction(homography: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    # The stored field is relative to exactly these float32 numbers: a change to
    # `homography_grid`'s arithmetic moves decoded maps by float32 rounding (< 1e-4 px) and
    # needs a new `PRODUCT_FORMAT`.
    from mitk_ops.pyramid import homography_grid

    return homography_grid(np.asarray(homography, np.float64), shape)


def _field_counts(cmap: np.ndarray, prediction: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The parallax field in counts of 1/256 px, rounded: (H, W, 2) float32 (0 where unseen)
    and the (H, W) unseen mask; None if the field exceeds the int16 range. float32 is exact
    here: scaling by a power of two and rounding lose nothing a float64 detour would keep."""
    # the two planes compared separately: numpy's reduction over a last axis of 2 is slow
    unseen = ~(np.isfinite(cmap[..., 0]) & np.isfinite(cmap[..., 1]))
    counts = np.subtract(cmap, prediction, dtype=np.float32)
    counts *= np.float32(MAP_COUNTS_PER_PX)
    np.rint(counts, out=counts)
    counts[unseen] = 0.0
    if np.abs(counts).max(initial=0) > _MAP_LIMIT:
        return None
    return counts, unseen


def _quantise_field(cmap: np.ndarray, prediction: np.ndarray) -> np.ndarray | None:
    """(2, H, W) int16 counts of the parallax field, or None if it exceeds the int16 range."""
    field = _field_counts(cmap, prediction)
    if field is None:
        return None
    counts, unseen = field
    counts = counts.astype(np.int16)
    counts[unseen] = MAP_UNSEEN_CODE
    return np.ascontiguousarray(np.moveaxis(counts, -1, 0))


def _dequantise_field(counts: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """Inverse of `_quantise_field`: the (H, W, 2) float32 map, NaN where unseen."""
    field = np.moveaxis(counts, 0, -1).astype(np.float32) * np.float32(1 / MAP_COUNTS_PER_PX)
    cmap = (prediction + field).astype(np.float32)
    cmap[(counts == MAP_UNSEEN_CODE).any(axis=0)] = np.nan
    return cmap


def snap_correspondence_map(
    correspondence_map: np.ndarray,
    homography: np.ndarray,
    *,
    prediction: np.ndarray | None = None,
) -> np.ndarray:
    """The map exactly as `encode_correspondence_map` stores it and `decode_...` reads it back.

    The parallax field (the map minus the homography's prediction) is rounded to 1/256 px;
    a pixel unseen in either coordinate is NaN in both. Applying this where a map is made
    means the in-memory map and the stored one are the same numbers, so products made from
    either are identical.

    Parameters
    ----------
    correspondence_map : (H, W, 2) float32 ndarray
        ``(x, y)`` in the image of every reference pixel, NaN where unseen.
    homography : (3, 3) array
        The image's ``homography_ref_to_img``.
    prediction : (H, W, 2) float32 ndarray, optional
        The homography's own map (`mitk_ops.pyramid.homography_grid`), when the caller has
        it: it is the same numbers, not computed again.

    Returns
    -------
    (H, W, 2) float32 ndarray
        Within `MAP_PRECISION_PX` of the input (the input itself if its parallax exceeds
        the int16 range and would be stored as float32).

    Examples
    --------
    >>> from mitk_ops.pyramid import homography_grid
    >>> cmap = homography_grid(np.eye(3), (32, 32)) + np.float32(0.3)
    >>> snapped = snap_correspondence_map(cmap, np.eye(3))
    >>> float(np.abs(snapped - cmap).max()) <= MAP_PRECISION_PX
    True
    """
    cmap = np.asarray(correspondence_map, np.float32)
    if prediction is None:
        prediction = _map_prediction(homography, cmap.shape[:2])
    field = _field_counts(cmap, prediction)
    if field is None:
        return cmap.copy()
    # what `_dequantise_field` computes from the stored counts, without the int16 round trip
    snapped, unseen = field
    snapped *= np.float32(1 / MAP_COUNTS_PER_PX)
    snapped += prediction
    snapped[unseen] = np.nan
    return snapped


def encode_correspondence_map(
    correspondence_map: np.ndarray, homography: np.ndarray
) -> tuple[bytes, dict]:
    """Compact TIFF bytes of a correspondence map: its parallax field, quantised, and a record.

    The map is stored as the parallax field relative to the homography (smooth, small
    numbers) in int16 counts of 1/256 px, two planes (x, y), unseen pixels coded
    `MAP_UNSEEN_CODE`; deflate with the horizontal predictor. A 1024 x 1024 map takes
    ~0.3-0.5 MB instead of 8 MB as float32. A field beyond +-127.99 px (no MI stack has
    one) is stored exactly instead, as the float32 map itself. The TIFF description holds
    the record (JSON), so the file reads back on its own (`decode_correspondence_map`).

    int16 in 1/256 px rather than float16: float16 keeps 11 significant bits, so its error
    grows with the parallax (0.004 px at 8-16 px, 0.008 px beyond 16 px), while int16 counts
    keep 1/512 px everywhere up to 128 px, at the same two bytes.

    Parameters
    ----------
    correspondence_map : (H, W, 2) float32 ndarray
        ``(x, y)`` in the image of every reference pixel, NaN where unseen.
    homography : (3, 3) array
        The image's ``homography_ref_to_img`` the field is relative to.

    Returns
    -------
    data : bytes
        The TIFF file.
    record : dict
        ``{"format", "encoding", "step_px", "precision_px", "homography_ref_to_img",
        "shape"}``; ``encoding`` is ``"int16-parallax"`` (``step_px`` 1/256,
        ``precision_px`` `MAP_PRECISION_PX`) or ``"float32-map"`` (exact, both 0).

    Examples
    --------
    >>> from mitk_ops.pyramid import homography_grid
    >>> cmap = homography_grid(np.eye(3), (64, 64)) + np.float32(0.25)
    >>> cmap[:4] = np.nan
    >>> data, record = encode_correspondence_map(cmap, np.eye(3))
    >>> record["encoding"], record["step_px"]
    ('int16-parallax', 0.00390625)
    >>> back = decode_correspondence_map(data)
    >>> bool(np.isnan(back[:4]).all()), float(np.nanmax(np.abs(back - cmap)))
    (True, 0.0)
    """
    cmap = np.asarray(correspondence_map, np.float32)
    if cmap.ndim != 3 or cmap.shape[-1] != 2:
        raise ValueError(f"a correspondence map is (H, W, 2), got shape {cmap.shape}")
    homography = np.asarray(homography, np.float64)
    counts = _quantise_field(cmap, _map_prediction(homography, cmap.shape[:2]))
    record = {
        "format": MAP_FORMAT,
        "encoding": "int16-parallax" if counts is not None else "float32-map",
        "step_px": 1 / MAP_COUNTS_PER_PX if counts is not None else 0.0,
        "precision_px": MAP_PRECISION_PX if counts is not None else 0.0,
        "unseen_code": MAP_UNSEEN_CODE if counts is not None else None,
        "homography_ref_to_img": homography.tolist(),
        "shape": [int(n) for n in cmap.shape],
    }
    description = json.dumps(record, sort_keys=True)
    if counts is None:
        return encode_tiff(cmap, description=description), record
    return _encode_planes(counts, description), record


def _encode_planes(planes: np.ndarray, description: str) -> bytes:
    # separate planes: each one is a smooth field on its own, which the predictor turns into
    # runs of small differences (interleaved x/y samples compress ~15 % worse)
    buf = io.BytesIO()
    tifffile.imwrite(
        buf, planes, photometric="minisblack", planarconfig="separate", compression="zlib",
        compressionargs={"level": DEFLATE_LEVEL}, predictor=2, rowsperstrip=64,
        description=description, metadata=None,
    )
    return buf.getvalue()


def decode_correspondence_map(data: bytes) -> np.ndarray:
    """Inverse of `encode_correspondence_map`: the (H, W, 2) float32 map, NaN where unseen.

    The result equals `snap_correspondence_map` of the map that was encoded, bit for bit.

    Raises
    ------
    ValueError
        If `data` is not a map written by `encode_correspondence_map`.
    """
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        page = tif.pages[0]
        try:
            record = json.loads(page.description)
        except ValueError:
            record = {}
        if record.get("format") != MAP_FORMAT:
            raise ValueError("not a correspondence map (no map record in the TIFF description)")
        pixels = page.asarray()
    shape = tuple(record["shape"])
    if record["encoding"] == "float32-map":
        return np.asarray(pixels, np.float32).reshape(shape)
    if record["encoding"] != "int16-parallax" or record["step_px"] != 1 / MAP_COUNTS_PER_PX:
        raise ValueError(f"unknown correspondence map encoding {record['encoding']!r}")
    prediction = _map_prediction(np.asarray(record["homography_ref_to_img"]), shape[:2])
    return _dequantise_field(np.asarray(pixels).reshape(2, *shape[:2]), prediction)


def read_correspondence_map(path: str | Path) -> np.ndarray:
    """Read a stored correspondence map: (H, W, 2) float32, NaN where unseen.

    Parameters
    ----------
    path : str or Path
        A map TIFF (`encode_correspondence_map`), or a float32 ``.npy`` map (the format of
        stores written before maps were compressed, and of ``mitk merge --maps``).

    Returns
    -------
    (H, W, 2) float32 ndarray

    Raises
    ------
    BadInputError
        Missing file, or not a correspondence map.
    """
    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such file", path)
    try:
        if path.suffix.lower() == ".npy":
            cmap = np.load(path, allow_pickle=False).astype(np.float32, copy=False)
            if cmap.ndim != 3 or cmap.shape[-1] != 2:
                raise ValueError(f"shape {cmap.shape} is not (H, W, 2)")
            return cmap
        return decode_correspondence_map(path.read_bytes())
    except (ValueError, OSError, KeyError, TypeError) as exc:
        raise BadInputError(f"cannot read correspondence map ({exc})", path) from exc


def write_correspondence_map(
    path: str | Path, correspondence_map: np.ndarray, homography: np.ndarray
) -> dict:
    """Write a map with `encode_correspondence_map`, atomically; returns its record."""
    data, record = encode_correspondence_map(correspondence_map, homography)
    atomic_write_bytes(path, data)
    return record

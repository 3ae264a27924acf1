"""Reading MER PDS3 image products: label (via pvl), record, and 12-bit or float pixels.

A product is an ``.IMG`` file with its label attached at the start, or a data file with a
detached label beside it (``X.LBL`` for ``X.IMG``, or ``x.img.lbl``, any case). The label says
where the pixels are (``^IMAGE``), how they are stored (IMAGE object: SAMPLE_TYPE,
SAMPLE_BITS, LINES, LINE_SAMPLES, ...) and what the rover was doing (identification keys,
GEOMETRIC_CAMERA_MODEL, IDD_ARTICULATION_STATE, ...).

Labels are parsed with pvl. pvl's lexer is pure Python (~4 us per character), so a full MER
label (~23 kB, ~340 statements) takes ~90 ms even with the two speed-ups below. For records,
`read_product` therefore hands pvl only the statements it uses (selected by keyword before
parsing; values, groups and objects are still parsed by pvl), which keeps a 2 MB MI frame
well under 50 ms; `read_label` gives the whole label when anything else is wanted.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pvl
from pvl.decoder import OmniDecoder
from pvl.grammar import OmniGrammar

from mitk_ops import names
from mitk_ops.camera import camera_model_from_label
from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from schemas.products import MerFilename, ProductRecord

__all__ = [
    "data_file_for_label",
    "detached_label_for",
    "find_label",
    "parse_label",
    "read_label",
    "read_label_text",
    "read_product",
]

LABEL_SUFFIXES = (".lbl",)
_HEAD_BYTES = 1 << 16
_MAX_LABEL_BYTES = 1 << 22

_HOSTS = {"MER1": "opportunity", "MER2": "spirit", "SIM": "sim"}
_INSTRUMENTS = {
    "MI": ("MI", "M"),
    "PANCAM_LEFT": ("PANCAM", "L"),
    "PANCAM_RIGHT": ("PANCAM", "R"),
    "NAVCAM_LEFT": ("NAVCAM", "L"),
    "NAVCAM_RIGHT": ("NAVCAM", "R"),
    "FRONT_HAZCAM_LEFT": ("FRONT_HAZCAM", "L"),
    "FRONT_HAZCAM_RIGHT": ("FRONT_HAZCAM", "R"),
    "REAR_HAZCAM_LEFT": ("REAR_HAZCAM", "L"),
    "REAR_HAZCAM_RIGHT": ("REAR_HAZCAM", "R"),
    "DESCENT_CAMERA": ("EDL", "M"),
}
# SAMPLE_TYPE -> (byte order, numpy kind); PDS3 Standards Reference appendix C.
_SAMPLE_TYPES = {
    "MSB_INTEGER": (">", "i"),
    "INTEGER": (">", "i"),
    "SUN_INTEGER": (">", "i"),
    "MAC_INTEGER": (">", "i"),
    "MSB_UNSIGNED_INTEGER": (">", "u"),
    "UNSIGNED_INTEGER": (">", "u"),
    "SUN_UNSIGNED_INTEGER": (">", "u"),
    "MAC_UNSIGNED_INTEGER": (">", "u"),
    "LSB_INTEGER": ("<", "i"),
    "PC_INTEGER": ("<", "i"),
    "VAX_INTEGER": ("<", "i"),
    "LSB_UNSIGNED_INTEGER": ("<", "u"),
    "PC_UNSIGNED_INTEGER": ("<", "u"),
    "VAX_UNSIGNED_INTEGER": ("<", "u"),
    "IEEE_REAL": (">", "f"),
    "REAL": (">", "f"),
    "FLOAT": (">", "f"),
    "SUN_REAL": (">", "f"),
    "MAC_REAL": (">", "f"),
    "PC_REAL": ("<", "f"),
}
_ALLOWED_BITS = {"i": (8, 16, 32), "u": (8, 16, 32), "f": (32, 64)}

# --- what the record needs from a label (see module docstring) ----------------------------
_TOP_KEYS = frozenset(
    """PDS_VERSION_ID ODL_VERSION_ID RECORD_TYPE RECORD_BYTES FILE_RECORDS LABEL_RECORDS
    ^IMAGE ^IMAGE_HEADER DATA_SET_ID PRODUCT_ID INSTRUMENT_HOST_ID INSTRUMENT_HOST_NAME
    INSTRUMENT_ID INSTRUMENT_NAME MISSION_NAME PLANET_DAY_NUMBER SEQUENCE_ID
    ROVER_MOTION_COUNTER ROVER_MOTION_COUNTER_NAME SPACECRAFT_CLOCK_START_COUNT
    SPACECRAFT_CLOCK_STOP_COUNT START_TIME STOP_TIME LOCAL_TRUE_SOLAR_TIME TARGET_NAME
    FRAME_TYPE PRODUCT_CREATION_TIME""".split()
)
_ALL = "all"
_BLOCKS: dict[str, Any] = {
    "IMAGE": _ALL,
    "GEOMETRIC_CAMERA_MODEL": _ALL,
    "GEOMETRIC_CAMERA_MODEL_PARMS": _ALL,
    "DERIVED_IMAGE_PARMS": _ALL,
    "IDD_ARTICULATION_STATE": frozenset(
        [
            "ARTICULATION_DEVICE_ANGLE",
            "ARTICULATION_DEVICE_ANGLE_NAME",
            "ARTICULATION_DEV_INSTRUMENT_ID",
        ]
    ),
    "INSTRUMENT_STATE_PARMS": frozenset(["EXPOSURE_DURATION", "FILTER_NAME", "FILTER_NUMBER"]),
    "OBSERVATION_REQUEST_PARMS": frozenset(["FILTER_NAME"]),
    "SITE_DERIVED_GEOMETRY_PARMS": frozenset(["SOLAR_AZIMUTH", "SOLAR_ELEVATION"]),
}
_AGGREGATION_BEGIN = frozenset(["GROUP", "OBJECT", "BEGIN_GROUP", "BEGIN_OBJECT"])
_AGGREGATION_END = frozenset(["END_GROUP", "END_OBJECT"])

_STATEMENT_RE = re.compile(r"^[ \t]*(\^?[A-Za-z][A-Za-z0-9_:]*)[ \t]*(?:=|\r?$)", re.M)
_END_RE = re.compile(rb"^[ \t]*END\b(?![_=])", re.M)
_BINARY_RE = re.compile(r"[\x00-\x08\x0e-\x1f\x7f-\x9f]")
_DATETIME_START_RE = re.compile(r"[+-]?\d{1,4}[-:T]")


# --- pvl, made faster -------------------------------------------------------------------------
class _Grammar(OmniGrammar):
    """pvl's permissive grammar with a cheaper character check (the lexer calls it per char)."""

    def char_allowed(self, char: str) -> bool:
        o = ord(char)
        return not (o > 255 or o <= 8 or 14 <= o <= 31 or 127 <= o <= 159)


class _Decoder(OmniDecoder):
    """pvl's permissive decoder that skips its ~20 strptime attempts for values that cannot
    be dates or times (they all start with digits followed by '-', ':' or 'T')."""

    def decode_datetime(self, value: str):
        if not _DATETIME_START_RE.match(value):
            raise ValueError(f"{value!r} is not a date or time")
        return super().decode_datetime(value)


def _pvl_loads(text: str) -> pvl.PVLModule:
    grammar = _Grammar()
    return pvl.loads(text, grammar=grammar, decoder=_Decoder(grammar=grammar))


class _SelectionError(ValueError):
    pass


def _select_statements(text: str) -> str:
    """The label text reduced to the statements mitk uses (top-level keys and blocks).

    Statements are split where a line starts with ``NAME =`` outside a quoted string; the
    values themselves are left to pvl.
    """
    statements: list[tuple[str, str]] = []
    key, start = None, 0
    for match in _STATEMENT_RE.finditer(text):
        if key is not None and text.count('"', start, match.start()) % 2:
            continue  # the "statement" is inside a multi-line quoted string
        if key is not None:
            statements.append((key, text[start : match.start()]))
        key, start = match.group(1).upper(), match.start()
    if key is not None:
        statements.append((key, text[start:]))

    kept: list[str] = []
    stack: list[Any] = []  # keep mode of each open aggregation: _ALL, a key set, or None
    for key, chunk in statements:
        if key in _AGGREGATION_BEGIN:
            name = chunk.split("=", 1)[1].split()[0].strip('"').upper() if "=" in chunk else ""
            if not stack:
                mode = _BLOCKS.get(name)
            else:
                mode = _ALL if stack[-1] is _ALL else None
            stack.append(mode)
            if mode is not None:
                kept.append(chunk)
        elif key in _AGGREGATION_END:
            if not stack:
                raise _SelectionError(f"{key} without an open GROUP/OBJECT")
            if stack.pop() is not None:
                kept.append(chunk)
        elif key == "END":
            break
        elif not stack:
            if key in _TOP_KEYS:
                kept.append(chunk)
        elif stack[-1] is _ALL or (stack[-1] is not None and key in stack[-1]):
            kept.append(chunk)
    if stack:
        raise _SelectionError("GROUP/OBJECT not closed before END")
    return "".join(kept) + "\r\nEND\r\n"


def parse_label(text: str, full: bool = True, path: str | Path | None = None) -> pvl.PVLModule:
    """Parse PDS3 label text with pvl.

    Parameters
    ----------
    text : str
        The label up to and including its END statement (anything after END is ignored).
    full : bool
        False: only the statements `read_product` uses (much faster; falls back to a full
        parse if the selection does not parse).
    path : str or Path, optional
        Named in errors.

    Raises
    ------
    BadInputError
        The label is not valid PVL/ODL.
    """
    if not full:
        try:
            return _pvl_loads(_select_statements(text))
        except (_SelectionError, ValueError, pvl.exceptions.ParseError, IndexError):
            pass  # let the full parse report what is wrong
    try:
        return _pvl_loads(text)
    except (ValueError, pvl.exceptions.ParseError, pvl.exceptions.QuantityError) as exc:
        problem = " ".join(str(exc).split())[:300]
        raise BadInputError(f"label is not valid PDS3/ODL ({problem})", path) from None


# --- finding the label and the data --------------------------------------------------------
def _is_label_path(path: Path) -> bool:
    return path.suffix.lower() in LABEL_SUFFIXES


def _find_case_insensitive(folder: Path, name: str) -> Path | None:
    exact = folder / name
    if exact.is_file():
        return exact
    wanted = name.lower()
    try:
        for entry in os.listdir(folder):
            if entry.lower() == wanted and (folder / entry).is_file():
                return folder / entry
    except OSError:
        return None
    return None


def detached_label_for(data_path: Path) -> Path | None:
    """The detached label beside a data file (``X.LBL`` or ``x.img.lbl``, any case), or None."""
    for name in (data_path.stem + ".lbl", data_path.name + ".lbl"):
        found = _find_case_insensitive(data_path.parent, name)
        if found is not None:
            return found
    return None


def data_file_for_label(label_path: Path) -> Path | None:
    """The data file beside a detached label, by name (``x.img.lbl`` -> ``x.img``,
    ``X.LBL`` -> ``X.IMG``, any case), or None."""
    stem = label_path.name[: -len(label_path.suffix)]
    if Path(stem).suffix:
        return _find_case_insensitive(label_path.parent, stem)
    return _find_case_insensitive(label_path.parent, stem + ".img")


def _has_attached_label(head: bytes) -> bool:
    start = head.lstrip()[:14]
    return start in (b"PDS_VERSION_ID", b"ODL_VERSION_ID")


def find_label(path: str | Path) -> tuple[Path, Path | None, bool]:
    """Locate a product's label.

    Parameters
    ----------
    path : str or Path
        The ``.IMG`` data file (attached or detached label) or a label file (``.LBL``).

    Returns
    -------
    label_path : Path
    data_path : Path or None
        The data file found by name (None when `path` is a label whose data file must come
        from its ``^IMAGE`` pointer or is missing).
    attached : bool
        True if the label is at the start of the data file.

    Raises
    ------
    BadInputError
        No such file, or no PDS3 label attached or beside it.
    """
    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such file", path)
    if _is_label_path(path):
        return path, data_file_for_label(path), False
    with open(path, "rb") as fh:
        head = fh.read(64)
    if _has_attached_label(head):
        return path, path, True
    label = detached_label_for(path)
    if label is None:
        what = (
            "a VICAR file without PDS3 label" if head.startswith(b"LBLSIZE=") else ("no PDS3 label")
        )
        raise BadInputError(
            f"{what}: neither attached (PDS_VERSION_ID at the start) nor detached "
            f"({path.stem}.LBL or {path.name}.lbl beside it)",
            path,
        )
    return label, path, False


def _label_text(data: bytes, path: Path) -> str:
    match = _END_RE.search(data)
    if match is None:
        raise BadInputError(
            f"no END statement in the first {len(data)} bytes: label truncated or not PDS3", path
        )
    text = data[: match.end()].decode("latin-1")
    # The parse below reads only the statements mitk uses, so check the whole label here:
    # control bytes mean it was overwritten or is not text at all.
    binary = _BINARY_RE.search(text)
    if binary is not None:
        raise BadInputError(
            f"label corrupt: binary byte 0x{ord(binary.group()):02x} at offset {binary.start()}",
            path,
        )
    return text


def _read_head(path: Path) -> bytes:
    """Enough of the start of `path` to hold its label (doubling until END is seen)."""
    n = _HEAD_BYTES
    with open(path, "rb") as fh:
        data = fh.read(n)
        while _END_RE.search(data) is None and len(data) == n and n < _MAX_LABEL_BYTES:
            data += fh.read(n)
            n *= 2
    return data


def read_label_text(path: str | Path) -> str:
    """The PDS3 label text of a product, up to its END statement.

    Parameters
    ----------
    path : str or Path
        Data file or label file, as for `read_product`.

    Raises
    ------
    BadInputError
        No END statement near the start, or control bytes in the label (corrupt).
    """
    label_path, _data, _attached = find_label(path)
    return _label_text(_read_head(label_path), label_path)


def read_label(path: str | Path) -> pvl.PVLModule:
    """The complete label of a product (every key), parsed by pvl.

    Parameters
    ----------
    path : str or Path
        Data file or label file, as for `read_product`.
    """
    label_path, _data, _attached = find_label(path)
    return parse_label(read_label_text(label_path), path=label_path)


# --- label values -----------------------------------------------------------------------------
def _plain(value: Any) -> Any:
    """A pvl Quantity's number, else the value itself."""
    return getattr(value, "value", value)


def _as_float(value: Any) -> float | None:
    try:
        out = float(_plain(value))
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _as_int(value: Any) -> int | None:
    number = _as_float(value)
    return None if number is None or number != int(number) else int(number)


def _as_str(value: Any) -> str | None:
    if value is None:
        return None
    text = str(value).strip()
    return text if text and text.upper() not in ("NULL", "N/A", "UNK") else None


def _as_datetime(value: Any) -> datetime | None:
    """A label time: pvl gives a datetime for unquoted times, ISIS labels quote them."""
    if isinstance(value, datetime):
        return value
    if isinstance(value, str):
        try:
            return datetime.fromisoformat(value.strip())
        except ValueError:
            return None
    return None


def _ms(value: Any) -> float | None:
    number = _as_float(value)
    if number is None:
        return None
    units = str(getattr(value, "units", "ms")).strip().lower()
    return number * {"s": 1000.0, "sec": 1000.0, "us": 1e-3}.get(units, 1.0)


def _group(label: Any, *names_: str) -> Any:
    for name in names_:
        value = label.get(name)
        if value is not None and hasattr(value, "get"):
            return value
    return {}


def _pointer(value: Any, record_bytes: int | None) -> tuple[str | None, int]:
    """``^IMAGE`` as (file name or None, byte offset); PDS3 counts records and bytes from 1."""
    filename = None
    if isinstance(value, list | tuple):
        if len(value) == 1:
            value = value[0]
        elif len(value) == 2:
            filename, value = str(value[0]), value[1]
        else:
            raise ValueError(f"cannot read pointer {value!r}")
    if isinstance(value, str):
        return value, 0
    units = str(getattr(value, "units", "")).strip().upper()
    number = _as_int(value)
    if number is None or number < 1:
        raise ValueError(f"pointer {value!r} is not a positive record or byte number")
    if units == "BYTES":
        return filename, number - 1
    if not record_bytes:
        raise ValueError("record pointer without RECORD_BYTES")
    return filename, (number - 1) * record_bytes


class _Layout:
    """Where and how the pixels are stored (from the IMAGE object and ^IMAGE)."""

    def __init__(self, label: Any):
        image = _group(label, "IMAGE")
        if not image:
            raise ValueError("the label has no IMAGE object")
        self.lines = _as_int(image.get("LINES"))
        self.samples = _as_int(image.get("LINE_SAMPLES"))
        self.bands = _as_int(image.get("BANDS", 1)) or 1
        self.sample_type = str(image.get("SAMPLE_TYPE", "")).upper()
        self.sample_bits = _as_int(image.get("SAMPLE_BITS"))
        self.bit_mask = _as_int(image.get("SAMPLE_BIT_MASK"))
        self.prefix = _as_int(image.get("LINE_PREFIX_BYTES", 0)) or 0
        self.suffix = _as_int(image.get("LINE_SUFFIX_BYTES", 0)) or 0
        self.band_storage = str(image.get("BAND_STORAGE_TYPE", "BAND_SEQUENTIAL")).upper()
        if not self.lines or not self.samples or self.lines < 0 or self.samples < 0:
            raise ValueError(f"IMAGE has LINES={self.lines}, LINE_SAMPLES={self.samples}")
        if self.sample_type not in _SAMPLE_TYPES:
            raise ValueError(f"unsupported SAMPLE_TYPE {self.sample_type!r}")
        order, kind = _SAMPLE_TYPES[self.sample_type]
        if self.sample_bits not in _ALLOWED_BITS[kind]:
            raise ValueError(
                f"SAMPLE_BITS {self.sample_bits} is impossible for {self.sample_type} "
                f"(expected one of {_ALLOWED_BITS[kind]}; 12-bit MI data are stored in 16)"
            )
        self.dtype = np.dtype(f"{order}{kind}{self.sample_bits // 8}")
        if "^IMAGE" not in label:
            raise ValueError("the label has no ^IMAGE pointer")
        self.file_name, self.offset = _pointer(label["^IMAGE"], _as_int(label.get("RECORD_BYTES")))
        self.line_bytes = self.prefix + self.samples * self.dtype.itemsize + self.suffix
        self.nbytes = self.line_bytes * self.lines * self.bands


def _layout_problems(label: Any, layout: _Layout, file_size: int, attached: bool) -> list[str]:
    """Why the pixel data cannot be right, from sizes alone (no pixel is read)."""
    problems = []
    end = layout.offset + layout.nbytes
    if layout.offset >= file_size:
        problems.append(
            f"image pointer (byte {layout.offset}) points past the end of the file "
            f"({file_size} bytes)"
        )
    elif end > file_size:
        problems.append(
            f"truncated: the image needs bytes {layout.offset}..{end} but the file has "
            f"{file_size} bytes ({end - file_size} missing)"
        )
    record_bytes = _as_int(label.get("RECORD_BYTES"))
    label_records = _as_int(label.get("LABEL_RECORDS"))
    if attached and record_bytes and label_records and layout.offset < label_records * record_bytes:
        problems.append(
            f"image pointer (byte {layout.offset}) lies inside the label "
            f"({label_records} records of {record_bytes} bytes): pixel data corrupt"
        )
    file_records = _as_int(label.get("FILE_RECORDS"))
    if (
        str(label.get("RECORD_TYPE", "")).upper() == "FIXED_LENGTH"
        and record_bytes
        and file_records
        and file_records * record_bytes > file_size
    ):
        problems.append(
            f"the file is {file_size} bytes but the label declares FILE_RECORDS x RECORD_BYTES "
            f"= {file_records} x {record_bytes} = {file_records * record_bytes} bytes "
            "(truncated or cropped)"
        )
    return problems


def _decode_pixels(buffer: Any, layout: _Layout, path: Path) -> np.ndarray:
    """The (lines, samples) image of a single-band product, float32 DN."""
    if layout.bands != 1:
        raise BadInputError(f"{layout.bands} bands: mitk reads single-band images (BANDS=1)", path)
    item = layout.dtype.itemsize
    if layout.prefix == 0 and layout.suffix == 0:
        raw = np.frombuffer(
            buffer, dtype=layout.dtype, count=layout.lines * layout.samples, offset=layout.offset
        ).reshape(layout.lines, layout.samples)
    else:
        rows = np.frombuffer(
            buffer, dtype=np.uint8, count=layout.nbytes, offset=layout.offset
        ).reshape(layout.lines, layout.line_bytes)
        body = rows[:, layout.prefix : layout.prefix + layout.samples * item]
        raw = np.ascontiguousarray(body).view(layout.dtype).reshape(layout.lines, layout.samples)
    if layout.dtype.kind in "iu" and layout.bit_mask:
        high, low = int(raw.max()), int(raw.min())
        if high > layout.bit_mask or low < 0:
            bad = int(np.count_nonzero((raw > layout.bit_mask) | (raw < 0)))
            raise BadInputError(
                f"pixel data corrupt: {bad} of {raw.size} pixels lie outside 0..{layout.bit_mask} "
                f"(SAMPLE_BIT_MASK), range {low}..{high}",
                path,
            )
    return raw.astype(np.float32)


# --- the record -------------------------------------------------------------------------------
def _identity(label: Any, path: Path) -> dict[str, Any]:
    host = str(label.get("INSTRUMENT_HOST_ID", "")).strip().upper()
    host_name = str(label.get("INSTRUMENT_HOST_NAME", "")).strip().upper()
    if not host and host_name.startswith("MARS EXPLORATION ROVER "):
        host = "MER" + host_name.rsplit(" ", 1)[-1]
    if host not in _HOSTS:
        raise BadInputError(
            f"not a MER product: INSTRUMENT_HOST_ID {label.get('INSTRUMENT_HOST_ID')!r} "
            "(expected MER1 = Opportunity or MER2 = Spirit)",
            path,
        )
    instrument = str(label.get("INSTRUMENT_ID", "")).strip().upper()
    if instrument not in _INSTRUMENTS:
        raise BadInputError(
            f"unknown camera: INSTRUMENT_ID {label.get('INSTRUMENT_ID')!r} "
            f"(expected one of {', '.join(_INSTRUMENTS)})",
            path,
        )
    family, eye = _INSTRUMENTS[instrument]
    return {"rover": _HOSTS[host], "camera": instrument, "camera_family": family, "eye": eye}


def _parse_name(text: str | None) -> MerFilename | None:
    if not text or not names.looks_like_mer_name(text):
        return None
    try:
        return names.parse_filename(text)
    except BadInputError:
        return None


def _name_conflicts(
    fname: MerFilename, fields: dict[str, Any], product_id: str | None
) -> list[str]:
    """Every field of the file name that disagrees with the label."""
    checks = [
        ("rover", fname.rover, fields["rover"]),
        ("camera", fname.camera, fields["camera_family"]),
        ("eye", fname.eye, fields["eye"]),
        ("SCLK", fname.sclk, int(fields["sclk"])),
        ("site", fname.site, fields.get("site")),
        ("position", fname.position, fields.get("position")),
        ("sequence", fname.sequence_id, fields.get("sequence_id")),
    ]
    cover = fields.get("dust_cover")
    if fname.camera == "MI" and cover is not None:
        checks.append(("MI filter", {"1": "closed", "2": "open"}.get(fname.filter), cover))
    out = [
        f"file name says {what} {named!r} but the label says {labelled!r}"
        for what, named, labelled in checks
        if labelled is not None and named != labelled
    ]
    if product_id and fname.stem.upper() != product_id.upper() and not out:
        out.append(f"file name {fname.stem!r} differs from PRODUCT_ID {product_id!r}")
    return out


def _record_fields(label: Any, path: Path, data_name: str) -> dict[str, Any]:
    """Everything of the record that comes from the label and the file name."""
    fields = _identity(label, path)
    warnings: list[str] = []
    conflicts: list[str] = []
    name_fields = None
    if names.looks_like_mer_name(data_name):
        try:
            name_fields = names.parse_filename(data_name)
        except BadInputError as exc:
            conflicts.append(f"file name: {exc.problem}")

    product_id = _as_str(label.get("PRODUCT_ID"))
    id_fields = _parse_name(product_id)
    if product_id and id_fields is None:
        warnings.append(f"PRODUCT_ID {product_id!r} is not a MER product name")

    sclk = _as_float(label.get("SPACECRAFT_CLOCK_START_COUNT"))
    if sclk is None:
        fallback = id_fields or name_fields
        if fallback is None:
            raise BadInputError("the label has no usable SPACECRAFT_CLOCK_START_COUNT", path)
        sclk = float(fallback.sclk)
        warnings.append("no SPACECRAFT_CLOCK_START_COUNT in the label: SCLK from the name")
    fields["sclk"] = sclk
    fields["sclk_stop"] = _as_float(label.get("SPACECRAFT_CLOCK_STOP_COUNT"))

    sol = _as_int(label.get("PLANET_DAY_NUMBER"))
    if fields["rover"] == "sim":
        if sol is None:
            raise BadInputError("simulated product without PLANET_DAY_NUMBER", path)
        fields.update(sol=sol, sol_source="label")
    else:
        clock_sol = names.sol_from_sclk(sclk, fields["rover"])
        if sol is None:
            fields.update(sol=clock_sol, sol_source="sclk")
        else:
            fields.update(sol=sol, sol_source="label")
            if sol != clock_sol:
                warnings.append(f"PLANET_DAY_NUMBER {sol} but the SCLK gives sol {clock_sol}")

    counter = label.get("ROVER_MOTION_COUNTER")
    counter_names = label.get("ROVER_MOTION_COUNTER_NAME")
    if isinstance(counter, list):
        keys = (
            [str(n).upper() for n in counter_names]
            if isinstance(counter_names, list) and len(counter_names) == len(counter)
            else ["SITE", "DRIVE", "IDD", "PMA", "HGA"][: len(counter)]
        )
        rmc = {k: int(v) for k, v in zip(keys, counter, strict=False) if _as_int(v) is not None}
        fields.update(rover_motion_counter=rmc, site=rmc.get("SITE"), position=rmc.get("DRIVE"))

    sequence = _as_str(label.get("SEQUENCE_ID"))
    fields["sequence_id"] = sequence.lower() if sequence else None

    state = _group(label, "INSTRUMENT_STATE_PARMS")
    model_group = _group(label, "GEOMETRIC_CAMERA_MODEL", "GEOMETRIC_CAMERA_MODEL_PARMS")
    request = _group(label, "OBSERVATION_REQUEST_PARMS")
    # INSTRUMENT_STATE_PARMS reports the Pancam filter wheel even in Navcam and Hazcam labels,
    # so it counts only for the cameras that have filters (MI dust cover, Pancam wheels).
    has_filters = fields["camera_family"] in ("MI", "PANCAM")
    sources = (model_group, request, state) if not has_filters else (state, model_group, request)
    filter_name = next((f for f in (_as_str(g.get("FILTER_NAME")) for g in sources) if f), None)
    fields["filter"] = filter_name.upper() if filter_name else None
    fields["filter_number"] = _as_int(state.get("FILTER_NUMBER")) if has_filters else None
    if fields["camera_family"] == "MI" and fields["filter"] in ("MI_OPEN", "MI_CLOSED"):
        fields["dust_cover"] = "open" if fields["filter"] == "MI_OPEN" else "closed"
    fields["exposure"] = _ms(state.get("EXPOSURE_DURATION"))

    if model_group:
        try:
            fields["camera_model"] = camera_model_from_label(model_group)
        except ValueError as exc:
            warnings.append(f"camera model unreadable: {exc}")
    else:
        warnings.append("no camera model (GEOMETRIC_CAMERA_MODEL) in the label")

    idd = _group(label, "IDD_ARTICULATION_STATE")
    angles = idd.get("ARTICULATION_DEVICE_ANGLE")
    if isinstance(angles, list):
        values = [_as_float(a) for a in angles]
        angle_names = idd.get("ARTICULATION_DEVICE_ANGLE_NAME")
        if isinstance(angle_names, list) and len(angle_names) == len(values):
            kinds = [str(n).upper() for n in angle_names]
            encoders = [v for v, k in zip(values, kinds, strict=True) if "ENCODER" in k]
            pots = [v for v, k in zip(values, kinds, strict=True) if "POTENTIOMETER" in k]
        else:
            encoders, pots = values[:5], values[5:10]
        if encoders and None not in encoders:
            fields["idd_joint_angles"] = encoders
        if pots and None not in pots:
            fields["idd_potentiometer_angles"] = pots
        fields["idd_instrument"] = _as_str(idd.get("ARTICULATION_DEV_INSTRUMENT_ID"))

    site_geometry = _group(label, "SITE_DERIVED_GEOMETRY_PARMS")
    fields["solar_azimuth"] = _as_float(site_geometry.get("SOLAR_AZIMUTH"))
    fields["solar_elevation"] = _as_float(site_geometry.get("SOLAR_ELEVATION"))

    fields["product_id"] = product_id
    named_fields = id_fields or name_fields
    fields["product_type"] = named_fields.product_type if named_fields else None
    fields["data_set_id"] = _as_str(label.get("DATA_SET_ID"))
    fields["start_time"] = _as_datetime(label.get("START_TIME"))
    fields["local_true_solar_time"] = _as_str(label.get("LOCAL_TRUE_SOLAR_TIME"))

    if name_fields is not None:
        fields["filename"] = name_fields
        conflicts.extend(_name_conflicts(name_fields, fields, product_id))
    fields["warnings"] = warnings
    fields["conflicts"] = conflicts
    return fields


def read_product(
    path: str | Path, labels_only: bool = False
) -> tuple[np.ndarray | None, ProductRecord]:
    """Read a MER PDS3 image product.

    Parameters
    ----------
    path : str or Path
        The ``.IMG`` file (attached label, or a detached label found beside it: ``X.LBL``,
        ``x.img.lbl``, any case) or the label file itself.
    labels_only : bool
        Read the label (and hash the file) but not the pixels. Pixel-layout problems that sizes
        reveal (truncation, pointer inside the label or past the end) are then listed in
        ``record.data_problems`` instead of raised.

    Returns
    -------
    pixels : (lines, samples) float32 ndarray or None
        DN as stored (12-bit MI data: 0..4095), never rescaled; None when `labels_only`.
    record : ProductRecord

    Raises
    ------
    BadInputError
        Naming the file and the problem: no label, label not PDS3, not a MER product, unknown
        camera, missing data file, truncated or corrupt pixel data, unsupported sample type
        or bits.

    Examples
    --------
    The real MI frame of the tests (Opportunity, sol 5104, a detached label):

    >>> frame = Path(__file__).parents[1] / "tests/data/mer/1m581290805ilfd2fcp2907m2m1.img"
    >>> pixels, record = read_product(frame)
    >>> pixels.shape, record.rover, record.sol, record.camera, record.camera_model.type
    ((1024, 1024), 'opportunity', 5104, 'MI', 'CAHVOR')
    """
    path = Path(path)
    label_path, data_path, attached = find_label(path)
    whole_label_file = None  # the attached-label file's bytes, when it holds the pixels too
    if attached and not labels_only:
        whole_label_file = label_bytes = label_path.read_bytes()
    elif attached:
        label_bytes = _read_head(label_path)
    else:
        label_bytes = label_path.read_bytes()
    label = parse_label(_label_text(label_bytes, label_path), full=False, path=label_path)

    problems: list[str] = []
    layout = None
    try:
        layout = _Layout(label)
    except ValueError as exc:
        problems.append(str(exc))
    if layout is not None and layout.file_name:
        named = _find_case_insensitive(label_path.parent, Path(layout.file_name).name)
        if named is None:
            raise BadInputError(
                f"data file {layout.file_name!r} named by the label's ^IMAGE not found", label_path
            )
        data_path = named
    if data_path is None:
        raise BadInputError("no data file found beside the detached label", label_path)

    data_bytes = None
    if labels_only:
        file_size = data_path.stat().st_size
        sha256 = sha256_file(data_path)
    else:
        same_file = whole_label_file is not None and data_path == label_path
        data_bytes = whole_label_file if same_file else data_path.read_bytes()
        file_size = len(data_bytes)
        sha256 = hashlib.sha256(data_bytes).hexdigest()

    fields = _record_fields(label, path, data_path.name)
    if layout is not None:
        problems.extend(_layout_problems(label, layout, file_size, attached))
        fields.update(
            lines=layout.lines,
            samples=layout.samples,
            bands=layout.bands,
            sample_type=layout.sample_type,
            sample_bits=layout.sample_bits,
            sample_bit_mask=layout.bit_mask,
            data_offset=layout.offset,
        )
    record = ProductRecord(
        path=str(data_path),
        label_path=str(label_path),
        sha256=sha256,
        label_sha256=None if attached else hashlib.sha256(label_bytes).hexdigest(),
        data_problems=problems if labels_only else [],
        **fields,
    )
    if labels_only:
        return None, record
    if problems:
        raise BadInputError("; ".join(problems), data_path)
    return _decode_pixels(data_bytes, layout, data_path), record

"""Writing MER-style PDS3 products, for test fixtures and synthetic downlinks.

`write_product` writes real PDS3 label syntax (through pvl's PDS label encoder) with the keys
`mitk_ops.pds.read_product` reads: identification (INSTRUMENT_HOST_ID, PRODUCT_ID,
PLANET_DAY_NUMBER, SPACECRAFT_CLOCK_START_COUNT, SEQUENCE_ID, ROVER_MOTION_COUNTER), the IMAGE
object, GEOMETRIC_CAMERA_MODEL, IDD_ARTICULATION_STATE and INSTRUMENT_STATE_PARMS.
`write_synthetic_downlink` builds a whole downlink folder with known stacks and known bad
files, so that sorting can be checked against the truth.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pvl
from pvl.collections import PVLGroup, PVLModule, PVLObject, Quantity

from mitk_ops import names
from mitk_ops.camera import CAHV, CAHVOR
from mitk_ops.files import atomic_write_bytes
from mitk_ops.imageio import write_png
from mitk_ops.mi import MI_MAX_DN
from schemas.products import MODEL_VECTORS, CameraModelRecord

_HOST_OF = {"opportunity": "MER1", "spirit": "MER2", "sim": "SIM"}
_HOST_NAME = {
    "opportunity": "MARS EXPLORATION ROVER 1",
    "spirit": "MARS EXPLORATION ROVER 2",
    "sim": "SIMULATED ROVER",
}
_INSTRUMENT_NAME = {
    "MI": "MICROSCOPIC IMAGER",
    "PANCAM": "PANORAMIC CAMERA",
    "NAVCAM": "NAVIGATION CAMERA",
    "FRONT_HAZCAM": "FRONT HAZARD AVOIDANCE CAMERA",
    "REAR_HAZCAM": "REAR HAZARD AVOIDANCE CAMERA",
    "EDL": "DESCENT CAMERA",
}
_SAMPLE_DTYPES = {
    "MSB_INTEGER": ">i",
    "MSB_UNSIGNED_INTEGER": ">u",
    "LSB_INTEGER": "<i",
    "LSB_UNSIGNED_INTEGER": "<u",
    "IEEE_REAL": ">f",
    "PC_REAL": "<f",
}
_IDD_JOINTS = ["AZIMUTH", "ELEVATION", "ELBOW", "WRIST", "TURRET"]

# The real MI's radial distortion (Opportunity sol 5104 label) for MI-like synthetic models.
MI_RADIAL = (0.001715, 0.070042, -0.724357)
MI_FOCAL_PX = 2370.0


def _family(instrument: str) -> tuple[str, str]:
    instrument = instrument.upper()
    if instrument == "MI":
        return "MI", "M"
    if instrument == "DESCENT_CAMERA":
        return "EDL", "M"
    for suffix, eye in (("_LEFT", "L"), ("_RIGHT", "R")):
        if instrument.endswith(suffix):
            return instrument[: -len(suffix)], eye
    raise ValueError(f"unknown instrument {instrument!r} (e.g. MI, PANCAM_LEFT, NAVCAM_RIGHT)")


def _encode(module: PVLModule) -> bytes:
    encoder = pvl.encoder.PDSLabelEncoder(symbol_single_quote=False)
    return pvl.dumps(module, encoder=encoder).encode("ascii")


def _camera_group(model: CameraModelRecord, reference_index: list[int], filter_name: str):
    group = PVLGroup()
    group["CALIBRATION_SOURCE_ID"] = model.calibration_source_id or "0"
    group["MODEL_TYPE"] = model.type
    letters = list(MODEL_VECTORS[model.type]) + (["T", "P"] if model.type == "CAHVORE" else [])
    group["MODEL_COMPONENT_ID"] = letters
    for index, letter in enumerate(letters, start=1):
        value = getattr(model, letter)
        if letter == "T":
            value = float(value)
        elif letter == "P":
            value = 1.0 if value is None else float(value)
        else:
            value = [float(x) for x in value]
        group[f"MODEL_COMPONENT_{index}"] = value
    group["REFERENCE_COORD_SYSTEM_NAME"] = model.reference_frame or "ROVER_FRAME"
    group["REFERENCE_COORD_SYSTEM_INDEX"] = model.reference_index or reference_index
    group["FILTER_NAME"] = filter_name
    return group


def write_product(
    path: str | Path,
    pixels: np.ndarray,
    *,
    rover: str,
    sclk: float,
    sol: int | None = None,
    instrument: str = "MI",
    sequence_id: str = "p2900",
    product_type: str = "EFF",
    site: int = 0,
    position: int = 0,
    idd_counter: int = 0,
    filter_name: str | None = None,
    filter_number: int | None = None,
    exposure_ms: float = 100.0,
    camera_model: CameraModelRecord | CAHV | None = None,
    idd_joint_angles: Any = None,
    solar_elevation_deg: float | None = None,
    sample_type: str = "MSB_INTEGER",
    sample_bit_mask: int | None = MI_MAX_DN,
    detached: bool = False,
    label_path: str | Path | None = None,
    product_id: str | None = None,
    planet_day_number: bool = True,
    extra: dict[str, Any] | None = None,
    image_extra: dict[str, Any] | None = None,
) -> Path:
    """Write one MER-style PDS3 image product.

    Parameters
    ----------
    path : str or Path
        The data file (``.IMG``); its folder is created.
    pixels : (lines, samples) ndarray
        DN; stored as 16-bit integers for integer sample types (12-bit MI data fit) or
        32-bit floats for ``IEEE_REAL`` / ``PC_REAL``.
    rover : {'opportunity', 'spirit', 'sim'}
    sclk : float
        SPACECRAFT_CLOCK_START_COUNT, s.
    sol : int, optional
        PLANET_DAY_NUMBER; by default computed from `sclk` (``sim`` needs it given).
    instrument : str
        INSTRUMENT_ID: ``MI``, ``PANCAM_LEFT``, ``NAVCAM_RIGHT``, ...
    sequence_id, product_type, site, position : str, str, int, int
        Identification fields (also used for the default PRODUCT_ID).
    idd_counter : int
        IDD entry of the rover motion counter (one step per arm motion).
    filter_name : str, optional
        FILTER_NAME; default ``MI_OPEN`` for the MI, ``NONE`` otherwise.
    filter_number : int, optional
    exposure_ms : float
    camera_model : CameraModelRecord or CAHV-family model, optional
        None writes a label without GEOMETRIC_CAMERA_MODEL.
    idd_joint_angles : (5,) array_like, optional
        Arm joint angles, rad (written as encoder and potentiometer values).
    solar_elevation_deg : float, optional
    sample_type : str
        ``MSB_INTEGER`` (MER EDRs), ``MSB_UNSIGNED_INTEGER``, ``LSB_INTEGER``,
        ``LSB_UNSIGNED_INTEGER``, ``IEEE_REAL`` or ``PC_REAL``.
    sample_bit_mask : int or None
        SAMPLE_BIT_MASK for integer data (4095: 12 bits).
    detached : bool
        Write the label to `label_path` (default ``X.LBL`` beside ``X.IMG``, same case) and
        only the pixels to `path`.
    product_id : str, optional
        Default: the 27-character name built from the fields.
    planet_day_number : bool
        False leaves PLANET_DAY_NUMBER out (readers then derive the sol from the SCLK).
    extra, image_extra : dict, optional
        Keys added to (or replacing) the top level and the IMAGE object: for making
        products that are wrong in a chosen way.

    Returns
    -------
    path : Path
        The data file.
    """
    path = Path(path)
    pixels = np.asarray(pixels)
    if pixels.ndim != 2:
        raise ValueError(f"pixels must be 2-D, got shape {pixels.shape}")
    lines, samples = pixels.shape
    family, eye = _family(instrument)
    if sample_type not in _SAMPLE_DTYPES:
        raise ValueError(f"sample_type must be one of {sorted(_SAMPLE_DTYPES)}")
    kind = _SAMPLE_DTYPES[sample_type]
    dtype = np.dtype(kind + ("4" if kind.endswith("f") else "2"))
    data = np.ascontiguousarray(pixels.astype(dtype)).tobytes()
    record_bytes = samples * dtype.itemsize

    if sol is None:
        if rover == "sim":
            raise ValueError("a simulated product needs its sol")
        sol = names.sol_from_sclk(sclk, rover)
    if filter_name is None:
        filter_name = "MI_OPEN" if family == "MI" else "NONE"
    if product_id is None and rover in names.ROVER_DIGIT_OF:
        filter_char = (
            {"MI_OPEN": "2", "MI_CLOSED": "1"}.get(filter_name, "0")
            if family == "MI"
            else str(filter_number or 0)
        )
        product_id = names.format_filename(
            rover=rover,
            camera=family,
            sclk=sclk,
            product_type=product_type,
            site=site,
            position=position,
            sequence_id=sequence_id,
            eye=eye,
            filter=filter_char,
        )
    if isinstance(camera_model, CAHV):
        camera_model = camera_model.to_record()
    rmc = [site, position, idd_counter, 0, 0]

    module = PVLModule()
    module["PDS_VERSION_ID"] = "PDS3"
    module["RECORD_TYPE"] = "FIXED_LENGTH"
    module["RECORD_BYTES"] = record_bytes
    module["FILE_RECORDS"] = lines
    if not detached:
        module["LABEL_RECORDS"] = 1
    module["^IMAGE"] = 1
    module["DATA_SET_ID"] = f"{_HOST_OF[rover]}-M-{family}-2-EDR-SCI-V1.0"
    module["INSTRUMENT_HOST_ID"] = _HOST_OF[rover]
    module["INSTRUMENT_HOST_NAME"] = _HOST_NAME[rover]
    module["INSTRUMENT_ID"] = instrument.upper()
    module["INSTRUMENT_NAME"] = _INSTRUMENT_NAME[family]
    module["MISSION_NAME"] = "MARS EXPLORATION ROVER"
    if planet_day_number:
        module["PLANET_DAY_NUMBER"] = int(sol)
    if product_id is not None:
        module["PRODUCT_ID"] = product_id
    module["ROVER_MOTION_COUNTER"] = rmc
    module["ROVER_MOTION_COUNTER_NAME"] = ["SITE", "DRIVE", "IDD", "PMA", "HGA"]
    module["SEQUENCE_ID"] = sequence_id.lower()
    module["SPACECRAFT_CLOCK_START_COUNT"] = f"{sclk:.3f}"
    module["SPACECRAFT_CLOCK_STOP_COUNT"] = f"{sclk + exposure_ms / 1000:.3f}"
    module["TARGET_NAME"] = "MARS"

    if idd_joint_angles is not None:
        joints = [float(a) for a in np.asarray(idd_joint_angles, dtype=float).ravel()]
        idd = PVLGroup()
        idd["ARTICULATION_DEVICE_ID"] = "IDD"
        idd["ARTICULATION_DEVICE_ANGLE"] = [Quantity(a, "rad") for a in joints + joints]
        idd["ARTICULATION_DEVICE_ANGLE_NAME"] = [
            f"JOINT {i + 1} {_IDD_JOINTS[i % 5]}-{sensor}"
            for sensor in ("ENCODER", "POTENTIOMETER")
            for i in range(len(joints))
        ]
        idd["ARTICULATION_DEV_INSTRUMENT_ID"] = "MI"
        module["IDD_ARTICULATION_STATE"] = idd

    request = PVLGroup()
    request["COMMAND_INSTRUMENT_ID"] = instrument.upper()
    request["FILTER_NAME"] = filter_name
    module["OBSERVATION_REQUEST_PARMS"] = request
    state = PVLGroup()
    state["EXPOSURE_DURATION"] = Quantity(float(exposure_ms), "ms")
    state["FILTER_NAME"] = filter_name
    if filter_number is not None or family == "MI":
        state["FILTER_NUMBER"] = (
            filter_number if filter_number is not None else (2 if filter_name == "MI_OPEN" else 1)
        )
    module["INSTRUMENT_STATE_PARMS"] = state
    if solar_elevation_deg is not None:
        geometry = PVLGroup()
        geometry["SOLAR_ELEVATION"] = Quantity(float(solar_elevation_deg), "deg")
        module["SITE_DERIVED_GEOMETRY_PARMS"] = geometry

    image = PVLObject()
    image["INTERCHANGE_FORMAT"] = "BINARY"
    image["LINES"] = lines
    image["LINE_SAMPLES"] = samples
    image["SAMPLE_TYPE"] = sample_type
    image["SAMPLE_BITS"] = dtype.itemsize * 8
    image["BANDS"] = 1
    image["BAND_STORAGE_TYPE"] = "BAND_SEQUENTIAL"
    if dtype.kind in "iu" and sample_bit_mask is not None:
        image["SAMPLE_BIT_MASK"] = int(sample_bit_mask)
    for key, value in (image_extra or {}).items():
        image[key] = value
    module["IMAGE"] = image
    if camera_model is not None:
        module["GEOMETRIC_CAMERA_MODEL"] = _camera_group(camera_model, rmc, filter_name)

    def apply_extra() -> None:
        for key, value in (extra or {}).items():
            module[key] = value

    if detached:
        if label_path is None:
            upper = path.suffix == path.suffix.upper()
            label_path = path.with_suffix(".LBL" if upper else ".lbl")
        module["^IMAGE"] = [path.name, 1]
        apply_extra()
        atomic_write_bytes(path, data)
        atomic_write_bytes(Path(label_path), _encode(module))
        return path

    # The label's own length fixes LABEL_RECORDS and ^IMAGE, which change its length.
    label_records = 1
    for _ in range(10):
        module["LABEL_RECORDS"] = label_records
        module["FILE_RECORDS"] = label_records + lines
        module["^IMAGE"] = label_records + 1
        apply_extra()
        text = _encode(module)
        needed = math.ceil(len(text) / record_bytes)
        if needed <= label_records:
            break
        label_records = needed
    label = text.ljust(label_records * record_bytes, b" ")
    atomic_write_bytes(path, label + data)
    return path


def mi_like_camera_model(
    center: Any,
    axis: Any = (0.0, 0.0, 1.0),
    right: Any = (1.0, 0.0, 0.0),
    size: int = 1024,
    reference_index: list[int] | None = None,
) -> CameraModelRecord:
    """A CAHVOR model with the real MI's optics, scaled to a `size` x `size` image.

    Parameters
    ----------
    center : (3,) array_like
        Camera centre, m.
    axis : (3,) array_like
        Viewing direction (toward the target).
    right : (3,) array_like
        Image +x direction (made perpendicular to `axis`).
    size : int
        Image side, px; the focal length scales with it so the field stays ~30 mm at 70 mm.
    reference_index : list of int, optional
        REFERENCE_COORD_SYSTEM_INDEX (the rover motion counter).
    """
    z = np.asarray(axis, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(right, dtype=float)
    x = x - (x @ z) * z
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    f = MI_FOCAL_PX * size / 1024
    c = (size - 1) / 2
    # the real MI's optical axis is ~2.4 degrees off its camera axis
    tilt = np.radians(2.4)
    optical = np.cos(tilt) * z + np.sin(tilt) * x
    model = CAHVOR.from_pinhole(center, np.stack([x, y, z]), f, f, c, c, O=optical, R=MI_RADIAL)
    extra = {"reference_frame": "ROVER_FRAME"}
    if reference_index is not None:
        extra["reference_index"] = list(reference_index)
    return model.to_record(**extra)


# --- synthetic downlinks ------------------------------------------------------------------
@dataclass
class SyntheticDownlink:
    """What `write_synthetic_downlink` wrote, with the truth to check a sorter against.

    Attributes
    ----------
    folder : Path
    stacks : list of (kind, members)
        Every expected stack: its kind and its member paths (relative to `folder`, in the
        expected order: far to near for focus stacks, clock order otherwise).
    quarantined : dict of str to str
        Relative path of every file that must be quarantined -> a word its reason contains.
    """

    folder: Path
    stacks: list[tuple[str, list[str]]] = field(default_factory=list)
    quarantined: dict[str, str] = field(default_factory=dict)


_AUTO = object()


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    return rng.integers(200, 4000, size=(size, size)).astype(np.uint16)


def write_synthetic_downlink(
    folder: str | Path, seed: int = 0, size: int = 64
) -> SyntheticDownlink:
    """Write a small downlink of MER-style products with known stacks and bad files.

    Contents: an Opportunity MI focus stack (5 images, taken near to far), a dust-cover-closed
    single, a stereo pair (10 mm baseline), a 3-tile mosaic (22 mm steps) on the next sol, a
    Pancam single; a Spirit focus stack with detached upper-case ``.IMG`` + ``.LBL`` labels and,
    on the next sol, two focus stacks 60 mm apart; a folder of plain PNG images. Bad files: a
    corrupt label, a truncated file, a re-sent duplicate, an MI image without camera model, an
    unknown camera letter, wrong SAMPLE_BITS, an image pointer past the end, another mission's
    product, a text file.

    Parameters
    ----------
    folder : str or Path
        Created if needed; should be empty.
    seed : int
        Pixel textures and small arm jitter.
    size : int
        Image side, px.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth = SyntheticDownlink(folder=folder)
    down = np.array([0.0, 0.0, 1.0])
    east = np.array([1.0, 0.0, 0.0])
    north = np.array([0.0, 1.0, 0.0])

    def mi(rel: str, rover: str, sol: int, seconds: float, center, **kw) -> str:
        site, position = kw.pop("site", 12), kw.pop("position", 34)
        rmc = [site, position, kw.pop("idd_counter", 0), 0, 0]
        model = kw.pop("camera_model", _AUTO)
        if model is _AUTO:
            model = mi_like_camera_model(center, down, east, size, reference_index=rmc)
        target = folder / rel
        write_product(
            target,
            _texture(rng, size),
            rover=rover,
            sol=sol,
            sclk=names.sclk_in_sol(rover, sol, seconds),
            site=site,
            position=position,
            idd_counter=rmc[2],
            camera_model=model,
            idd_joint_angles=rng.normal(0, 1, 5),
            **kw,
        )
        return rel

    def name(rover: str, sol: int, seconds: float, seq: str, cover: str = "2", ext=".IMG"):
        stem = names.format_filename(
            rover=rover,
            camera="MI",
            sclk=names.sclk_in_sol(rover, sol, seconds),
            site=12,
            position=34,
            sequence_id=seq,
            filter=cover,
        )
        return stem + ext

    def jitter() -> np.ndarray:
        return rng.normal(0, 5e-5, 3) * np.array([1, 1, 0])  # 0.05 mm lateral arm noise

    opp, spi = "opportunity", "spirit"
    base = np.array([0.9, -0.1, 0.2])
    # A: focus stack moving 3 mm per step toward the target, taken near to far
    focus = []
    for step in range(5):
        t = 40000 + (4 - step) * 60
        focus.append(
            mi(
                name(opp, 5104, t, "P2907"),
                opp,
                5104,
                t,
                base + step * 0.003 * down + jitter(),
                sequence_id="p2907",
                idd_counter=step,
            )
        )
    truth.stacks.append(("focus", focus))
    # B: dust cover closed, same sequence: a single
    t = 39000
    truth.stacks.append(
        (
            "single",
            [
                mi(
                    name(opp, 5104, t, "P2907", "1"),
                    opp,
                    5104,
                    t,
                    base - 0.003 * down,
                    sequence_id="p2907",
                    filter_name="MI_CLOSED",
                )
            ],
        )
    )
    # C: stereo pair, 10 mm lateral baseline (a third of the field)
    pair = [
        mi(
            name(opp, 5104, 41000 + 30 * k, "P2936"),
            opp,
            5104,
            41000 + 30 * k,
            base + 0.02 * north + k * 0.010 * east,
            sequence_id="p2936",
        )
        for k in range(2)
    ]
    truth.stacks.append(("stereo", pair))
    # D: mosaic of 3 tiles 22 mm apart on the next sol
    tiles = [
        mi(
            name(opp, 5105, 30000 + 30 * k, "P2938").lower(),
            opp,
            5105,
            30000 + 30 * k,
            base + k * 0.022 * east,
            sequence_id="p2938",
        )
        for k in range(3)
    ]
    truth.stacks.append(("mosaic", tiles))
    # G: a Pancam frame
    pancam = CAHVOR.from_pinhole(
        [0.46, -0.15, -1.2],
        np.stack([east, down, -north]),
        3625 * size / 1024,
        3625 * size / 1024,
        (size - 1) / 2,
        (size - 1) / 2,
        R=[0.001, 0.004, -0.057],
    )
    t = 42000
    stem = names.format_filename(
        rover=opp,
        camera="PANCAM",
        sclk=names.sclk_in_sol(opp, 5104, t),
        product_type="RSD",
        site=12,
        position=34,
        sequence_id="P2398",
        eye="L",
        filter="2",
    )
    rel = f"pancam/{stem}.IMG"
    write_product(
        folder / rel,
        _texture(rng, size),
        rover=opp,
        sclk=names.sclk_in_sol(opp, 5104, t),
        instrument="PANCAM_LEFT",
        sequence_id="p2398",
        product_type="RSD",
        site=12,
        position=34,
        filter_name="PANCAM_L2_753NM",
        filter_number=2,
        camera_model=pancam.to_record(
            reference_frame="ROVER_FRAME", reference_index=[12, 34, 0, 0, 0]
        ),
    )
    truth.stacks.append(("single", [rel]))
    # E: Spirit focus stack with detached labels (X.IMG + X.LBL)
    sbase = np.array([1.1, 0.05, 0.15])
    truth.stacks.append(
        (
            "focus",
            [
                mi(
                    "spirit/" + name(spi, 710, 50000 + 60 * k, "P2977"),
                    spi,
                    710,
                    50000 + 60 * k,
                    sbase + k * 0.004 * down + jitter(),
                    sequence_id="p2977",
                    detached=True,
                    idd_counter=k,
                )
                for k in range(4)
            ],
        )
    )
    # F: two focus stacks 60 mm apart (two targets), same sequence and sol
    for station in range(2):
        members = [
            mi(
                "spirit/" + name(spi, 711, 20000 + 600 * station + 60 * k, "P2977"),
                spi,
                711,
                20000 + 600 * station + 60 * k,
                sbase + station * 0.06 * east + k * 0.003 * down + jitter(),
                sequence_id="p2977",
            )
            for k in range(3)
        ]
        truth.stacks.append(("focus", members))
    # P: plain images of one target, in natural name order
    plain = []
    for k in (1, 2, 10):
        rel = f"plain/target_a/img_{k}.png"
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        write_png(folder / rel, _texture(rng, size))
        plain.append(rel)
    truth.stacks.append(("focus", plain))

    # --- bad files ---
    bad = folder / "bad"
    t = 43000
    corrupt = mi("bad/" + name(opp, 5104, t, "P2907"), opp, 5104, t, base, sequence_id="p2907")
    blob = bytearray((folder / corrupt).read_bytes())
    blob[600:900] = rng.integers(0, 256, 300, dtype=np.uint8).tobytes()
    (folder / corrupt).write_bytes(bytes(blob))
    truth.quarantined[corrupt] = "label"
    t += 60
    truncated = mi("bad/" + name(opp, 5104, t, "P2907"), opp, 5104, t, base, sequence_id="p2907")
    blob = (folder / truncated).read_bytes()
    (folder / truncated).write_bytes(blob[: len(blob) - size * size])
    truth.quarantined[truncated] = "truncated"
    duplicate = "resent/" + Path(focus[2]).name
    (folder / duplicate).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(folder / focus[2], folder / duplicate)
    truth.quarantined[duplicate] = "duplicate"
    t += 60
    no_model = mi(
        "bad/" + name(opp, 5104, t, "P2907"),
        opp,
        5104,
        t,
        base,
        sequence_id="p2907",
        camera_model=None,
    )
    truth.quarantined[no_model] = "camera model"
    t += 60
    letter = name(opp, 5104, t, "P2907")
    letter = "bad/" + letter[0] + "X" + letter[2:]
    mi(letter, opp, 5104, t, base, sequence_id="p2907")
    truth.quarantined[letter] = "camera letter"
    t += 60
    bits = mi(
        "bad/" + name(opp, 5104, t, "P2907"),
        opp,
        5104,
        t,
        base,
        sequence_id="p2907",
        image_extra={"SAMPLE_BITS": 12},
    )
    truth.quarantined[bits] = "SAMPLE_BITS"
    t += 60
    past = mi(
        "bad/" + name(opp, 5104, t, "P2907"),
        opp,
        5104,
        t,
        base,
        sequence_id="p2907",
        extra={"^IMAGE": 100000},
    )
    truth.quarantined[past] = "past the end"
    other = "bad/other_mission.IMG"
    write_product(
        folder / other,
        _texture(rng, size),
        rover="sim",
        sol=1,
        sclk=1.0,
        extra={"INSTRUMENT_HOST_ID": "MRO"},
    )
    truth.quarantined[other] = "not a MER product"
    (bad / "README.txt").write_text("notes from the downlink operator\n")
    truth.quarantined["bad/README.txt"] = "not an image"
    return truth

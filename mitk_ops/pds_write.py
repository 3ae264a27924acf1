"""Writing MER-style PDS3 products, for test fixtures and simulated downlinks.

`write_product` writes real PDS3 label syntax (through pvl's PDS label encoder) with the keys
`mitk_ops.pds.read_product` reads: identification (INSTRUMENT_HOST_ID, PRODUCT_ID,
PLANET_DAY_NUMBER, SPACECRAFT_CLOCK_START_COUNT, SEQUENCE_ID, ROVER_MOTION_COUNTER), the IMAGE
object, GEOMETRIC_CAMERA_MODEL, IDD_ARTICULATION_STATE and INSTRUMENT_STATE_PARMS.
The simulated downlinks that use it are in `mitk_ops.simulate_downlink`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pvl
from pvl.collections import PVLGroup, PVLModule, PVLObject, Quantity

from mitk_ops import names
from mitk_ops.camera import CAHV, CAHVOR
from mitk_ops.files import atomic_write_bytes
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

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> model = mi_like_camera_model([0.9, -0.1, 0.2], axis=[0, 0, 1.0], right=[1.0, 0, 0], size=64)
    >>> path = write_product(folder / "frame.IMG", np.full((64, 64), 1234, np.uint16),
    ...                      rover="opportunity", sol=5104, sclk=581279073.0, camera_model=model)
    >>> from mitk_ops.pds import read_product
    >>> pixels, record = read_product(path)
    >>> float(pixels[0, 0]), record.rover, record.sol, record.camera_model.type
    (1234.0, 'opportunity', 5104, 'CAHVOR')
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

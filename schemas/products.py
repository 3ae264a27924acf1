"""Records of MER image products, of stacks sorted from a downlink, and of quarantined files.

Plain pydantic v2 models: `mitk_ops.pds` fills `ProductRecord` from a PDS3 label,
`mitk_ops.names` fills `MerFilename` from a product file name, and `mitk_ops.stacks` groups
records into `StackRecord` objects and reports unusable files as `QuarantineEntry` objects.
Units are in the field descriptions; coordinates follow docs/design.md.
"""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

Rover = Literal["spirit", "opportunity", "sim"]
CameraModelType = Literal["CAHV", "CAHVOR", "CAHVORE"]
StackKind = Literal["focus", "stereo", "mosaic", "single"]

# Which vectors each camera-model type carries (JPL cmod naming).
MODEL_VECTORS: dict[str, tuple[str, ...]] = {
    "CAHV": ("C", "A", "H", "V"),
    "CAHVOR": ("C", "A", "H", "V", "O", "R"),
    "CAHVORE": ("C", "A", "H", "V", "O", "R", "E"),
}


class CameraModelRecord(BaseModel):
    """A CAHV-family camera model as stored in a label's GEOMETRIC_CAMERA_MODEL group.

    Vectors are 3-element lists in the reference frame named by `reference_frame`
    (for MER usually ROVER_FRAME of the rover motion counter in `reference_index`).
    ``C`` is in metres; ``H`` and ``V`` in pixels; ``A`` and ``O`` are unit vectors;
    ``R`` and ``E`` are the dimensionless radial-distortion and entrance-pupil terms.
    Pixel coordinates are 0-based with the centre of the top-left pixel at (0, 0).
    """

    type: CameraModelType
    C: list[float] = Field(description="camera centre (entrance pupil), m")
    A: list[float] = Field(description="unit vector along the camera axis, toward the scene")
    H: list[float] = Field(description="horizontal vector, px")
    V: list[float] = Field(description="vertical vector, px")
    O: list[float] | None = Field(None, description="optical (distortion) axis, CAHVOR(E)")
    R: list[float] | None = Field(None, description="radial distortion terms, CAHVOR(E)")
    E: list[float] | None = Field(None, description="entrance-pupil terms, CAHVORE")
    T: int | None = Field(
        None, description="CAHVORE model type (MTYPE): 1 perspective, 2 fisheye, 3 general"
    )
    P: float | None = Field(None, description="CAHVORE linearity parameter (MPARM)")
    reference_frame: str | None = Field(None, description="REFERENCE_COORD_SYSTEM_NAME")
    reference_index: list[int] | None = Field(None, description="REFERENCE_COORD_SYSTEM_INDEX")
    calibration_source_id: str | None = None

    @field_validator("C", "A", "H", "V", "O", "R", "E")
    @classmethod
    def _three_elements(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and len(value) != 3:
            raise ValueError(f"camera-model vectors have 3 elements, got {len(value)}")
        return value

    @model_validator(mode="after")
    def _vectors_for_type(self) -> CameraModelRecord:
        missing = [name for name in MODEL_VECTORS[self.type] if getattr(self, name) is None]
        if missing:
            raise ValueError(f"{self.type} model lacks {', '.join(missing)}")
        if self.type == "CAHVORE" and self.T is None:
            raise ValueError("CAHVORE model lacks its type T (MTYPE)")
        return self


class MerFilename(BaseModel):
    """The fields of a 27-character MER product file name (e.g. ``1M128287212EFF0454P2933M2M1``).

    Character positions: rover ``[0]``, camera ``[1]``, SCLK ``[2:11]``, product type
    ``[11:14]``, site ``[14:16]``, position ``[16:18]``, sequence ``[18:23]``, eye ``[23]``,
    filter ``[24]``, producer ``[25]``, version ``[26]``. Letters are normalised to upper case
    except `sequence_id`, which is lower case as MER labels write it (``p2933``).
    """

    stem: str = Field(description="the 27 characters as they appear in the name")
    suffix: str = Field("", description="anything after the 27 characters, e.g. '_cropped'")
    rover: Literal["spirit", "opportunity"]
    camera_letter: str
    camera: str = Field(description="camera family: MI, PANCAM, NAVCAM, FRONT_HAZCAM, ...")
    sclk: int = Field(description="spacecraft clock, whole seconds")
    product_type: str = Field(description="3-letter product type code, e.g. EFF, ILF, RSD")
    site_code: str
    site: int
    position_code: str
    position: int = Field(description="position (drive) index within the site")
    sequence_id: str = Field(description="command sequence, lower case, e.g. p2907")
    eye: str = Field(description="L, R, or M (mono: MI)")
    filter: str = Field(description="filter character (MI: 1 dust cover closed, 2 open)")
    producer: str
    version: str

    @property
    def product_id(self) -> str:
        """The upper-case 27-character product id as labels write it."""
        return self.stem.upper()


class ProductRecord(BaseModel):
    """Everything mitk needs from one MER PDS3 image product (its label and file).

    Filled by `mitk_ops.pds.read_product`. Identity fields come from the label; the file name
    is parsed separately (`filename`) and every disagreement between the two is listed in
    `conflicts`.
    """

    path: str = Field(description="the data file (.IMG) holding the pixels")
    label_path: str = Field(description="the file holding the label (== path when attached)")
    sha256: str = Field(description="sha256 of the data file's bytes")
    label_sha256: str | None = Field(None, description="sha256 of a detached label file")
    product_id: str | None = None
    rover: Rover
    camera: str = Field(description="INSTRUMENT_ID as in the label, e.g. MI, PANCAM_LEFT")
    camera_family: str = Field(description="MI, PANCAM, NAVCAM, FRONT_HAZCAM, REAR_HAZCAM, EDL")
    eye: str | None = Field(None, description="L, R, or M (mono)")
    sol: int = Field(description="mission sol of the exposure start")
    sol_source: Literal["label", "sclk"] = Field(
        description="'label': PLANET_DAY_NUMBER; 'sclk': computed from the spacecraft clock"
    )
    sclk: float = Field(description="SPACECRAFT_CLOCK_START_COUNT, s")
    sclk_stop: float | None = None
    start_time: datetime | None = Field(None, description="START_TIME, UTC")
    local_true_solar_time: str | None = None
    product_type: str | None = Field(None, description="3-letter code from PRODUCT_ID / name")
    data_set_id: str | None = None
    site: int | None = Field(None, description="rover motion counter: SITE")
    position: int | None = Field(None, description="rover motion counter: DRIVE (position)")
    rover_motion_counter: dict[str, int] | None = Field(
        None, description="ROVER_MOTION_COUNTER by name (SITE, DRIVE, IDD, PMA, HGA)"
    )
    sequence_id: str | None = Field(None, description="lower case, e.g. p2907")
    filter: str | None = Field(None, description="FILTER_NAME, e.g. MI_OPEN, PANCAM_L2_753NM")
    filter_number: int | None = None
    dust_cover: Literal["open", "closed"] | None = Field(None, description="MI only")
    exposure: float | None = Field(None, description="exposure duration, ms")
    camera_model: CameraModelRecord | None = None
    idd_joint_angles: list[float] | None = Field(
        None, description="IDD (arm) joints 1-5 from the encoders, rad"
    )
    idd_potentiometer_angles: list[float] | None = Field(
        None, description="IDD joints 1-5 from the potentiometers, rad"
    )
    idd_instrument: str | None = Field(None, description="tool the IDD pose refers to")
    solar_azimuth: float | None = Field(None, description="site frame, deg")
    solar_elevation: float | None = Field(None, description="site frame, deg")
    lines: int | None = None
    samples: int | None = None
    bands: int | None = None
    sample_type: str | None = None
    sample_bits: int | None = None
    sample_bit_mask: int | None = None
    data_offset: int | None = Field(None, description="byte offset of the pixels in `path`")
    filename: MerFilename | None = Field(None, description="fields parsed from the file name")
    warnings: list[str] = Field(default_factory=list)
    conflicts: list[str] = Field(
        default_factory=list, description="disagreements between the file name and the label"
    )
    data_problems: list[str] = Field(
        default_factory=list,
        description="why the pixel data is unusable (only filled when read with labels_only)",
    )


class StackRecord(BaseModel):
    """One stack sorted out of a downlink: the ordered images of one target.

    For a focus stack the members run far to near and the reference (index 0) is the farthest
    from the target (docs/design.md); stereo pairs and mosaics are in clock order; plain image files
    keep the order of their folder or manifest (first = reference).
    """

    stack_id: str = Field(description="stable: the same inputs always give the same id")
    rover: Rover | None = Field(None, description="None for plain images without a manifest")
    sol: int | None = None
    kind: StackKind
    camera: str | None = None
    sequence_id: str | None = None
    filter: str | None = None
    members: list[str] = Field(description="image paths in stack order")
    records: list[ProductRecord] = Field(
        default_factory=list, description="the members' records, same order (empty for plain)"
    )
    reference: int = Field(0, description="index of the reference member")
    axis_distance_mm: list[float] | None = Field(
        None,
        description="per member: camera displacement along the reference's optical axis from "
        "the reference toward the target, mm (reference 0; focus stacks only)",
    )
    baseline_mm: float | None = Field(
        None, description="largest camera-centre separation across the axis (stereo/mosaic), mm"
    )
    pairs: list[str] | None = Field(
        None,
        description="a mosaic of stereo pairs: its pairs' stack ids in clock order (each pair "
        "is also a stereo stack of its own); None for other stacks",
    )
    source: Literal["label", "folder", "manifest"] = "label"
    warnings: list[str] = Field(default_factory=list)


class QuarantineEntry(BaseModel):
    """A file of a downlink that was not sorted into any stack, and why."""

    path: str
    reason: str

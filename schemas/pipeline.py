"""Records passed between the pipeline's tasks: paths, content hashes, key numbers, provenance.

Every step of a stack (ingest -> shadow -> register -> parallax -> merge -> publish) returns one
of these descriptors instead of arrays (Prefect persists them as task results, and the next
step's cache key is built from their content hashes, see `tasks.cache`). Product paths are
store-relative (`schemas.provenance.ProductRef`), so a descriptor stays valid when the store is
moved or mounted elsewhere.

`StepOutput.fingerprint` is what a downstream cache key sees of an upstream step: the sha256 of
every product plus the metadata that changes results (reference index, gains...), never
timestamps, hosts or absolute paths.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.products import QuarantineEntry
from schemas.provenance import ProductRef, Provenance

__all__ = [
    "RunnerSpec",
    "StoreSettings",
    "PipelineParameters",
    "SourceFile",
    "StackJob",
    "SkippedStack",
    "Downlink",
    "StepOutput",
    "RawProduct",
    "IngestedStack",
    "ShadowImage",
    "ShadowProducts",
    "ImageRegistration",
    "RegistrationProducts",
    "ParallaxImage",
    "ParallaxProducts",
    "MergeProducts",
    "PublishRecord",
    "CompressionStudyRecord",
    "MosaicJob",
    "MosaicMember",
    "MeshPose",
    "MosaicProducts",
    "TerrainJob",
    "DrapeImage",
    "DrapeProducts",
    "StackOutcome",
    "RunReport",
    "canonical_hash",
]

#: How a run executes its tasks: ``thread``, ``dask`` (a local cluster), ``dask://HOST:PORT``.
RunnerSpec = str
StepMode = Literal["computed", "cached", "skipped"]


def canonical_hash(payload: Any) -> str:
    """Hex sha256 of `payload` as canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _now() -> datetime:
    return datetime.now(UTC)


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --------------------------------------------------------------------------- settings
class StoreSettings(_Record):
    """Where a run writes: the product store, its catalog and Prefect's result storage.

    Not part of any cache key: the same inputs give the same products wherever they are
    written (the products' paths in descriptors are store-relative).

    Parameters
    ----------
    root : str
        The product store folder (absolute).
    catalog_url : str, optional
        SQLAlchemy URL of the catalog; default ``$MITK_CATALOG_URL`` or
        ``sqlite:///<root>/catalog.sqlite`` (see `store.catalog.catalog_url`).
    results_dir : str, optional
        Prefect result storage for the tasks' descriptors; default ``<root>/.results``, so the
        cache lives with the products and every worker that sees the store sees it.
    retries : int
        Retries of a step after a transient I/O error (never after bad data).
    retry_delays_s : list of float
        Back-off before each retry, s.
    """

    root: str
    catalog_url: str | None = None
    results_dir: str | None = None
    retries: int = 2
    retry_delays_s: list[float] = Field(default_factory=lambda: [2.0, 10.0])

    @property
    def root_path(self) -> Path:
        return Path(self.root)

    @property
    def results_path(self) -> Path:
        """Folder of Prefect's persisted task results."""
        return Path(self.results_dir) if self.results_dir else Path(self.root) / ".results"


class PipelineParameters(_Record):
    """What a run computes with; every field enters the cache keys of the steps that use it.

    Parameters
    ----------
    shadow : bool
        Run the shadow step (detection on every image; correction and edge weights wherever
        a cast shadow is found). False skips it: registration and merge use the raw images.
    stretch_from : {'merged', 'reference', 'all'}
        Which data set the one 8-bit stretch of a stack's frame previews comes from.
    three_d : bool
        Run the 3-D branch: stereo pairs become jobs (stereo and mesh steps). False leaves
        them out of the run, reported as skipped.
    """

    shadow: bool = True
    stretch_from: Literal["merged", "reference", "all"] = "merged"
    three_d: bool = True


# --------------------------------------------------------------------------- sorting a downlink
class SourceFile(_Record):
    """One input image of a stack, where it was found and what it holds."""

    name: str = Field(description="file name, unique in the stack (the raw/ copy's name)")
    path: str = Field(description="absolute path of the data file (.IMG, PNG, TIFF)")
    sha256: str
    label_path: str | None = Field(None, description="detached PDS3 label, if any")
    label_sha256: str | None = None
    product_id: str | None = None
    sclk: float | None = None

    def fingerprint(self) -> dict[str, Any]:
        # What the file *is*, not where it was: a re-sent copy in another inbox folder, or
        # the store's raw/ copy, gives the same key.
        return {"name": self.name, "sha256": self.sha256, "label_sha256": self.label_sha256}


class StackJob(_Record):
    """A stack sorted out of a downlink (or rebuilt from the store), ready to process.

    Members run in stack order: for focus stacks far to near, the reference (the farthest)
    at `reference` (docs/design.md).
    """

    stack_id: str
    rover: str
    sol: int
    kind: str = "focus"
    camera: str | None = None
    sequence_id: str | None = None
    reference: int = 0
    members: list[SourceFile]
    axis_distance_mm: list[float] | None = Field(
        None,
        description="camera displacement along the reference's axis toward the target, mm "
        "(from the CAHVOR C vectors projected on A)",
    )
    source: str = Field(description="the inbox folder, or 'store' when rebuilt from raw/")

    def fingerprint(self) -> dict[str, Any]:
        return {
            "stack_id": self.stack_id,
            "rover": self.rover,
            "sol": self.sol,
            "kind": self.kind,
            "reference": self.reference,
            "members": [m.fingerprint() for m in self.members],
            "axis_distance_mm": self.axis_distance_mm,
        }


class MosaicJob(_Record):
    """A mosaic of stereo pairs to register (`tasks.mosaic`): the sorter's ``mosaic`` stack.

    `members` are its pairs' stack ids in clock order; the first pair's mesh is the mosaic's
    frame (``fixed``). A pair that arrives in a later downlink joins the mosaic, which keeps
    its id (`tasks.mosaic.mosaic_jobs`).
    """

    stack_id: str
    rover: str
    sol: int
    kind: Literal["mosaic"] = "mosaic"
    members: list[str] = Field(description="the stereo pairs' stack ids, clock order")

    def fingerprint(self) -> dict[str, Any]:
        return {"stack_id": self.stack_id, "rover": self.rover, "sol": self.sol,
                "members": list(self.members)}


class TerrainJob(_Record):
    """A Pancam/Navcam terrain mesh of a site and the MI images to drape on it (`tasks.drape`).

    The terrain arrives as a mesh file (PLY, OBJ, GLB; metres) beside a ``*.terrain.json``
    naming its rover, sol and frame (docs/mosaic.md); `members` are the MI images whose camera
    models are in that frame.
    """

    stack_id: str
    rover: str
    sol: int
    kind: Literal["terrain"] = "terrain"
    descriptor: SourceFile = Field(description="the *.terrain.json")
    mesh: SourceFile = Field(description="the terrain mesh file")
    frame: str = Field(description="reference frame and index, e.g. 'ROVER_FRAME(12,35)'")
    camera: str | None = Field(None, description="the camera it was made from (NAVCAM...)")
    members: list[SourceFile] = Field(description="MI images in the frame, clock order")
    source: str

    def fingerprint(self) -> dict[str, Any]:
        return {"stack_id": self.stack_id, "frame": self.frame,
                "descriptor": self.descriptor.fingerprint(), "mesh": self.mesh.fingerprint(),
                "members": [m.fingerprint() for m in self.members]}


class SkippedStack(_Record):
    """A stack of the downlink the 2-D pipeline does not process, and why."""

    stack_id: str
    kind: str
    rover: str | None = None
    sol: int | None = None
    members: list[str]
    reason: str


class Downlink(_Record):
    """An inbox folder read and sorted: the stacks to process and everything set aside."""

    inbox: str
    scanned_at: datetime = Field(default_factory=_now)
    jobs: list[StackJob] = Field(default_factory=list)
    mosaics: list[MosaicJob] = Field(
        default_factory=list, description="mosaics of stereo pairs, run after their pairs")
    terrains: list[TerrainJob] = Field(
        default_factory=list, description="terrain meshes to drape MI images on")
    skipped: list[SkippedStack] = Field(default_factory=list)
    quarantine: list[QuarantineEntry] = Field(default_factory=list)
    sols: list[tuple[str, int]] = Field(
        default_factory=list, description="every (rover, sol) the downlink touched"
    )
    notes: list[str] = Field(
        default_factory=list,
        description="what sorting against the store did: late images joined, files already "
        "stored",
    )
    grown: dict[str, int] = Field(
        default_factory=dict,
        description="stack id -> images its stored version had, for stacks late images joined",
    )


# --------------------------------------------------------------------------- step outputs
class StepOutput(_Record):
    """Common fields of every step's descriptor.

    Attributes
    ----------
    stack_id, rover, sol : str, str, int
        The stack.
    step : str
        The pipeline step that made it.
    cache_key : str
        The key it was made (and cached) under, see `tasks.cache.step_key`.
    provenance : Provenance
        Inputs (content hashes), parameters, versions.
    elapsed_s : float
        Wall time of the step's own work (load, compute, write), s.
    """

    #: Fields left out of `fingerprint`: how and when it was made, not what it holds.
    _volatile: ClassVar[frozenset[str]] = frozenset({"provenance", "elapsed_s", "cache_key"})

    stack_id: str
    rover: str
    sol: int
    step: str
    cache_key: str
    provenance: Provenance
    elapsed_s: float = 0.0

    def products(self) -> list[ProductRef]:
        """Every product file this step wrote."""
        out: list[ProductRef] = []
        for name in type(self).model_fields:
            out += _refs_in(getattr(self, name))
        return out

    def fingerprint(self) -> str:
        """Hash of what a downstream step depends on: product hashes and result metadata."""
        data = self.model_dump(mode="json", exclude=set(self._volatile))
        return canonical_hash(data)


def _refs_in(value: Any) -> list[ProductRef]:
    if isinstance(value, ProductRef):
        return [value]
    if isinstance(value, BaseModel) and not isinstance(value, Provenance):
        return [r for name in type(value).model_fields for r in _refs_in(getattr(value, name))]
    if isinstance(value, list | tuple):
        return [r for item in value for r in _refs_in(item)]
    return []


class RawProduct(_Record):
    """An input image copied into the stack's ``raw/`` folder."""

    index: int
    source: SourceFile
    data: ProductRef
    label: ProductRef | None = None


class IngestedStack(StepOutput):
    """The ingest step's output: the stack recorded in the catalog, its inputs under ``raw/``."""

    kind: str
    reference_index: int
    raw: list[RawProduct]
    stack_record: ProductRef = Field(description="stack.json: the job, for reprocessing")
    axis_distance_mm: list[float] | None = None
    camera_distances_mm: list[float] | None = Field(
        None,
        description="per image, relative camera distance to the target along the reference "
        "axis, mm (minus the axis displacement: only differences enter depth from focus)",
    )
    focus_distance_mm: float | None = Field(None, description="MI object distance in focus")

    @property
    def n_images(self) -> int:
        return len(self.raw)


class ShadowImage(_Record):
    """Shadow detection (and correction) of one image of the stack, in its own pixel grid."""

    index: int
    has_shadow: bool
    reason: str | None = Field(None, description="why no shadow was found")
    shadow_fraction: float = 0.0
    mask: ProductRef | None = Field(None, description="shadow/shadow_mask_<i>.png, 255 = shadow")
    matte: ProductRef | None = Field(None, description="shadow/shadow_matte_<i>.tif, 0..1")
    corrected: ProductRef | None = Field(None, description="shadow/corrected_<i>.tif, DN")
    weights: ProductRef | None = Field(
        None,
        description="shadow/shadow_weights_<i>.tif, 0..1 in the image's grid: 0 on the shadow "
        "edge, low in corrected shadow (registration and merge trust)",
    )
    params: ProductRef | None = Field(None, description="shadow/shadow_<i>.json")
    seam_visibility: float | None = Field(
        None, description="how much the corrected boundary still shows: its profile residual "
        "over the texture's own (`mitk_ops.shadow.seam_visibility`; about 1: hidden)")
    caution: str | None = Field(
        None, description="the corrected boundary still shows (`ShadowResult.caution`): kept, "
        "with this said about it")


class ShadowProducts(StepOutput):
    """The shadow step's output. With the step disabled `enabled` is False and nothing is set."""

    enabled: bool
    images: list[ShadowImage] = Field(default_factory=list)
    summary: ProductRef | None = Field(None, description="shadow/shadow.json")

    @property
    def any_shadow(self) -> bool:
        return any(im.has_shadow for im in self.images)

    def image(self, index: int) -> ShadowImage | None:
        """The record of image `index`, or None (step disabled)."""
        return next((im for im in self.images if im.index == index), None)


class ImageRegistration(_Record):
    """Registration of one image to the reference (docs/design.md: reference -> image)."""

    index: int
    homography_ref_to_img: list[list[float]]
    gain: float
    offset: float
    rms_dn: float
    overlap: float
    converged: bool
    inlier_fraction: float = 1.0
    ncc: float = 1.0
    confidence: float = Field(1.0, description="0..1; below the gate the image is left out")
    flags: list[str] = Field(default_factory=list, description="why it is doubtful")
    trusted: bool = True
    shadow_caution: str | None = Field(
        None, description="a region still dimmed against the stack's other registered frames "
        "(a cast shadow the shadow step left): merged, with this caution")


class RegistrationProducts(StepOutput):
    """The register step's output: ``registered/registration.json``.

    The registered images themselves are made on demand (``mitk export --what registered``);
    `registered` lists them only when a step stored them.
    """

    reference_index: int
    record: ProductRef
    registered: list[ProductRef] = Field(default_factory=list)
    images: list[ImageRegistration]

    @property
    def used(self) -> list[int]:
        """Images the products may use (trusted registrations, the reference among them)."""
        return [im.index for im in self.images if im.trusted]

    @property
    def flagged(self) -> list[ImageRegistration]:
        """Images left out of the products, with their reasons."""
        return [im for im in self.images if not im.trusted]

    @property
    def cautioned(self) -> list[ImageRegistration]:
        """Images in the products whose registration still carries a flag or a shadow
        caution."""
        return [im for im in self.images if im.trusted and (im.flags or im.shadow_caution)]


class ParallaxImage(_Record):
    """Parallax statistics of one image (px, over the reference pixels it sees)."""

    index: int
    max_px: float
    p99_px: float
    median_px: float
    final_update_px: float
    residual_dn: float = 0.0
    flags: list[str] = Field(default_factory=list, description="why the map is not trusted")

    @property
    def trusted(self) -> bool:
        return not self.flags


class ParallaxProducts(StepOutput):
    """The parallax step's output: the correspondence maps and per-image statistics.

    The de-parallaxed images and the parallax magnitude are made on demand from the raw
    images, the registration and the maps (``mitk export --what parallax``); `deparallaxed`
    and `magnitude` name them only when a step stored them.
    """

    maps: list[ProductRef] = Field(
        description="parallax/map_<i>.tif: (H, W, 2) maps, stored as their parallax field, "
        "int16 in 1/256 px (`mitk_ops.imageio.read_correspondence_map` reads them)"
    )
    deparallaxed: list[ProductRef] = Field(default_factory=list)
    magnitude: ProductRef | None = Field(None, description="parallax_magnitude.tif, px")
    images: list[ParallaxImage]
    max_parallax_px: float = Field(
        description="largest 99th-percentile parallax of the images, px (robust to outliers)"
    )


class MergeProducts(StepOutput):
    """The merge step's output."""

    merged: ProductRef = Field(description="merge/merged.tif, uint16 12-bit DN")
    depth_index: ProductRef = Field(description="merge/depth_index.tif, uint8")
    depth_mm: ProductRef | None = Field(None, description="merge/depth_mm.tif, float32 mm")
    sharpness_gain: float
    depth_range_mm: tuple[float, float] | None = None


class CompressionStudyRecord(StepOutput):
    """The on-demand compression study of a stack (`flows.plan`, not a pipeline step)."""

    study: ProductRef = Field(description="plan/compression.json (`mitk plan compression`'s)")
    chart: ProductRef = Field(description="plan/compression.png")
    recommended_bits_per_pixel: float | None = Field(
        None, description="lowest JPEG 2000 rate within the tolerances; None: none tried"
    )
    reused: bool = Field(False, description="an existing study under the same key was kept")


class PublishRecord(StepOutput):
    """The publish step's output: the browser previews."""

    previews: ProductRef = Field(description="previews/previews.json")
    n_previews: int


class StereoProducts(StepOutput):
    """The stereo step's output (`mitk_ops.stereo.reconstruct_pair` on a stereo pair)."""

    disparity: ProductRef = Field(description="stereo/disparity.tif, float32 px, rectified")
    xyz: ProductRef = Field(description="stereo/xyz.tif, float32 (H, W, 3) m, left grid")
    record: ProductRef = Field(description="stereo/stereo.json: pose, baseline, coverage")
    coverage: float
    confidence: float
    reliable: bool
    baseline_m: float
    scale_uncertainty: float
    residual_rms_px: float


class MergedTexture(_Record):
    """The merge of a focus stack that a stereo pair's member also belongs to (same file): the
    texture of the pair's mesh when that member is the left image."""

    member: int = Field(description="index of the member in the stereo pair")
    stack_id: str = Field(description="the focus stack")
    index: int = Field(description="index of the member in the focus stack")
    merged: ProductRef = Field(description="its merge/merged.tif")
    registration: ProductRef = Field(description="its registered/registration.json")
    correspondence_map: ProductRef | None = Field(None, description="its parallax/map_<i>.tif")


class MeshProducts(StepOutput):
    """The mesh step's output: the textured mesh of a stereo pair in three formats."""

    glb: ProductRef = Field(description="stereo/mesh.glb, textured")
    ply: ProductRef = Field(description="stereo/mesh.ply, vertex colours")
    obj: ProductRef = Field(description="stereo/mesh.obj")
    mtl: ProductRef = Field(description="stereo/mesh.mtl")
    texture: ProductRef = Field(description="stereo/mesh.png")
    n_triangles: int


class MosaicMember(_Record):
    """A stereo pair's mesh as a mosaic's member (its mesh step done)."""

    stack_id: str
    mesh: ProductRef = Field(description="the pair's stereo/mesh.glb")
    stereo_record: ProductRef = Field(description="the pair's stereo/stereo.json")
    stereo_reliable: bool = Field(description="the pair's reconstruction was trusted")


class MeshPose(_Record):
    """One mesh's pose in a mosaic (`mitk_ops.mosaic.MeshPose`)."""

    stack_id: str
    transform: list[list[float]] = Field(description="4x4, mesh -> mosaic frame, m")
    confidence: float
    uncertainty_um: float = Field(description="predicted RMS vertex error (1 sigma), um")
    reliable: bool
    flags: list[str] = Field(default_factory=list)
    source: str


class MosaicProducts(StepOutput):
    """The mosaic step's output: ``mosaic/poses.json`` and ``mosaic/mosaic.glb``."""

    poses: ProductRef = Field(description="mosaic/poses.json (`mitk mesh-register`'s)")
    glb: ProductRef = Field(description="mosaic/mosaic.glb: every mesh placed, one node each")
    fixed: str = Field(description="the pair whose mesh is the mosaic's frame")
    meshes: list[MeshPose]
    missing: dict[str, str] = Field(
        default_factory=dict, description="pairs left out (no mesh yet): stack id -> why")

    @property
    def flagged(self) -> list[MeshPose]:
        """Meshes whose pose is not trusted, with their flags."""
        return [m for m in self.meshes if not m.reliable]


class DrapeImage(_Record):
    """What one MI image gave a draped terrain (`mitk_ops.drape.DrapeResult.per_image`)."""

    name: str
    vertices_textured: int
    vertices_blended: int
    vertices_occluded: int
    ground_resolution_m: dict[str, float | None] = Field(default_factory=dict)


class DrapeProducts(StepOutput):
    """The drape step's output: ``drape/draped.glb`` and ``drape/drape.json``."""

    glb: ProductRef = Field(description="drape/draped.glb: the terrain with its UV atlas")
    record: ProductRef = Field(description="drape/drape.json: per-image statistics")
    terrain: ProductRef = Field(description="terrain/<mesh>: the terrain as it arrived")
    images: list[DrapeImage]
    n_vertices: int
    vertices_textured: int


# --------------------------------------------------------------------------- run reports
class StackOutcome(_Record):
    """What became of one stack in a run."""

    stack_id: str
    rover: str
    sol: int
    status: Literal["done", "failed"]
    failed_step: str | None = None
    error: str | None = None
    steps: dict[str, StepMode] = Field(
        default_factory=dict, description="per step: computed, cached (skipped) or skipped"
    )
    n_images: int = 0
    wall_s: float = 0.0
    compute_s: float = Field(0.0, description="summed elapsed_s of the steps computed this run")
    max_rms_dn: float | None = None
    max_parallax_px: float | None = None
    sharpness_gain: float | None = None
    shadow_images: list[int] = Field(default_factory=list)
    flagged_images: dict[int, str] = Field(
        default_factory=dict, description="images left out of the products: index -> reason"
    )
    caution_images: dict[int, str] = Field(
        default_factory=dict,
        description="images in the products whose registration carries a flag (e.g. a "
        "predicted error above the precision target): index -> flags",
    )
    flagged_meshes: dict[int, str] = Field(
        default_factory=dict,
        description="a mosaic's meshes whose pose is not trusted (kept in the mosaic, "
        "flagged), or pairs left out of it: index among its pairs -> reason")
    min_confidence: float | None = None


class RunReport(_Record):
    """The outcome of a downlink, backfill or reprocess run (also written to the store)."""

    flow: str
    flow_run_id: str | None = Field(None, description="the Prefect flow run that made it")
    started_at: datetime = Field(default_factory=_now)
    wall_s: float = 0.0
    inbox: str | None = None
    store: str
    stacks: list[StackOutcome] = Field(default_factory=list)
    skipped: list[SkippedStack] = Field(default_factory=list)
    quarantine: list[QuarantineEntry] = Field(default_factory=list)
    sols: list[tuple[str, int]] = Field(default_factory=list)
    notes: list[str] = Field(default_factory=list)

    @property
    def failed(self) -> list[StackOutcome]:
        return [s for s in self.stacks if s.status == "failed"]

    @property
    def done(self) -> list[StackOutcome]:
        return [s for s in self.stacks if s.status == "done"]

    def summary_line(self) -> str:
        """One line: counts of stacks done, failed, skipped and files quarantined."""
        return (
            f"{len(self.done)} stack(s) done, {len(self.failed)} failed, "
            f"{len(self.skipped)} skipped, {len(self.quarantine)} file(s) quarantined"
        )

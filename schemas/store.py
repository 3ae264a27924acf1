"""Records the product store and its catalog return: steps, stacks, sols, products, manifests.

These are what `store.catalog.Catalog` queries return and what ``manifest.json`` /
``previews.json`` hold, so the pipeline, ``mitk status`` and the browser agree on one shape.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from schemas.provenance import ProductRef, Provenance

__all__ = [
    "STEPS",
    "FINAL_STEPS",
    "STEP_STATUSES",
    "Step",
    "StepStatus",
    "StackStatus",
    "StepRecord",
    "StackSummary",
    "SolSummary",
    "CatalogProduct",
    "ManifestEntry",
    "Manifest",
    "PreviewFile",
    "PreviewIndex",
]

#: Pipeline steps of a stack, in the order they run: a focus stack's, then a stereo pair's
#: (ingest, stereo, mesh), a mosaic of pairs' (mosaic) and a terrain's (drape).
STEPS: tuple[str, ...] = ("ingest", "shadow", "register", "parallax", "merge", "publish",
                          "stereo", "mesh", "mosaic", "drape")
#: The step whose completion makes a stack done: per stack kind.
FINAL_STEPS: dict[str, str] = {"focus": "publish", "stereo": "mesh", "mosaic": "mosaic",
                               "terrain": "drape"}
#: Status values of one step.
STEP_STATUSES: tuple[str, ...] = ("pending", "running", "done", "failed", "stale")

Step = Literal["ingest", "shadow", "register", "parallax", "merge", "publish", "stereo", "mesh",
               "mosaic", "drape"]
StepStatus = Literal["pending", "running", "done", "failed", "stale"]
#: A stack's or a sol's overall status: the worst of its parts, see `StackSummary`.
StackStatus = Literal["pending", "running", "done", "failed", "stale"]


def _as_utc(value: datetime) -> datetime:
    # SQLite hands back naive datetimes; everything the catalog writes is UTC.
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


#: A datetime normalised to UTC (naive values are taken as UTC).
UtcDatetime = Annotated[datetime, AfterValidator(_as_utc)]


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StepRecord(_Record):
    """The state of one pipeline step of one stack."""

    step: Step
    status: StepStatus
    error: str | None = None
    algorithm_version: str | None = None
    input_hash: str | None = None
    updated_at: UtcDatetime


class StackSummary(_Record):
    """One stack as the catalog knows it.

    ``status`` is derived from the steps: ``failed`` if any step failed, else ``running`` if one
    is running, else ``stale`` if one is stale, else ``done`` once the last step of its kind
(``publish``, or ``mesh`` for a stereo pair) is done, else
    ``pending``. ``failed_step`` / ``error`` name the first failed step in pipeline order.
    """

    stack_id: str
    rover: str
    sol: int
    kind: str
    n_images: int
    reference_index: int
    members: list[str]
    status: StackStatus
    failed_step: Step | None = None
    error: str | None = None
    running_step: Step | None = None
    steps: dict[str, StepRecord] = Field(default_factory=dict)
    created_at: UtcDatetime
    updated_at: UtcDatetime


class SolSummary(_Record):
    """Counts of a sol's stacks by status, and the sol's overall status.

    The overall status is ``failed`` if any stack failed, else ``running``, ``stale``,
    ``pending`` in that order, else ``done`` (also for a recorded sol with no stacks).
    """

    rover: str
    sol: int
    n_stacks: int
    n_done: int
    n_failed: int
    n_stale: int
    n_pending: int
    n_running: int
    status: StackStatus


class CatalogProduct(_Record):
    """One product row of the catalog (path relative to the store root)."""

    path: str
    sha256: str
    kind: str
    stack_id: str | None = None
    step: str | None = None
    provenance: Provenance | None = None
    created_at: UtcDatetime


class ManifestEntry(_Record):
    """A product in a stack's ``manifest.json``: what it is, how it was made, what it replaced."""

    product: ProductRef
    provenance: Provenance
    history: list[dict[str, Any]] = Field(
        default_factory=list,
        description="earlier versions of this product: {'sha256', 'provenance'}, oldest first",
    )


class Manifest(_Record):
    """A stack folder's ``manifest.json``: every product, keyed by its store-relative path."""

    rover: str
    sol: int
    stack_id: str
    products: dict[str, ManifestEntry] = Field(default_factory=dict)


class PreviewFile(_Record):
    """One preview PNG listed in ``previews.json`` (path relative to the store root)."""

    path: str
    sha256: str
    kind: str


class PreviewIndex(_Record):
    """A stack's ``previews/previews.json``.

    ``stretch`` maps a stretch group (``"frames"``, ``"parallax_magnitude"``, ``"depth_index"``,
    ``"depth_mm"``, ``"shadow_mask"``) to how its values became 8-bit; ``files`` maps a preview
    name (``"registered_0"``, ``"merged"``...) to its file.
    """

    n_images: int
    stretch: dict[str, dict[str, Any]]
    files: dict[str, PreviewFile]

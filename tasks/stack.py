"""The per-stack driver: ingest -> shadow -> register -> parallax -> merge -> publish.

Stereo pairs (the 3-D branch) go ingest -> stereo -> mesh instead.

`run_stack` is one Prefect task per stack that calls the step tasks in order. The task
runner spreads stacks over threads or Dask workers, and each stack's steps then run where its
data already is. For every step it

1. computes the step's cache key from the upstream descriptors (`tasks.cache.step_key`);
2. asks the catalog whether the step is done under that key with its products intact
   (`tasks.cache.outputs_intact`); if not, the step runs with ``refresh_cache=True``, so a
   cached result whose files went missing or changed is recomputed, not trusted;
3. runs the step task in an *eager* transaction: Prefect would otherwise commit a nested
   task's cache record only when the driver finishes, so a stack failing (or a process killed)
   at its merge would lose its finished registration too, and a Retry would redo it.

A failing step fails the driver with `StackFailedError` (the stack shows red in the Prefect UI,
with the step and error); the other stacks are not affected. A table artifact per stack
(``stack-<id>``) shows registration RMS, gain/offset, parallax and the merge's sharpness gain.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect import task
from prefect.transactions import CommitMode, transaction

from mitk_ops.errors import MitkError
from schemas.pipeline import (
    IngestedStack,
    MergeProducts,
    ParallaxProducts,
    PipelineParameters,
    RegistrationProducts,
    ShadowProducts,
    StackJob,
    StackOutcome,
    StoreSettings,
)
from store.layout import StackPaths
from tasks.cache import outputs_intact, step_digest
from tasks.common import open_catalog, short_error, state_error, task_logger
from tasks.ingest import ingest_stack
from tasks.merge import merge_stack
from tasks.mesh import find_merged_textures, mesh_stereo
from tasks.parallax import estimate_parallax
from tasks.publish import publish_stack
from tasks.register import register_images
from tasks.shadow import detect_shadows, disabled_shadow
from tasks.stereo import reconstruct_stereo

__all__ = [
    "STALE_TEMP_S",
    "StackFailedError",
    "StepFailedError",
    "run_stack",
    "remove_stale_temp_files",
    "artifact_key",
    "stack_table",
    "StepRunner",
    "run_locked",
]


class StepFailedError(MitkError):
    """A step task of a stack ended Failed (after its retries)."""

    def __init__(self, step: str, error: str):
        super().__init__(step, error)
        self.step, self.error = step, error

    def __str__(self) -> str:
        return f"{self.step} failed: {self.error}"


class StackFailedError(MitkError):
    """A stack could not be processed; carries the stack's `StackOutcome` as JSON.

    Both values are in ``args`` so that the exception survives pickling (Dask workers).
    """

    def __init__(self, message: str, outcome_json: str):
        super().__init__(message, outcome_json)

    def __str__(self) -> str:
        return str(self.args[0])

    @property
    def outcome(self) -> StackOutcome:
        return StackOutcome.model_validate_json(self.args[1])


#: A hidden temporary file older than this is left by a killed writer (live ones are young).
STALE_TEMP_S = 600.0


def remove_stale_temp_files(stack_dir: Path, older_than_s: float = STALE_TEMP_S) -> list[Path]:
    """Delete the hidden ``.<name>.*.tmp`` files a killed process left in a stack folder.

    Atomic writes (`mitk_ops.files.atomic_write_bytes`) write to such a file and rename it:
    a process killed in between leaves it behind, never a partial product. Only files not
    modified for `older_than_s` are removed, so a concurrent run's writes are left alone.
    """
    if not stack_dir.is_dir():
        return []
    cutoff = time.time() - older_than_s
    removed = []
    for path in stack_dir.rglob(".*.tmp"):
        try:
            if path.is_file() and path.stat().st_mtime < cutoff:
                path.unlink()
                removed.append(path)
        except OSError:  # gone already (another run cleaned it)
            continue
    return removed


def artifact_key(prefix: str, name: str) -> str:
    """A Prefect artifact key (lowercase letters, digits, dashes) for `name`."""
    slug = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    return f"{prefix}-{slug}"[:100].rstrip("-")


class StepRunner:
    """Runs one stack's step tasks with the cache check, recording what each did."""

    def __init__(self, job: StackJob, store: StoreSettings, force: bool):
        self.job, self.store, self.force = job, store, force
        self.catalog = open_catalog(store)
        self.outcome = StackOutcome(stack_id=job.stack_id, rover=job.rover, sol=job.sol,
                                    status="done", n_images=len(job.members))
        self.lock_owner: str | None = None

    def run(self, step: str, step_task: Any, **arguments: Any) -> Any:
        if self.lock_owner is not None:  # still alive: keep the stack's lock fresh
            self.catalog.try_lock_stack(self.job.stack_id, self.lock_owner)
        digest = step_digest(step, arguments)
        intact = not self.force and outputs_intact(
            self.catalog, self.store, self.job.stack_id, step, digest
        )
        configured = step_task.with_options(
            refresh_cache=not intact,
            result_storage=Path(self.store.results_path),
            retries=self.store.retries,
            retry_delay_seconds=list(self.store.retry_delays_s) or 0,
        )
        with transaction(commit_mode=CommitMode.EAGER):
            state = configured(**arguments, return_state=True)
        if not state.is_completed():
            exc = state_error(state)
            error = short_error(exc) if isinstance(exc, BaseException) else str(state.message)
            raise StepFailedError(step, error)
        result = state.result()
        cached = state.name == "Cached"
        self.outcome.steps[step] = "cached" if cached else "computed"
        if not cached:
            self.outcome.compute_s += float(getattr(result, "elapsed_s", 0.0))
        return result


#: Seconds between looks at a stack another run is processing.
LOCK_POLL_S = 2.0


def _lock_owner() -> str:
    """``<flow run id>/<task run id>`` of the running task (who holds a stack lock)."""
    from prefect.context import TaskRunContext

    context = TaskRunContext.get()
    if context is None:
        return f"process-{time.time_ns()}"
    return f"{context.task_run.flow_run_id}/{context.task_run.id}"


def _owner_finished(owner: str) -> bool:
    """True when the flow run holding a lock has ended (a crash that left the lock behind)."""
    from uuid import UUID

    from prefect.client.orchestration import get_client

    try:
        flow_run_id = UUID(owner.split("/", 1)[0])
        with get_client(sync_client=True) as client:
            state = client.read_flow_run(flow_run_id).state
    except Exception:  # not a Prefect run, or not readable: only staleness frees it
        return False
    return state is not None and state.is_final()


def hold_stack_lock(steps: StepRunner, logger: Any) -> None:
    """Take the stack's processing lock, waiting while another live run holds it.

    Two runs of one downlink at once (a retry beside a slow run, two operators) must not
    compute the same stack twice: the second waits, then finds the first's products intact
    and reports its steps cached. A lock whose run has ended or that has not been refreshed
    for `store.catalog.STACK_LOCK_STALE_S` is a dead run's and is taken over.
    """
    owner = _lock_owner()
    stack_id = steps.job.stack_id
    waited_for = None
    while True:
        acquired, holder = steps.catalog.try_lock_stack(stack_id, owner)
        if acquired:
            break
        if _owner_finished(holder):
            logger.warning("stack %s: taking over the lock of run %s, which has ended",
                           stack_id, holder)
            steps.catalog.try_lock_stack(stack_id, owner, stale_after_s=0.0)
            continue
        if holder != waited_for:
            logger.warning("stack %s is being processed by another run (%s): waiting for it",
                           stack_id, holder)
            waited_for = holder
        time.sleep(LOCK_POLL_S)
    if waited_for is not None:
        logger.info("stack %s: the other run is done with it; checking its products", stack_id)
    steps.lock_owner = owner


@task(name="process-stack", persist_result=False, retries=0,
      task_run_name="stack-{job.stack_id}")
def run_stack(
    job: StackJob,
    store: StoreSettings,
    params: PipelineParameters,
    force: bool = False,
) -> StackOutcome:
    """Run every step of one stack; fail with `StackFailedError` if a step fails.

    Parameters
    ----------
    job : StackJob
    store : StoreSettings
    params : PipelineParameters
    force : bool
        Recompute every step even when its cached products are intact.

    Returns
    -------
    StackOutcome
    """
    started = time.perf_counter()
    steps = StepRunner(job, store, force)
    logger = task_logger()
    hold_stack_lock(steps, logger)
    try:
        return _process_locked(steps, job, store, params, started, logger)
    finally:
        steps.catalog.unlock_stack(job.stack_id, steps.lock_owner)


def run_locked(job: Any, store: StoreSettings, force: bool,
               body: Callable[[StepRunner], None]) -> StackOutcome:
    """Run `body` (which calls ``steps.run(...)`` for each step) under the stack's lock.

    For jobs other than a stack of images (a mosaic, a terrain): `job` needs ``stack_id``,
    ``rover``, ``sol`` and ``members``. Fails with `StackFailedError` like `run_stack`.
    """
    started = time.perf_counter()
    steps = StepRunner(job, store, force)
    logger = task_logger()
    hold_stack_lock(steps, logger)
    try:
        try:
            body(steps)
        except Exception as exc:
            _fail(steps, job, started, logger, exc)
        return _finish(steps, job, started, logger)
    finally:
        steps.catalog.unlock_stack(job.stack_id, steps.lock_owner)


def _process_locked(steps: StepRunner, job: StackJob, store: StoreSettings,
                    params: PipelineParameters, started: float, logger: Any) -> StackOutcome:
    stack_dir = StackPaths(store.root_path, job.rover, job.sol, job.stack_id).dir
    for path in remove_stale_temp_files(stack_dir):
        logger.warning("removed %s, left by an interrupted write", path)
    try:
        ingested: IngestedStack = steps.run("ingest", ingest_stack, job=job, store=store)
        if job.kind == "stereo":
            stereo = steps.run("stereo", reconstruct_stereo, stack=ingested, store=store)
            steps.run("mesh", mesh_stereo, stack=ingested, stereo=stereo, store=store,
                      textures=find_merged_textures(ingested, store))
            return _finish(steps, job, started, logger)
        if params.shadow:
            shadow: ShadowProducts = steps.run("shadow", detect_shadows, stack=ingested,
                                               store=store)
        else:
            shadow = disabled_shadow(ingested)
            steps.outcome.steps["shadow"] = "skipped"
        registration: RegistrationProducts = steps.run(
            "register", register_images, stack=ingested, shadow=shadow, store=store)
        parallax: ParallaxProducts = steps.run(
            "parallax", estimate_parallax, stack=ingested, shadow=shadow,
            registration=registration, store=store)
        merge: MergeProducts = steps.run(
            "merge", merge_stack, stack=ingested, shadow=shadow, registration=registration,
            parallax=parallax, store=store)
        steps.run("publish", publish_stack, stack=ingested, shadow=shadow,
                  registration=registration, parallax=parallax, merge=merge, store=store,
                  stretch_from=params.stretch_from)
    except Exception as exc:
        _fail(steps, job, started, logger, exc)

    outcome = steps.outcome
    outcome.max_rms_dn = max(im.rms_dn for im in registration.images if im.trusted)
    outcome.min_confidence = min(im.confidence for im in registration.images)
    outcome.flagged_images = {
        im.index: "; ".join(im.flags) or "doubtful" for im in registration.flagged
    }
    outcome.flagged_images.update(
        {p.index: "; ".join(p.flags) for p in parallax.images if not p.trusted}
    )
    outcome.caution_images = {
        im.index: "; ".join([*im.flags, *filter(None, [im.shadow_caution])])
        for im in registration.cautioned
        if im.index not in outcome.flagged_images
    }
    for index, reason in outcome.flagged_images.items():
        # a flagged stack completes, but never silently: the log and a warning artifact say so
        logger.warning("stack %s: image %d left out of the products: %s", job.stack_id,
                       index, reason)
    for index, reason in outcome.caution_images.items():
        logger.warning("stack %s: image %d merged with a caution: %s", job.stack_id, index,
                       reason)
    outcome.max_parallax_px = parallax.max_parallax_px
    outcome.sharpness_gain = merge.sharpness_gain
    outcome.shadow_images = [im.index for im in shadow.images if im.has_shadow]
    _table_artifact(job, ingested, shadow, registration, parallax, merge, outcome)
    return _finish(steps, job, started, logger)


def _fail(steps: StepRunner, job: StackJob, started: float, logger: Any, exc: Exception) -> None:
    """Record the failure in the outcome and raise `StackFailedError`."""
    outcome = steps.outcome
    outcome.status = "failed"
    outcome.failed_step = exc.step if isinstance(exc, StepFailedError) else None
    outcome.error = exc.error if isinstance(exc, StepFailedError) else short_error(exc)
    outcome.wall_s = time.perf_counter() - started
    where = f" at {outcome.failed_step}" if outcome.failed_step else ""
    message = f"stack {job.stack_id} failed{where}: {outcome.error}"
    logger.error(message)
    raise StackFailedError(message, outcome.model_dump_json()) from None


def _finish(steps: StepRunner, job: StackJob, started: float, logger: Any) -> StackOutcome:
    outcome = steps.outcome
    outcome.wall_s = time.perf_counter() - started
    computed = [s for s, mode in outcome.steps.items() if mode == "computed"]
    logger.info("stack %s done (%s)", job.stack_id,
                "computed: " + ", ".join(computed) if computed else "all cached")
    return outcome


def stack_table(
    ingested: IngestedStack,
    shadow: ShadowProducts,
    registration: RegistrationProducts,
    parallax: ParallaxProducts,
) -> list[dict[str, Any]]:
    """One row per image: registration, parallax and shadow figures (for the UI's table)."""
    rows = []
    for raw, reg, par in zip(ingested.raw, registration.images, parallax.images, strict=True):
        record = shadow.image(raw.index)
        rows.append({
            "image": raw.index,
            "file": raw.source.name,
            "reference": raw.index == ingested.reference_index,
            "axis_mm": (round(ingested.axis_distance_mm[raw.index], 3)
                        if ingested.axis_distance_mm else None),
            "rms_dn": round(reg.rms_dn, 3),
            "gain": round(reg.gain, 4),
            "offset_dn": round(reg.offset, 2),
            "overlap": round(reg.overlap, 3),
            "converged": reg.converged,
            "confidence": round(reg.confidence, 3),
            "used": reg.trusted,
            "flags": "; ".join(reg.flags),
            "parallax_p99_px": round(par.p99_px, 3),
            "parallax_max_px": round(par.max_px, 3),
            "shadow": bool(record and record.has_shadow),
        })
    return rows


def _table_artifact(job, ingested, shadow, registration, parallax, merge, outcome) -> None:
    from prefect.artifacts import create_table_artifact

    description = (
        f"**{job.stack_id}** ({job.rover} sol {job.sol}, {len(job.members)} images): merge "
        f"sharpness gain {merge.sharpness_gain:.3f}, max parallax (p99) "
        f"{parallax.max_parallax_px:.2f} px, worst registration RMS "
        f"{outcome.max_rms_dn:.2f} DN; steps "
        + ", ".join(f"{s} {m}" for s, m in outcome.steps.items())
    )
    # each prepended: the left-out images' warning comes first, then the cautions
    for heading, what, images in (
        ("CAUTION", "merged with a flag", outcome.caution_images),
        ("WARNING", "left out of the products", outcome.flagged_images),
    ):
        if images:
            description = (
                f"**{heading}: {len(images)} image(s) {what}** "
                + "; ".join(f"image {i}: {r}" for i, r in images.items())
                + ". "
                + description
            )
    try:
        create_table_artifact(
            stack_table(ingested, shadow, registration, parallax),
            key=artifact_key("stack", job.stack_id),
            description=description,
        )
    except Exception as exc:  # the UI table is a convenience; never fail a stack for it
        task_logger().warning("could not create the table artifact: %s", short_error(exc))

"""The downlink flow: an inbox folder of new MI products -> processed stacks in the store.

``downlink_flow(inbox, store)`` reads and sorts the inbox (`tasks.ingest.scan_inbox`), sets
bad files aside under ``<store>/quarantine/`` with their reasons, and runs every focus stack
and stereo pair through `tasks.stack.run_stack` on the flow's task runner (threads by default,
Dask with ``--runner``), then every mosaic of stereo pairs (`tasks.mosaic`) and terrain
(`tasks.drape`). One failing stack never stops the others; the run ends **Failed** when any
stack failed, with every failure in its message, in the logs, in the ``downlink-summary``
markdown artifact and in the catalog (step ``failed`` with the error).

Running it again on the same inbox recomputes nothing (every step is a cache hit on its
content key and its products are verified); Prefect's Retry on a failed run re-runs only what
failed. `run_stacks` and `finish_run` are shared with the backfill and reprocess flows.
"""

from __future__ import annotations

import os
import time
from collections import deque
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.futures import as_completed
from prefect.states import Failed

from flows.runners import default_task_runner, embedded_server_mode
from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from schemas.pipeline import (
    Downlink,
    PipelineParameters,
    RunReport,
    StackJob,
    StackOutcome,
    StoreSettings,
)
from schemas.products import QuarantineEntry
from store.atomic import encode_json, write_bytes_atomic
from store.layout import QUARANTINE_DIR, REPORTS_DIR
from tasks.common import open_catalog, short_error, state_error
from tasks.ingest import hold_single, scan_inbox
from tasks.stack import StackFailedError, run_stack

__all__ = [
    "QUARANTINE_DIR",
    "RETRY_DELAYS_ENV",
    "REPORTS_DIR",
    "store_settings",
    "quarantine_files",
    "run_stacks",
    "run_mosaics_and_terrains",
    "finish_run",
    "summary_markdown",
    "downlink_flow",
]

#: Back-off before each retry of a step after a transient error, s (comma-separated):
#: the number of values is the number of retries. Default "2,10".
RETRY_DELAYS_ENV = "MITK_RETRY_DELAYS"
_MESSAGE_LIMIT = 2000


def store_settings(
    store: str | Path,
    catalog_url: str | None = None,
    results_dir: str | None = None,
    retries: int | None = None,
    retry_delays_s: list[float] | None = None,
) -> StoreSettings:
    """`StoreSettings` for a store folder (created if needed), paths made absolute.

    Retries default to ``$MITK_RETRY_DELAYS`` (e.g. ``2,10``: two retries, after 2 s and
    10 s; ``0`` for one immediate retry; empty for none).
    """
    root = Path(store).expanduser().resolve()
    root.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}
    if retry_delays_s is None and RETRY_DELAYS_ENV in os.environ:
        text = os.environ[RETRY_DELAYS_ENV].strip()
        try:
            retry_delays_s = [float(v) for v in text.split(",")] if text else []
        except ValueError:
            raise BadInputError(
                f"${RETRY_DELAYS_ENV} must be seconds separated by commas, got {text!r}"
            ) from None
        retries = len(retry_delays_s) if retries is None else retries
    if retries is not None:
        extra["retries"] = retries
    if retry_delays_s is not None:
        extra["retry_delays_s"] = retry_delays_s
    return StoreSettings(
        root=str(root),
        catalog_url=catalog_url,
        results_dir=str(Path(results_dir).expanduser().resolve()) if results_dir else None,
        **extra,
    )


@task(name="quarantine", persist_result=False)
def quarantine_files(entries: list[QuarantineEntry], store: StoreSettings) -> list[str]:
    """Copy every quarantined file to ``<store>/quarantine/`` beside a JSON note of the reason.

    The copy is named ``<sha256[:12]>-<name>``: the same bad file re-sent is not copied twice,
    and two bad files of one name stay apart. Returns the store-relative paths of the notes.
    """
    folder = store.root_path / QUARANTINE_DIR
    notes = []
    for entry in entries:
        source = Path(entry.path)
        note: dict[str, Any] = {"source": str(source), "reason": entry.reason}
        try:
            digest = sha256_file(source)
            name = f"{digest[:12]}-{source.name}"
            write_bytes_atomic(folder / name, source.read_bytes())
            note.update(sha256=digest, copy=f"{QUARANTINE_DIR}/{name}")
        except OSError as exc:  # unreadable: the note still says what and why
            name = f"unreadable-{source.name}"
            note["copy_error"] = short_error(exc)
        write_bytes_atomic(folder / f"{name}.json", encode_json(note), allow_replace=True)
        notes.append(f"{QUARANTINE_DIR}/{name}.json")
    return notes


def _check_task_runner() -> None:
    from prefect.context import FlowRunContext
    from prefect.task_runners import ThreadPoolTaskRunner

    context = FlowRunContext.get()
    runner = context.task_runner if context else None
    if runner is not None and not isinstance(runner, ThreadPoolTaskRunner):
        if embedded_server_mode():
            raise BadInputError(
                f"{type(runner).__name__} needs a real Prefect server (PREFECT_API_URL is not "
                "set: every worker process would start its own temporary one); run "
                "`prefect server start` and set PREFECT_API_URL, or use the thread runner"
            )


def _failed_outcome(job: StackJob, state: Any, store: StoreSettings) -> StackOutcome:
    exc = state_error(state)
    if isinstance(exc, StackFailedError):
        return exc.outcome
    error = short_error(exc) if isinstance(exc, BaseException) else str(state.message)
    failed_step = None
    try:  # the catalog knows which step failed even when the driver's error is generic
        summary = open_catalog(store).stack(job.stack_id)
        if summary is not None and summary.failed_step:
            failed_step, error = summary.failed_step, summary.error or error
    except Exception as unreadable:  # the report still names the stack and its error
        get_run_logger().warning("catalog not readable for %s: %s", job.stack_id,
                                 short_error(unreadable))
    return StackOutcome(
        stack_id=job.stack_id,
        rover=job.rover,
        sol=job.sol,
        status="failed",
        failed_step=failed_step,
        error=error,
        n_images=len(job.members),
    )


def _ready(pending: deque, running: dict) -> list[tuple[int, StackJob]]:
    """Pending jobs that may start: all but stereo pairs sharing an image with a focus stack
    still pending or running (the pair's mesh is textured with that stack's merge)."""
    focus = [set(m.sha256 for m in job.members) for _, job in pending if job.kind == "focus"]
    focus += [set(m.sha256 for m in job.members) for _, job, _ in running.values()
              if job.kind == "focus"]
    return [(position, job) for position, job in pending
            if job.kind != "stereo" or not any({m.sha256 for m in job.members} & members
                                                for members in focus)]


def run_stacks(
    jobs: list[StackJob],
    store: StoreSettings,
    params: PipelineParameters,
    *,
    force: bool = False,
    max_in_flight: int | None = None,
    label: str = "downlink",
) -> list[StackOutcome]:
    """Process `jobs` on the flow's task runner; never stops at a failed stack.

    Parameters
    ----------
    jobs : list of StackJob
    store : StoreSettings
    params : PipelineParameters
    force : bool
        Recompute every step.
    max_in_flight : int, optional
        At most this many stacks submitted at once (backfills); default all.
    label : str
        Prefix of the progress artifact's key.

    Returns
    -------
    list of StackOutcome
        In the order of `jobs`.
    """
    from prefect.artifacts import create_progress_artifact, update_progress_artifact

    _check_task_runner()
    logger = get_run_logger()
    total = len(jobs)
    progress_id = None
    try:
        progress_id = create_progress_artifact(
            0.0, key=f"{label}-progress", description=f"0 of {total} stack(s) processed"
        )
    except Exception as exc:  # progress display only
        logger.warning("no progress artifact: %s", short_error(exc))
    if total == 0 and progress_id is not None:
        update_progress_artifact(progress_id, 100.0, description="no stacks to process")
    pending = deque(enumerate(jobs))
    running: dict[int, tuple[int, StackJob, Any]] = {}
    outcomes: dict[int, StackOutcome] = {}
    while pending or running:
        for position, job in _ready(pending, running):
            if max_in_flight is not None and len(running) >= max_in_flight:
                break
            pending.remove((position, job))
            future = run_stack.submit(job, store, params, force)
            running[id(future)] = (position, job, future)
        finished = next(as_completed([entry[2] for entry in running.values()]))
        position, job, future = running.pop(id(finished))
        future.wait()  # sets the final state locally; `.state` alone may ask the API too early
        state = future.state
        if state.is_completed():
            outcomes[position] = future.result()
        else:
            outcomes[position] = _failed_outcome(job, state, store)
            outcome = outcomes[position]
            logger.error(
                "stack %s failed%s: %s",
                job.stack_id,
                f" at {outcome.failed_step}" if outcome.failed_step else "",
                outcome.error,
            )
        if progress_id is not None:
            n_done = len(outcomes)
            n_failed = sum(o.status == "failed" for o in outcomes.values())
            try:
                update_progress_artifact(
                    progress_id,
                    100.0 * n_done / max(total, 1),
                    description=f"{n_done} of {total} stack(s) processed, {n_failed} failed",
                )
            except Exception as exc:
                logger.warning("progress update failed: %s", short_error(exc))
    return [outcomes[k] for k in range(total)]


def run_mosaics_and_terrains(
    downlink: Downlink, store: StoreSettings, *, force: bool = False
) -> tuple[list[StackOutcome], list[str]]:
    """The 3-D branch after the stereo pairs: register each mosaic of pairs
    (`tasks.mosaic.run_mosaic`) and drape each terrain (`tasks.drape.run_terrain`).

    Returns
    -------
    outcomes : list of StackOutcome
        Mosaics, then terrains, in the downlink's order.
    notes : list of str
        One per mesh of a mosaic whose pose is not trusted (never published silently).
    """
    from tasks.drape import run_terrain
    from tasks.mosaic import run_mosaic

    logger = get_run_logger()
    jobs = [*downlink.mosaics, *downlink.terrains]
    futures = [run_mosaic.submit(job, store, force) if job.kind == "mosaic"
               else run_terrain.submit(job, store, force) for job in jobs]
    outcomes, notes = [], []
    for job, future in zip(jobs, futures, strict=True):
        future.wait()
        state = future.state
        if state.is_completed():
            outcome = future.result()
        else:
            outcome = _failed_outcome(job, state, store)
            logger.error("%s %s failed%s: %s", job.kind, job.stack_id,
                         f" at {outcome.failed_step}" if outcome.failed_step else "",
                         outcome.error)
        outcomes.append(outcome)
        for reason in outcome.flagged_meshes.values():
            notes.append(f"mosaic {job.stack_id}: LOW CONFIDENCE {reason}")
            logger.warning("mosaic %s: LOW CONFIDENCE %s", job.stack_id, reason)
    return outcomes, notes


#: The summary's sections of what a stack kept with a flag or left out: (title, the
#: `StackOutcome` field mapping an index to its reason, what the index counts).
_FLAG_SECTIONS = (
    ("Flagged images (left out of their stack's products)", "flagged_images", "image"),
    ("Images merged with a caution (in the products, flagged)", "caution_images", "image"),
    ("Low-confidence meshes (flagged in their mosaic)", "flagged_meshes", "mesh"),
)


def summary_markdown(report: RunReport, title: str) -> str:
    """The run's markdown summary: stacks, failures, quarantined and skipped files."""
    lines = [f"# {title}", "", f"**{report.summary_line()}** in {report.wall_s:.1f} s", ""]
    if report.stacks:
        lines += [
            "| stack | rover | sol | images | status | computed | sharpness gain | "
            "max parallax (px) | error |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for s in report.stacks:
            computed = ", ".join(k for k, v in s.steps.items() if v == "computed") or "-"
            gain = f"{s.sharpness_gain:.3f}" if s.sharpness_gain is not None else "-"
            parallax = f"{s.max_parallax_px:.2f}" if s.max_parallax_px is not None else "-"
            error = f"{s.failed_step}: {s.error}" if s.failed_step else s.error or ""
            error = error.replace("|", "/")
            lines.append(
                f"| {s.stack_id} | {s.rover} | {s.sol} | {s.n_images} | "
                f"**{s.status}** | {computed} | {gain} | {parallax} | {error} |"
            )
        lines.append("")
    for title, field, noun in _FLAG_SECTIONS:
        rows = [
            f"- `{s.stack_id}` {noun} {index}: {reason}"
            for s in report.stacks
            for index, reason in getattr(s, field).items()
        ]
        if rows:
            lines += [f"## {title}", "", *rows, ""]
    if report.failed:
        lines += ["## Failed stacks", ""]
        lines += [
            f"- `{s.stack_id}` failed at **{s.failed_step or '?'}**: {s.error}"
            for s in report.failed
        ]
        lines += [
            "",
            "Fix the cause, then press **Retry** on this flow run: finished work is "
            "reused from the cache, only the failed steps run again.",
            "",
        ]
    if report.quarantine:
        lines += ["## Quarantined files", ""]
        lines += [f"- `{q.path}`: {q.reason}" for q in report.quarantine]
        lines.append("")
    if report.skipped:
        lines += ["## Not processed", ""]
        lines += [
            f"- `{s.stack_id}` ({s.kind}, {len(s.members)} file(s)): {s.reason}"
            for s in report.skipped
        ]
        lines.append("")
    if report.notes:
        lines += ["## Notes", ""] + [f"- {note}" for note in report.notes] + [""]
    return "\n".join(lines)


def finish_run(report: RunReport, title: str, key: str) -> Any:
    """Write the run report (store + markdown artifact); Failed state if any stack failed.

    Returns
    -------
    RunReport or prefect State
        The report, or a ``Failed`` state carrying it (``state.result(raise_on_failure=False)``
        gives the report back) whose message names every failed stack.
    """
    from prefect.artifacts import create_markdown_artifact
    from prefect.runtime import flow_run

    logger = get_run_logger()
    report.flow_run_id = str(flow_run.id) if flow_run.id else None
    stamp = report.started_at.astimezone(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    path = Path(report.store) / REPORTS_DIR / f"{stamp}-{report.flow}.json"
    write_bytes_atomic(path, encode_json(report))
    try:
        create_markdown_artifact(
            summary_markdown(report, title), key=key, description=report.summary_line()
        )
    except Exception as exc:
        logger.warning("no summary artifact: %s", short_error(exc))
    logger.info("%s (report %s)", report.summary_line(), path)
    if not report.failed:
        return report
    reasons = "; ".join(f"{s.stack_id} at {s.failed_step or '?'}: {s.error}" for s in report.failed)
    message = f"{len(report.failed)} of {len(report.stacks)} stack(s) failed: {reasons}"
    if len(message) > _MESSAGE_LIMIT:
        message = message[: _MESSAGE_LIMIT - 3] + "..."
    return Failed(message=message, data=report)


@flow(name="downlink", task_runner=default_task_runner(), log_prints=False)
def downlink_flow(
    inbox: str,
    store: str,
    catalog_url: str | None = None,
    results_dir: str | None = None,
    shadow: bool = True,
    force: bool = False,
    three_d: bool = True,
) -> RunReport:
    """Process a downlink: every focus stack and stereo pair of `inbox` into `store`.

    Parameters
    ----------
    inbox : str
        Folder of new products (searched recursively).
    store : str
        The product store folder (created if needed).
    catalog_url : str, optional
        SQLAlchemy URL of the catalog (default ``<store>/catalog.sqlite``).
    results_dir : str, optional
        Prefect result storage (default ``<store>/.results``).
    shadow : bool
        Run the shadow step.
    force : bool
        Recompute every step even if its cached products are intact.
    three_d : bool
        Run the 3-D branch: stereo pairs through the stereo and mesh steps into
        ``<stack>/stereo/``, then mosaics of pairs through the mosaic step and terrains
        through the drape step (`run_mosaics_and_terrains`); False reports them as skipped.

    Returns
    -------
    RunReport
        (In a ``Failed`` state when any stack failed.)
    """
    started = time.perf_counter()
    report = RunReport(flow="downlink", started_at=datetime.now(UTC), store="", inbox=inbox)
    settings = store_settings(store, catalog_url, results_dir)
    report.store = settings.root
    downlink: Downlink = scan_inbox(inbox, three_d, settings)
    if downlink.quarantine:
        quarantine_files(downlink.quarantine, settings)
    for single in downlink.skipped:
        if single.kind == "single" and single.rover is not None and single.sol is not None:
            hold_single(single, settings)
    report.stacks = run_stacks(downlink.jobs, settings,
                               PipelineParameters(shadow=shadow, three_d=three_d),
                               force=force, label="downlink")
    if downlink.mosaics or downlink.terrains:  # the 3-D branch, after the pairs' meshes
        outcomes, notes = run_mosaics_and_terrains(downlink, settings, force=force)
        report.stacks += outcomes
        report.notes += notes
    catalog = open_catalog(settings)
    for rover, sol in downlink.sols:
        catalog.record_sol(rover, sol)
    report.inbox = downlink.inbox
    report.notes += downlink.notes
    report.skipped, report.quarantine, report.sols = (
        downlink.skipped,
        downlink.quarantine,
        downlink.sols,
    )
    report.wall_s = time.perf_counter() - started
    return finish_run(report, f"Downlink {downlink.inbox}", key="downlink-summary")

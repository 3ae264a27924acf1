"""The backfill flow: reprocess a rover's sols, by default only those not done.

``backfill_flow(store, rover, sols)`` first marks every step done by an older algorithm version
``stale`` in the catalog (`store.catalog.Catalog.mark_stale`), then takes the sols of the range
that are missing, failed, stale, pending or left running (`Catalog.sols_needing_work`; all of
them with ``force``) and reprocesses their stacks, at most `concurrency` at a time:

- from an ``archive`` folder of downlinks when one is given (the only source for sols the
  store has never seen);
- otherwise from the store itself: each stack's ``stack.json`` and ``raw/`` copies.

Steps whose products are current are cache hits, so a stale merge recomputes the merge and
the previews, not the registration. The run ends Failed when any stack failed, as the
downlink flow does.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime

from prefect import flow, get_run_logger

from flows.downlink import finish_run, run_stacks, store_settings
from flows.runners import default_task_runner
from mitk_ops.errors import BadInputError
from schemas.pipeline import PipelineParameters, RunReport, StackJob
from schemas.store import STEPS
from tasks.cache import algorithm_version
from tasks.common import open_catalog
from tasks.ingest import hold_single, job_from_store, scan_inbox

__all__ = ["parse_sols", "format_sols", "mark_stale_steps", "backfill_flow"]


def parse_sols(text: str | int | list[int]) -> list[int]:
    """Sols of ``--sols``: ``5100-5110``, ``5104``, ``5100,5102`` or ``5100-5102,5110``.

    Raises
    ------
    BadInputError
        For anything else (or a range that runs backwards).
    """
    if isinstance(text, int):
        return [text]
    if isinstance(text, list):
        return sorted({int(s) for s in text})
    sols: set[int] = set()
    for part in str(text).replace(" ", "").split(","):
        first, dash, last = part.partition("-")
        if not first.isdigit() or (dash and not last.isdigit()):
            raise BadInputError(f"bad sol range {text!r}: use A-B, A or A,B,...")
        a, b = int(first), int(last) if dash else int(first)
        if b < a:
            raise BadInputError(f"sol range {part!r} runs backwards")
        sols.update(range(a, b + 1))
    return sorted(sols)


def mark_stale_steps(catalog) -> dict[str, int]:
    """Mark every step done by another algorithm version than the current one ``stale``."""
    return {step: catalog.mark_stale(step, algorithm_version(step)) for step in STEPS}


@flow(name="backfill", task_runner=default_task_runner(), log_prints=False)
def backfill_flow(
    store: str,
    rover: str,
    sols: str,
    archive: str | None = None,
    force: bool = False,
    concurrency: int = 2,
    catalog_url: str | None = None,
    results_dir: str | None = None,
    shadow: bool = True,
) -> RunReport:
    """Reprocess the sols `sols` of `rover` that need it (or all of them with `force`).

    Parameters
    ----------
    store : str
        The product store.
    rover : str
        ``spirit``, ``opportunity`` or ``sim``.
    sols : str
        ``A-B``, ``A`` or a comma-separated list of those.
    archive : str, optional
        Folder of old downlinks to read the sols from (needed for sols the store lacks).
    force : bool
        Every sol of the range, every step recomputed.
    concurrency : int
        At most this many stacks in flight at once.
    catalog_url, results_dir : str, optional
        As for the downlink flow.
    shadow : bool
        Run the shadow step.

    Returns
    -------
    RunReport
        (In a ``Failed`` state when any stack failed.)
    """
    from store.layout import validate_rover

    started = time.perf_counter()
    logger = get_run_logger()
    validate_rover(rover)
    wanted = parse_sols(sols)
    settings = store_settings(store, catalog_url, results_dir)
    catalog = open_catalog(settings)
    report = RunReport(
        flow="backfill", started_at=datetime.now(UTC), store=settings.root, inbox=archive
    )
    stale = {step: n for step, n in mark_stale_steps(catalog).items() if n}
    if stale:
        report.notes.append(
            "marked stale (older algorithm version): "
            + ", ".join(f"{step} x{n}" for step, n in stale.items())
        )
    needed = catalog.sols_needing_work(rover, wanted, force=force)
    done = sorted(set(wanted) - set(needed))
    if done:
        report.notes.append(f"{len(done)} sol(s) already done, skipped: {format_sols(done)}")
    logger.info("%s sols %s: %d need work, %d done", rover, format_sols(wanted), len(needed),
                len(done))

    jobs: dict[str, StackJob] = {}
    if archive:
        # sorted against the store: images that reached the archive after their sol was
        # processed join their stack (or make a new one) even in a sol that is done
        downlink = scan_inbox(archive, store=settings)
        for job in downlink.jobs:
            late = job.stack_id in downlink.grown or catalog.stack(job.stack_id) is None
            if job.rover == rover and job.sol in wanted and (job.sol in needed or late):
                jobs[job.stack_id] = job
        report.quarantine = [q for q in downlink.quarantine]
        report.skipped = [s for s in downlink.skipped if s.rover == rover and s.sol in wanted]
        report.notes += downlink.notes
        for single in report.skipped:
            if single.kind == "single" and single.sol is not None:
                hold_single(single, settings)
    for sol in needed:
        for stack in catalog.stacks(rover, sol):
            if stack.stack_id in jobs:
                continue
            try:
                jobs[stack.stack_id] = job_from_store(settings, rover, sol, stack.stack_id)
            except BadInputError as exc:
                report.notes.append(f"stack {stack.stack_id}: cannot rebuild from the store: {exc}")
    with_data = {job.sol for job in jobs.values()}
    missing = [sol for sol in needed if sol not in with_data and catalog.sol(rover, sol) is None]
    if missing:
        report.notes.append(
            f"no data for sol(s) {format_sols(missing)} in the store"
            + (" or the archive" if archive else " (give an archive)")
        )
    ordered = sorted(jobs.values(), key=lambda j: (j.sol, j.stack_id))
    report.stacks = run_stacks(
        ordered,
        settings,
        PipelineParameters(shadow=shadow),
        force=force,
        max_in_flight=max(1, concurrency),
        label="backfill",
    )
    for sol in sorted(with_data):
        catalog.record_sol(rover, sol)
    report.sols = [(rover, sol) for sol in sorted(with_data)]
    report.wall_s = time.perf_counter() - started
    return finish_run(report, f"Backfill {rover} sols {format_sols(wanted)}",
                      key="backfill-summary")


def format_sols(sols: list[int]) -> str:
    """``[1, 2, 3, 7]`` -> ``"1-3, 7"``."""
    out: list[str] = []
    for sol in sorted(sols):
        if out and "-" not in out[-1] and int(out[-1]) == sol - 1:
            out[-1] = f"{out[-1]}-{sol}"
        elif out and "-" in out[-1] and int(out[-1].split("-")[1]) == sol - 1:
            out[-1] = f"{out[-1].split('-')[0]}-{sol}"
        else:
            out.append(str(sol))
    return ", ".join(out) or "none"

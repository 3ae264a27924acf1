"""The reprocess-stack flow: one stack of the store again, from its ``raw/`` copies.

For a stack whose processing failed, after the cause is fixed, or whose steps are stale:
``reprocess_stack_flow(store, stack_id)`` rebuilds the job from ``stack.json`` and ``raw/``
(`tasks.ingest.job_from_store`), marks steps of older algorithm versions stale, and runs the
stack. Current steps are cache hits; ``force`` recomputes everything.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime

from prefect import flow

from flows.backfill import mark_stale_steps
from flows.downlink import finish_run, run_stacks, store_settings
from flows.runners import default_task_runner
from mitk_ops.errors import BadInputError
from schemas.pipeline import PipelineParameters, RunReport
from tasks.common import open_catalog
from tasks.ingest import job_from_store

__all__ = ["reprocess_stack_flow"]


@flow(name="reprocess-stack", task_runner=default_task_runner(), log_prints=False)
def reprocess_stack_flow(
    store: str,
    stack_id: str,
    force: bool = False,
    catalog_url: str | None = None,
    results_dir: str | None = None,
    shadow: bool = True,
) -> RunReport:
    """Reprocess stack `stack_id` of `store`.

    Raises
    ------
    BadInputError
        If the catalog does not know the stack, or its raw inputs are gone.
    """
    started = time.perf_counter()
    settings = store_settings(store, catalog_url, results_dir)
    catalog = open_catalog(settings)
    summary = catalog.stack(stack_id)
    if summary is None:
        raise BadInputError(f"no stack {stack_id!r} in the catalog of {settings.root}")
    report = RunReport(flow="reprocess-stack", started_at=datetime.now(UTC), store=settings.root)
    stale = {step: n for step, n in mark_stale_steps(catalog).items() if n}
    if stale:
        report.notes.append(
            "marked stale (older algorithm version): "
            + ", ".join(f"{step} x{n}" for step, n in stale.items())
        )
    job = job_from_store(settings, summary.rover, summary.sol, stack_id)
    report.stacks = run_stacks(
        [job], settings, PipelineParameters(shadow=shadow), force=force, label="reprocess"
    )
    report.sols = [(summary.rover, summary.sol)]
    report.wall_s = time.perf_counter() - started
    return finish_run(report, f"Reprocess {stack_id}", key="reprocess-summary")

"""The pipeline's deployments: a daily downlink, a parameterised backfill, a reprocess.

Two routes (docs/operations.md):

- **one process**: `serve_deployments` (``mitk serve``) registers the deployments with the
  Prefect API and runs their flow runs itself (``prefect.serve``), until stopped;
- **work pool**: ``deployments/prefect.yaml`` + ``prefect --no-prompt deploy --all
  --prefect-file deployments/prefect.yaml`` + ``prefect worker start --pool mitk``.

The runner of served runs comes from ``$MITK_RUNNER`` / ``$MITK_WORKERS`` (the flow runs load
the flows from their modules, so the environment is how a runner reaches them).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = [
    "DAILY_CRON",
    "DOWNLINK_DEPLOYMENT",
    "ON_DEMAND_DEPLOYMENT",
    "BACKFILL_DEPLOYMENT",
    "REPROCESS_DEPLOYMENT",
    "PREFECT_YAML",
    "build_deployments",
    "serve_deployments",
]

#: Every day at 06:00 UTC: after the night's downlink, before the science team plans.
DAILY_CRON = "0 6 * * *"
DOWNLINK_DEPLOYMENT = "daily-downlink"
#: Where ``mitk downlink`` submits its runs when ``mitk serve`` serves it: runs of a
#: deployment can be retried from the dashboard.
ON_DEMAND_DEPLOYMENT = "on-demand"
BACKFILL_DEPLOYMENT = "backfill"
REPROCESS_DEPLOYMENT = "reprocess-stack"
#: The work-pool route's deployment file.
PREFECT_YAML = Path(__file__).with_name("prefect.yaml")


def build_deployments(
    store: str | Path,
    inbox: str | Path,
    *,
    cron: str = DAILY_CRON,
    timezone: str = "UTC",
    archive: str | Path | None = None,
    catalog_url: str | None = None,
    results_dir: str | None = None,
) -> list[Any]:
    """The three deployments, ready for ``prefect.serve``.

    Parameters
    ----------
    store : str or Path
        The product store every run writes to.
    inbox : str or Path
        The folder the daily downlink run reads.
    cron, timezone : str
        The downlink's schedule.
    archive : str or Path, optional
        Default archive of old downlinks for backfill runs.
    catalog_url, results_dir : str, optional
        As for the flows.

    Returns
    -------
    list of RunnerDeployment
        ``downlink/daily-downlink`` (scheduled), ``downlink/on-demand``, ``backfill/backfill`` and
        ``reprocess-stack/reprocess-stack`` (run on demand, e.g. ``prefect deployment run
        backfill/backfill -p rover=opportunity -p sols=5100-5110``).
    """
    from prefect.schedules import Cron

    from flows.backfill import backfill_flow
    from flows.downlink import downlink_flow
    from flows.reprocess import reprocess_stack_flow

    common: dict[str, Any] = {"store": str(Path(store).resolve())}
    if catalog_url:
        common["catalog_url"] = catalog_url
    if results_dir:
        common["results_dir"] = str(Path(results_dir).resolve())
    downlink = downlink_flow.to_deployment(
        name=DOWNLINK_DEPLOYMENT,
        schedules=[Cron(cron, timezone=timezone)],
        parameters={**common, "inbox": str(Path(inbox).resolve())},
        description="Process the day's MI downlink into the product store.",
        tags=["mitk", "downlink"],
        # Two downlinks at once would only duplicate work (the products stay consistent).
        concurrency_limit=1,
    )
    on_demand = downlink_flow.to_deployment(
        name=ON_DEMAND_DEPLOYMENT,
        parameters={**common, "inbox": str(Path(inbox).resolve())},
        description="Process an inbox now (what `mitk downlink INBOX` submits while this is "
        "served): -p inbox=/data/mer/resent",
        tags=["mitk", "downlink"],
    )
    backfill_params = dict(common)
    if archive:
        backfill_params["archive"] = str(Path(archive).resolve())
    backfill = backfill_flow.to_deployment(
        name=BACKFILL_DEPLOYMENT,
        parameters=backfill_params,
        description="Reprocess a rover's sols (missing, failed or stale ones; -p force=true "
        "for all): -p rover=opportunity -p sols=5100-5110",
        tags=["mitk", "backfill"],
    )
    reprocess = reprocess_stack_flow.to_deployment(
        name=REPROCESS_DEPLOYMENT,
        parameters=common,
        description="Reprocess one stack from its raw copies: -p stack_id=...",
        tags=["mitk"],
    )
    return [downlink, on_demand, backfill, reprocess]


def serve_deployments(
    store: str | Path,
    inbox: str | Path,
    *,
    runner: str | None = None,
    workers: int | None = None,
    limit: int | None = None,
    **options: Any,
) -> None:
    """Serve the deployments of `build_deployments` in this process until interrupted.

    Parameters
    ----------
    runner, workers
        Task runner of the served runs (``$MITK_RUNNER``, ``$MITK_WORKERS``).
    limit : int, optional
        Flow runs at once.
    **options
        Passed to `build_deployments`.
    """
    from prefect import serve

    from flows.runners import RUNNER_ENV, WORKERS_ENV, install_zombie_automation

    install_zombie_automation()
    if runner:
        os.environ[RUNNER_ENV] = runner
    if workers:
        os.environ[WORKERS_ENV] = str(workers)
    serve(*build_deployments(store, inbox, **options), limit=limit)

"""``mitk serve [--store STORE] [--inbox INBOX]``: serve the scheduled deployments (flow.serve).

The store and inbox default to ``$MITK_STORE`` and ``$MITK_INBOX`` (as in
``deployments/prefect.yaml``), so a service runs plain ``mitk serve``.

Registers ``downlink/daily-downlink`` (cron, default every day at 06:00 UTC),
``downlink/on-demand`` (where ``mitk downlink INBOX`` submits its runs while this serves),
``backfill/backfill`` and ``reprocess-stack/reprocess-stack`` with the Prefect API and runs
their flow runs in this process until interrupted. With a real server (``prefect server
start``, ``PREFECT_API_URL``) they show in the dashboard, where Run and Retry work;
``--dry-run`` only prints what would be served.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mitk_ops.errors import BadInputError

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``serve`` sub-command."""
    from deployments.serve import DAILY_CRON

    parser = subparsers.add_parser(
        "serve",
        description="Serve the pipeline's deployments (prefect flow.serve): the daily "
        "downlink of INBOX on a cron schedule, and on-demand backfill and reprocess runs.",
    )
    parser.add_argument(
        "--store",
        type=Path,
        default=_env_path("MITK_STORE"),
        help="the product store folder (default $MITK_STORE)",
    )
    parser.add_argument(
        "--inbox",
        type=Path,
        default=_env_path("MITK_INBOX"),
        help="folder the daily downlink run processes (default $MITK_INBOX)",
    )
    parser.add_argument("--archive", type=Path, help="default archive for backfill runs")
    parser.add_argument(
        "--cron", default=DAILY_CRON, help=f"downlink schedule (default {DAILY_CRON!r})"
    )
    parser.add_argument("--timezone", default="UTC", help="of the schedule (default UTC)")
    parser.add_argument("--catalog", metavar="URL", help="SQLAlchemy URL of the catalog")
    parser.add_argument(
        "--runner",
        default=None,
        help="task runner of the served runs (thread, dask, dask://HOST:PORT)",
    )
    parser.add_argument("--workers", type=int, metavar="N")
    parser.add_argument("--limit", type=int, metavar="N", help="flow runs at once")
    parser.add_argument(
        "--dry-run", action="store_true", help="print the deployments and exit without serving"
    )
    parser.set_defaults(func=run)


def _env_path(name: str) -> Path | None:
    value = os.environ.get(name)
    return Path(value) if value else None


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted (or print the deployments with ``--dry-run``)."""
    if args.store is None or args.inbox is None:
        raise BadInputError("give --store and --inbox (or set MITK_STORE and MITK_INBOX)")
    from prefect.schedules import Cron

    from deployments.serve import build_deployments, serve_deployments
    from flows.runners import check_runner, embedded_server_mode

    try:
        Cron(args.cron, timezone=args.timezone)
    except ValueError as exc:
        raise BadInputError(f"bad schedule: {exc}") from None
    if args.runner:
        check_runner(args.runner)
    if not args.inbox.is_dir() and not args.dry_run:
        raise BadInputError("inbox folder not found", args.inbox)
    options = {
        "cron": args.cron,
        "timezone": args.timezone,
        "archive": args.archive,
        "catalog_url": args.catalog,
    }
    if args.dry_run:
        for deployment in build_deployments(args.store, args.inbox, **options):
            schedules = ", ".join(
                str(getattr(s.schedule, "cron", s.schedule)) for s in deployment.schedules or []
            )
            print(
                f"{deployment.flow_name}/{deployment.name}: "
                f"{('schedule ' + schedules) if schedules else 'on demand'}; parameters "
                f"{deployment.parameters}"
            )
        return 0
    if embedded_server_mode():
        print(
            "mitk serve: note: no PREFECT_API_URL, so the runs go to a temporary embedded "
            "server without a dashboard; start `prefect server start` and set "
            "PREFECT_API_URL to see them and press Retry (docs/operations.md)",
            file=sys.stderr,
        )
    serve_deployments(
        args.store,
        args.inbox,
        runner=args.runner,
        workers=args.workers,
        limit=args.limit,
        **options,
    )
    return 0

"""``mitk backfill --store STORE --rover R --sols A-B``: reprocess old sols.

By default only the sols of the range that are missing, failed or stale (an algorithm
version was bumped) are processed; ``--force`` redoes them all. Exit status as ``mitk
downlink``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flows.commands.downlink import (
    add_runner_arguments,
    add_store_arguments,
    begin_server_start,
    print_report,
    run_flow,
    store_parameters,
)
from mitk_ops.errors import BadInputError
from store.layout import ROVERS

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``backfill`` sub-command."""
    parser = subparsers.add_parser(
        "backfill",
        description="Run the backfill flow over a sol range: sols already done are skipped, "
        "failed and stale ones (older algorithm versions) redone from the store's raw copies "
        "or from --archive; --force redoes every sol.",
    )
    add_store_arguments(parser)
    parser.add_argument("--rover", required=True, choices=ROVERS)
    parser.add_argument(
        "--sols",
        required=True,
        metavar="A-B",
        help="sol range: A-B, A, or a comma-separated list of those",
    )
    parser.add_argument(
        "--archive",
        type=Path,
        metavar="DIR",
        help="folder of old downlinks (needed for sols the store lacks)",
    )
    parser.add_argument(
        "--concurrency",
        type=int,
        default=2,
        metavar="N",
        help="stacks in flight at once (default 2)",
    )
    add_runner_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the run report as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the backfill flow; returns the exit status."""
    from flows.backfill import backfill_flow, parse_sols
    from flows.runners import check_runner

    parse_sols(args.sols)  # bad ranges are usage errors, before anything starts
    check_runner(args.runner)
    if args.archive is not None and not args.archive.is_dir():
        raise BadInputError("archive folder not found", args.archive)
    if args.concurrency < 1:
        raise BadInputError(f"--concurrency must be >= 1, got {args.concurrency}")
    server_start = begin_server_start(args)
    result = run_flow(
        backfill_flow,
        args,
        server_start=server_start,
        rover=args.rover,
        sols=args.sols,
        archive=str(args.archive.resolve()) if args.archive else None,
        concurrency=args.concurrency,
        **store_parameters(args),
    )
    return print_report(result, as_json=args.json)

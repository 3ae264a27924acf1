"""``mitk downlink INBOX --store STORE``: run the downlink flow on a folder of new products.

Also the options and printing the other pipeline commands (backfill, reprocess, demo) share:
`add_store_arguments`, `add_runner_arguments`, `run_flow` and `print_report`.

Exit status: 0 when every stack was processed, 1 when any stack failed (the run is Failed in
Prefect; Retry it there once the cause is fixed), 2 for bad usage or input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from mitk_ops.errors import BadInputError

__all__ = [
    "register",
    "run",
    "add_store_arguments",
    "add_runner_arguments",
    "run_flow",
    "print_report",
]


def add_store_arguments(parser: argparse.ArgumentParser, *, required: bool = True) -> None:
    """``--store``, ``--catalog``, ``--results``."""
    parser.add_argument(
        "--store", required=required, type=Path, help="the product store folder (created if needed)"
    )
    parser.add_argument(
        "--catalog",
        metavar="URL",
        help="SQLAlchemy URL of the catalog (default: $MITK_CATALOG_URL or "
        "STORE/catalog.sqlite), e.g. postgresql+psycopg://host/mitk",
    )
    parser.add_argument(
        "--results",
        metavar="DIR",
        type=Path,
        help="Prefect result storage (default STORE/.results)",
    )


def add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    """``--runner``, ``--workers``, ``--no-shadow``, ``--force``."""
    parser.add_argument(
        "--runner",
        default="thread",
        metavar="RUNNER",
        help="thread (default), dask (a local Dask cluster) or dask://HOST:PORT "
        "(an existing scheduler); Dask needs a real Prefect server "
        "(PREFECT_API_URL)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="threads or local Dask workers (default: the number of cores)",
    )
    parser.add_argument(
        "--no-shadow", dest="shadow", action="store_false", help="skip the shadow step"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="recompute every step even when its products are current",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``downlink`` sub-command."""
    parser = subparsers.add_parser(
        "downlink",
        description="Run the downlink flow: sort INBOX into stacks, quarantine bad files, and "
        "register, de-parallax, merge and publish every focus stack into STORE; stereo pairs "
        "go to textured meshes (unless --no-3d). Finished "
        "work is cached: a second run recomputes nothing.",
    )
    parser.add_argument("inbox", type=Path, help="folder of new products (searched recursively)")
    add_store_arguments(parser)
    add_runner_arguments(parser)
    parser.add_argument("--no-3d", dest="three_d", action="store_false",
                        help="skip the 3-D branch (stereo pairs are reported, not processed)")
    parser.add_argument("--json", action="store_true", help="print the run report as JSON")
    parser.set_defaults(func=run)


def run_flow(flow: Any, args: argparse.Namespace, **parameters: Any) -> tuple[Any, Any]:
    """Run `flow` on the runner ``args`` ask for; return (final state, report or error).

    Raises
    ------
    BadInputError
        For a runner that needs a real Prefect server in embedded mode, or when the flow
        failed on bad input (e.g. an unknown stack).
    """
    from prefect import tags

    from flows.automations import RUN_TAG
    from flows.runners import check_runner, install_zombie_automation, make_task_runner

    check_runner(args.runner)
    runner = make_task_runner(args.runner, args.workers)
    install_zombie_automation()
    with tags(RUN_TAG):
        state = flow.with_options(task_runner=runner)(**parameters, return_state=True)
    result = state.result(raise_on_failure=False)
    if isinstance(result, BadInputError):
        raise result
    return state, result


def _store_parameters(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "store": str(args.store),
        "catalog_url": args.catalog,
        "results_dir": str(args.results) if args.results else None,
        "shadow": args.shadow,
        "force": args.force,
    }


def print_report(report: Any, state: Any, *, as_json: bool = False) -> int:
    """Print a run report; return the exit status (0 done, 1 any failure)."""
    from schemas.pipeline import RunReport

    if not isinstance(report, RunReport):
        print(f"the flow run ended {state.type.value}: {state.message or report}", file=sys.stderr)
        return 1
    if as_json:
        print(report.model_dump_json(indent=2))
        return 0 if state.is_completed() else 1
    where = f"{report.inbox} -> " if report.inbox else ""
    print(f"{report.flow} {where}{report.store}: {report.summary_line()} in {report.wall_s:.1f} s")
    for s in report.stacks:
        if s.status == "done":
            computed = [k for k, v in s.steps.items() if v == "computed"]
            work = "computed " + ", ".join(computed) if computed else "all cached"
            gain = f", sharpness gain {s.sharpness_gain:.2f}" if s.sharpness_gain else ""
            print(
                f"  done    {s.rover} sol {s.sol}  {s.stack_id}  ({s.n_images} images; "
                f"{work}{gain})"
            )
            for index, reason in s.flagged_images.items():
                print(f"    FLAGGED image {index} left out of the products: {reason}")
        else:
            print(
                f"  FAILED  {s.rover} sol {s.sol}  {s.stack_id}  at "
                f"{s.failed_step or '?'}: {s.error}"
            )
    for q in report.quarantine:
        print(f"  quarantined {q.path}: {q.reason}")
    for s in report.skipped:
        print(f"  not processed {s.stack_id} ({s.kind}): {s.reason}")
    for note in report.notes:
        print(f"  note: {note}")
    if report.failed:
        print(
            "Fix the cause, then Retry the flow run in the Prefect dashboard (or run this "
            "command again): finished work is reused.",
            file=sys.stderr,
        )
    return 0 if state.is_completed() else 1


def run(args: argparse.Namespace) -> int:
    """Run the downlink flow; returns the exit status."""
    from flows.downlink import downlink_flow

    if not args.inbox.is_dir():
        raise BadInputError("inbox folder not found", args.inbox)
    state, report = run_flow(downlink_flow, args, inbox=str(args.inbox.resolve()),
                             three_d=args.three_d, **_store_parameters(args))
    return print_report(report, state, as_json=args.json)

"""``mitk status --store STORE [--rover R] [--sol N] [--json]``: the catalog's view.

Without ``--sol``: every rover's sols with their status and stack counts (the partition view
Prefect does not have). With ``--sol``: that sol's stacks, each step's status, and the error
of any failed step.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from mitk_ops.errors import BadInputError
from store.layout import ROVERS

__all__ = ["register", "run"]

_STEP_MARK = {
    "done": "ok",
    "failed": "FAILED",
    "running": "running",
    "stale": "stale",
    "pending": "pending",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``status`` sub-command."""
    parser = subparsers.add_parser(
        "status",
        description="Show what the store's catalog knows: per rover and sol the status "
        "(done / failed / stale / pending / running) and stack counts; with --sol the "
        "stacks, each step's status and the errors.",
    )
    parser.add_argument(
        "--store",
        type=Path,
        default=_env_path("MITK_STORE"),
        help="the product store folder (default $MITK_STORE)",
    )
    parser.add_argument("--catalog", metavar="URL", help="SQLAlchemy URL of the catalog")
    parser.add_argument("--rover", choices=ROVERS)
    parser.add_argument("--sol", type=int, metavar="N", help="show this sol's stacks")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.set_defaults(func=run)


def _env_path(name: str) -> Path | None:
    value = os.environ.get(name)
    return Path(value) if value else None


def run(args: argparse.Namespace) -> int:
    """Print the catalog's view; returns the exit status."""
    from store.catalog import Catalog

    if args.store is None and args.catalog is None:
        raise BadInputError("give --store STORE (or set MITK_STORE)")
    if args.catalog is None and not args.store.is_dir():
        raise BadInputError("store folder not found", args.store)
    with Catalog(args.catalog or args.store, create=False) as catalog:
        rovers = [args.rover] if args.rover else catalog.rovers()
        if args.sol is None:
            return _print_sols(catalog, rovers, args.json)
        return _print_stacks(catalog, rovers, args.sol, args.json)


def _print_sols(catalog, rovers: list[str], as_json: bool) -> int:
    summaries = {rover: catalog.sols(rover) for rover in rovers}
    if as_json:
        print(
            json.dumps(
                {r: [s.model_dump(mode="json") for s in sols] for r, sols in summaries.items()},
                indent=2,
            )
        )
        return 0
    if not any(summaries.values()):
        print("no sols recorded yet")
        return 0
    for rover, sols in summaries.items():
        print(f"{rover}: {len(sols)} sol(s)")
        for s in sols:
            counts = ", ".join(
                f"{n} {name}"
                for name, n in (
                    ("done", s.n_done),
                    ("failed", s.n_failed),
                    ("stale", s.n_stale),
                    ("pending", s.n_pending),
                    ("running", s.n_running),
                )
                if n
            )
            print(
                f"  sol {s.sol:5d}  {s.status:8s} {s.n_stacks} stack(s)"
                + (f" ({counts})" if counts else "")
            )
    return 0


def _print_stacks(catalog, rovers: list[str], sol: int, as_json: bool) -> int:
    found = {
        rover: catalog.stacks(rover, sol) for rover in rovers if catalog.sol(rover, sol) is not None
    }
    if not found:
        raise BadInputError(
            f"sol {sol} is not in the catalog" + (f" for {rovers[0]}" if len(rovers) == 1 else "")
        )
    if as_json:
        print(
            json.dumps(
                {r: [s.model_dump(mode="json") for s in stacks] for r, stacks in found.items()},
                indent=2,
            )
        )
        return 0
    for rover, stacks in found.items():
        summary = catalog.sol(rover, sol)
        print(f"{rover} sol {sol}: {summary.status}, {len(stacks)} stack(s)")
        for stack in stacks:
            steps = "  ".join(
                f"{name} {_STEP_MARK.get(rec.status, rec.status)}"
                for name, rec in stack.steps.items()
            )
            print(f"  {stack.status:8s} {stack.stack_id}  ({stack.n_images} images)  {steps}")
            if stack.status == "failed":
                print(f"           failed at {stack.failed_step}: {stack.error}")
    return 0

"""``mitk reprocess STACK_ID --store STORE [--force]``: one stack again, from its raw copies."""

from __future__ import annotations

import argparse

from flows.commands.downlink import (
    add_runner_arguments,
    add_store_arguments,
    begin_server_start,
    print_report,
    run_flow,
    store_parameters,
)

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``reprocess`` sub-command."""
    parser = subparsers.add_parser(
        "reprocess",
        description="Run the reprocess-stack flow: rebuild the stack from its stack.json and "
        "raw/ copies and run every step that is not current (--force: every step).",
    )
    parser.add_argument("stack_id", metavar="STACK_ID", help="as `mitk status --sol N` lists")
    add_store_arguments(parser)
    add_runner_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the run report as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the reprocess flow; returns the exit status."""
    from flows.runners import check_runner
    from store.catalog import Catalog

    check_runner(args.runner)
    # Unknown stacks and stores are bad input: say so before a flow run is made.
    with Catalog(args.catalog or args.store, create=False) as catalog:
        if catalog.stack(args.stack_id) is None:
            from mitk_ops.errors import BadInputError

            raise BadInputError(f"no stack {args.stack_id!r} in the catalog", args.store)
    server_start = begin_server_start(args)  # boots while the flow's modules import
    from flows.reprocess import reprocess_stack_flow

    result = run_flow(
        reprocess_stack_flow, args, server_start=server_start, stack_id=args.stack_id,
        **store_parameters(args),
    )
    return print_report(result, as_json=args.json)

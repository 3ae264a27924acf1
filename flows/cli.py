"""The ``mitk`` command.

Each sub-command lives in its own module under ``flows.commands`` exposing
``register(subparsers)``, which adds its parser and sets ``func`` (``args -> int``).
`BadInputError` anywhere becomes one line on stderr and exit status 2 (docs/design.md).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from mitk_ops.errors import BadInputError

# Order is the order of `mitk --help`.
COMMANDS = (
    "simulate",
    "register",
    "merge",
    "shadow",
    "plan",
    "stereo",
    "mesh_register",
    "drape",
    "browse",
    "inspect",
    "demo",
    "downlink",
    "backfill",
    "reprocess",
    "status",
    "serve",
)


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="mitk",
        description="MER Microscopic Imager toolkit: register, de-parallax and merge MI focus "
        "stacks, and run the downlink pipeline.",
    )
    from mitk_ops import __version__

    parser.add_argument("--version", action="version", version=f"mitk {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMANDS:
        importlib.import_module(f"flows.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mitk`` console script; returns the exit status."""
    # Offline machines: Prefect's analytics heartbeat only produces lock errors there.
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # Prefect's temporary server gets 20 s to start by default; a busy 2-core machine has
    # been seen to need more, and a run should never fail for that alone
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    from flows.automations import configure_heartbeat

    try:
        # before Prefect reads its settings: flow runs' heartbeats are how a killed run is
        # told from a running one (flows.automations)
        configure_heartbeat()
    except BadInputError as exc:
        print(f"mitk: error: {exc}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BadInputError as exc:
        print(f"mitk {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mitk {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""The ``mitk`` command.

Each sub-command lives in its own module ``flows.commands.<name>`` (``-`` in the name becomes
``_``) exposing ``register(subparsers)``, which adds its parser (its description and arguments)
and sets ``func`` (``args -> int``). `COMMANDS` lists the commands with their one-line help:
only the module of the chosen command is imported, so that ``mitk merge`` does not wait for the
imports of the Prefect pipeline, the shadow models or the 3-D stack, and ``mitk --help`` lists
every command without importing any. Adding a command is its module plus one line in
`COMMANDS`. `BadInputError` anywhere becomes one line on stderr and exit status 2
(docs/design.md).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from mitk_ops.errors import BadInputError, MitkError

#: name -> one-line help, in the order of ``mitk --help``.
COMMANDS: dict[str, str] = {
    "simulate": "simulate an MI focus stack with ground truth (to try the toolkit)",
    "register": "register a stack to its reference image (homography + gain/offset)",
    "merge": "merge a focus stack into one all-in-focus image",
    "shadow": "detect and remove the cast shadow in one image (mask, matte, corrected image)",
    "plan": "plan a stack: how many images, and how much compression the downlink can afford",
    "stereo": "stereo pair to disparity, xyz and textured meshes (GLB, PLY, OBJ)",
    "mesh-register": "register MI stereo meshes into one mosaic (poses.json, mosaic.glb)",
    "drape": "drape MI images onto a Pancam/Navcam terrain mesh (draped.glb, drape.json)",
    "browse": "serve the MI Browser over a product store",
    "inspect": "print the parsed label record of MER products (and their stacks)",
    "export": "write a stack's registered, de-parallaxed or merged images (made on demand)",
    "demo": "simulate a downlink, process it with the real flow, show where to look",
    "downlink": "process a downlink folder into the product store (Prefect flow)",
    "backfill": "reprocess a rover's old sols (missing, failed or stale ones)",
    "reprocess": "reprocess one stack of the store (after a fix, or when stale)",
    "status": "show the catalog: sols and stacks with their status",
    "serve": "serve the daily and on-demand downlink, backfill and reprocess deployments",
}


def command_module(name: str):
    """Import and return the module of command `name` (``flows.commands.<name>``)."""
    return importlib.import_module(f"flows.commands.{name.replace('-', '_')}")


def chosen_command(argv: list[str]) -> str | None:
    """The command named in `argv` (its first non-option word), or None.

    The top-level options take no value, so the first word that is not an option is the
    command; an unknown one is left to the parser to refuse. None as well when a top-level
    ``--help`` or ``--version`` comes first (they act before any command is parsed).
    """
    for arg in argv:
        if arg in ("-h", "--help", "--version"):
            return None
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Return the top-level parser, with the full parser of `command` only.

    Parameters
    ----------
    command : str, optional
        The chosen command: its module is imported and registers its parser. The other
        commands get a placeholder carrying their help line (enough for ``mitk --help`` and
        for refusing an unknown command).
    """
    parser = argparse.ArgumentParser(
        prog="mitk",
        description="MER Microscopic Imager toolkit: register, de-parallax and merge MI focus "
        "stacks, and run the downlink pipeline.",
    )
    from mitk_ops import __version__

    parser.add_argument("--version", action="version", version=f"mitk {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name, help_line in COMMANDS.items():
        if name == command:
            command_module(name).register(subparsers)
        else:
            subparsers.add_parser(name, help=help_line, add_help=False)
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
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(chosen_command(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BadInputError as exc:
        print(f"mitk {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except MitkError as exc:  # an operational failure (e.g. no Prefect server): one line
        print(f"mitk {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"mitk {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

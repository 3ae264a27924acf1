"""``mitk browse --store STORE [--host 127.0.0.1] [--port 8000]``: serve the MI Browser."""

from __future__ import annotations

import argparse
import ipaddress
import sys
from pathlib import Path

from mitk_ops.errors import BadInputError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``browse`` sub-command."""
    parser = subparsers.add_parser(
        "browse",
        description="Serve the MI Browser (rover -> sol -> stack pages, frame flipping, "
        "downloads) over a product store. Read-only; binds 127.0.0.1 unless told otherwise.",
    )
    parser.add_argument("--store", required=True, type=Path, help="the product store folder")
    parser.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"address to bind (default {DEFAULT_HOST}: this machine only)",
    )
    parser.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT})"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted; returns the exit status."""
    import uvicorn

    from browser.app import create_app

    if not 0 < args.port < 65536:
        raise BadInputError(f"--port must be 1..65535, got {args.port}")
    if not args.store.is_dir():
        raise BadInputError("store folder not found", args.store)
    app = create_app(args.store)
    if not _is_loopback(args.host):
        # Not refused (a team may want it on their network), but never by accident.
        print(
            f"mitk browse: warning: serving on {args.host}, reachable from other machines",
            file=sys.stderr,
        )
    print(f"MI Browser on http://{args.host}:{args.port}/ (store {args.store.resolve()})")
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

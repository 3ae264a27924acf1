"""``mitk export STACK --store STORE --what registered|parallax|merged [--out DIR]``.

The store keeps raw images, registrations, correspondence maps, merges and previews; the
registered and de-parallaxed images are made from them on demand (`tasks.derived`). This
command writes them for a user: to ``DIR``, or, without ``--out``, into the stack's own folder
(``registered/``, ``parallax/``) recorded in its manifest with their provenance. One line per
file on stdout.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mitk_ops.errors import BadInputError

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` sub-command."""
    parser = subparsers.add_parser(
        "export",
        description="Make a stored stack's registered images (registered_<i>.tif and "
        "registration.json), parallax-removed images (deparallaxed_<i>.tif and "
        "parallax_magnitude.tif) or merge products (merged.tif, depth_index.tif, "
        "depth_mm.tif) from what the store keeps, and write them to --out DIR, or into the "
        "stack's folder in the store when --out is not given.",
    )
    parser.add_argument("stack", metavar="STACK", help="the stack id (see mitk status --sol N)")
    parser.add_argument(
        "--store",
        type=Path,
        default=_env_path("MITK_STORE"),
        help="the product store folder (default $MITK_STORE)",
    )
    # checked by tasks.derived.export_stack (its EXPORTS), imported only when the command runs
    parser.add_argument("--what", required=True, metavar="registered|parallax|merged",
                        help="which images")
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="folder to write to (default: the store)"
    )
    parser.set_defaults(func=run)


def _env_path(name: str) -> Path | None:
    value = os.environ.get(name)
    return Path(value) if value else None


def run(args: argparse.Namespace) -> int:
    """Export the images; returns the exit status."""
    from store.catalog import Catalog
    from store.layout import StackPaths
    from tasks.derived import export_stack

    if args.store is None:
        raise BadInputError("give --store STORE (or set MITK_STORE)")
    if not args.store.is_dir():
        raise BadInputError("store folder not found", args.store)
    root = args.store.resolve()
    with Catalog(root, create=False) as catalog:
        stack = catalog.stack(args.stack)
        if stack is None:
            raise BadInputError(f"unknown stack {args.stack!r} in the catalog", root)
        paths = StackPaths(root, stack.rover, stack.sol, stack.stack_id)
        files = export_stack(paths, args.what, args.out,
                             catalog=None if args.out is not None else catalog)
    for file in files:
        print(file)
    where = args.out if args.out is not None else paths.dir
    print(f"mitk export: {len(files)} file(s) of {args.stack} ({args.what}) in {where}",
          file=sys.stderr)
    return 0

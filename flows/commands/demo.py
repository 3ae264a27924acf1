"""``mitk demo [--store STORE]``: simulate a downlink, run the real flow on it, say where to look.

Writes a simulated multi-rover, multi-sol MI downlink (PDS3 products with CAHVOR models, one
of them corrupt) into ``STORE/demo-inbox``, runs the downlink flow on Prefect's embedded
server, prints what was made and the ``mitk browse`` command. Default store
``./mitk-demo-store``; the sizes are options (the defaults take about a minute here).
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from mitk_ops.errors import BadInputError

__all__ = ["DEFAULT_STORE", "register", "run"]

DEFAULT_STORE = Path("mitk-demo-store")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``demo`` sub-command."""
    parser = subparsers.add_parser(
        "demo",
        description="Simulate an MI downlink (Opportunity and Spirit, several sols, focus "
        "stacks as PDS3 products with camera models, one corrupt file), run the downlink "
        "flow on it and print how to browse the result.",
    )
    parser.add_argument(
        "--store",
        type=Path,
        default=DEFAULT_STORE,
        help=f"product store to fill (default ./{DEFAULT_STORE})",
    )
    parser.add_argument(
        "--rovers",
        type=int,
        default=2,
        choices=(1, 2),
        help="1: Opportunity; 2: and Spirit (default 2)",
    )
    parser.add_argument(
        "--sols", type=int, default=2, metavar="N", help="sols per rover (default 2)"
    )
    parser.add_argument(
        "--stacks", type=int, default=5, metavar="N", help="focus stacks in all (default 5)"
    )
    parser.add_argument(
        "--images", type=int, default=4, metavar="N", help="images per stack (default 4)"
    )
    parser.add_argument(
        "--binning",
        type=int,
        default=2,
        choices=(1, 2, 4),
        help="1: full 1024x1024 frames, 2: 512x512 (default), 4: 256x256",
    )
    parser.add_argument(
        "--shadow-stacks",
        type=int,
        default=1,
        metavar="N",
        help="stacks with a simulated cast shadow (default 1)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--runner",
        default="thread",
        help="thread (default), dask or dask://HOST:PORT (needs a Prefect server)",
    )
    parser.add_argument("--workers", type=int, metavar="N")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Simulate, process, report; returns the exit status."""
    from flows.commands.downlink import FlowRunResult, print_report
    from flows.demo import run_demo
    from flows.runners import check_runner
    from store.catalog import Catalog

    if args.sols < 1 or args.stacks < 1 or args.images < 2:
        raise BadInputError("need --sols >= 1, --stacks >= 1 and --images >= 2")
    check_runner(args.runner)
    store = args.store.resolve()
    print(
        f"mitk demo: simulating {args.stacks} focus stack(s) of {args.images} images "
        f"({1024 // args.binning}x{1024 // args.binning}) over {args.rovers} rover(s) x "
        f"{args.sols} sol(s), plus one corrupt file, into {store / 'demo-inbox'}"
    )
    demo, state = run_demo(
        store,
        runner=args.runner,
        workers=args.workers,
        n_rovers=args.rovers,
        n_sols=args.sols,
        n_stacks=args.stacks,
        n_images=args.images,
        binning=args.binning,
        shadow_stacks=args.shadow_stacks,
        seed=args.seed,
    )
    report = state.result(raise_on_failure=False)
    status = print_report(FlowRunResult.of_local_run(state, report))
    print()
    with Catalog(store, create=False) as catalog:
        for rover in catalog.rovers():
            for sol in catalog.sols(rover):
                print(f"  {rover} sol {sol.sol}: {sol.status}, {sol.n_stacks} stack(s)")
        n_products = catalog.count_products()
    print(f"\n{n_products} products in {store} (catalog {store / 'catalog.sqlite'})")
    quoted = shlex.quote(str(store))
    print(f"Browse them:   mitk browse --store {quoted}   (then open http://127.0.0.1:8000/)")
    print(f"Status:        mitk status --store {quoted}")
    print(f"Again (cached): mitk downlink {shlex.quote(str(demo.folder))} --store {quoted}")
    return status

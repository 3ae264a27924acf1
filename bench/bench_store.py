"""Store size benchmark: a stack's folder against its raw images, and on-demand export time.

Runs the real downlink flow (threads, Prefect's embedded server) on

1. the demo downlink (`mitk_ops.simulate_downlink.write_demo_downlink` with ``mitk demo``'s
   defaults: 5 stacks of 4 512x512 frames, one with a cast shadow), or an existing store
   (``--demo-store``, e.g. one ``mitk demo --store DIR`` filled);
2. a bench downlink of full-size stacks (``--stacks`` stacks of 5 1024x1024 frames, the first
   with a cast shadow),

and prints per stack its folder size / raw size (target <= 3x) with the breakdown by folder.
Then the export of one full-size stack's registered images (``mitk export --what registered
--out DIR``, `tasks.derived.export_stack`), median of ``--repeats`` runs (target <= 1 s), wall
and CPU time, next to a peer timed in the same runs: reading the five input images and writing
them as float32 TIFF, the floor of any export made from the raw images.

    .venv/bin/python bench/bench_store.py [--demo-store DIR] [--stacks 2] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_RATIO = 3.0
TARGET_EXPORT_S = 1.0
FOLDERS = ("raw", "registered", "parallax", "merge", "shadow", "previews")


def folder_sizes(stack_dir: Path) -> dict[str, int]:
    """Bytes per top-level folder of a stack (files directly in it under ``other``)."""
    from store.layout import stored_bytes

    sizes = {name: stored_bytes(stack_dir / name) for name in FOLDERS}
    sizes["other"] = stored_bytes(stack_dir) - sum(sizes.values())
    return sizes


def stack_dirs(store: Path) -> list[Path]:
    from store.catalog import Catalog
    from store.layout import StackPaths

    with Catalog(store, create=False) as catalog:
        return [StackPaths(store, s.rover, s.sol, s.stack_id).dir
                for rover in catalog.rovers() for sol in catalog.sols(rover)
                for s in catalog.stacks(rover, sol.sol) if s.status == "done"]


def report_sizes(title: str, store: Path) -> list[float]:
    """Print each stack's size ratio and breakdown; return the ratios."""
    print(f"\n{title}: {store}")
    header = "".join(f"{k:>11}" for k in (*FOLDERS, "other"))
    print(f"  {'stack (MB)':<42}{'total':>7}{'ratio':>7}{header}")
    ratios = []
    for folder in stack_dirs(store):
        sizes = folder_sizes(folder)
        total, raw = sum(sizes.values()), sizes["raw"]
        ratio = total / raw
        ratios.append(ratio)
        parts = "".join(f"{sizes.get(k, 0) / 1e6:>11.2f}" for k in (*FOLDERS, "other"))
        print(f"  {folder.name:<42}{total / 1e6:>7.2f}{ratio:>6.2f}x{parts}")
    verdict = "met" if max(ratios) <= TARGET_RATIO else "MISSED"
    print(f"  store / raw per stack: median {statistics.median(ratios):.2f}x, "
          f"max {max(ratios):.2f}x (target <= {TARGET_RATIO:g}x: {verdict})")
    return ratios


def run_downlink(inbox: Path, store: Path) -> None:
    from flows.downlink import downlink_flow

    t0 = time.perf_counter()
    state = downlink_flow(inbox=str(inbox), store=str(store), return_state=True)
    if not state.is_completed():
        raise SystemExit(f"flow run ended {state.type.value}: {state.message}")
    print(f"  downlink flow: {time.perf_counter() - t0:.0f} s")


def time_export(stack_dir: Path, repeats: int) -> None:
    """Median export time of one stack's registered images, and a peer timed alongside."""
    from mitk_ops.imageio import read_image, write_tiff
    from store.layout import StackPaths
    from tasks.derived import export_stack, sources_in_store

    sol = int(stack_dir.parent.name.removeprefix("sol"))
    paths = StackPaths(stack_dir.parents[2], stack_dir.parents[1].name, sol, stack_dir.name)
    sources = sources_in_store(paths, with_maps=False)
    inputs = [paths.root / ref.path for ref in sources.inputs[1:]]  # [0]: registration.json
    walls: dict[str, list[float]] = {"registered": [], "parallax": [], "peer": []}
    cpus: dict[str, list[float]] = {"registered": [], "parallax": [], "peer": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            for what in ("registered", "parallax", "peer"):
                t0, c0 = time.perf_counter(), time.process_time()
                if what == "peer":
                    for i, path in enumerate(inputs):
                        write_tiff(Path(tmp) / f"peer_{i}.tif", read_image(path))
                else:
                    files = export_stack(paths, what, Path(tmp) / f"{what}{k}")
                walls[what].append(time.perf_counter() - t0)
                cpus[what].append(time.process_time() - c0)
                if what == "registered":
                    size = sum(f.stat().st_size for f in files if f.suffix == ".tif")
    n, shape = len(inputs), sources.shape
    wall = {what: statistics.median(values) for what, values in walls.items()}
    cpu = {what: statistics.median(values) for what, values in cpus.items()}
    load = os.getloadavg()[0]
    verdict = "met" if wall["registered"] <= TARGET_EXPORT_S else "MISSED"
    print(f"\nexport of {stack_dir.name} ({n} x {shape[1]}x{shape[0]}), median of {repeats}, "
          f"load average {load:.1f} on {os.cpu_count()} cores:")
    print(f"  --what registered: {wall['registered']:.2f} s wall, {cpu['registered']:.2f} CPU-s "
          f"(target <= {TARGET_EXPORT_S:g} s: {verdict}), {size / 1e6:.1f} MB of float32 TIFF")
    print(f"  --what parallax:   {wall['parallax']:.2f} s wall, {cpu['parallax']:.2f} CPU-s "
          "(maps read and applied, plus the magnitude)")
    print(f"  peer, reading the {n} input images and writing them as float32 TIFF (the floor of "
          f"any export): {wall['peer']:.2f} s wall, {cpu['peer']:.2f} CPU-s; registered export "
          f"/ peer = {wall['registered'] / wall['peer']:.1f}x")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demo-store", type=Path, help="an existing demo store to measure")
    parser.add_argument("--stacks", type=int, default=2, help="full-size bench stacks")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--work", type=Path, help="keep the stores here (default: a temp dir)")
    parser.add_argument("--export-only", type=Path, metavar="STACK_DIR",
                        help="only time the export of this stack folder")
    args = parser.parse_args(argv)
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    from mitk_ops.simulate_downlink import write_demo_downlink

    if args.export_only is not None:
        time_export(args.export_only.resolve(), args.repeats)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        ratios = []
        if args.demo_store is not None:
            ratios += report_sizes("demo store", args.demo_store.resolve())
        else:
            store = work / "demo-store"
            demo = write_demo_downlink(store / "demo-inbox")
            run_downlink(demo.folder, store)
            ratios += report_sizes("demo downlink (mitk demo's defaults)", store)
        store = work / "full-store"
        bench = write_demo_downlink(store / "inbox", n_rovers=1, n_sols=1, n_stacks=args.stacks,
                                    n_images=5, binning=1, shadow_stacks=1, seed=7)
        run_downlink(bench.folder, store)
        ratios += report_sizes(f"bench downlink ({args.stacks} stacks of 5 x 1024x1024)", store)
        time_export(stack_dirs(store)[0], args.repeats)
    return 0 if max(ratios) <= TARGET_RATIO else 1


if __name__ == "__main__":
    sys.exit(main())

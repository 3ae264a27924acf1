"""Embedded-mode rerun benchmark: what an operator waits for when nothing changed.

Writes the demo's downlink (default 5 stacks of 4 images at 512x512, one shadowed, plus the
corrupt file), then runs ``mitk downlink INBOX --store STORE`` in its own process on Prefect's
temporary (embedded) server: the first run computes everything; an unchanged rerun is then
recognised before Prefect starts (`flows.unchanged`); and, with that record removed, a rerun
through the flow finds every step cached. Prints each wall time, the rerun/first ratios
(target <= 25 %), and whether any run printed a traceback (target: none).

    .venv/bin/python bench/bench_rerun.py [--stacks 5] [--images 4] [--binning 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stacks", type=int, default=5)
    parser.add_argument("--images", type=int, default=4)
    parser.add_argument("--binning", type=int, default=2)
    parser.add_argument("--reruns", type=int, default=2)
    args = parser.parse_args()

    from flows.unchanged import UNCHANGED_RECORD
    from mitk_ops.simulate_downlink import write_demo_downlink

    with tempfile.TemporaryDirectory(prefix="mitk-bench-rerun-") as tmp:
        root = Path(tmp)
        demo = write_demo_downlink(root / "inbox", n_rovers=2, n_sols=2, n_stacks=args.stacks,
                                   n_images=args.images, binning=args.binning)
        env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
        env["PREFECT_HOME"] = str(root / "prefect-home")
        argv = [sys.executable, "-m", "flows.cli", "downlink", str(demo.folder), "--store",
                str(root / "store")]
        # a first start of Prefect on a fresh home migrates its database: not what ops wait for
        warm = "from prefect import flow\n@flow\ndef warm():\n    return 1\nwarm()\n"
        subprocess.run([sys.executable, "-c", warm], env=env, capture_output=True)
        record = root / "store" / UNCHANGED_RECORD
        times: dict[str, list[float]] = {"first": [], "unchanged": [], "flow": []}
        tracebacks = 0
        kinds = ["first"] + ["unchanged", "flow"] * args.reruns
        for kind in kinds:
            if kind == "flow":
                record.unlink()  # the caches stay: a rerun through the flow, every step cached
            t0 = time.perf_counter()
            run = subprocess.run(argv, env=env, capture_output=True, text=True)
            times[kind].append(time.perf_counter() - t0)
            tracebacks += run.stderr.count("Traceback")
            assert run.returncode == 0, run.stderr[-2000:]
            done = run.stdout.count("all cached") + run.stdout.count("images; up to date")
            print(f"{kind:10s} {times[kind][-1]:6.1f} s  ({done} of {args.stacks} stacks "
                  "cached or up to date)")
        first = times["first"][0]
        for kind, what in (("unchanged", "unchanged rerun (no flow run)"),
                           ("flow", "rerun through the flow, all cached")):
            print(f"{what} / first run: {statistics.median(times[kind]) / first:.0%} "
                  "(target <= 25 %)")
        print(f"tracebacks printed: {tracebacks} (target 0)")


if __name__ == "__main__":
    main()

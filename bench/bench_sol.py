"""A whole sol through `mitk downlink` on the embedded server: wall time and orchestration cost.

Writes a one-sol downlink of ``--stacks`` focus stacks (default 20 stacks of 5 full-size
1024x1024 MI frames, plus the demo's corrupt file), runs ``mitk downlink INBOX --store STORE``
in its own process with Prefect's temporary server, as an operator would, and reads the run
report. Prints:

- the command's wall time, the flow's, and what lies between (process start, the temporary
  server's start and stop);
- the summed compute of the steps (their own timers: reading, computing, writing) against the
  summed wall time of the per-stack tasks: the difference is the orchestration (Prefect task
  runs, caching, catalog, locks), target <= 10 % of the compute.

    .venv/bin/python bench/bench_sol.py [--stacks 20] [--images 5] [--binning 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stacks", type=int, default=20)
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--binning", type=int, default=1, choices=(1, 2, 4))
    args = parser.parse_args()

    from mitk_ops.simulate_downlink import write_demo_downlink

    with tempfile.TemporaryDirectory(prefix="mitk-bench-sol-") as tmp:
        root = Path(tmp)
        demo = write_demo_downlink(root / "inbox", n_rovers=1, n_sols=1, n_stacks=args.stacks,
                                   n_images=args.images, binning=args.binning, shadow_stacks=1)
        env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
        env.update(PREFECT_HOME=str(root / "prefect-home"),
                   PREFECT_SERVER_ANALYTICS_ENABLED="false")
        # a first start of Prefect on a fresh home migrates its database: not what ops wait for
        warm = "from prefect import flow\n@flow\ndef warm():\n    return 1\nwarm()\n"
        subprocess.run([sys.executable, "-c", warm], env=env, capture_output=True)
        store = root / "store"
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "flows.cli", "downlink", str(demo.folder),
                              "--store", str(store), "--json"], env=env, capture_output=True,
                             text=True)
        wall = time.perf_counter() - t0
        if run.returncode != 0:
            raise SystemExit(f"mitk downlink exited {run.returncode}:\n{run.stderr[-3000:]}")
        report = json.loads(run.stdout)
    stacks = report["stacks"]
    compute = sum(s["compute_s"] for s in stacks)
    task_wall = sum(s["wall_s"] for s in stacks)
    overhead = task_wall - compute
    print(f"{len(stacks)} stacks of {args.images} x {1024 // args.binning}^2, "
          f"{sum(s['status'] == 'done' for s in stacks)} done")
    print(f"mitk downlink wall {wall:.1f} s; flow {report['wall_s']:.1f} s; outside the flow "
          f"(process, temporary server start and stop) {wall - report['wall_s']:.1f} s")
    print(f"steps' compute {compute:.1f} s; per-stack task wall {task_wall:.1f} s; "
          f"orchestration {overhead:.1f} s = {overhead / compute:.1%} of compute "
          f"({overhead / len(stacks):.2f} s per stack; target <= 10 %)")
    print(f"whole command against compute on 2 cores: {wall / (compute / 2):.2f}x the ideal")


if __name__ == "__main__":
    main()

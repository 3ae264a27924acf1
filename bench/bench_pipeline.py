"""Pipeline benchmark: idempotence, Dask throughput on 1 and 2 workers, orchestration overhead.

Simulates a downlink of ``--stacks`` focus stacks (default 8 stacks of 5 full-size 1024x1024
MI frames, plus the demo's corrupt file), starts a real Prefect server on a free 127.0.0.1
port (Dask workers need one), and runs the real downlink flow:

1. threads (the default runner), twice on one store: the second run must take <= 10 % of the
   first and rewrite nothing (target);
2. a Dask cluster of 1, then 2, single-threaded worker processes (``dask://HOST:PORT``, the
   cluster started beforehand so its start-up is not counted), each on a fresh store:
   throughput in stacks/minute, target 2 workers >= 1.7x one;
3. orchestration overhead per stack on 1 worker: (flow wall time - summed step compute) /
   stacks, target <= 10 % of the compute per stack.

    .venv/bin/python bench/bench_pipeline.py [--stacks 8] [--images 5] [--binning 1]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flows.runners import local_prefect_server  # noqa: E402  (no Prefect import yet)

PRODUCTS_EXCLUDED = ("catalog.sqlite", "reports/", ".results/")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "OPENCV_FOR_THREADS_NUM": "1", "MITK_TASK_THREADS": "1"}


def snapshot(store: Path) -> dict[str, int]:
    return {
        p.relative_to(store).as_posix(): p.stat().st_mtime_ns
        for p in store.rglob("*")
        if p.is_file() and not p.relative_to(store).as_posix().startswith(PRODUCTS_EXCLUDED)
    }


def run_flow(task_runner, inbox: Path, store: Path):
    """One downlink run; returns (wall s, RunReport)."""
    from flows.downlink import downlink_flow

    t0 = time.perf_counter()
    state = downlink_flow.with_options(task_runner=task_runner)(
        inbox=str(inbox), store=str(store), return_state=True)
    wall = time.perf_counter() - t0
    report = state.result(raise_on_failure=False)
    if not state.is_completed():
        raise SystemExit(f"flow run ended {state.type.value}: {state.message}")
    return wall, report


def cpu_seconds(process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def dask_run(n_workers: int, inbox: Path, store: Path, server_pid: int):
    """A run on a Dask cluster of `n_workers` single-threaded processes started beforehand.

    Returns (wall s, RunReport, CPU seconds used by the flow process, the Prefect server and
    the workers during the run).
    """
    import psutil
    from distributed import Client, LocalCluster
    from prefect_dask import DaskTaskRunner

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", env=ONE_THREAD) as cluster, Client(cluster) as c:
        c.wait_for_workers(n_workers)  # all workers in before the clock starts
        me, server = psutil.Process(), psutil.Process(server_pid)
        workers = [p for p in me.children(recursive=True) if p.pid != server_pid]
        before = [cpu_seconds(p) for p in (me, server, *workers)]
        wall, report = run_flow(DaskTaskRunner(address=cluster.scheduler_address), inbox, store)
        after = [cpu_seconds(p) for p in (me, server, *workers)]
    used = [b - a for a, b in zip(before, after, strict=True)]
    return wall, report, {"flow process": used[0], "Prefect server": used[1],
                          "workers (incl. nannies)": sum(used[2:])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stacks", type=int, default=8)
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--binning", type=int, default=1, choices=(1, 2, 4))
    parser.add_argument("--keep", type=Path, help="keep the stores and server here")
    args = parser.parse_args(argv)

    work = args.keep or Path(tempfile.mkdtemp(prefix="mitk-bench-pipeline-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"starting a Prefect server (home {work / 'server'}) ...", flush=True)
    server = local_prefect_server(work / "server", timeout_s=120)
    os.environ.update(server.client_env())
    os.environ["PREFECT_HOME"] = str(work / "client")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    try:
        from flows.runners import make_task_runner
        from mitk_ops.simulate_downlink import write_demo_downlink

        inbox = work / "inbox"
        shutil.rmtree(inbox, ignore_errors=True)
        size = 1024 // args.binning
        t0 = time.perf_counter()
        write_demo_downlink(inbox, n_rovers=2, n_sols=2, n_stacks=args.stacks,
                            n_images=args.images, binning=args.binning, relief_mm=10.0,
                            shadow_stacks=1, seed=7)
        print(f"downlink: {args.stacks} stacks x {args.images} images of {size}x{size}, one "
              f"with a cast shadow, plus a corrupt file (simulated in "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)

        # 1. idempotence (threads)
        store = work / "store-threads"
        shutil.rmtree(store, ignore_errors=True)
        first, report1 = run_flow(make_task_runner("thread"), inbox, store)
        before = snapshot(store)
        second, report2 = run_flow(make_task_runner("thread"), inbox, store)
        rewritten = [k for k, v in snapshot(store).items() if before.get(k) != v]
        cached = all(set(s.steps.values()) == {"cached"} for s in report2.stacks)
        ratio = second / first
        print("\nidempotence (thread runner, 2 threads)")
        print(f"  first run  {first:7.1f} s   ({len(report1.stacks)} stacks computed)")
        print(f"  second run {second:7.2f} s   all steps cached: {cached}; product files "
              f"rewritten: {len(rewritten)}")
        print(f"  ratio {100 * ratio:.1f} % (target <= 10 %: "
              f"{'met' if ratio <= 0.10 else 'MISSED'})", flush=True)

        # 2. Dask throughput, 3. overhead
        results = {}
        for n_workers in (1, 2):
            store = work / f"store-dask-{n_workers}"
            shutil.rmtree(store, ignore_errors=True)
            wall, report, cpu = dask_run(n_workers, inbox, store, server.process.pid)
            compute = sum(s.compute_s for s in report.stacks)
            results[n_workers] = (wall, compute, report)
            print(f"\ndask, {n_workers} worker(s): {wall:.1f} s for {len(report.stacks)} stacks "
                  f"= {60 * len(report.stacks) / wall:.2f} stacks/min "
                  f"(summed step compute {compute:.1f} s)")
            print("  CPU during the run: " + ", ".join(f"{k} {v:.1f} s" for k, v in cpu.items()),
                  flush=True)
        (wall1, compute1, report1), (wall2, _c2, _r2) = results[1], results[2]
        speedup = wall1 / wall2
        n = len(report1.stacks)
        overhead = (wall1 - compute1) / n
        per_stack = compute1 / n
        print("\nsummary")
        print(f"  throughput: 1 worker {60 * n / wall1:.2f} stacks/min, 2 workers "
              f"{60 * n / wall2:.2f} stacks/min: {speedup:.2f}x (target >= 1.7x: "
              f"{'met' if speedup >= 1.7 else 'MISSED'})")
        print(f"  orchestration overhead per stack (1 worker): {overhead:.2f} s = "
              f"{100 * overhead / per_stack:.1f} % of {per_stack:.2f} s compute per stack "
              f"(target <= 10 %: {'met' if overhead <= 0.1 * per_stack else 'MISSED'})")
        print(f"  idempotence: second run {100 * ratio:.1f} % of the first, "
              f"{len(rewritten)} product files rewritten")
    finally:
        server.stop()
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

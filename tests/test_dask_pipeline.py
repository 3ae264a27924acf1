"""The pipeline in separate processes against a real Prefect server started by the fixture.

A Dask LocalCluster of two worker processes makes the same products as threads; a process
killed (SIGKILL) in the middle of writing a merge leaves no partial product and a consistent
catalog, the rerun completes, and the server marks the killed run Crashed once its
heartbeats stop; two runs of one downlink at once corrupt nothing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import tifffile

from flows.runners import local_prefect_server
from mitk_ops.files import sha256_file
from mitk_ops.simulate_downlink import write_demo_downlink
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import read_manifest

# Dask clusters and killed runs take minutes: out of `make test-fast`
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
STALL_SCRIPT = '''
import os, sys, tempfile, time
from pathlib import Path

import store.atomic

real = store.atomic.atomic_write_bytes
target, marker = os.environ["STALL_STACK"], Path(os.environ["STALL_MARKER"])


def stalling(path, data):
    path = Path(path)
    if path.name == "merged.tif" and target in path.parts:
        # what a write killed half-way leaves: the temporary file, half full
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.write(fd, data[: len(data) // 2])
        os.fsync(fd)
        marker.write_text(tmp)
        time.sleep(600)
    return real(path, data)


store.atomic.atomic_write_bytes = stalling
from flows.cli import main

sys.exit(main(sys.argv[1:]))
'''


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    server = local_prefect_server(tmp_path_factory.mktemp("prefect-server"), timeout_s=120)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def demo_inbox(tmp_path_factory):
    """The demo downlink, small: 2 rovers x 2 sols, 4 stacks (one shadowed), 256x256."""
    demo = write_demo_downlink(tmp_path_factory.mktemp("demo") / "inbox", n_rovers=2,
                               n_sols=2, n_stacks=4, n_images=4, binning=4, shadow_stacks=1,
                               seed=60)
    return demo


def client_env(server, home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(server.client_env() if server else {})
    env["PREFECT_HOME"] = str(home)
    env["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    # the shortest heartbeat Prefect allows: a killed run is marked Crashed 90 s after its
    # last heartbeat (flows.automations)
    env["MITK_HEARTBEAT_S"] = "30"
    return env


def flow_runs(server, **filters) -> list[dict]:
    """The server's flow runs (REST API ``/flow_runs/filter``)."""
    response = httpx.post(f"{server.api_url}/flow_runs/filter", json=filters, timeout=30)
    response.raise_for_status()
    return response.json()


def mitk(*args: str, env: dict[str, str], script: Path | None = None,
         timeout: float = 300) -> subprocess.CompletedProcess:
    command = [sys.executable, str(script)] if script else [sys.executable, "-m", "flows.cli"]
    return subprocess.run([*command, *args], env=env, cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def product_hashes(store: Path) -> dict[str, str]:
    """Every product of every stack (manifest and previews), by path inside its stack."""
    out = {}
    for manifest in store.glob("*/sol*/*/manifest.json"):
        stack_dir = manifest.parent
        data = json.loads(manifest.read_text())
        for path, entry in data["products"].items():
            out[path] = entry["product"]["sha256"]
        previews = json.loads((stack_dir / "previews" / "previews.json").read_text())
        for entry in previews["files"].values():
            out[entry["path"]] = entry["sha256"]
    return out


def assert_consistent(store: Path, *, allow_missing: set[str] = frozenset()) -> None:
    """Every product the manifests and the catalog list exists with the recorded hash."""
    with Catalog(store) as catalog:
        for rover in catalog.rovers():
            for sol in catalog.sols(rover):
                for stack in catalog.stacks(rover, sol.sol):
                    for product in catalog.products(stack.stack_id):
                        assert sha256_file(store / product.path) == product.sha256, product.path
                    manifest = read_manifest(StackPaths(store, rover, sol.sol, stack.stack_id))
                    for path, entry in manifest.products.items():
                        if path in allow_missing:
                            continue
                        assert sha256_file(store / path) == entry.product.sha256, path
                        if path.endswith(".tif"):
                            assert tifffile.imread(store / path).size > 0


def visible_files(store: Path) -> list[Path]:
    return [p for p in store.rglob("*") if p.is_file() and not p.name.startswith(".")]


def test_dask_runner_is_refused_without_a_real_prefect_server(demo_inbox, tmp_path):
    done = mitk("downlink", str(demo_inbox.folder), "--store", str(tmp_path / "store"),
                "--runner", "dask", env=client_env(None, tmp_path / "home"), timeout=60)
    assert done.returncode == 2
    assert "needs a real Prefect server" in done.stderr


@pytest.mark.parametrize("command", [["backfill", "--rover", "spirit", "--sols", "3"],
                                     ["reprocess", "s1"]])
def test_backfill_and_reprocess_refuse_worker_processes_before_reading_the_store(command,
                                                                                 tmp_path):
    done = mitk(*command, "--store", str(tmp_path / "store"), "--runner", "dask",
                env=client_env(None, tmp_path / "home"), timeout=60)
    assert done.returncode == 2
    assert "needs a real Prefect server" in done.stderr
    assert not (tmp_path / "store").exists()
    assert "prefect server start" in done.stderr and "PREFECT_API_URL" in done.stderr
    assert not (tmp_path / "store").exists()


def test_dask_local_cluster_makes_the_same_products_as_threads(prefect_server, demo_inbox,
                                                               tmp_path):
    env = client_env(prefect_server, tmp_path / "home")
    # Dask's workers compute with one thread each (OpenCV, BLAS): so does the reference run,
    # else the libraries' multi-threaded sums round differently (1e-9 in a homography).
    one_thread = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                         "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM",
                                         "MITK_TASK_THREADS")}
    threads = mitk("downlink", str(demo_inbox.folder), "--store", str(tmp_path / "threads"),
                   env={**env, **one_thread})
    assert threads.returncode == 0, threads.stderr[-3000:]
    t0 = time.perf_counter()
    dask = mitk("downlink", str(demo_inbox.folder), "--store", str(tmp_path / "dask"),
                "--runner", "dask", "--workers", "2", env=env)
    print(f"dask run (2 workers, incl. cluster start): {time.perf_counter() - t0:.1f} s")
    assert dask.returncode == 0, dask.stderr[-3000:]
    assert "LocalCluster" in dask.stderr + dask.stdout
    assert "4 stack(s) done, 0 failed, 0 skipped, 1 file(s) quarantined" in dask.stdout
    reference = product_hashes(tmp_path / "threads")
    assert len(reference) > 100
    assert product_hashes(tmp_path / "dask") == reference
    assert_consistent(tmp_path / "dask")


def test_killed_in_the_middle_of_a_merge_then_rerun(prefect_server, demo_inbox, tmp_path):
    env = client_env(prefect_server, tmp_path / "home")
    store = tmp_path / "store"
    script = tmp_path / "stall.py"
    script.write_text(STALL_SCRIPT)
    marker = tmp_path / "stalled"
    target = "opportunity-sol5104-mi-p2901-581279073"
    log = tmp_path / "stalled-run.log"
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [sys.executable, str(script), "downlink", str(demo_inbox.folder), "--store",
             str(store)],
            env={**env, "STALL_STACK": target, "STALL_MARKER": str(marker)}, cwd=REPO,
            stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 180
        while not marker.exists() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL, log.read_text()[-3000:]

    paths = StackPaths(store, "opportunity", 5104, target)
    partial = Path(marker.read_text())
    assert partial.exists() and partial.name.startswith(".merged.tif.")
    assert not (paths.merge / "merged.tif").exists()  # never a half-written product
    with Catalog(store) as catalog:
        killed = catalog.stack(target)
        assert killed.steps["merge"].status == "running"
        assert killed.steps["parallax"].status == "done"
        assert killed.status == "running"
    assert_consistent(store)

    killed_at = time.monotonic()
    running = flow_runs(prefect_server, flow_runs={"state": {"type": {"any_": ["RUNNING"]}}})
    assert len(running) == 1  # the killed run: nothing told the server it ended

    # The rerun: a fresh run. Time passes: the temporary files the kill left (this one, and
    # any other stack's write caught half-way) are now clearly dead.
    old = time.time() - 3600
    for leftover in store.rglob(".*.tmp"):
        os.utime(leftover, (old, old))
    rerun = mitk("downlink", str(demo_inbox.folder), "--store", str(store), env=env)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "4 stack(s) done, 0 failed" in rerun.stdout
    assert not partial.exists()
    assert (paths.merge / "merged.tif").exists()
    with Catalog(store) as catalog:
        assert catalog.stack(target).status == "done"
        assert {s.status for r in catalog.rovers() for s in catalog.sols(r)} == {"done"}
    assert_consistent(store)
    assert not [p for p in store.rglob(".*.tmp")]

    # Meanwhile the server noticed that the killed run's heartbeats stopped: it is Crashed,
    # with the reason, and nothing else is (the rerun Completed).
    deadline = killed_at + 240
    while time.monotonic() < deadline:
        killed_run = flow_runs(prefect_server, flow_runs={"id": {"any_": [running[0]["id"]]}})[0]
        if killed_run["state"]["type"] != "RUNNING":
            break
        time.sleep(5)
    assert killed_run["state"]["type"] == "CRASHED", killed_run["state"]
    assert "No heartbeat" in killed_run["state"]["message"]
    states = [r["state"]["type"] for r in flow_runs(prefect_server)]
    assert states.count("CRASHED") == 1 and "RUNNING" not in states


def test_two_runs_of_one_downlink_at_once_corrupt_nothing(prefect_server, demo_inbox,
                                                          tmp_path):
    env = client_env(prefect_server, tmp_path / "home")
    store = tmp_path / "store"
    command = [sys.executable, "-m", "flows.cli", "downlink", str(demo_inbox.folder),
               "--store", str(store)]
    runs = [subprocess.Popen(command, env=env, cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outputs = [run.communicate(timeout=300) for run in runs]
    for run, (out, err) in zip(runs, outputs, strict=True):
        assert run.returncode == 0, err[-3000:]
        assert "4 stack(s) done, 0 failed" in out
    assert_consistent(store)
    with Catalog(store) as catalog:
        assert {s.status for r in catalog.rovers() for s in catalog.sols(r)} == {"done"}
    assert not [p for p in store.rglob(".*.tmp")]
    assert len(visible_files(store)) > 100

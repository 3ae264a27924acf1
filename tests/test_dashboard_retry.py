"""Ops retry failed work from the Prefect dashboard, for real.

A real ``prefect server start``, ``mitk serve`` serving the deployments, and ``mitk downlink``
submitting its run to the served ``downlink/on-demand`` deployment. One stack fails at merge
(its merge folder is blocked by a stray file); the operator removes the file, opens the failed
run in the Prefect UI in Chromium and presses Retry: the same run completes, and only the
failed stack's failed steps ran again.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mitk_ops.simulate_downlink import write_demo_downlink
from mitk_ops.stacks import scan_downlink

CHROMIUM = Path("/usr/bin/chromium")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium is not installed at "
                       "/usr/bin/chromium (apt-get install chromium; .ci/run installs it)"),
]


def wait_until(condition, timeout_s: float, what: str, poll_s: float = 0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@pytest.fixture
def server(tmp_path):
    from flows.runners import local_prefect_server

    server = local_prefect_server(tmp_path / "prefect-server")
    yield server
    server.stop()


def test_retry_in_the_dashboard_reruns_only_the_failed_steps(server, tmp_path):
    from playwright.sync_api import sync_playwright
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    demo = write_demo_downlink(tmp_path / "inbox", n_rovers=1, n_sols=1, n_stacks=2,
                               n_images=2, binning=4, shadow_stacks=0, seed=21)
    store = tmp_path / "store"
    stacks, _q = scan_downlink(demo.folder)
    victim = stacks[1]
    blocker = store / victim.rover / f"sol{victim.sol:04d}" / victim.stack_id / "merge"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("not a folder\n")  # the merge step cannot make its folder

    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(server.client_env(), PREFECT_HOME=str(tmp_path / "client-home"),
               MITK_RETRY_DELAYS="")
    serve = subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "serve", "--store", str(store), "--inbox",
         str(demo.folder)], env=env, stdout=subprocess.DEVNULL,
        stderr=open(tmp_path / "serve.log", "wb"), start_new_session=True)
    try:
        with temporary_settings({PREFECT_API_URL: server.api_url}):
            with get_client(sync_client=True) as client:
                def ready():
                    try:
                        d = client.read_deployment_by_name("downlink/on-demand")
                    except Exception:
                        return False
                    return str(d.status).endswith("READY") and "NOT" not in str(d.status)
                wait_until(ready, 90, "mitk serve to serve downlink/on-demand")

        run = subprocess.run(
            [sys.executable, "-m", "flows.cli", "downlink", str(demo.folder), "--store",
             str(store)], env=env, capture_output=True, text=True, timeout=600)
        assert run.returncode == 1, run.stdout + run.stderr
        assert f"FAILED  {victim.rover} sol {victim.sol}  {victim.stack_id}  at merge" in run.stdout
        assert "press Retry" in run.stderr and "/runs/flow-run/" in run.stderr
        flow_run_id = run.stderr.split("/runs/flow-run/")[-1].split(")")[0].strip()
        assert "Traceback" not in run.stderr

        blocker.unlink()  # the operator fixes the cause
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"{server.ui_url}runs/flow-run/{flow_run_id}")
            page.get_by_text("Failed", exact=True).first.wait_for(timeout=60_000)
            skip = page.get_by_role("button", name="Skip")  # the UI's newsletter pop-up
            if skip.count():
                skip.first.click()
            page.get_by_role("button", name="Retry").first.click(timeout=60_000)
            page.wait_for_timeout(1500)
            page.screenshot(path=str(tmp_path / "after-retry.png"))
            dialog = page.get_by_role("dialog")
            if dialog.count():  # a confirmation, if this UI version asks for one
                dialog.get_by_role("button", name="Retry").click()
            browser.close()

        with temporary_settings({PREFECT_API_URL: server.api_url}):
            with get_client(sync_client=True) as client:
                def finished():
                    state = client.read_flow_run(flow_run_id).state
                    return state if state is not None and state.is_final() and \
                        client.read_flow_run(flow_run_id).run_count >= 2 else None
                state = wait_until(finished, 180, "the retried run to finish")
        assert state.is_completed(), state
        reports = [json.loads(p.read_text()) for p in sorted((store / "reports").glob("*.json"))]
        retried = [r for r in reports if r["flow_run_id"] == flow_run_id][-1]
        steps = {s["stack_id"]: s["steps"] for s in retried["stacks"]}
        assert all(s["status"] == "done" for s in retried["stacks"])
        assert steps[victim.stack_id]["merge"] == "computed"
        assert steps[victim.stack_id]["register"] == "cached"
        assert set(steps[stacks[0].stack_id].values()) <= {"cached", "skipped"}
    finally:
        os.killpg(serve.pid, 15)
        serve.wait(timeout=30)

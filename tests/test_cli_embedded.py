"""`mitk` as an operator runs it: its own process, Prefect's temporary (embedded) server.

A successful run must look successful: exit 0 and not one traceback on the console, first run
and cached rerun alike (the temporary server is stopped at exit, after it has recorded the run).
A rerun with nothing changed since a clean run prints that run's report and starts no server.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # two runs, each starting its own temporary Prefect server


def mitk(*argv: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flows.cli", *argv], capture_output=True,
                          text=True, env=env, timeout=600)


def test_successful_runs_print_no_traceback(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env["PREFECT_HOME"] = str(tmp_path / "prefect-home")
    store = tmp_path / "store"
    first = mitk("demo", "--store", str(store), "--rovers", "1", "--sols", "1", "--stacks", "4",
                 "--images", "3", "--binning", "4", "--shadow-stacks", "0", env=env)
    assert first.returncode == 0, first.stderr
    assert "4 stack(s) done, 0 failed" in first.stdout
    rerun = mitk("downlink", str(store / "demo-inbox"), "--store", str(store), env=env)
    assert rerun.returncode == 0, rerun.stderr
    assert rerun.stdout.count("all cached") == 4
    # nothing changed since that clean run: its report again, without a flow run
    reports = sorted((store / "reports").glob("*-downlink.json"))
    unchanged = mitk("downlink", str(store / "demo-inbox"), "--store", str(store), env=env)
    assert unchanged.returncode == 0, unchanged.stderr
    assert unchanged.stdout.startswith("nothing changed since flow run")
    assert unchanged.stdout.count("images; up to date") == 4
    assert "temporary server" not in unchanged.stderr
    assert sorted((store / "reports").glob("*-downlink.json")) == reports
    for run in (first, rerun, unchanged):
        assert "Traceback" not in run.stderr, run.stderr
        assert "Error flushing" not in run.stderr, run.stderr

"""Deployments, runner choice and sol ranges: what ops staff type, checked without a server."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from deployments.serve import DAILY_CRON, PREFECT_YAML, build_deployments
from flows.backfill import format_sols, parse_sols
from flows.runners import check_runner, make_task_runner, parse_runner
from mitk_ops.errors import BadInputError

REPO = Path(__file__).resolve().parents[1]


def test_served_deployments_are_a_daily_downlink_and_on_demand_backfill_and_reprocess(tmp_path):
    deployments = build_deployments(tmp_path / "store", tmp_path / "inbox", archive="/archive")
    by_name = {f"{d.flow_name}/{d.name}": d for d in deployments}
    assert set(by_name) == {"downlink/daily-downlink", "downlink/on-demand", "backfill/backfill",
                            "reprocess-stack/reprocess-stack"}
    # what `mitk downlink` submits to while served: no schedule, any inbox
    assert not by_name["downlink/on-demand"].schedules
    daily = by_name["downlink/daily-downlink"]
    [schedule] = daily.schedules
    assert schedule.schedule.cron == DAILY_CRON == "0 6 * * *"
    assert schedule.schedule.timezone == "UTC"
    assert daily.parameters == {"store": str((tmp_path / "store").resolve()),
                                "inbox": str((tmp_path / "inbox").resolve())}
    backfill = by_name["backfill/backfill"]
    assert not backfill.schedules
    assert backfill.parameters["archive"] == "/archive"
    assert {"rover", "sols"} <= set(backfill._parameter_openapi_schema.required)


def test_prefect_yaml_entrypoints_load_the_flows():
    from prefect.flows import load_flow_from_entrypoint

    document = yaml.safe_load(PREFECT_YAML.read_text())
    names = {}
    for deployment in document["deployments"]:
        flow = load_flow_from_entrypoint(str(REPO / deployment["entrypoint"]))
        names[deployment["name"]] = flow.name
        assert deployment["work_pool"]["name"] == "mitk"
        assert set(deployment["parameters"]) <= set(flow.parameters.properties)
    assert names == {"daily-downlink": "downlink", "on-demand": "downlink",
                     "backfill": "backfill", "reprocess-stack": "reprocess-stack"}
    daily = next(d for d in document["deployments"] if d["name"] == "daily-downlink")
    assert daily["schedules"] == [{"cron": DAILY_CRON, "timezone": "UTC"}]


def test_mitk_serve_dry_run_lists_the_deployments(tmp_path, capsys):
    from flows.cli import main

    assert main(["serve", "--store", str(tmp_path), "--inbox", str(tmp_path),
                 "--cron", "30 5 * * *", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "downlink/daily-downlink: schedule 30 5 * * *" in out
    assert "backfill/backfill: on demand" in out
    assert main(["serve", "--store", str(tmp_path), "--inbox", str(tmp_path),
                 "--cron", "every day", "--dry-run"]) == 2


@pytest.mark.parametrize(
    ("spec", "parsed"),
    [
        ("thread", ("thread", None)),
        (None, ("thread", None)),
        ("dask", ("dask", None)),
        ("dask://10.0.0.5:8786", ("dask", "tcp://10.0.0.5:8786")),
        ("tcp://scheduler:8786", ("dask", "tcp://scheduler:8786")),
    ],
)
def test_runner_specs(spec, parsed):
    assert parse_runner(spec) == parsed


@pytest.mark.parametrize("spec", ["dask://nohost", "dask://h:99999", "ray", "threads"])
def test_bad_runner_specs_are_bad_usage(spec):
    with pytest.raises(BadInputError, match="runner"):
        parse_runner(spec)


def test_worker_processes_need_a_real_server(monkeypatch):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(restore_defaults={PREFECT_API_URL}):
        assert check_runner("thread") == ("thread", None)
        with pytest.raises(BadInputError, match="prefect server start"):
            check_runner("dask")
        with pytest.raises(BadInputError, match="PREFECT_API_URL"):
            check_runner("dask://127.0.0.1:8786")
    with temporary_settings({PREFECT_API_URL: "http://127.0.0.1:4200/api"}):
        assert check_runner("dask") == ("dask", None)


def test_local_dask_workers_run_one_task_thread_each():
    runner = make_task_runner("dask", workers=2)
    assert runner.cluster_kwargs["n_workers"] == 2
    assert runner.cluster_kwargs["threads_per_worker"] == 1
    assert runner.cluster_kwargs["processes"] is True
    assert runner.cluster_kwargs["env"]["MITK_TASK_THREADS"] == "1"
    assert make_task_runner("dask://127.0.0.1:8786").address == "tcp://127.0.0.1:8786"
    assert make_task_runner("thread", workers=3)._max_workers == 3


@pytest.mark.parametrize(
    ("text", "sols"),
    [("5100-5103", [5100, 5101, 5102, 5103]), ("710", [710]),
     ("1-2,7, 9-10", [1, 2, 7, 9, 10]), (5, [5])],
)
def test_solformat_sols(text, sols):
    assert parse_sols(text) == sols
    assert parse_sols(format_sols(sols)) == sols


@pytest.mark.parametrize("text", ["9-3", "a-b", "", "1-", "-4"])
def test_bad_solformat_sols(text):
    with pytest.raises(BadInputError):
        parse_sols(text)


class FlakyServer:
    """Stands in for Prefect's SubprocessASGIServer: its first `fail` starts time out."""

    starts = stops = 0
    fail = 1

    def start(self):
        FlakyServer.starts += 1
        if FlakyServer.starts <= FlakyServer.fail:
            raise RuntimeError("Timed out while attempting to connect to ephemeral server")

    def stop(self):
        FlakyServer.stops += 1


@pytest.mark.parametrize("fail, ok", [(0, True), (1, True), (2, False)])
@pytest.mark.slow
def test_the_temporary_server_gets_one_more_start(monkeypatch, capsys, fail, ok):
    import prefect.server.api.server

    from flows.runners import EmbeddedServerError, start_embedded_server

    monkeypatch.setattr(FlakyServer, "starts", 0)
    monkeypatch.setattr(FlakyServer, "stops", 0)
    monkeypatch.setattr(FlakyServer, "fail", fail)
    monkeypatch.setattr(prefect.server.api.server, "SubprocessASGIServer", FlakyServer)
    monkeypatch.setattr("flows.runners.embedded_server_mode", lambda: True)
    if ok:
        start_embedded_server()
    else:
        with pytest.raises(EmbeddedServerError, match="prefect server start"):
            start_embedded_server()
    assert FlakyServer.starts == min(fail + 1, 2) and FlakyServer.stops == fail
    assert ("trying once more" in capsys.readouterr().err) == (fail >= 1)

"""Killed runs are marked Crashed: the heartbeat settings and the automation's definition.

The end-to-end check (a run killed with SIGKILL becomes Crashed on a real server) is in
tests/test_dask_pipeline.py.
"""

from __future__ import annotations

from datetime import timedelta

import pytest

from flows.automations import (
    DEFAULT_HEARTBEAT_S,
    MISSED_HEARTBEATS,
    RUN_TAG,
    configure_heartbeat,
    heartbeat_seconds,
    zombie_run_automation,
)
from mitk_ops.errors import BadInputError


def test_heartbeat_defaults_to_a_minute_and_is_set_for_prefect():
    environ: dict[str, str] = {}
    assert configure_heartbeat(environ) == DEFAULT_HEARTBEAT_S == 60
    assert environ["PREFECT_FLOWS_HEARTBEAT_FREQUENCY"] == "60"


def test_heartbeat_follows_mitk_heartbeat_s_and_keeps_an_explicit_prefect_setting():
    environ = {"MITK_HEARTBEAT_S": "45"}
    assert configure_heartbeat(environ) == 45
    assert environ["PREFECT_FLOWS_HEARTBEAT_FREQUENCY"] == "45"
    explicit = {"MITK_HEARTBEAT_S": "45", "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": "120"}
    assert configure_heartbeat(explicit) == 120


@pytest.mark.parametrize("value", ["ten", "10", "0"])
def test_a_bad_heartbeat_is_refused_naming_the_variable(value):
    with pytest.raises(BadInputError, match="MITK_HEARTBEAT_S"):
        heartbeat_seconds({"MITK_HEARTBEAT_S": value})


def test_the_automation_crashes_mitk_runs_after_three_missed_heartbeats():
    automation = zombie_run_automation(30)
    trigger = automation.trigger
    assert trigger.posture == "Proactive"
    assert trigger.within == timedelta(seconds=MISSED_HEARTBEATS * 30) == timedelta(seconds=90)
    assert trigger.after == {"prefect.flow-run.heartbeat"}
    # a heartbeat or the run's end, whichever comes: only silence fires it
    assert {"prefect.flow-run.heartbeat", "prefect.flow-run.Completed",
            "prefect.flow-run.Failed", "prefect.flow-run.Crashed",
            "prefect.flow-run.Cancelled"} == trigger.expect
    assert trigger.for_each == {"prefect.resource.id"}
    # only runs mitk started, whose heartbeat mitk sets
    assert trigger.match_related.model_dump() == {
        "prefect.resource.role": "tag", "prefect.resource.id": f"prefect.tag.{RUN_TAG}"}
    (action,) = automation.actions
    assert action.type == "change-flow-run-state" and action.state.value == "CRASHED"

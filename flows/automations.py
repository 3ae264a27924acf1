"""Killed runs become *Crashed* in Prefect, not *Running* forever.

A flow run whose process dies without a word (``kill -9``, the OOM killer, a power cut, a
node lost from the cluster) cannot report its end: Prefect shows it *Running* until someone
cancels it. Every flow run sends a heartbeat event every ``$MITK_HEARTBEAT_S`` seconds
(`configure_heartbeat`, Prefect's ``PREFECT_FLOWS_HEARTBEAT_FREQUENCY``); the automation of
`zombie_run_automation`, installed on the server by `ensure_zombie_automation`, marks a mitk
run *Crashed* once `MISSED_HEARTBEATS` heartbeats in a row have not arrived and it has not
ended. Its products are safe either way (atomic writes); a crashed run is retried or rerun
like a failed one (docs/operations.md). Prefect's recipe:
https://docs.prefect.io/v3/advanced/detect-zombie-flows
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from datetime import timedelta
from typing import Any

from mitk_ops.errors import BadInputError

__all__ = [
    "DEFAULT_HEARTBEAT_S",
    "HEARTBEAT_ENV",
    "MISSED_HEARTBEATS",
    "RUN_TAG",
    "ZOMBIE_AUTOMATION",
    "configure_heartbeat",
    "ensure_zombie_automation",
    "heartbeat_seconds",
    "zombie_run_automation",
]

HEARTBEAT_ENV = "MITK_HEARTBEAT_S"
#: Seconds between a flow run's heartbeats (Prefect's minimum is 30).
DEFAULT_HEARTBEAT_S = 60
#: Heartbeats missed in a row before a run counts as dead.
MISSED_HEARTBEATS = 3
#: Every mitk flow run carries this tag; the automation watches only these runs, whose
#: heartbeat frequency mitk sets.
RUN_TAG = "mitk"
ZOMBIE_AUTOMATION = "mitk: crash runs whose heartbeat stopped"
_PREFECT_HEARTBEAT_ENV = "PREFECT_FLOWS_HEARTBEAT_FREQUENCY"


def heartbeat_seconds(environ: MutableMapping[str, str] | None = None) -> int:
    """The heartbeat interval, from ``$MITK_HEARTBEAT_S`` (default 60 s).

    Raises
    ------
    BadInputError
        Not an integer of at least 30.
    """
    environ = os.environ if environ is None else environ
    value = environ.get(HEARTBEAT_ENV, str(DEFAULT_HEARTBEAT_S))
    try:
        seconds = int(value)
    except ValueError:
        raise BadInputError(f"{HEARTBEAT_ENV}={value!r} is not a number of seconds") from None
    if seconds < 30:
        raise BadInputError(
            f"{HEARTBEAT_ENV}={seconds}: Prefect's heartbeats are at least 30 s apart"
        )
    return seconds


def configure_heartbeat(environ: MutableMapping[str, str] | None = None) -> int:
    """Set Prefect's heartbeat frequency to `heartbeat_seconds` in `environ` (the process's
    by default, before Prefect reads its settings); an explicit
    ``PREFECT_FLOWS_HEARTBEAT_FREQUENCY`` is kept. Returns the frequency in effect."""
    environ = os.environ if environ is None else environ
    if _PREFECT_HEARTBEAT_ENV in environ:
        return int(environ[_PREFECT_HEARTBEAT_ENV])
    seconds = heartbeat_seconds(environ)
    environ[_PREFECT_HEARTBEAT_ENV] = str(seconds)
    return seconds


def zombie_run_automation(heartbeat_s: int) -> Any:
    """The automation that marks a mitk flow run *Crashed* when its heartbeats stop.

    Proactive: for each flow run tagged `RUN_TAG`, after a heartbeat it expects another
    heartbeat, or the run's end, within ``MISSED_HEARTBEATS * heartbeat_s`` seconds.
    """
    from prefect.automations import Automation
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture
    from prefect.events.schemas.events import ResourceSpecification

    window = timedelta(seconds=MISSED_HEARTBEATS * int(heartbeat_s))
    return Automation(
        name=ZOMBIE_AUTOMATION,
        description=(
            f"A mitk flow run that sent no heartbeat for {window.seconds} s and did "
            "not end has lost its process: mark it Crashed (then Retry or rerun)."
        ),
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={
                "prefect.flow-run.heartbeat",
                "prefect.flow-run.Completed",
                "prefect.flow-run.Failed",
                "prefect.flow-run.Cancelled",
                "prefect.flow-run.Crashed",
            },
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            match_related=ResourceSpecification(
                {
                    "prefect.resource.role": "tag",
                    "prefect.resource.id": f"prefect.tag.{RUN_TAG}",
                }
            ),
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=window,
        ),
        actions=[
            ChangeFlowRunState(
                state=StateType.CRASHED,
                message=f"No heartbeat for {window.seconds} s: the run's process is gone "
                "(killed, out of memory, machine lost). Its finished work is kept; "
                "Retry or rerun to finish the rest.",
            )
        ],
    )


def ensure_zombie_automation(heartbeat_s: int) -> Any:
    """Install `zombie_run_automation` on the Prefect server, or update it.

    Idempotent. The window never shrinks: a server shared by processes with different
    heartbeat intervals keeps the longest, so that no living run is marked crashed.

    Returns
    -------
    prefect.automations.Automation
        As stored on the server.
    """
    from prefect.automations import Automation

    wanted = zombie_run_automation(heartbeat_s)
    try:
        existing = Automation.read(name=ZOMBIE_AUTOMATION)
    except ValueError:  # none of that name
        existing = None
    if existing is None:
        return wanted.create()
    if existing.trigger.within > wanted.trigger.within:
        wanted.trigger.within = existing.trigger.within
    if (
        existing.trigger.model_dump() == wanted.trigger.model_dump()
        and existing.actions == wanted.actions
        and existing.enabled
    ):
        return existing
    wanted.id = existing.id
    wanted.update()
    return wanted

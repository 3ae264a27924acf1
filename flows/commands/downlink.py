"""``mitk downlink INBOX --store STORE``: run the downlink flow on a folder of new products.

Also the options and printing the other pipeline commands (backfill, reprocess, demo) share:
`add_store_arguments`, `add_runner_arguments`, `run_flow` and `print_report`.

Exit status: 0 when every stack was processed, 1 when any stack failed (the run is Failed in
Prefect; Retry it there once the cause is fixed), 2 for bad usage or input.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mitk_ops.errors import BadInputError

__all__ = [
    "register",
    "run",
    "add_store_arguments",
    "add_runner_arguments",
    "run_flow",
    "begin_server_start",
    "print_report",
    "retry_hint",
    "served_deployment",
    "store_parameters",
    "FlowRunResult",
]


def add_store_arguments(parser: argparse.ArgumentParser, *, required: bool = True) -> None:
    """``--store``, ``--catalog``, ``--results``."""
    parser.add_argument(
        "--store", required=required, type=Path, help="the product store folder (created if needed)"
    )
    parser.add_argument(
        "--catalog",
        metavar="URL",
        help="SQLAlchemy URL of the catalog (default: $MITK_CATALOG_URL or "
        "STORE/catalog.sqlite), e.g. postgresql+psycopg://host/mitk",
    )
    parser.add_argument(
        "--results",
        metavar="DIR",
        type=Path,
        help="Prefect result storage (default STORE/.results)",
    )


def add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    """``--runner``, ``--workers``, ``--no-shadow``, ``--force``."""
    parser.add_argument(
        "--runner",
        default="thread",
        metavar="RUNNER",
        help="thread (default), dask (a local Dask cluster) or dask://HOST:PORT "
        "(an existing scheduler); Dask needs a real Prefect server "
        "(PREFECT_API_URL)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="threads or local Dask workers (default: the number of cores)",
    )
    parser.add_argument(
        "--no-shadow", dest="shadow", action="store_false", help="skip the shadow step"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="recompute every step even when its products are current",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``downlink`` sub-command."""
    parser = subparsers.add_parser(
        "downlink",
        description="Run the downlink flow: sort INBOX into stacks, quarantine bad files, and "
        "register, de-parallax, merge and publish every focus stack into STORE; stereo pairs "
        "go to textured meshes (unless --no-3d). Finished "
        "work is cached: a second run recomputes nothing.",
    )
    parser.add_argument("inbox", type=Path, help="folder of new products (searched recursively)")
    add_store_arguments(parser)
    add_runner_arguments(parser)
    parser.add_argument("--no-3d", dest="three_d", action="store_false",
                        help="skip the 3-D branch (stereo pairs are reported, not processed)")
    parser.add_argument("--json", action="store_true", help="print the run report as JSON")
    parser.set_defaults(func=run)


#: The served deployment a command's runs go to when one is up (`served_deployment`).
DEPLOYMENT_OF_FLOW = {
    "downlink": "downlink/on-demand",
    "backfill": "backfill/backfill",
    "reprocess-stack": "reprocess-stack/reprocess-stack",
}


@dataclass
class FlowRunResult:
    """What `run_flow` gives back: the final state, the report, and how the run was made."""

    state: Any
    report: Any
    flow_run_id: str | None
    #: "deployment" (retryable in the dashboard), "in-process" (a real server, no
    #: deployment served) or "embedded" (no dashboard at all)
    mode: str

    @classmethod
    def of_local_run(cls, state: Any, report: Any) -> FlowRunResult:
        """A flow run made in this process: "embedded" or "in-process" by the server."""
        from flows.runners import embedded_server_mode

        mode = "embedded" if embedded_server_mode() else "in-process"
        return cls(state, report, str(state.state_details.flow_run_id), mode)


def served_deployment(flow_name: str) -> str | None:
    """The deployment of `flow_name` that a serving process (``mitk serve``) or a work pool's
    worker is polling right now, or None (embedded mode, not deployed, nobody serving it)."""
    from flows.runners import embedded_server_mode

    name = DEPLOYMENT_OF_FLOW.get(flow_name)
    if name is None or embedded_server_mode():
        return None
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.objects import DeploymentStatus
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            deployment = client.read_deployment_by_name(name)
        except ObjectNotFound:
            return None
    return name if deployment.status == DeploymentStatus.READY else None


def begin_server_start(args: argparse.Namespace) -> Any:
    """In embedded mode, start Prefect's temporary server in the background now
    (`flows.runners.EmbeddedServerStart`); None with a real server. Give it to `run_flow`.

    Check ``args.runner`` (`flows.runners.check_runner`) before: a usage error must not leave
    a server starting."""
    from flows.runners import EmbeddedServerStart, embedded_server_mode

    return EmbeddedServerStart() if embedded_server_mode() else None


def run_flow(flow: Any, args: argparse.Namespace, *, server_start: Any = None,
             **parameters: Any) -> FlowRunResult:
    """Run `flow`: as a run of its served deployment when one is up (so the dashboard can
    Retry it), else in this process on the runner ``args`` ask for (on the embedded server
    `server_start` began, if given).

    Raises
    ------
    BadInputError
        For a runner that needs a real Prefect server in embedded mode (checked here unless
        `server_start` is given: its caller checked), or when the flow failed on bad input
        (e.g. an unknown stack).
    """
    from prefect import tags

    from flows.automations import RUN_TAG
    from flows.runners import (
        check_runner,
        install_zombie_automation,
        make_task_runner,
        settle_embedded_run,
        start_embedded_server,
    )

    if server_start is None:
        check_runner(args.runner)
    deployment = served_deployment(flow.name)
    if deployment is not None:
        return _run_deployment(deployment, parameters)
    runner = make_task_runner(args.runner, args.workers)
    if server_start is not None:
        server_start.wait()
    else:
        start_embedded_server()
    install_zombie_automation()
    with tags(RUN_TAG):
        state = flow.with_options(task_runner=runner)(**parameters, return_state=True)
    settle_embedded_run(state)
    result = state.result(raise_on_failure=False)
    if isinstance(result, BadInputError):
        raise result
    return FlowRunResult.of_local_run(state, result)


def _run_deployment(name: str, parameters: dict[str, Any]) -> FlowRunResult:
    """Submit a run of deployment `name`, wait for it, and read its report from the store."""
    from prefect.deployments import run_deployment

    from flows.automations import RUN_TAG

    submitted = run_deployment(name, parameters=parameters, timeout=0, tags=[RUN_TAG],
                               as_subflow=False)
    print(f"submitted flow run {submitted.name} ({submitted.id}) to the served deployment "
          f"{name}; waiting for it (dashboard: {flow_run_url(submitted.id)})", file=sys.stderr)
    finished = _wait_for_flow_run(submitted.id)
    report = find_report(Path(parameters["store"]), str(submitted.id))
    if report is None:  # it failed before writing one: its state's message says why
        report = finished.state.message if finished.state else "no state"
    return FlowRunResult(finished.state, report, str(submitted.id), "deployment")


def _wait_for_flow_run(flow_run_id: Any, poll_s: float = 1.0) -> Any:
    """Poll the API until the flow run is in a final state; return it."""
    import time

    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        while True:
            flow_run = client.read_flow_run(flow_run_id)
            if flow_run.state is not None and flow_run.state.is_final():
                return flow_run
            time.sleep(poll_s)


def flow_run_url(flow_run_id: Any) -> str:
    """The flow run's page in the Prefect dashboard (``PREFECT_UI_URL``)."""
    from prefect.settings import get_current_settings

    ui = get_current_settings().ui_url or ""
    return f"{ui.rstrip('/')}/runs/flow-run/{flow_run_id}"


def find_report(store: Path, flow_run_id: str) -> Any:
    """The run report a flow run wrote to ``STORE/reports/`` (None if it wrote none)."""
    from schemas.pipeline import RunReport
    from store.layout import REPORTS_DIR

    for path in sorted((store / REPORTS_DIR).glob("*.json"), reverse=True):
        try:
            report = RunReport.model_validate_json(path.read_bytes())
        except ValueError:
            continue
        if report.flow_run_id == flow_run_id:
            return report
    return None


def store_parameters(args: argparse.Namespace) -> dict[str, Any]:
    """The store and pipeline parameters of ``--store``, ``--catalog``, ``--results``,
    ``--no-shadow`` and ``--force`` for a flow run (paths absolute: a served deployment runs
    them in another process and folder)."""
    return {
        "store": str(args.store.resolve()),
        "catalog_url": args.catalog,
        "results_dir": str(args.results.resolve()) if args.results else None,
        "shadow": args.shadow,
        "force": args.force,
    }


def print_report(run: FlowRunResult, *, as_json: bool = False) -> int:
    """Print a run's report; return the exit status (0 done, 1 any failure)."""
    from schemas.pipeline import RunReport

    report, state = run.report, run.state
    if not isinstance(report, RunReport):
        print(f"the flow run ended {state.type.value}: {state.message or report}", file=sys.stderr)
        return 1
    if as_json:
        print(report.model_dump_json(indent=2))
        return 0 if state.is_completed() else 1
    _print_report_body(report)
    if report.failed:
        print(retry_hint(run), file=sys.stderr)
    return 0 if state.is_completed() else 1


def _print_report_body(report: Any, *, unchanged: bool = False) -> None:
    """The report's lines; `unchanged`: for a rerun that made no flow run (no time, no work)."""
    where = f"{report.inbox} -> " if report.inbox else ""
    took = "" if unchanged else f" in {report.wall_s:.1f} s"
    print(f"{report.flow} {where}{report.store}: {report.summary_line()}{took}")
    for s in report.stacks:
        if s.status == "done":
            computed = [k for k, v in s.steps.items() if v == "computed"]
            work = "computed " + ", ".join(computed) if computed else "all cached"
            work = "up to date" if unchanged else work
            gain = f", sharpness gain {s.sharpness_gain:.2f}" if s.sharpness_gain else ""
            print(
                f"  done    {s.rover} sol {s.sol}  {s.stack_id}  ({s.n_images} images; "
                f"{work}{gain})"
            )
            for index, reason in s.flagged_images.items():
                print(f"    FLAGGED image {index} left out of the products: {reason}")
            for index, reason in s.caution_images.items():
                print(f"    CAUTION image {index} merged with a flag: {reason}")
            for index, reason in s.flagged_meshes.items():
                print(f"    LOW CONFIDENCE mesh {index} (flagged in the mosaic): {reason}")
        else:
            print(
                f"  FAILED  {s.rover} sol {s.sol}  {s.stack_id}  at "
                f"{s.failed_step or '?'}: {s.error}"
            )
    for q in report.quarantine:
        print(f"  quarantined {q.path}: {q.reason}")
    for s in report.skipped:
        print(f"  not processed {s.stack_id} ({s.kind}): {s.reason}")
    for note in report.notes:
        print(f"  note: {note}")


def retry_hint(run: FlowRunResult) -> str:
    """What to do about a failed run, for the way it was run."""
    if run.mode == "deployment":
        return (
            f"Fix the cause, then open the flow run in the Prefect dashboard "
            f"({flow_run_url(run.flow_run_id)}) and press Retry: only the failed steps run "
            "again, finished work is reused."
        )
    if run.mode == "in-process":
        return (
            "Fix the cause, then run this command again (finished work is reused). This run "
            "was made in this process, not by a served deployment, so the dashboard has no "
            "Retry for it: run `mitk serve` to make later runs retryable there."
        )
    return (
        "Fix the cause, then run this command again: finished work is reused. (No dashboard: "
        "Prefect runs embedded in this command; see docs/operations.md for a real server.)"
    )


def run(args: argparse.Namespace) -> int:
    """Run the downlink flow; returns the exit status.

    In embedded mode an unchanged rerun (`flows.unchanged`) prints the last clean run's
    report without starting Prefect."""
    from flows.runners import check_runner, embedded_server_mode
    from flows.unchanged import record_unchanged_state, unchanged_report
    from schemas.pipeline import RunReport

    if not args.inbox.is_dir():
        raise BadInputError("inbox folder not found", args.inbox)
    inbox, store = args.inbox.resolve(), args.store.resolve()
    parameters = dict(inbox=str(inbox), three_d=args.three_d, **store_parameters(args))
    check_runner(args.runner)  # a usage error also on an unchanged rerun
    if embedded_server_mode() and not args.force:
        last = unchanged_report(store, inbox, parameters)
        if last is not None:
            return print_unchanged(last, as_json=args.json)
    server_start = begin_server_start(args)  # boots while the flow's modules import
    from flows.downlink import downlink_flow

    result = run_flow(downlink_flow, args, server_start=server_start, **parameters)
    status = print_report(result, as_json=args.json)
    if status == 0 and isinstance(result.report, RunReport) and not result.report.failed:
        record_unchanged_state(store, inbox, parameters, result.report)
    return status


def print_unchanged(report: Any, *, as_json: bool = False) -> int:
    """Print the report of the last clean run, which an unchanged rerun would repeat."""
    when = report.started_at.strftime("%Y-%m-%d %H:%M:%S UTC")
    line = (f"nothing changed since flow run {report.flow_run_id} ({when}): every product is "
            "up to date, no flow run made (--force runs the flow)")
    if as_json:
        unchanged = report.model_copy(update={"notes": [*report.notes, line]})
        print(unchanged.model_dump_json(indent=2))
        return 0
    print(line)
    _print_report_body(report, unchanged=True)
    return 0

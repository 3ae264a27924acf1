"""Task runners for the pipeline's flows, and the Prefect-server checks that go with them.

``--runner`` takes:

- ``thread`` (default): a thread pool in the flow's process; works with Prefect's embedded
  server (no ``PREFECT_API_URL``), fine on one machine.
- ``dask``: a temporary Dask ``LocalCluster`` of worker *processes* (one task thread each).
- ``dask://HOST:PORT``: an existing Dask scheduler (``dask scheduler`` + ``dask worker``).

With Dask (or process) workers a real Prefect server is required: in embedded mode every
worker process would start its own temporary API server on the same SQLite file (20+ s per
worker, "database is locked"). `check_runner` detects that and refuses with the command to
run. `local_prefect_server` starts one (``prefect server start``) for tests and benchmarks.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mitk_ops.errors import BadInputError, MitkError

__all__ = [
    "RUNNER_ENV",
    "WORKERS_ENV",
    "default_workers",
    "parse_runner",
    "embedded_server_mode",
    "check_runner",
    "make_task_runner",
    "default_task_runner",
    "free_port",
    "LocalPrefectServer",
    "local_prefect_server",
]

#: Runner of flows started without ``--runner`` (deployments, ``mitk serve``).
RUNNER_ENV = "MITK_RUNNER"
#: Worker count of those runs.
WORKERS_ENV = "MITK_WORKERS"

_SERVER_HINT = (
    "start one with `prefect server start --host 127.0.0.1 --port 4200` and set "
    "PREFECT_API_URL=http://127.0.0.1:4200/api (see docs/operations.md)"
)


def default_workers() -> int:
    """Workers when none are asked for: ``$MITK_WORKERS`` or the number of cores."""
    value = os.environ.get(WORKERS_ENV)
    return max(1, int(value)) if value else max(1, os.cpu_count() or 1)


def parse_runner(spec: str | None) -> tuple[str, str | None]:
    """Split a ``--runner`` value into its kind and scheduler address.

    Returns
    -------
    kind : {'thread', 'process', 'dask'}
    address : str or None
        ``tcp://HOST:PORT`` for ``dask://HOST:PORT``, else None.

    Raises
    ------
    BadInputError
        For anything else.
    """
    spec = (spec or "thread").strip()
    if spec in ("thread", "process", "dask"):
        return spec, None
    for prefix in ("dask://", "tcp://"):
        if spec.startswith(prefix):
            host_port = spec[len(prefix) :]
            host, _, port = host_port.rpartition(":")
            if host and port.isdigit() and 0 < int(port) < 65536:
                return "dask", f"tcp://{host}:{port}"
    raise BadInputError(
        f"unknown runner {spec!r}: use thread, dask (a local cluster) or dask://HOST:PORT"
    )


def embedded_server_mode() -> bool:
    """True when Prefect would use its embedded (ephemeral) server: no ``PREFECT_API_URL``."""
    from prefect.settings import get_current_settings

    return not get_current_settings().api.url


def install_zombie_automation() -> bool:
    """With a real Prefect server, make sure it marks killed mitk runs *Crashed*
    (`flows.automations.ensure_zombie_automation`); a warning on stderr, not a failure,
    when the server refuses. Returns whether the automation is in place."""
    if embedded_server_mode():
        return False  # the embedded server ends with this process
    from prefect.settings import get_current_settings

    from flows.automations import ensure_zombie_automation, heartbeat_seconds

    try:
        ensure_zombie_automation(
            get_current_settings().flows.heartbeat_frequency or heartbeat_seconds()
        )
    except Exception as exc:  # noqa: BLE001 - a missing safety net must not stop the run
        print(
            f"mitk: warning: could not install the automation that marks killed runs "
            f"Crashed ({type(exc).__name__}: {exc}); such runs stay Running until "
            "cancelled",
            file=sys.stderr,
        )
        return False
    return True


def check_runner(spec: str | None) -> tuple[str, str | None]:
    """`parse_runner`, refusing worker processes without a real Prefect server.

    Raises
    ------
    BadInputError
        With the command that starts a server, for ``dask``/``process`` in embedded mode.
    """
    kind, address = parse_runner(spec)
    if kind != "thread" and embedded_server_mode():
        raise BadInputError(
            f"the {spec} runner needs a real Prefect server, and PREFECT_API_URL is not set: "
            "in embedded mode every worker process starts its own temporary server on the "
            f"same SQLite file; {_SERVER_HINT}"
        )
    return kind, address


def make_task_runner(spec: str | None = None, workers: int | None = None) -> Any:
    """A Prefect task runner for ``--runner`` `spec` with `workers` workers.

    Parameters
    ----------
    spec : str, optional
        ``thread`` (default), ``process``, ``dask`` or ``dask://HOST:PORT``.
    workers : int, optional
        Threads, processes or local Dask workers (default `default_workers`); ignored for an
        existing Dask scheduler, whose workers are its own.

    Notes
    -----
    Local Dask workers get one thread each and ``MITK_TASK_THREADS=1`` (OpenCV) beside Dask's
    own ``OMP_NUM_THREADS=1``: one stack per core, no oversubscription.
    """
    kind, address = parse_runner(spec)
    n = workers or default_workers()
    if kind == "thread":
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=n)
    if kind == "process":
        from prefect.task_runners import ProcessPoolTaskRunner

        return ProcessPoolTaskRunner(max_workers=n)
    from prefect_dask import DaskTaskRunner

    if address is not None:
        return DaskTaskRunner(address=address)
    return DaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={
            "n_workers": n,
            "threads_per_worker": 1,
            "processes": True,
            "dashboard_address": ":0",  # never a fixed port: two runs may share a machine
            "env": {"MITK_TASK_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1"},
        },
    )


def default_task_runner() -> Any:
    """The runner flows are declared with: ``$MITK_RUNNER`` (default thread), ``$MITK_WORKERS``.

    Deployment runs (``mitk serve``, workers) load the flow from its module, so the
    environment is how they choose a runner.
    """
    return make_task_runner(os.environ.get(RUNNER_ENV) or "thread")


# --------------------------------------------------------------------------- a local server
def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` right now."""
    with socket.socket() as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@dataclass
class LocalPrefectServer:
    """A ``prefect server start`` child process (see `local_prefect_server`)."""

    host: str
    port: int
    home: Path
    process: subprocess.Popen
    log_path: Path
    env: dict[str, str] = field(default_factory=dict)

    @property
    def api_url(self) -> str:
        return f"http://{self.host}:{self.port}/api"

    @property
    def ui_url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def client_env(self) -> dict[str, str]:
        """Environment variables that point a process (flow, worker) at this server."""
        return {
            "PREFECT_API_URL": self.api_url,
            "PREFECT_UI_API_URL": self.api_url,
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        }

    def healthy(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.api_url}/health", timeout=2) as response:
                return response.read().strip() == b"true"
        except OSError:
            return False

    def stop(self, timeout_s: float = 20.0) -> None:
        """Stop the server (SIGTERM, then SIGKILL after `timeout_s`)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=timeout_s)


def local_prefect_server(
    home: str | Path,
    *,
    host: str = "127.0.0.1",
    port: int | None = None,
    timeout_s: float = 90.0,
    database_url: str | None = None,
) -> LocalPrefectServer:
    """Start ``prefect server start`` on `host`:`port` and wait until it is healthy.

    Parameters
    ----------
    home : str or Path
        ``PREFECT_HOME`` of the server (its SQLite database, unless `database_url`).
    host : str
        Address to bind; 127.0.0.1 keeps it on this machine.
    port : int, optional
        Default: a free port.
    timeout_s : float
        How long to wait for ``/api/health`` (a fresh database needs ~10 s of migrations).
    database_url : str, optional
        ``PREFECT_API_DATABASE_CONNECTION_URL`` (e.g. PostgreSQL) instead of SQLite.

    Returns
    -------
    LocalPrefectServer
        Call ``stop()`` when done.

    Raises
    ------
    RuntimeError
        If the server exits or is not healthy in time (the log's tail is in the message).
    """
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    port = port or free_port(host)
    env = dict(os.environ)
    for name in ("PREFECT_API_URL", "PREFECT_UI_API_URL"):
        env.pop(name, None)
    env.update(
        {
            "PREFECT_HOME": str(home),
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
            "PREFECT_UI_API_URL": f"http://{host}:{port}/api",
        }
    )
    if database_url:
        env["PREFECT_API_DATABASE_CONNECTION_URL"] = database_url
    prefect = shutil.which("prefect", path=str(Path(sys.executable).parent)) or "prefect"
    log_path = home / "server.log"
    log = open(log_path, "ab")  # the child keeps writing to it; our copy is closed below
    process = subprocess.Popen(
        [prefect, "server", "start", "--host", host, "--port", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    log.close()
    server = LocalPrefectServer(host, port, home, process, log_path, env)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            break
        if server.healthy():
            return server
        time.sleep(0.25)
    server.stop()
    tail = log_path.read_text(errors="replace")[-2000:]
    raise RuntimeError(f"prefect server did not become healthy on {host}:{port}:\n{tail}")


def wait_for_recorded_task_runs(
    flow_run_id: Any, *, quiet_s: float = 0.75, timeout_s: float = 30.0
) -> bool:
    """Wait until the Prefect server has recorded every task run state of `flow_run_id`.

    Task run states reach the server as events, written one by one by its task-run recorder.
    The embedded server is stopped when the process exits; stopped while that backlog is not
    yet written (a burst of cached task runs on a rerun makes one), it prints "Error flushing
    ... events" and ``CancelledError`` tracebacks after a run that succeeded. So before the
    process exits: flush this process's event queue, then poll the flow run's task runs until
    each is in a final state and nothing has changed for `quiet_s` seconds.

    Parameters
    ----------
    flow_run_id : UUID
        The flow run whose task runs to wait for.
    quiet_s : float
        Seconds without any change that count as settled.
    timeout_s : float
        Give up (return False) after this many seconds; the run's result is unaffected.

    Returns
    -------
    bool
        True when the records settled in time.
    """
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
    from prefect.events.worker import EventsWorker

    EventsWorker.drain_all(timeout=timeout_s)
    deadline = time.monotonic() + timeout_s
    flow_runs = FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id]))
    last: tuple | None = None
    quiet_since = time.monotonic()
    with get_client(sync_client=True) as client:
        while time.monotonic() < deadline:
            runs = _all_task_runs(client, flow_runs)
            signature = tuple(sorted((str(r.id), str(r.state_type), str(r.updated)) for r in runs))
            final = all(r.state is not None and r.state.is_final() for r in runs)
            now = time.monotonic()
            if signature != last:
                last, quiet_since = signature, now
            elif final and now - quiet_since >= quiet_s:
                return True
            time.sleep(0.25)
    return False


def _all_task_runs(client: Any, flow_runs: Any, page: int = 200) -> list[Any]:
    """Every task run of the filtered flow runs (the API returns at most `page` per call)."""
    runs: list[Any] = []
    while True:
        batch = client.read_task_runs(flow_run_filter=flow_runs, limit=page, offset=len(runs))
        runs.extend(batch)
        if len(batch) < page:
            return runs


def settle_embedded_run(state: Any) -> None:
    """After a flow run in embedded mode, wait until its task runs are all recorded
    (`wait_for_recorded_task_runs`), so that the temporary server stops cleanly at exit.
    Nothing to do against a real server, which keeps running."""
    if embedded_server_mode():
        wait_for_recorded_task_runs(state.state_details.flow_run_id)


class EmbeddedServerError(MitkError, RuntimeError):
    """Prefect's temporary server did not start (twice): the run cannot be recorded."""


def start_embedded_server(*, attempts: int = 2) -> None:
    """Start Prefect's temporary server now, retrying once, so a slow start never fails a run.

    In embedded mode Prefect starts the server on first use and gives it
    ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` (``mitk`` raises the default 20 s to
    120 s). A busy machine has been seen to need more than 20 s; should even the longer limit
    pass, the half-started server is stopped and started once more. The flow run then uses
    this server (Prefect keeps one instance per process). Nothing to do with a real server.

    Raises
    ------
    EmbeddedServerError
        When every attempt timed out; the message says how to run against a real server.
    """
    if not embedded_server_mode():
        return
    from prefect.server.api.server import SubprocessASGIServer

    for attempt in range(1, attempts + 1):
        server = SubprocessASGIServer()
        try:
            server.start()
            return
        except RuntimeError as exc:
            server.stop()
            if attempt == attempts:
                raise EmbeddedServerError(
                    f"Prefect's temporary server did not start ({attempts} attempts): {exc}. "
                    "Start one with `prefect server start` and set PREFECT_API_URL "
                    "(docs/operations.md)"
                ) from exc
            print(f"Prefect's temporary server did not start ({exc}); trying once more",
                  file=sys.stderr)


class EmbeddedServerStart:
    """Prefect's temporary server, started in a thread while the command imports its flows.

    Both take seconds (Prefect alone takes ~2 s to import; the server a few more to boot), so
    a command that will run a flow in embedded mode starts the server first and waits for it
    only when the flow is about to run. `wait` gives `start_embedded_server`'s result: the
    server is up, or its `EmbeddedServerError` is raised.
    """

    def __init__(self) -> None:
        import threading

        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._start, name="mitk-embedded-server",
                                        daemon=True)
        self._thread.start()

    def _start(self) -> None:
        try:
            start_embedded_server()
        except BaseException as exc:  # handed to the caller by wait()
            self._error = exc

    def wait(self) -> None:
        """Block until the server is up; raise what the start raised."""
        self._thread.join()
        if self._error is not None:
            raise self._error

"""The demo: a simulated multi-rover, multi-sol MI downlink, processed by the real flow.

`run_demo` writes `mitk_ops.simulate_downlink.write_demo_downlink`'s downlink next to the store
and runs `flows.downlink.downlink_flow` on it (embedded Prefect server by default), as
``mitk demo`` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mitk_ops.simulate_downlink import DemoDownlink, write_demo_downlink

__all__ = ["run_demo"]


def run_demo(
    store: str | Path,
    *,
    inbox: str | Path | None = None,
    runner: str | None = None,
    workers: int | None = None,
    **sizes: Any,
) -> tuple[DemoDownlink, Any]:
    """Write the demo downlink (unless `inbox` already holds one) and run the downlink flow.

    Parameters
    ----------
    store : str or Path
        The product store to fill.
    inbox : str or Path, optional
        Where to write the simulated downlink; default ``<store>/demo-inbox``.
    runner, workers
        Task runner (`flows.runners.make_task_runner`); default threads.
    **sizes
        Passed to `write_demo_downlink` (``n_stacks``, ``n_images``, ``binning``...).

    Returns
    -------
    demo : DemoDownlink
    state : prefect State
        The flow run's final state; ``state.result(raise_on_failure=False)`` is the RunReport.
    """
    from flows.downlink import downlink_flow
    from flows.runners import make_task_runner, settle_embedded_run, start_embedded_server

    store = Path(store).resolve()
    inbox = Path(inbox) if inbox is not None else store / "demo-inbox"
    demo = write_demo_downlink(inbox, **sizes)
    flow = downlink_flow.with_options(task_runner=make_task_runner(runner, workers))
    start_embedded_server()
    state = flow(inbox=str(inbox), store=str(store), return_state=True)
    settle_embedded_run(state)
    return demo, state

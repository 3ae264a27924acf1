"""What every step task shares: the catalog handle, step status bookkeeping, image loading,
provenance records, and which errors are worth a retry.

No algorithm here: tasks load inputs, call `mitk_ops`, write products through
`store.manifest.store_product` and return `schemas.pipeline` descriptors.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mitk_ops.errors import MitkError
from schemas.pipeline import StoreSettings
from schemas.provenance import InputRef, ProductRef, Provenance
from store.catalog import Catalog
from store.layout import StackPaths
from tasks.cache import algorithm_version, cache_key_fn

__all__ = [
    "TASK_THREADS_ENV",
    "open_catalog",
    "stack_paths",
    "step_status",
    "short_error",
    "is_transient",
    "retry_if_transient",
    "state_error",
    "STEP_RETRY_DELAYS_S",
    "step_task",
    "task_threads",
    "limit_threads",
    "load_image",
    "load_product",
    "load_map",
    "provenance_for",
    "task_logger",
]

#: Threads one task may use for OpenCV (Dask workers run one task per core: set 1 there).
TASK_THREADS_ENV = "MITK_TASK_THREADS"

_catalogs: dict[tuple[int, str], Catalog] = {}
_catalogs_lock = threading.Lock()


def open_catalog(store: StoreSettings) -> Catalog:
    """The store's catalog, one engine per process and URL (tasks run in threads and workers)."""
    from store.catalog import catalog_url

    url = catalog_url(store.catalog_url or store.root)
    key = (os.getpid(), url)
    with _catalogs_lock:
        catalog = _catalogs.get(key)
        if catalog is None:
            catalog = _catalogs[key] = Catalog(url)
        return catalog


def stack_paths(store: StoreSettings, rover: str, sol: int, stack_id: str) -> StackPaths:
    """`StackPaths` of a stack in `store`."""
    return StackPaths(store.root_path, rover, sol, stack_id)


def short_error(exc: BaseException, limit: int = 500) -> str:
    """``Type: message`` of an exception, one line, at most `limit` characters."""
    text = f"{type(exc).__name__}: {exc}".replace("\n", " ").strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


@contextmanager
def step_status(
    catalog: Catalog, stack_id: str, step: str, digest: str
) -> Iterator[None]:
    """Mark `step` running, then done (with its version and digest) or failed (with the error).

    The failed status keeps the error text the browser, ``mitk status`` and the run summary
    show; the exception is re-raised so Prefect sees the task fail (and maybe retries it).
    """
    catalog.set_step(stack_id, step, "running")
    try:
        yield
    except BaseException as exc:
        catalog.set_step(stack_id, step, "failed", error=short_error(exc))
        raise
    catalog.set_step(
        stack_id, step, "done", algorithm_version=algorithm_version(step), input_hash=digest
    )


def is_transient(exc: BaseException) -> bool:
    """Whether `exc` is worth retrying: I/O trouble, not bad data or a bug.

    Bad data (`BadInputError`, `RegistrationError`, every `MitkError`) fails the same way on
    every attempt; a missing input file or a permission problem too (fix it, then Retry).
    Busy databases, network file systems and full disks being cleaned up are the transient
    kind.
    """
    not_transient = (
        MitkError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError
    )
    if isinstance(exc, not_transient):
        return False
    if isinstance(exc, TimeoutError | ConnectionError | InterruptedError | BlockingIOError):
        return True
    if isinstance(exc, OSError):
        return True
    if isinstance(exc, sqlite3.OperationalError):
        return True
    try:
        from sqlalchemy.exc import OperationalError

        return isinstance(exc, OperationalError)
    except ImportError:  # pragma: no cover - sqlalchemy is a dependency
        return False


def state_error(state: Any) -> Any:
    """What a failed Prefect state holds: its exception (or other result), or the exception
    raised while loading it back (a failure whose result cannot be read is still a failure)."""
    try:
        return state.result(raise_on_failure=False)
    except Exception as unreadable:
        return unreadable


def retry_if_transient(_task: Any, _task_run: Any, state: Any) -> bool:
    """Prefect ``retry_condition_fn``: retry only after a transient error (see `is_transient`)."""
    exc = state_error(state)
    return isinstance(exc, BaseException) and is_transient(exc)


#: Back-off before each Prefect retry of a pipeline step after a transient error, s.
STEP_RETRY_DELAYS_S: tuple[float, ...] = (2, 10)


def step_task(step: str, *, run_name: str) -> Any:
    """The Prefect ``@task`` of a pipeline step, cached and retried like every other step.

    Its cache key is `tasks.cache.cache_key_fn` of `step`; the result is persisted (a retry or
    rerun reuses it) and not kept in memory; a transient error (`retry_if_transient`) is
    retried after each of `STEP_RETRY_DELAYS_S`.

    Parameters
    ----------
    step : str
        The step's name: the task's name and its cache key's step.
    run_name : str
        Template of each task run's name, e.g. ``"merge-{stack.stack_id}"``.
    """
    from prefect import task

    return task(name=step, cache_key_fn=cache_key_fn(step), persist_result=True,
                cache_result_in_memory=False, retries=len(STEP_RETRY_DELAYS_S),
                retry_delay_seconds=list(STEP_RETRY_DELAYS_S),
                retry_condition_fn=retry_if_transient, task_run_name=run_name)


def task_threads() -> int | None:
    """``$MITK_TASK_THREADS`` as an int: threads one step may use (None: one per core)."""
    value = os.environ.get(TASK_THREADS_ENV)
    return max(1, int(value)) if value else None


def limit_threads() -> int | None:
    """Apply ``$MITK_TASK_THREADS`` to OpenCV (one worker process per core needs 1).

    Returns the limit, to pass on as the ``workers`` of `mitk_ops`' per-image threads.
    """
    threads = task_threads()
    if threads is not None:
        import cv2

        cv2.setNumThreads(threads)
    return threads


def load_image(path: str | Path) -> np.ndarray:
    """A stack member's pixels as float32 DN: PDS3 products or plain PNG/TIFF images."""
    from mitk_ops.imageio import read_image

    return read_image(path)


def load_product(store: StoreSettings, product: ProductRef) -> np.ndarray:
    """Pixels of a TIFF/PNG product of the store, as stored (dtype kept)."""
    import tifffile

    path = store.root_path / product.path
    if path.suffix.lower() in (".tif", ".tiff"):
        return tifffile.imread(path)
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def load_map(store: StoreSettings, product: ProductRef) -> np.ndarray:
    """A correspondence map product ``(H, W, 2)`` float32, NaN where unseen
    (`mitk_ops.imageio.read_correspondence_map`)."""
    from mitk_ops.imageio import read_correspondence_map

    return read_correspondence_map(store.root_path / product.path)


def provenance_for(
    step: str, inputs: list[ProductRef | InputRef], parameters: dict[str, Any]
) -> Provenance:
    """Provenance of a step's products: its inputs by content, parameters, versions."""
    refs = [InputRef(path=ref.path, sha256=ref.sha256) for ref in inputs]
    return Provenance(
        inputs=refs, parameters=parameters, algorithm_version=algorithm_version(step)
    )


def task_logger() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a run, a plain logger outside (``task.fn`` calls, tests)."""
    try:
        from prefect import get_run_logger

        return get_run_logger()
    except Exception:  # MissingContextError outside a run
        return logging.getLogger("mitk.tasks")


class Timer:
    """Wall time of a block: ``with Timer() as t: ...; t.elapsed``."""

    def __enter__(self) -> Timer:
        self._start = time.perf_counter()
        self.elapsed = 0.0
        return self

    def __exit__(self, *exc: object) -> None:
        self.elapsed = time.perf_counter() - self._start

"""Running independent per-image work on a few threads.

OpenCV and NumPy release the GIL in the heavy calls, so images of one stack registered or
de-parallaxed on separate threads use the machine's cores without copying any array. While
they run, the BLAS library is held to one thread: its own worker threads spin-wait between
the small matrix products of the LM and would otherwise occupy the cores our threads need
(measured on 2 cores: 2.9 s -> 1.9 s for register + parallax + merge of an MI stack). The
same on one thread of ours (a pipeline task with a thread budget of one).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from threadpoolctl import threadpool_limits

T = TypeVar("T")


def default_workers(n_jobs: int) -> int:
    """Threads for `n_jobs` independent jobs: one per core, at most one per job."""
    return max(1, min(n_jobs, os.cpu_count() or 1))


def map_in_threads(
    function: Callable[[int], T],
    indices: Sequence[int],
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    total: int | None = None,
    already_done: int = 0,
) -> dict[int, T]:
    """``{i: function(i)}`` for every i, on `workers` threads; the first exception propagates.

    `progress(done, total)` is called from the calling thread as jobs finish.
    """
    workers = default_workers(len(indices)) if workers is None else max(1, workers)
    total = len(indices) if total is None else total
    results: dict[int, T] = {}
    if workers == 1 or len(indices) <= 1:
        # one thread of ours: BLAS still held to one, its spinning workers cost more CPU than
        # they save on our small products (register_stack on one thread: 2.7 s -> 1.6-1.9 s)
        with threadpool_limits(limits=1, user_api="blas"):
            for count, i in enumerate(indices, start=1):
                results[i] = function(i)
                if progress is not None:
                    progress(already_done + count, total)
        return results
    with (
        threadpool_limits(limits=1, user_api="blas"),
        ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mitk") as pool,
    ):
        futures = {pool.submit(function, i): i for i in indices}
        pending = list(futures)
        count = 0
        # in submission order: a failure surfaces as the first failing image, deterministically
        for future in pending:
            results[futures[future]] = future.result()
            count += 1
            if progress is not None:
                progress(already_done + count, total)
    return results

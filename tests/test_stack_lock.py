"""One run per stack at a time: a second run of the same downlink waits for the first's stack
and then finds its products done, instead of computing them again beside it."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import pytest

from store.catalog import Catalog


def test_a_stack_lock_has_one_owner_until_released_or_stale(tmp_path):
    with Catalog(tmp_path) as catalog:
        assert catalog.try_lock_stack("s1", "run-a") == (True, "run-a")
        assert catalog.try_lock_stack("s1", "run-b") == (False, "run-a")
        assert catalog.try_lock_stack("s1", "run-a") == (True, "run-a")  # a refresh
        catalog.unlock_stack("s1", "run-b")  # not the owner: nothing happens
        assert catalog.try_lock_stack("s1", "run-b") == (False, "run-a")
        assert catalog.try_lock_stack("s1", "run-b", stale_after_s=0.0) == (True, "run-b")
        catalog.unlock_stack("s1", "run-b")
        assert catalog.try_lock_stack("s1", "run-c") == (True, "run-c")


def test_a_lock_not_refreshed_for_half_an_hour_is_taken_over(tmp_path, monkeypatch):
    import store.catalog

    with Catalog(tmp_path) as catalog:
        catalog.try_lock_stack("s1", "dead-run")
        later = datetime.now(UTC) + timedelta(minutes=31)
        monkeypatch.setattr(store.catalog, "_now", lambda: later)
        assert catalog.try_lock_stack("s1", "new-run") == (True, "new-run")


@pytest.mark.slow
@pytest.mark.usefixtures("prefect_api")
def test_a_second_run_waits_for_the_stack_then_finds_it_done(tmp_path, monkeypatch):
    import tasks.stack
    from flows.downlink import downlink_flow
    from mitk_ops.simulate_downlink import write_demo_downlink

    monkeypatch.setattr(tasks.stack, "LOCK_POLL_S", 0.2)
    demo = write_demo_downlink(tmp_path / "inbox", n_rovers=1, n_sols=1, n_stacks=1,
                               n_images=2, binning=4, shadow_stacks=0, seed=7)
    store = tmp_path / "store"
    first = downlink_flow(inbox=str(demo.folder), store=str(store), shadow=False)
    (stack,) = first.stacks
    # another run (say, on another machine) is busy with the stack
    with Catalog(store) as catalog:
        assert catalog.try_lock_stack(stack.stack_id, "other-machine/run")[0]
    reports = []
    second = threading.Thread(target=lambda: reports.append(
        downlink_flow(inbox=str(demo.folder), store=str(store), shadow=False)))
    second.start()
    time.sleep(8.0)
    assert second.is_alive() and reports == []  # waiting, not computing beside it
    with Catalog(store) as catalog:
        catalog.unlock_stack(stack.stack_id, "other-machine/run")
    second.join(timeout=120)
    (again,) = reports[0].stacks
    assert again.status == "done" and set(again.steps.values()) <= {"cached", "skipped"}
    with Catalog(store) as catalog:  # and it let go of the lock
        assert catalog.try_lock_stack(stack.stack_id, "someone-else")[0]

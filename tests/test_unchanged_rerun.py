"""An unchanged rerun of `mitk downlink` is recognised without a flow run (flows.unchanged).

The state recorded after a clean run must match exactly what a new run would depend on: the
inbox's files and content, the run's parameters, and the stored files of the sols it touched.
Any change there means a real flow run.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from flows.unchanged import record_unchanged_state, unchanged_report
from schemas.pipeline import RunReport, StackOutcome

PARAMETERS = {"shadow": True, "force": False, "three_d": True}


@pytest.fixture
def recorded(tmp_path: Path) -> tuple[Path, Path, RunReport]:
    inbox, store = tmp_path / "inbox", tmp_path / "store"
    (inbox / "sol0710").mkdir(parents=True)
    for k in range(3):
        (inbox / "sol0710" / f"img{k}.IMG").write_bytes(bytes([k]) * 1000)
    stack = store / "spirit" / "sol0710" / "s1"
    (stack / "merge").mkdir(parents=True)
    (stack / "merge" / "merged.tif").write_bytes(b"merged")
    (store / "catalog.sqlite").write_bytes(b"")
    report = RunReport(flow="downlink", flow_run_id="run-1", store=str(store), inbox=str(inbox),
                       stacks=[StackOutcome(stack_id="s1", rover="spirit", sol=710,
                                            status="done", n_images=3)],
                       sols=[("spirit", 710)])
    record_unchanged_state(store, inbox, PARAMETERS, report)
    return inbox, store, report


def test_nothing_changed_gives_the_recorded_report(recorded):
    inbox, store, report = recorded
    again = unchanged_report(store, inbox, PARAMETERS)
    assert again is not None and again.flow_run_id == "run-1"
    assert [s.stack_id for s in again.stacks] == ["s1"]


def test_new_changed_or_removed_inbox_files_need_a_run(recorded):
    inbox, store, _ = recorded
    late = inbox / "sol0710" / "img3.IMG"
    late.write_bytes(b"late")
    assert unchanged_report(store, inbox, PARAMETERS) is None
    late.unlink()
    assert unchanged_report(store, inbox, PARAMETERS) is not None
    # same name and size, other content: only the content digest sees it
    first = inbox / "sol0710" / "img0.IMG"
    stat = first.stat()
    first.write_bytes(b"\x09" * 1000)
    os.utime(first, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert unchanged_report(store, inbox, PARAMETERS) is None


def test_other_parameters_need_a_run(recorded):
    inbox, store, _ = recorded
    assert unchanged_report(store, inbox, {**PARAMETERS, "shadow": False}) is None


def test_a_touched_or_removed_stored_product_needs_a_run(recorded):
    inbox, store, _ = recorded
    merged = store / "spirit" / "sol0710" / "s1" / "merge" / "merged.tif"
    merged.write_bytes(b"merged, edited")
    assert unchanged_report(store, inbox, PARAMETERS) is None
    merged.unlink()
    assert unchanged_report(store, inbox, PARAMETERS) is None


def test_a_missing_catalog_needs_a_run(recorded):
    inbox, store, _ = recorded
    (store / "catalog.sqlite").unlink()
    assert unchanged_report(store, inbox, PARAMETERS) is None


def test_a_run_with_failed_stacks_is_never_repeated(tmp_path):
    inbox, store = tmp_path / "inbox", tmp_path / "store"
    inbox.mkdir()
    report = RunReport(flow="downlink", store=str(store), inbox=str(inbox),
                       stacks=[StackOutcome(stack_id="s1", rover="spirit", sol=1,
                                            status="failed", failed_step="merge")])
    record_unchanged_state(store, inbox, PARAMETERS, report)
    assert unchanged_report(store, inbox, PARAMETERS) is None


def test_a_damaged_record_means_a_run(recorded):
    inbox, store, _ = recorded
    record = store / "reports" / "last-downlink.json"
    record.write_text("{not json")
    assert unchanged_report(store, inbox, PARAMETERS) is None

"""The pipeline's flows on Prefect's test harness: simulated downlinks through the real flow.

What ops staff rely on: every stack processed and browsable, merges as good as the core
promises, a second run doing nothing, a changed file redoing only its stack, a failed run
retried from the dashboard redoing only what failed, backfills skipping done sols and redoing
stale ones.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

import mitk_ops.merge
import mitk_ops.parallax
import mitk_ops.process
import mitk_ops.register
import tasks.merge
import tasks.publish
from flows.backfill import backfill_flow
from flows.downlink import downlink_flow
from flows.reprocess import reprocess_stack_flow
from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from mitk_ops.metrics import psnr
from mitk_ops.simulate import oracle_merge
from mitk_ops.simulate_downlink import write_demo_downlink
from schemas.pipeline import RunReport
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import read_manifest

# the real flows on a temporary Prefect server take minutes: out of `make test-fast`
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("prefect_api")]

STEPS = ("ingest", "shadow", "register", "parallax", "merge", "publish")
# Bookkeeping that changes on every run by design; everything else is a product.
NOT_PRODUCTS = ("catalog.sqlite", "reports/", ".results/")


# --------------------------------------------------------------------------- fixtures


def run(flow, **parameters) -> tuple[object, RunReport]:
    state = flow(**parameters, return_state=True)
    report = state.result(raise_on_failure=False)
    assert isinstance(report, RunReport), report
    return state, report


def snapshot(store: Path) -> dict[str, tuple[int, str]]:
    """mtime (ns) and sha256 of every product file of a store."""
    out = {}
    for path in sorted(store.rglob("*")):
        rel = path.relative_to(store).as_posix()
        if path.is_file() and not rel.startswith(NOT_PRODUCTS):
            out[rel] = (path.stat().st_mtime_ns, sha256_file(path))
    return out


def modes(report: RunReport) -> dict[str, dict[str, str]]:
    return {s.stack_id: s.steps for s in report.stacks}


@pytest.fixture(scope="module")
def downlink(tmp_path_factory):
    """Two rovers x two sols, four 512x512 stacks of four images of rough rocks (16 mm of
    relief: at 512x512 the defocus blur is half the full frame's, in pixels), one corrupt
    file; run twice."""
    import time

    root = tmp_path_factory.mktemp("downlink")
    demo = write_demo_downlink(root / "inbox", n_rovers=2, n_sols=2, n_stacks=4, n_images=4,
                               binning=2, relief_mm=16.0, shadow_stacks=0, seed=40,
                               keep_truth=True)
    store = root / "store"
    t0 = time.perf_counter()
    state1, report1 = run(downlink_flow, inbox=str(demo.folder), store=str(store))
    first_s = time.perf_counter() - t0
    before = snapshot(store)
    t0 = time.perf_counter()
    state2, report2 = run(downlink_flow, inbox=str(demo.folder), store=str(store))
    second_s = time.perf_counter() - t0
    return dict(demo=demo, store=store, state1=state1, report1=report1, first_s=first_s,
                before=before, state2=state2, report2=report2, second_s=second_s)


@pytest.fixture(scope="module")
def small_inbox(tmp_path_factory):
    """Three 256x256 stacks of three images on two Opportunity sols (plus the corrupt file)."""
    root = tmp_path_factory.mktemp("small")
    return write_demo_downlink(root / "inbox", n_rovers=1, n_sols=2, n_stacks=3, n_images=3,
                               binning=4, shadow_stacks=0, seed=50)


@pytest.fixture()
def counters(monkeypatch):
    """Count the algorithm calls per stack (the tasks import them at call time)."""
    from prefect.context import TaskRunContext

    counts: dict[str, dict[str, int]] = {}
    faults: dict[tuple[str, str], BaseException] = {}

    def counted(name, module, attribute, argument="stack"):
        original = getattr(module, attribute)

        def wrapper(*args, **kwargs):
            stack_id = TaskRunContext.get().parameters[argument].stack_id
            per = counts.setdefault(name, {})
            per[stack_id] = per.get(stack_id, 0) + 1
            fault = faults.get((name, stack_id))
            if fault is not None:
                raise fault
            return original(*args, **kwargs)

        monkeypatch.setattr(module, attribute, wrapper)

    counted("shadow", mitk_ops.process, "compensate_shadows")  # once per stack
    counted("register", mitk_ops.register, "register_stack")
    counted("parallax", mitk_ops.process, "estimate_stack_parallax")
    counted("merge", mitk_ops.process, "focal_section_merge")
    counted("publish", tasks.publish, "publish_previews")
    return counts, faults


# --------------------------------------------------------------------------- downlink
def test_downlink_processes_every_stack_and_quarantines_the_corrupt_file(downlink):
    state, report, demo = downlink["state1"], downlink["report1"], downlink["demo"]
    store = downlink["store"]
    assert state.is_completed()
    assert len(report.stacks) == 4 and not report.failed
    assert all(set(s.steps.values()) == {"computed"} for s in report.stacks)
    assert sorted(report.sols) == sorted(demo.sols)
    [bad] = report.quarantine
    assert Path(bad.path).name == Path(demo.corrupt[0]).name and "label" in bad.reason
    [note] = (store / "quarantine").glob("*.json")
    assert json.loads(note.read_text())["reason"] == bad.reason
    assert (store / json.loads(note.read_text())["copy"]).is_file()
    with Catalog(store) as catalog:
        assert catalog.rovers() == ["spirit", "opportunity"]
        for rover, sol in demo.sols:
            summary = catalog.sol(rover, sol)
            assert summary.status == "done" and summary.n_done == summary.n_stacks >= 1
        for outcome in report.stacks:
            kinds = {p.kind for p in catalog.products(outcome.stack_id)}
            assert {"raw", "registration", "correspondence_map", "merged", "depth_index",
                    "depth_mm", "preview_merged", "preview_registered", "preview_deparallaxed",
                    "preview_parallax_magnitude", "previews_index"} <= kinds
            # made on demand (mitk export), not stored
            assert not kinds & {"registered", "deparallaxed", "parallax_magnitude"}


def test_merges_meet_the_core_accuracy(downlink):
    """The merge criteria: within 2 dB of the oracle merge, and >= 6 dB above the reference
    alone wherever the stack allows it (the oracle itself gains >= 8 dB: a rock whose relief
    is mostly in focus in the reference has little to gain), and on average."""
    store, demo = downlink["store"], downlink["demo"]
    gains = []
    by_rover_sol_seq = {(o.rover, o.sol, o.stack_id.split("-")[3]): o
                        for o in downlink["report1"].stacks}
    for stack in demo.stacks:
        outcome = by_rover_sol_seq[(stack.rover, stack.sol, stack.sequence_id)]
        paths = StackPaths(store, stack.rover, stack.sol, outcome.stack_id)
        merged = tifffile.imread(paths.merge / "merged.tif")
        truth = stack.truth
        seen = np.all([np.isfinite(m[..., 0]) for m in truth.correspondence_maps], axis=0)
        seen[:8], seen[-8:], seen[:, :8], seen[:, -8:] = False, False, False, False
        oracle, _ = oracle_merge(truth)
        ours = psnr(merged, truth.sharp_reference, seen)
        best = psnr(oracle, truth.sharp_reference, seen)
        reference_alone = psnr(truth.images[0], truth.sharp_reference, seen)
        print(f"{outcome.stack_id}: merge {ours:.2f} dB, oracle {best:.2f}, reference alone "
              f"{reference_alone:.2f}")
        assert ours >= best - 2.0, outcome.stack_id
        if best - reference_alone >= 8.0:
            assert ours >= reference_alone + 6.0, outcome.stack_id
        gains.append(best - reference_alone)
    assert sum(g >= 8.0 for g in gains) >= 3  # the criterion was tested, not skipped


def test_second_run_recomputes_and_rewrites_nothing(downlink):
    # how long the rerun takes is bench/bench_rerun.py's (a timed test fails on a loaded
    # machine); what it must not do is compute or write anything
    report = downlink["report2"]
    assert downlink["state2"].is_completed()
    assert all(set(s.steps.values()) == {"cached"} for s in report.stacks)
    assert snapshot(downlink["store"]) == downlink["before"]
    share = downlink["second_s"] / downlink["first_s"]
    print(f"idempotence: first {downlink['first_s']:.1f} s, second "
          f"{downlink['second_s']:.2f} s ({100 * share:.1f} %)")


def test_ui_artifacts_show_stacks_failures_and_progress(downlink):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    flow_run_id = downlink["state1"].state_details.flow_run_id
    with get_client(sync_client=True) as client:
        artifacts = client.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run_id])))
    by_key = {a.key: a for a in artifacts}
    summary = by_key["downlink-summary"]
    assert summary.type == "markdown"
    assert "4 stack(s) done, 0 failed" in summary.data
    assert Path(downlink["demo"].corrupt[0]).name in summary.data
    assert by_key["downlink-progress"].data == pytest.approx(100.0)
    tables = [a for a in artifacts if a.type == "table"]
    assert len(tables) == 4
    rows = json.loads(tables[0].data)
    assert [r["image"] for r in rows] == [0, 1, 2, 3]
    assert {"rms_dn", "gain", "offset_dn", "parallax_p99_px"} <= set(rows[0])
    assert "sharpness gain" in tables[0].description


def test_a_stored_product_resent_with_other_content_is_quarantined_not_overwritten(
        downlink, tmp_path):
    """Same name and PRODUCT_ID, other pixels: which copy is right is for a human to say, so
    the new one is set aside with the reason and the stack's products stay as they were."""
    inbox = tmp_path / "inbox"
    store = tmp_path / "store"
    shutil.copytree(downlink["demo"].folder, inbox)
    shutil.copytree(downlink["store"], store)
    before = snapshot(store)
    victim = inbox / downlink["demo"].stacks[2].members[1]
    data = bytearray(victim.read_bytes())
    data[-4000:-2000] = bytes(len(data[-4000:-2000]))  # a band of pixels set to 0 DN
    victim.write_bytes(bytes(data))
    _state, report = run(downlink_flow, inbox=str(inbox), store=str(store))
    assert all(set(m.values()) <= {"cached", "skipped"} for m in modes(report).values())
    (clash,) = [q for q in report.quarantine if q.path == str(victim)]
    assert "is already in stack" in clash.reason and "with different content" in clash.reason
    raw = next(store.rglob(f"*/raw/{victim.name}"))
    assert sha256_file(raw) != sha256_file(victim)
    def products(snap):  # the quarantine's own notes are rewritten on every run
        return {k: v for k, v in snap.items() if not k.startswith("quarantine/")}

    assert products(snapshot(store)) == products(before)


def test_missing_or_changed_product_is_recomputed_not_trusted(downlink, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(downlink["store"], store)
    first, second = downlink["report1"].stacks[:2]
    merged = next(store.rglob(f"{first.stack_id}/merge/merged.tif"))
    expected = sha256_file(merged)
    merged.unlink()
    depth = next(store.rglob(f"{second.stack_id}/merge/depth_mm.tif"))
    depth_sha = sha256_file(depth)
    depth.write_bytes(depth.read_bytes()[:-8] + b"\x00" * 8)
    _state, report = run(downlink_flow, inbox=str(downlink["demo"].folder), store=str(store))
    steps = modes(report)
    for stack_id in (first.stack_id, second.stack_id):
        assert steps[stack_id]["merge"] == "computed"
        assert steps[stack_id]["register"] == "cached"
    assert sha256_file(merged) == expected and sha256_file(depth) == depth_sha
    others = [s for s in report.stacks if s.stack_id not in (first.stack_id, second.stack_id)]
    assert all(set(s.steps.values()) == {"cached"} for s in others)


# --------------------------------------------------------------------------- failures, retry
def test_a_failed_merge_fails_the_run_and_retry_reruns_only_it(small_inbox, tmp_path, counters):
    from prefect.client.orchestration import get_client
    from prefect.flow_engine import run_flow
    from prefect.states import Scheduled

    counts, faults = counters
    store = tmp_path / "store"
    from tasks.ingest import scan_inbox

    jobs = scan_inbox.fn(str(small_inbox.folder)).jobs
    victim = jobs[1].stack_id
    faults[("merge", victim)] = RuntimeError("injected fault: merge")
    state, report = run(downlink_flow, inbox=str(small_inbox.folder), store=str(store))

    assert state.is_failed()
    assert victim in state.message and "injected fault" in state.message
    assert [s.stack_id for s in report.failed] == [victim]
    assert report.failed[0].failed_step == "merge"
    assert len(report.done) == 2
    with Catalog(store) as catalog:
        failed = catalog.stack(victim)
        assert failed.status == "failed" and failed.failed_step == "merge"
        assert failed.error == "RuntimeError: injected fault: merge"
        assert failed.steps["parallax"].status == "done"
        assert all(catalog.stack(j.stack_id).status == "done" for j in jobs if j.stack_id
                   != victim)
    assert counts["merge"][victim] == 1  # bad data is not retried
    products_before = snapshot(store)
    calls_before = {name: dict(per) for name, per in counts.items()}

    # The cause is fixed; then the dashboard's Retry: the same flow run, forced to Scheduled.
    del faults[("merge", victim)]
    flow_run_id = state.state_details.flow_run_id
    with get_client(sync_client=True) as client:
        client.set_flow_run_state(flow_run_id, Scheduled(message="Retry"), force=True)
        flow_run = client.read_flow_run(flow_run_id)
    retried = run_flow(downlink_flow, flow_run=flow_run, parameters=flow_run.parameters,
                       return_type="state")
    with get_client(sync_client=True) as client:
        flow_run = client.read_flow_run(flow_run_id)

    assert retried.is_completed() and flow_run.state.is_completed()
    assert flow_run.run_count == 2
    ran_again = {name: {k: n - calls_before.get(name, {}).get(k, 0) for k, n in per.items()
                        if n != calls_before.get(name, {}).get(k, 0)}
                 for name, per in counts.items()}
    assert ran_again == {"shadow": {}, "register": {}, "parallax": {}, "merge": {victim: 1},
                         "publish": {victim: 1}}
    after = snapshot(store)
    untouched = {k: v for k, v in products_before.items() if victim not in k}
    assert {k: after[k] for k in untouched} == untouched
    assert all(after[k] == v for k, v in products_before.items()
               if victim in k and ("/registered/" in k or "/parallax/" in k))
    with Catalog(store) as catalog:
        assert catalog.stack(victim).status == "done"


def test_a_transient_io_error_is_retried_and_bad_data_is_not(small_inbox, tmp_path,
                                                              counters, monkeypatch):
    counts, faults = counters
    monkeypatch.setenv("MITK_RETRY_DELAYS", "0")  # one retry, at once
    from tasks.ingest import scan_inbox

    jobs = scan_inbox.fn(str(small_inbox.folder)).jobs
    flaky, bad = jobs[0].stack_id, jobs[2].stack_id
    original = tasks.merge.store_product
    hiccups = {"left": 1}

    def flaky_write(stack_paths, *args, **kwargs):
        if stack_paths.stack_id == flaky and hiccups["left"]:
            hiccups["left"] -= 1
            raise OSError(5, "Input/output error (NFS hiccup)")
        return original(stack_paths, *args, **kwargs)

    monkeypatch.setattr(tasks.merge, "store_product", flaky_write)
    faults[("register", bad)] = BadInputError("image 2 is flat", "X.IMG")
    state, report = run(downlink_flow, inbox=str(small_inbox.folder), store=str(tmp_path))

    assert state.is_failed()
    assert counts["merge"][flaky] == 2 and hiccups["left"] == 0
    assert counts["register"][bad] == 1
    outcome = {s.stack_id: s for s in report.stacks}
    assert outcome[flaky].status == "done"
    assert outcome[bad].status == "failed" and outcome[bad].failed_step == "register"
    assert "flat" in outcome[bad].error


# --------------------------------------------------------------------------- backfill
def test_backfill_skips_done_sols_and_redoes_stale_ones(downlink, tmp_path, monkeypatch):
    store = tmp_path / "store"
    shutil.copytree(downlink["store"], store)
    opportunity = sorted({o.sol for o in downlink["report1"].stacks if o.rover == "opportunity"})
    sols = f"{opportunity[0]}-{opportunity[-1]}"

    _state, report = run(backfill_flow, store=str(store), rover="opportunity", sols=sols)
    assert report.stacks == []
    assert any("2 sol(s) already done" in note for note in report.notes)

    monkeypatch.setattr(mitk_ops.merge, "ALGORITHM_VERSION", "merge-1.0.1-test")
    state, report = run(backfill_flow, store=str(store), rover="opportunity", sols=sols)
    assert state.is_completed()
    assert {s.rover for s in report.stacks} == {"opportunity"} and len(report.stacks) == 2
    for steps in modes(report).values():
        assert steps["merge"] == "computed"
        assert steps["register"] == steps["parallax"] == steps["ingest"] == "cached"
    with Catalog(store) as catalog:
        for outcome in report.stacks:
            merge = catalog.stack(outcome.stack_id).steps["merge"]
            assert merge.status == "done" and merge.algorithm_version == "merge-1.0.1-test"
        # Spirit's merges were made by the old version too: stale until its backfill.
        assert {s.status for s in catalog.sols("spirit")} == {"stale"}
        assert {s.status for s in catalog.sols("opportunity")} == {"done"}


def test_backfill_processes_missing_sols_from_an_archive(small_inbox, tmp_path):
    store = tmp_path / "store"
    state, report = run(backfill_flow, store=str(store), rover="opportunity",
                        sols="5104-5106", archive=str(small_inbox.folder), concurrency=1)
    assert state.is_completed()
    assert sorted({s.sol for s in report.stacks}) == [5104, 5105] and len(report.stacks) == 3
    assert any("no data for sol(s) 5106" in note for note in report.notes)
    with Catalog(store) as catalog:
        assert [(s.sol, s.status) for s in catalog.sols("opportunity")] == [
            (5104, "done"), (5105, "done")]

    _state, again = run(backfill_flow, store=str(store), rover="opportunity", sols="5104-5106")
    assert again.stacks == []

    _state, forced = run(backfill_flow, store=str(store), rover="opportunity", sols="5104",
                         force=True)
    assert forced.stacks and all(set(s.steps.values()) == {"computed"} for s in forced.stacks)


def test_reprocess_one_stack_from_its_raw_copies(small_inbox, tmp_path):
    store = tmp_path / "store"
    run(downlink_flow, inbox=str(small_inbox.folder), store=str(store))
    with Catalog(store) as catalog:
        stack_id = catalog.stacks("opportunity", 5104)[0].stack_id
    paths = StackPaths(store, "opportunity", 5104, stack_id)
    before = read_manifest(paths).products[f"opportunity/sol5104/{stack_id}/merge/merged.tif"]

    _state, report = run(reprocess_stack_flow, store=str(store), stack_id=stack_id)
    assert set(report.stacks[0].steps.values()) == {"cached"}
    _state, report = run(reprocess_stack_flow, store=str(store), stack_id=stack_id, force=True)
    assert set(report.stacks[0].steps.values()) == {"computed"}
    after = read_manifest(paths).products[before.product.path]
    assert after.product.sha256 == before.product.sha256  # deterministic: same merge again

    state = reprocess_stack_flow(store=str(store), stack_id="no-such-stack", return_state=True)
    assert state.is_failed()
    assert isinstance(state.result(raise_on_failure=False), BadInputError)


# --------------------------------------------------------------------------- command line
def test_mitk_demo_then_status(tmp_path, capsys):
    from flows.cli import main

    store = tmp_path / "demo-store"
    assert main(["demo", "--store", str(store), "--rovers", "1", "--sols", "1", "--stacks",
                 "2", "--images", "3", "--binning", "4", "--shadow-stacks", "0"]) == 0
    out = capsys.readouterr().out
    assert "2 stack(s) done, 0 failed, 0 skipped, 1 file(s) quarantined" in out
    assert f"mitk browse --store {store}" in out
    assert main(["status", "--store", str(store)]) == 0
    out = capsys.readouterr().out
    assert "opportunity: 1 sol(s)" in out and "sol  5104  done     2 stack(s) (2 done)" in out
    assert main(["status", "--store", str(store), "--sol", "5104", "--json"]) == 0
    stacks = json.loads(capsys.readouterr().out)["opportunity"]
    assert [s["status"] for s in stacks] == ["done", "done"]
    assert all(s["steps"]["merge"]["status"] == "done" for s in stacks)
    assert main(["downlink", str(store / "demo-inbox"), "--store", str(store)]) == 0
    assert "all cached" in capsys.readouterr().out


def test_mitk_downlink_bad_input_is_exit_2(tmp_path, capsys):
    from flows.cli import main

    assert main(["downlink", str(tmp_path / "nowhere"), "--store", str(tmp_path)]) == 2
    assert "nowhere: inbox folder not found" in capsys.readouterr().err
    assert main(["backfill", "--store", str(tmp_path), "--rover", "spirit",
                 "--sols", "9-3"]) == 2
    assert main(["reprocess", "nope", "--store", str(tmp_path)]) == 2

"""Images of one stack that arrive in several downlinks end as one stack.

MER images were downlinked the next day or hundreds of days later, one or more downlinks a
day. A focus stack whose images come 2 + 2 or 1 + 3 must end as the one 4-image stack (same
members, same order, same reference, same products) that one downlink would have made; its
id stays the one it was first stored under, and what the store held before stays as a
superseded version.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from mitk_ops.simulate_downlink import write_demo_downlink
from mitk_ops.stacks import join_stored_stacks, scan_downlink


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """One 4-image Opportunity stack at 256x256 (and the demo's corrupt file)."""
    root = tmp_path_factory.mktemp("late")
    demo = write_demo_downlink(root / "all", n_rovers=1, n_sols=1, n_stacks=1, n_images=4,
                               binning=4, shadow_stacks=0, seed=5)
    return demo


def split(demo, parts: list[list[int]], root: Path) -> list[Path]:
    """Inbox folders holding the stack's members in clock order, split into `parts`."""
    members = sorted(demo.stacks[0].members, key=lambda m: Path(m).name)  # clock order
    folders = []
    for k, indices in enumerate(parts):
        folder = root / f"downlink{k}"
        for i in indices:
            target = folder / members[i]
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(demo.folder / members[i], target)
        folders.append(folder)
    return folders


@pytest.mark.parametrize("parts", [[[0, 1], [2, 3]], [[2, 3], [0, 1]], [[1, 2, 3], [0]]])
def test_late_images_join_the_stored_stack_in_one_downlink_order(full, tmp_path, parts):
    (whole,), _q = scan_downlink(full.folder)
    first, second = split(full, parts, tmp_path)
    (stored,), _q = scan_downlink(first)
    late, _q = scan_downlink(second)
    joined = join_stored_stacks(late, [stored])
    (stack,) = joined.stacks
    assert stack.stack_id == stored.stack_id  # the id it was first stored under
    assert joined.grown == {stored.stack_id: len(parts[0])}
    assert [Path(m).name for m in stack.members] == [Path(m).name for m in whole.members]
    assert stack.reference == whole.reference
    assert np.allclose(stack.axis_distance_mm, whole.axis_distance_mm, atol=1e-9)


def test_a_lone_held_image_joins_the_stack_that_arrives_later(full, tmp_path):
    (whole,), _q = scan_downlink(full.folder)
    first, second = split(full, [[0], [1, 2, 3]], tmp_path)
    (single,), _q = scan_downlink(first)
    assert single.kind == "single"
    late, _q = scan_downlink(second)
    joined = join_stored_stacks(late, [], held=single.records)
    (stack,) = joined.stacks
    assert stack.stack_id == whole.stack_id and joined.grown == {}
    assert [Path(m).name for m in stack.members] == [Path(m).name for m in whole.members]


def test_a_late_duplicate_changes_nothing_and_a_clash_is_quarantined(full, tmp_path):
    first, second = split(full, [[0, 1], [1]], tmp_path)
    (stored,), _q = scan_downlink(first)
    late, _q = scan_downlink(second)
    joined = join_stored_stacks(late, [stored])
    # the stack comes back as it was stored (its steps are then found done): not grown
    (again,) = joined.stacks
    assert again.stack_id == stored.stack_id and joined.grown == {} and joined.quarantine == []
    assert [Path(m).name for m in again.members] == [Path(m).name for m in stored.members]
    # the same product name and PRODUCT_ID, other pixels: which one is right is for a human
    (resent,) = [p for p in second.rglob("*.IMG")]
    blob = bytearray(resent.read_bytes())
    blob[-100] ^= 0xFF
    resent.write_bytes(bytes(blob))
    late, _q = scan_downlink(second)
    joined = join_stored_stacks(late, [stored])
    assert joined.stacks == [] and joined.grown == {}
    (clash,) = joined.quarantine
    assert f"is already in stack {stored.stack_id} with different content" in clash.reason


# --------------------------------------------------------------------------- through the flows
def run(flow, **parameters):
    from schemas.pipeline import RunReport

    state = flow(**parameters, return_state=True)
    report = state.result(raise_on_failure=False)
    assert isinstance(report, RunReport) and state.is_completed(), report
    return report


def merged_pixels(store: Path, stack_id: str) -> np.ndarray:
    (path,) = store.glob(f"opportunity/sol*/{stack_id}/merge/merged.tif")
    return tifffile.imread(path)


@pytest.fixture(scope="module")
def one_downlink(full, tmp_path_factory, prefect_api):
    from flows.downlink import downlink_flow

    store = tmp_path_factory.mktemp("one") / "store"
    report = run(downlink_flow, inbox=str(full.folder), store=str(store), shadow=False)
    (stack,) = report.stacks
    return store, stack.stack_id


@pytest.mark.slow
@pytest.mark.usefixtures("prefect_api")
@pytest.mark.parametrize("parts", [[[0, 1], [2, 3]], [[1, 2, 3], [0]], [[0], [1, 2, 3]]])
def test_two_downlinks_make_the_one_downlink_stack(full, one_downlink, tmp_path, parts):
    from flows.downlink import downlink_flow
    from store.catalog import Catalog
    from store.layout import StackPaths
    from store.versions import list_versions

    store = tmp_path / "store"
    first, second = split(full, parts, tmp_path)
    report1 = run(downlink_flow, inbox=str(first), store=str(store), shadow=False)
    report2 = run(downlink_flow, inbox=str(second), store=str(store), shadow=False)
    with Catalog(store, create=False) as catalog:
        (stack,) = catalog.stacks("opportunity", 5104)
    assert stack.n_images == 4 and stack.status == "done"
    one_store, one_id = one_downlink
    assert np.array_equal(merged_pixels(store, stack.stack_id), merged_pixels(one_store, one_id))
    versions = list_versions(StackPaths(store, "opportunity", 5104, stack.stack_id))
    if len(parts[0]) >= 2:  # a first stack was processed: it stays as version 1
        assert stack.stack_id == report1.stacks[0].stack_id
        assert [(v.version, v.n_images) for v in versions] == [(1, len(parts[0]))]
        assert any("late image(s) joined" in note for note in report2.notes)
        v1 = StackPaths(store, "opportunity", 5104, stack.stack_id).versions / "v1"
        assert (v1 / "merge" / "merged.tif").is_file() and (v1 / "manifest.json").is_file()
    else:  # a lone image was held, then joined: one version, the one-downlink id
        assert report1.stacks == [] and "held in the store" in report1.skipped[0].reason
        assert stack.stack_id == one_id and versions == []
    # the same files again change nothing: the stack is found done, no new version
    report3 = run(downlink_flow, inbox=str(second), store=str(store), shadow=False)
    (again,) = report3.stacks
    assert again.stack_id == stack.stack_id and again.n_images == 4
    assert set(again.steps.values()) <= {"cached", "skipped"}
    assert len(list_versions(StackPaths(store, "opportunity", 5104, stack.stack_id))) == len(
        versions)


@pytest.mark.slow
@pytest.mark.usefixtures("prefect_api")
def test_a_backfill_from_the_archive_completes_a_stack_of_a_done_sol(full, one_downlink,
                                                                     tmp_path):
    from flows.backfill import backfill_flow
    from flows.downlink import downlink_flow
    from store.catalog import Catalog

    store = tmp_path / "store"
    (first,) = split(full, [[0, 1]], tmp_path)
    run(downlink_flow, inbox=str(first), store=str(store), shadow=False)
    report = run(backfill_flow, store=str(store), rover="opportunity", sols="5104",
                 archive=str(full.folder), shadow=False)
    assert [s.n_images for s in report.stacks] == [4]
    with Catalog(store, create=False) as catalog:
        (stack,) = catalog.stacks("opportunity", 5104)
    one_store, one_id = one_downlink
    assert np.array_equal(merged_pixels(store, stack.stack_id), merged_pixels(one_store, one_id))

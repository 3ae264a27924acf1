"""The catalog: products, per-step stack status, sol status, staleness, backfill selection."""

from __future__ import annotations

import multiprocessing
import sqlite3
from pathlib import Path

import pytest

from mitk_ops.errors import BadInputError
from schemas.provenance import Provenance
from schemas.store import SolSummary
from store.catalog import CATALOG_URL_ENV, Catalog, catalog_url, stack_overall_status


@pytest.fixture
def catalog(tmp_path):
    with Catalog(tmp_path) as cat:
        yield cat


def _stack(cat: Catalog, stack_id: str, rover: str = "sim", sol: int = 1, n: int = 3) -> None:
    cat.upsert_stack(
        stack_id,
        rover=rover,
        sol=sol,
        n_images=n,
        members=[f"{stack_id}_{i}.img" for i in range(n)],
    )


def _finish(cat: Catalog, stack_id: str, version: str = "1") -> None:
    for step in ("ingest", "register", "parallax", "merge", "publish"):
        cat.set_step(stack_id, step, "done", algorithm_version=version)


def test_default_is_a_wal_sqlite_file_at_the_store_root(tmp_path, monkeypatch):
    monkeypatch.delenv(CATALOG_URL_ENV, raising=False)
    cat = Catalog(tmp_path)
    _stack(cat, "a")
    assert cat.url == f"sqlite:///{tmp_path.resolve() / 'catalog.sqlite'}"
    with sqlite3.connect(tmp_path / "catalog.sqlite") as raw:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        tables = {r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"products", "stacks", "stack_steps", "sols"} <= tables
    cat.close()


def test_url_comes_from_argument_then_environment(tmp_path, monkeypatch):
    other = f"sqlite:///{tmp_path / 'elsewhere.db'}"
    monkeypatch.setenv(CATALOG_URL_ENV, other)
    assert catalog_url(tmp_path) == other  # the setting beats the default file
    explicit = f"sqlite:///{tmp_path / 'explicit.db'}"
    assert catalog_url(explicit) == explicit  # an explicit URL beats the setting
    Catalog(tmp_path).close()
    assert (tmp_path / "elsewhere.db").exists() and not (tmp_path / "catalog.sqlite").exists()


def test_a_reader_does_not_create_a_missing_catalog(tmp_path, monkeypatch):
    monkeypatch.delenv(CATALOG_URL_ENV, raising=False)
    with pytest.raises(BadInputError, match="no catalog"):
        Catalog(tmp_path, create=False)
    assert not (tmp_path / "catalog.sqlite").exists()


def test_upsert_stack_creates_then_updates(catalog):
    first = catalog.upsert_stack("s1", rover="spirit", sol=12, n_images=2, members=["a", "b"])
    assert (first.rover, first.sol, first.n_images, first.status) == ("spirit", 12, 2, "pending")
    again = catalog.upsert_stack(
        "s1", rover="spirit", sol=12, n_images=3, members=["a", "b", "c"], reference_index=2
    )
    assert again.members == ["a", "b", "c"] and again.reference_index == 2
    assert again.created_at == first.created_at and again.updated_at >= first.updated_at
    with pytest.raises(BadInputError):
        catalog.upsert_stack("s2", rover="spirit", sol=1, n_images=2, members=["a"])
    with pytest.raises(BadInputError):
        catalog.upsert_stack("../s", rover="spirit", sol=1, n_images=1, members=["a"])


def test_stack_status_reports_steps_and_the_failure(catalog):
    _stack(catalog, "s1")
    catalog.set_step("s1", "ingest", "done", algorithm_version="1", input_hash="h" * 64)
    catalog.set_step("s1", "register", "running")
    assert catalog.stack_status("s1")["status"] == "running"
    assert catalog.stack_status("s1")["running_step"] == "register"

    catalog.set_step("s1", "register", "failed", error="RegistrationError: no overlap")
    status = catalog.stack_status("s1")

    assert status["status"] == "failed"
    assert status["failed_step"] == "register"
    assert status["error"] == "RegistrationError: no overlap"
    assert status["steps"]["ingest"]["input_hash"] == "h" * 64
    assert list(status["steps"]) == ["ingest", "register"]  # pipeline order

    catalog.set_step("s1", "register", "done")  # the retry worked: the error goes away
    assert catalog.stack_status("s1")["steps"]["register"]["error"] is None


def test_set_step_validates_its_arguments(catalog):
    _stack(catalog, "s1")
    with pytest.raises(BadInputError):
        catalog.set_step("s1", "polish", "done")
    with pytest.raises(BadInputError):
        catalog.set_step("s1", "merge", "finished")
    with pytest.raises(KeyError):
        catalog.set_step("nope", "merge", "done")
    with pytest.raises(KeyError):
        catalog.stack_status("nope")


@pytest.mark.parametrize(
    "steps, expected",
    [
        ({}, "pending"),
        ({"ingest": "done", "register": "done"}, "pending"),  # not published yet
        ({"ingest": "done", "publish": "done"}, "done"),
        ({"merge": "stale", "publish": "done"}, "stale"),
        ({"merge": "failed", "register": "running"}, "failed"),
        ({"register": "running", "merge": "stale"}, "running"),
    ],
)
def test_overall_stack_status_is_the_worst_step(steps, expected):
    assert stack_overall_status(steps) == expected


def test_sols_count_stacks_by_status(catalog):
    for name in ("a", "b", "c", "d"):
        _stack(catalog, name, sol=5)
    _finish(catalog, "a")
    _finish(catalog, "b")
    catalog.set_step("c", "merge", "failed", error="boom")
    _stack(catalog, "e", sol=6)
    _finish(catalog, "e")
    catalog.record_sol("sim", 7)  # processed, but held no MI stack
    _stack(catalog, "f", rover="opportunity", sol=5)

    sols = catalog.sols("sim")

    assert sols == [
        SolSummary(
            rover="sim", sol=5, n_stacks=4, n_done=2, n_failed=1, n_stale=0, n_pending=1,
            n_running=0, status="failed",
        ),
        SolSummary(
            rover="sim", sol=6, n_stacks=1, n_done=1, n_failed=0, n_stale=0, n_pending=0,
            n_running=0, status="done",
        ),
        SolSummary(
            rover="sim", sol=7, n_stacks=0, n_done=0, n_failed=0, n_stale=0, n_pending=0,
            n_running=0, status="done",
        ),
    ]  # fmt: skip
    assert catalog.rovers() == ["opportunity", "sim"]
    assert catalog.sol("sim", 6).n_done == 1 and catalog.sol("sim", 99) is None
    assert [s.stack_id for s in catalog.stacks("sim", 5)] == ["a", "b", "c", "d"]
    assert catalog.stacks("sim", 99) == []


def test_mark_stale_hits_only_older_algorithm_versions(catalog):
    for name in ("old", "new", "failed"):
        _stack(catalog, name)
    _finish(catalog, "old", version="1")
    _finish(catalog, "new", version="2")
    catalog.set_step("failed", "merge", "failed", error="x", algorithm_version="1")

    assert catalog.mark_stale("merge", "2") == 1

    assert catalog.stack_status("old")["steps"]["merge"]["status"] == "stale"
    assert catalog.stack_status("old")["status"] == "stale"
    assert catalog.stack_status("new")["status"] == "done"
    assert catalog.stack_status("failed")["status"] == "failed"  # failures stay failures
    assert catalog.mark_stale("merge", "2") == 0


def test_sols_needing_work_skips_done_sols_unless_forced(catalog):
    _stack(catalog, "done", sol=10)
    _finish(catalog, "done", version="2")
    _stack(catalog, "failed", sol=11)
    catalog.set_step("failed", "register", "failed", error="x")
    _stack(catalog, "stale", sol=12)
    _finish(catalog, "stale", version="1")
    catalog.mark_stale("register", "2")
    _stack(catalog, "other-rover", rover="spirit", sol=13)
    _finish(catalog, "other-rover", version="2")

    # 13 is done for spirit, not for sim: missing there. 14 was never seen.
    assert catalog.sols_needing_work("sim", range(10, 15)) == [11, 12, 13, 14]
    assert catalog.sols_needing_work("spirit", range(10, 15)) == [10, 11, 12, 14]
    assert catalog.sols_needing_work("sim", range(10, 15), force=True) == [10, 11, 12, 13, 14]


def test_products_are_recorded_by_path_with_provenance(catalog):
    _stack(catalog, "s1")
    prov = Provenance(algorithm_version="3", parameters={"levels": 4})
    catalog.record_product("sim/sol0001/s1/merge/merged.tif", "a" * 64, "merged", stack_id="s1",
                           step="merge", provenance=prov)  # fmt: skip
    catalog.record_product(
        "sim/sol0001/s1/merge/depth_index.tif", "b" * 64, "depth_index", stack_id="s1"
    )
    catalog.record_product("sim/sol0001/s1/merge/merged.tif", "c" * 64, "merged", stack_id="s1")

    products = catalog.products("s1")

    assert [(p.path.rsplit("/", 1)[1], p.sha256[0]) for p in products] == [
        ("depth_index.tif", "b"),
        ("merged.tif", "c"),
    ]
    assert catalog.count_products() == 2
    assert catalog.products("unknown") == []
    with pytest.raises(BadInputError):
        catalog.record_product("/abs/x.tif", "a" * 64, "merged")
    with pytest.raises(BadInputError):
        catalog.record_product("sim/../../x.tif", "a" * 64, "merged")


def _hammer(store: str, worker: int, n: int) -> None:
    # Runs in a separate process: its own engine, writing at the same time as the other.
    # A failure is written next to the store, so that the test can say what it was.
    try:
        _hammer_writes(store, worker, n)
    except BaseException:
        import traceback

        Path(store, f"worker{worker}.error").write_text(traceback.format_exc())
        raise


def _hammer_writes(store: str, worker: int, n: int) -> None:
    cat = Catalog(store)
    for i in range(n):
        stack_id = f"w{worker}-{i}"
        cat.upsert_stack(stack_id, rover="sim", sol=i % 3, n_images=1, members=["x"])
        for step in ("ingest", "register", "merge", "publish"):
            cat.set_step(stack_id, step, "running")
            cat.set_step(stack_id, step, "done", algorithm_version="1")
        cat.record_product(f"sim/sol{i % 3:04d}/{stack_id}/merge/merged.tif", "d" * 64, "merged",
                           stack_id=stack_id)  # fmt: skip
        cat.sols("sim")  # reads interleaved with the other process's writes
    cat.close()


@pytest.mark.slow
def test_two_processes_can_write_at_once(tmp_path):
    n = 25
    ctx = multiprocessing.get_context("spawn")
    workers = [ctx.Process(target=_hammer, args=(str(tmp_path), w, n)) for w in range(2)]
    for p in workers:
        p.start()
    for p in workers:
        p.join(timeout=120)
    errors = {p.name: p.read_text() for p in tmp_path.glob("worker*.error")}
    assert [p.exitcode for p in workers] == [0, 0], errors

    cat = Catalog(tmp_path)
    assert sum(s.n_stacks for s in cat.sols("sim")) == 2 * n
    assert all(s.status == "done" for s in cat.sols("sim"))
    assert cat.count_products() == 2 * n
    cat.close()

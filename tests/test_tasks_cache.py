"""Cache keys are made of content, parameters and versions; a cache hit needs intact products."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from sqlalchemy.exc import OperationalError

import mitk_ops.merge
from mitk_ops.errors import BadInputError, RegistrationError
from schemas.pipeline import SourceFile, StackJob, StoreSettings
from schemas.provenance import ProductRef, Provenance
from store.atomic import ProductConflictError
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import store_product
from tasks.cache import algorithm_version, fingerprint, outputs_intact, step_digest, step_key
from tasks.common import is_transient

SHA_A = "a" * 64
SHA_B = "b" * 64


def job(path: str = "/inbox/one/X.IMG", sha: str = SHA_A, source: str = "/inbox/one") -> StackJob:
    members = [SourceFile(name="X.IMG", path=path, sha256=sha),
               SourceFile(name="Y.IMG", path=path.replace("X", "Y"), sha256=SHA_B)]
    return StackJob(stack_id="s1", rover="sim", sol=3, members=members,
                    axis_distance_mm=[0.0, 3.0], source=source)


def test_key_depends_on_content_not_on_where_files_are():
    here = step_key("ingest", {"job": job()})
    moved = step_key("ingest", {"job": job("/elsewhere/X.IMG", source="/elsewhere")})
    changed = step_key("ingest", {"job": job(sha="c" * 64)})
    assert here == moved
    assert here != changed
    assert here.startswith("mitk-ingest-") and len(here) == len("mitk-ingest-") + 64


def test_key_ignores_the_store_it_writes_to():
    a = step_digest("ingest", {"job": job(), "store": StoreSettings(root="/store/a")})
    b = step_digest("ingest", {"job": job(), "store": StoreSettings(root="/mnt/b")})
    assert a == b


def test_key_changes_with_parameters_and_step():
    base = step_digest("publish", {"job": job(), "stretch_from": "merged"})
    assert base != step_digest("publish", {"job": job(), "stretch_from": "all"})
    assert base != step_digest("merge", {"job": job(), "stretch_from": "merged"})


def test_algorithm_version_is_read_at_call_time(monkeypatch):
    merge_before = step_digest("merge", {"job": job()})
    register_before = step_digest("register", {"job": job()})
    monkeypatch.setattr(mitk_ops.merge, "ALGORITHM_VERSION", "merge-99")
    assert algorithm_version("merge") == "merge-99"
    assert step_digest("merge", {"job": job()}) != merge_before
    assert step_digest("register", {"job": job()}) == register_before


def test_descriptor_fingerprint_ignores_provenance_and_timing():
    from schemas.pipeline import MergeProducts

    ref = ProductRef(path="sim/sol0003/s1/merge/merged.tif", sha256=SHA_A, kind="merged")
    index = ProductRef(path="sim/sol0003/s1/merge/depth_index.tif", sha256=SHA_B,
                       kind="depth_index")

    def made(elapsed: float, merged_sha: str = SHA_A) -> MergeProducts:
        return MergeProducts(
            stack_id="s1", rover="sim", sol=3, step="merge", cache_key="k",
            provenance=Provenance(algorithm_version="merge-1"), elapsed_s=elapsed,
            merged=ref.model_copy(update={"sha256": merged_sha}), depth_index=index,
            sharpness_gain=1.2,
        )

    assert made(1.0).fingerprint() == made(7.5).fingerprint()
    assert made(1.0).fingerprint() != made(1.0, "c" * 64).fingerprint()
    assert fingerprint(made(1.0)) == made(1.0).fingerprint()
    assert [p.path for p in made(1.0).products()] == [ref.path, index.path]


@pytest.fixture()
def done_step(tmp_path):
    """A stack whose merge step is done under digest D with two products on disk."""
    store = StoreSettings(root=str(tmp_path))
    catalog = Catalog(tmp_path)
    paths = StackPaths(tmp_path, "sim", 3, "s1")
    catalog.upsert_stack("s1", rover="sim", sol=3, n_images=2, members=["X.IMG", "Y.IMG"])
    prov = Provenance(algorithm_version="merge-1")
    for name in ("merged.tif", "depth_index.tif"):
        store_product(paths, f"merge/{name}", np.full((4, 4), 7, np.uint16), kind=name,
                      provenance=prov, step="merge", catalog=catalog)
    digest = "d" * 64
    catalog.set_step("s1", "merge", "done", algorithm_version="merge-1", input_hash=digest)
    yield catalog, store, paths, digest
    catalog.close()


def test_outputs_intact_when_done_under_the_same_digest(done_step):
    catalog, store, _paths, digest = done_step
    assert outputs_intact(catalog, store, "s1", "merge", digest)


def test_outputs_not_intact_for_another_digest_or_status(done_step):
    catalog, store, _paths, digest = done_step
    assert not outputs_intact(catalog, store, "s1", "merge", "e" * 64)
    assert not outputs_intact(catalog, store, "s1", "register", digest)  # never done
    assert not outputs_intact(catalog, store, "unknown", "merge", digest)
    catalog.mark_stale("merge", "merge-2")
    assert not outputs_intact(catalog, store, "s1", "merge", digest)


def test_outputs_not_intact_when_a_product_is_missing(done_step):
    catalog, store, paths, digest = done_step
    (paths.merge / "depth_index.tif").unlink()
    assert not outputs_intact(catalog, store, "s1", "merge", digest)


def test_outputs_not_intact_when_a_product_changed(done_step):
    catalog, store, paths, digest = done_step
    path = paths.merge / "merged.tif"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    assert not outputs_intact(catalog, store, "s1", "merge", digest)


@pytest.mark.parametrize(
    ("exc", "transient"),
    [
        (OSError(5, "Input/output error"), True),
        (TimeoutError("NFS timeout"), True),
        (sqlite3.OperationalError("database is locked"), True),
        (OperationalError("UPDATE", {}, sqlite3.OperationalError("database is locked")), True),
        (FileNotFoundError(2, "No such file"), False),
        (PermissionError(13, "Permission denied"), False),
        (BadInputError("flat image", "x.IMG"), False),
        (RegistrationError("no overlap"), False),
        (ProductConflictError("different content"), False),
        (ValueError("a bug"), False),
    ],
)
def test_only_transient_errors_are_retried(exc, transient):
    assert is_transient(exc) is transient

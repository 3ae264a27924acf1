"""Ingest: read an inbox and sort it into stacks; copy a stack's inputs into the store.

`scan_inbox` reads every label (and hashes every file) of a downlink folder with
`mitk_ops.stacks.scan_downlink` and turns the focus stacks and stereo pairs into `StackJob`
records; everything
else is reported: quarantined files with the reason, and stacks the 2-D pipeline does not
process (singles, mosaics, plain images without rover and sol; stereo pairs when the 3-D
branch is off).

`ingest_stack` copies the members into ``raw/`` (so the store can reprocess a stack without
the inbox), writes ``stack.json`` (the job) and records the stack in the catalog.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import task

from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from schemas.pipeline import (
    Downlink,
    IngestedStack,
    RawProduct,
    SkippedStack,
    SourceFile,
    StackJob,
    StoreSettings,
)
from schemas.products import ProductRecord, StackRecord
from schemas.provenance import InputRef, Provenance
from store.atomic import encode_json, sha256_bytes
from store.layout import StackPaths, held_dir, held_images
from store.manifest import store_product
from tasks.cache import step_digest
from tasks.common import (
    STEP_RETRY_DELAYS_S,
    Timer,
    open_catalog,
    retry_if_transient,
    stack_paths,
    step_status,
    step_task,
    task_logger,
)

__all__ = [
    "INGEST_VERSION",
    "STACK_RECORD",
    "jobs_from_stacks",
    "scan_inbox",
    "ingest_stack",
    "job_from_store",
]

#: Bump when what ingest writes changes for the same inputs.
INGEST_VERSION = "ingest-1"
#: The job as ingested, at the stack folder's top (read back by reprocess and backfill).
STACK_RECORD = "stack.json"
#: Steps after ingest, whose products depend on the raw inputs.
_LATER_STEPS = ("shadow", "register", "parallax", "merge", "publish", "stereo", "mesh")


def _member_names(paths: list[str]) -> list[str]:
    names = [Path(p).name for p in paths]
    if len(set(names)) == len(names):
        return names
    # Plain images of one stack may share a name across folders: keep them apart by index.
    return [f"{k:02d}_{name}" for k, name in enumerate(names)]


def source_file(name: str, path: str | Path, record: ProductRecord | None = None) -> SourceFile:
    """A member's `SourceFile`: from its parsed product `record` (its hash, and its detached
    label's) when there is one, else hashed from `path` (a plain image or a mesh)."""
    if record is None:
        return SourceFile(name=name, path=str(Path(path).resolve()), sha256=sha256_file(path))
    detached = record.label_path != record.path
    return SourceFile(
        name=name,
        path=str(Path(record.path).resolve()),
        sha256=record.sha256,
        label_path=str(Path(record.label_path).resolve()) if detached else None,
        label_sha256=record.label_sha256 if detached else None,
        product_id=record.product_id,
        sclk=record.sclk,
    )


def _source_files(stack: StackRecord) -> list[SourceFile]:
    names = _member_names(stack.members)
    return [
        source_file(name, member, stack.records[k] if k < len(stack.records) else None)
        for k, (name, member) in enumerate(zip(names, stack.members, strict=True))
    ]


def jobs_from_stacks(
    stacks: list[StackRecord], source: str, three_d: bool = True
) -> tuple[list[StackJob], list[SkippedStack]]:
    """Split sorted stacks into the ones to process and the ones to report.

    Parameters
    ----------
    stacks : list of StackRecord
        From `mitk_ops.stacks.scan_downlink`.
    source : str
        Where they came from (the inbox folder), recorded in each job.
    three_d : bool
        Stereo pairs become jobs too (the 3-D branch); False reports them as skipped.

    Returns
    -------
    jobs : list of StackJob
        Focus stacks of two or more images and (with `three_d`) stereo pairs, with a rover
        and sol.
    skipped : list of SkippedStack
        The others, each with the reason.
    """
    jobs: list[StackJob] = []
    skipped: list[SkippedStack] = []
    for stack in stacks:
        reason = None
        if stack.kind == "stereo" and not three_d:
            reason = "stereo pairs are not processed: the 3-D branch is off (--no-3d)"
        elif stack.kind == "mosaic" and stack.pairs and not three_d:
            reason = ("mosaics of stereo pairs are not registered: the 3-D branch is off "
                      "(--no-3d)")
        elif stack.kind == "single" and stack.rover is not None and stack.sol is not None:
            reason = ("one image of its sequence so far: held in the store, it joins its "
                      "stack when the other images arrive")
        elif stack.kind not in ("focus", "stereo"):
            reason = f"{stack.kind} stacks are not processed by the pipeline"
        elif len(stack.members) < 2:
            reason = "a focus stack needs at least 2 images"
        elif stack.rover is None or stack.sol is None:
            reason = (
                "no rover and sol (plain images): list them in a stacks.json with rover and "
                "sol, or use `mitk merge`"
            )
        if reason is not None:
            skipped.append(SkippedStack(stack_id=stack.stack_id, kind=stack.kind,
                                        rover=stack.rover, sol=stack.sol,
                                        members=list(stack.members), reason=reason))
            continue
        jobs.append(
            StackJob(
                stack_id=stack.stack_id,
                rover=stack.rover,
                sol=stack.sol,
                kind=stack.kind,
                camera=stack.camera,
                sequence_id=stack.sequence_id,
                reference=stack.reference,
                members=_source_files(stack),
                axis_distance_mm=stack.axis_distance_mm,
                source=source,
            )
        )
    return jobs, skipped


def stored_stacks(store: StoreSettings, sols: list[tuple[str, int]]) -> list[StackRecord]:
    """The stacks the store holds for `sols`, with their members' records read from ``raw/``.

    What late images are sorted against (`mitk_ops.stacks.join_stored_stacks`).
    """
    from mitk_ops.pds import read_product

    catalog = open_catalog(store)
    out: list[StackRecord] = []
    for rover, sol in sols:
        for summary in catalog.stacks(rover, sol):
            try:
                job, paths = stored_job(store, rover, sol, summary.stack_id)
            except BadInputError:
                continue  # never ingested: nothing to join
            raw = [paths.raw / m.name for m in job.members]
            if not all(p.is_file() for p in raw):
                continue  # an interrupted ingest: its stack is redone from its inbox
            # read_product hashes each file: the records carry what the store holds now
            records = [read_product(p, labels_only=True)[1] for p in raw]
            out.append(StackRecord(
                stack_id=job.stack_id, rover=rover, sol=sol, kind=job.kind,
                camera=job.camera, sequence_id=job.sequence_id,
                members=[str(p) for p in raw], records=records,
                reference=job.reference, axis_distance_mm=job.axis_distance_mm,
            ))
    return out


def held_products(store: StoreSettings, sols: list[tuple[str, int]]) -> list[Any]:
    """Records of the products held for `sols` (`hold_single`): lone images of a sequence."""
    from mitk_ops.pds import read_product

    return [read_product(p, labels_only=True)[1]
            for rover, sol in sols for p in held_images(store.root_path, rover, sol)]


@task(name="hold-single", persist_result=False, retries=len(STEP_RETRY_DELAYS_S),
      retry_delay_seconds=list(STEP_RETRY_DELAYS_S), retry_condition_fn=retry_if_transient)
def hold_single(stack: SkippedStack, store: StoreSettings) -> list[str]:
    """Keep the lone image of a sequence in ``<rover>/sol<NNNN>/_held/`` until its stack's
    other images arrive (then it joins them: `scan_inbox`). Returns the held paths."""
    from mitk_ops.files import atomic_write_bytes
    from mitk_ops.pds import find_label

    folder = held_dir(store.root_path, stack.rover, stack.sol)
    written = []
    for member in stack.members:
        label, data, _attached = find_label(member)
        for f in {label, data or label}:
            target = folder / f.name
            if not target.exists():
                atomic_write_bytes(target, f.read_bytes())
            written.append(str(target))
    return written


def _terrain_sols(folder: Path) -> set[tuple[str, int]]:
    """(rover, sol) of the readable terrain JSONs of a downlink (`mitk_ops.terrain`)."""
    from mitk_ops.terrain import read_terrain_descriptor, terrain_files

    sols = set()
    for path in terrain_files(folder)[0]:
        try:
            terrain = read_terrain_descriptor(path)
        except BadInputError:
            continue  # quarantined with its reason by tasks.drape.terrain_jobs
        sols.add((terrain.rover, terrain.sol))
    return sols


@task(name="scan-inbox", persist_result=False, retries=len(STEP_RETRY_DELAYS_S),
      retry_delay_seconds=list(STEP_RETRY_DELAYS_S), retry_condition_fn=retry_if_transient)
def scan_inbox(inbox: str, three_d: bool = True, store: StoreSettings | None = None) -> Downlink:
    """Read and sort a downlink folder (labels and hashes of every file).

    Not cached: it is what notices new or changed files. With `three_d` stereo pairs are
    jobs too (`jobs_from_stacks`). With `store`, the new products are sorted together with
    the stacks (and held lone images) the store already has for the same sols
    (`mitk_ops.stacks.join_stored_stacks`): a late image joins its stack, which keeps its id
    and is processed again with all its members; a file already stored changes nothing; one
    with a stored PRODUCT_ID but other content is quarantined.

    Raises
    ------
    BadInputError
        If `inbox` is not a folder.
    """
    from mitk_ops.stacks import join_stored_stacks, scan_downlink

    folder = Path(inbox).resolve()
    stacks, quarantine = scan_downlink(folder)
    notes: list[str] = []
    grown: dict[str, int] = {}
    sols = sorted({(s.rover, s.sol) for s in stacks if s.rover is not None and s.sol is not None}
                  | (_terrain_sols(folder) if three_d else set()))
    stored: list[StackRecord] = []
    held: list[Any] = []
    if store is not None:  # joining regroups within a sol: the sols stay the same
        stored, held = stored_stacks(store, sols), held_products(store, sols)
        joined = join_stored_stacks(stacks, stored, held)
        stacks, grown = joined.stacks, joined.grown
        quarantine = sorted(quarantine + joined.quarantine, key=lambda q: q.path)
    mosaics, terrains = [], []
    if three_d:  # the 3-D branch's mosaics of stereo pairs and terrains (tasks.mosaic, .drape)
        from tasks.drape import terrain_jobs
        from tasks.mosaic import mosaic_jobs

        mosaics = mosaic_jobs(stacks, store)
        stacks = [s for s in stacks if not (s.kind == "mosaic" and s.pairs)]
        records = [r for s in stacks + stored for r in s.records] + list(held)
        terrains, rejected = terrain_jobs(folder, records)
        quarantine = sorted(quarantine + rejected, key=lambda q: q.path)
    jobs, skipped = jobs_from_stacks(stacks, str(folder), three_d)
    for job in jobs:
        if job.stack_id in grown:
            notes.append(f"{job.stack_id}: {len(job.members) - grown[job.stack_id]} late "
                         f"image(s) joined the {grown[job.stack_id]} stored: now "
                         f"{len(job.members)} images, reprocessed")
    logger = task_logger()
    for entry in quarantine:
        logger.warning("quarantined %s: %s", entry.path, entry.reason)
    logger.info(
        "%s: %d stack(s) to process (%d stereo), %d other stack(s), %d file(s) quarantined",
        folder, len(jobs), sum(j.kind == "stereo" for j in jobs), len(skipped),
        len(quarantine),
    )
    for note in notes:
        logger.info("%s", note)
    return Downlink(inbox=str(folder), jobs=jobs, mosaics=mosaics, terrains=terrains,
                    skipped=skipped, quarantine=quarantine, sols=sols, notes=notes, grown=grown)


@step_task("ingest", run_name="ingest-{job.stack_id}")
def ingest_stack(job: StackJob, store: StoreSettings) -> IngestedStack:
    """Copy a stack's inputs into ``raw/``, write ``stack.json``, record it in the catalog.

    Parameters
    ----------
    job : StackJob
    store : StoreSettings

    Returns
    -------
    IngestedStack

    Raises
    ------
    BadInputError
        If a member's content changed since the inbox was scanned.
    """
    from mitk_ops.simulate import MICamera

    digest = step_digest("ingest", {"job": job})
    catalog = open_catalog(store)
    paths = stack_paths(store, job.rover, job.sol, job.stack_id)
    _supersede_if_grown(paths, job)
    catalog.upsert_stack(
        job.stack_id, rover=job.rover, sol=job.sol, n_images=len(job.members),
        members=[m.name for m in job.members], reference_index=job.reference, kind=job.kind,
    )
    raw: list[RawProduct] = []
    changed = False
    with step_status(catalog, job.stack_id, "ingest", digest), Timer() as timer:
        for k, member in enumerate(job.members):
            data = _read_checked(member.path, member.sha256)
            provenance = Provenance(
                inputs=[InputRef(path=member.path, sha256=member.sha256)],
                parameters={"stack_id": job.stack_id, "member": k},
                algorithm_version=INGEST_VERSION,
            )
            ref, result = store_product(paths, f"raw/{member.name}", data, kind="raw",
                                        provenance=provenance, step="ingest", catalog=catalog)
            changed |= result.status != "unchanged"
            label_ref = None
            if member.label_path is not None:
                label_name = Path(member.label_path).name
                label = _read_checked(member.label_path, member.label_sha256)
                label_prov = provenance.model_copy(update={
                    "inputs": [InputRef(path=member.label_path, sha256=sha256_bytes(label))]})
                label_ref, result = store_product(
                    paths, f"raw/{label_name}", label, kind="raw_label",
                    provenance=label_prov, step="ingest", catalog=catalog)
                changed |= result.status != "unchanged"
            raw.append(RawProduct(index=k, source=member, data=ref, label=label_ref))
        record_prov = Provenance(
            inputs=[InputRef(path=r.data.path, sha256=r.data.sha256) for r in raw],
            parameters={"stack_id": job.stack_id}, algorithm_version=INGEST_VERSION,
        )
        record_ref, _ = store_product(paths, STACK_RECORD, encode_json(job), kind="stack_record",
                                      provenance=record_prov, step="ingest", catalog=catalog)
    if changed:
        # New inputs: whatever later steps made from the old ones is out of date until redone.
        for step in _LATER_STEPS:
            if step in (catalog.stack(job.stack_id).steps or {}):
                catalog.set_step(job.stack_id, step, "pending")
    axis = job.axis_distance_mm
    return IngestedStack(
        stack_id=job.stack_id, rover=job.rover, sol=job.sol, step="ingest",
        cache_key=f"mitk-ingest-{digest}", provenance=record_prov, elapsed_s=timer.elapsed,
        kind=job.kind, reference_index=job.reference, raw=raw, stack_record=record_ref,
        axis_distance_mm=axis,
        # Only differences of camera distance enter depth from focus (mitk_ops.merge):
        # minus the displacement toward the target is the distance up to a constant.
        camera_distances_mm=[-a for a in axis] if axis is not None else None,
        focus_distance_mm=MICamera().focus_distance_mm if axis is not None else None,
    )


def _supersede_if_grown(paths: StackPaths, job: StackJob) -> None:
    """Keep the products of the stack's earlier members as a superseded version
    (`store.versions`) when the job's members are not the ones they were made from."""
    from store.versions import supersede_current_version

    record = paths.dir / STACK_RECORD
    if not record.is_file():
        return
    previous = StackJob.model_validate_json(record.read_bytes())
    before = [m.fingerprint() for m in previous.members]
    if before == [m.fingerprint() for m in job.members]:
        return
    added = len({m.sha256 for m in job.members} - {m.sha256 for m in previous.members})
    supersede_current_version(
        paths, members=[m.name for m in previous.members],
        new_members=[m.name for m in job.members],
        reason=f"{added} late image(s) joined" if added else "its members changed",
    )


def _read_checked(path: str, sha256: str | None) -> bytes:
    data = Path(path).read_bytes()
    if sha256 is not None and sha256_bytes(data) != sha256:
        raise BadInputError("changed since the downlink was scanned (sha256 differs)", path)
    return data


def stored_job(
    store: StoreSettings, rover: str, sol: int, stack_id: str
) -> tuple[StackJob, StackPaths]:
    """The job a stack was ingested with (its ``stack.json``, member paths as ingested) and
    the stack's `StackPaths`.

    Raises
    ------
    BadInputError
        If the stack has no ``stack.json``.
    """
    paths = stack_paths(store, rover, sol, stack_id)
    record = paths.dir / STACK_RECORD
    if not record.is_file():
        raise BadInputError("no stack.json: the stack was never ingested here", paths.dir)
    return StackJob.model_validate_json(record.read_bytes()), paths


def job_from_store(store: StoreSettings, rover: str, sol: int, stack_id: str) -> StackJob:
    """Rebuild a stack's job from the store: its ``stack.json`` and the ``raw/`` copies.

    Member paths point at the raw copies and their hashes are recomputed, so the job
    describes what the store holds now (a raw copy changed by hand is noticed).

    Raises
    ------
    BadInputError
        If the stack has no ``stack.json`` or a raw copy is missing.
    """
    job, paths = stored_job(store, rover, sol, stack_id)
    members = []
    for member in job.members:
        data = paths.raw / member.name
        if not data.is_file():
            raise BadInputError("raw copy missing: re-run the downlink from its inbox", data)
        label = paths.raw / Path(member.label_path).name if member.label_path else None
        members.append(member.model_copy(update={
            "path": str(data),
            "sha256": sha256_file(data),
            "label_path": str(label) if label else None,
            "label_sha256": sha256_file(label) if label else None,
        }))
    return job.model_copy(update={"members": members, "source": "store"})

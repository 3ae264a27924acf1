"""Mosaic step: the meshes of a mosaic's stereo pairs registered into one (`mitk_ops.mosaic`).

The sorter (`mitk_ops.stacks`) names a mosaic of stereo pairs in a ``mosaic`` stack; its pairs
go through the stereo and mesh steps as stacks of their own (cached as always), then
`run_mosaic` registers their meshes from the arm poses (their texture images refine the
overlaps photometrically): ``mosaic/poses.json`` (per mesh its
4x4 transform to the frame of the first pair's mesh, confidence, predicted error, flags; the
`mitk mesh-register` document with each mesh's pair ``stack_id``) and ``mosaic/mosaic.glb``
(every mesh placed, one node per pair) in the mosaic's stack folder. A mesh whose pose is not
trusted is flagged there, in the run report (a note per mesh and the stack's flagged images)
and in the browser; a pair whose reconstruction was not reliable is flagged too.

The step's cache key holds the pairs' mesh hashes: a later downlink that brings another pair
of the mosaic (`mosaic_jobs` keeps the stored mosaic's id) reruns this step only, the other
pairs' steps are cache hits.
"""

from __future__ import annotations

import json

import numpy as np
from prefect import task

from mitk_ops.errors import BadInputError
from schemas.pipeline import (
    MeshPose,
    MosaicJob,
    MosaicMember,
    MosaicProducts,
    StackOutcome,
    StoreSettings,
)
from schemas.products import StackRecord
from schemas.provenance import ProductRef
from store.atomic import encode_json
from store.manifest import store_product
from tasks.cache import step_digest
from tasks.common import (
    Timer,
    limit_threads,
    open_catalog,
    provenance_for,
    stack_paths,
    step_status,
    step_task,
    task_logger,
)
from tasks.stack import run_locked

__all__ = ["mosaic_jobs", "mosaic_members", "register_mosaic", "run_mosaic"]

#: Flag of a mesh whose stereo pair was not reliably reconstructed.
UNRELIABLE_STEREO = "its stereo pair's reconstruction is not reliable"


def mosaic_jobs(stacks: list[StackRecord], store: StoreSettings | None) -> list[MosaicJob]:
    """The mosaics of stereo pairs among sorted `stacks`, each under its stored id if it has
    one: a stored mosaic of the same rover and sol sharing a pair with it.

    Returns
    -------
    list of MosaicJob
    """
    jobs = []
    catalog = open_catalog(store) if store is not None else None
    for stack in stacks:
        if stack.kind != "mosaic" or not stack.pairs or stack.rover is None or stack.sol is None:
            continue
        stack_id = stack.stack_id
        if catalog is not None:
            stored = [s for s in catalog.stacks(stack.rover, stack.sol)
                      if s.kind == "mosaic" and set(s.members) & set(stack.pairs)]
            if stored:
                stack_id = min(s.stack_id for s in stored)
        jobs.append(MosaicJob(stack_id=stack_id, rover=stack.rover, sol=stack.sol,
                              members=list(stack.pairs)))
    return jobs


def _ref(product) -> ProductRef:
    return ProductRef(path=product.path, sha256=product.sha256, kind=product.kind)


def mosaic_members(job: MosaicJob, store: StoreSettings) -> tuple[list[MosaicMember],
                                                                  dict[str, str]]:
    """The pairs of `job` whose mesh step is done, and why the others are left out.

    Returns
    -------
    members : list of MosaicMember
        In the job's order.
    missing : dict of str to str
        Pair stack id -> reason.
    """
    catalog = open_catalog(store)
    members, missing = [], {}
    for pair in job.members:
        summary = catalog.stack(pair)
        step = summary.steps.get("mesh") if summary is not None else None
        if step is None or step.status != "done":
            missing[pair] = ("not reconstructed yet" if summary is None else
                             f"its mesh step is {step.status if step else 'not run'}")
            continue
        products = {p.path.split("/", 3)[-1]: p for p in catalog.products(pair)}
        glb, record = products.get("stereo/mesh.glb"), products.get("stereo/stereo.json")
        if glb is None or record is None:
            missing[pair] = "its mesh.glb or stereo.json is not in the catalog"
            continue
        reliable = bool(json.loads((store.root_path / record.path).read_text())
                        .get("reliable", False))
        members.append(MosaicMember(stack_id=pair, mesh=_ref(glb), stereo_record=_ref(record),
                                    stereo_reliable=reliable))
    return members, missing


@step_task("mosaic", run_name="mosaic-{job.stack_id}")
def register_mosaic(job: MosaicJob, members: list[MosaicMember], store: StoreSettings,
                    missing: dict[str, str] | None = None) -> MosaicProducts:
    """Register the members' meshes into the first one's frame; write poses.json, mosaic.glb.

    Raises
    ------
    BadInputError
        Fewer than two members have a mesh (the step fails with the reasons).
    """
    from mitk_ops import mosaic as mo
    from mitk_ops.mesh import mesh_photometry, read_mesh_file

    limit_threads()
    missing = dict(missing or {})
    digest = step_digest("mosaic", {"job": job, "members": members, "missing": missing})
    catalog = open_catalog(store)
    paths = stack_paths(store, job.rover, job.sol, job.stack_id)
    with step_status(catalog, job.stack_id, "mosaic", digest), Timer() as timer:
        if len(members) < 2:
            left_out = "; ".join(f"{k}: {v}" for k, v in missing.items()) or "none"
            raise BadInputError(f"mosaic {job.stack_id}: {len(members)} of its "
                                f"{len(job.members)} pairs have a mesh, 2 are needed (left "
                                f"out: {left_out})")
        meshes = [read_mesh_file(store.root_path / m.mesh.path) for m in members]
        arrays = [(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
                  for m in meshes]
        # the meshes' texture images (each with its pair's own 8-bit stretch) refine the
        # overlaps; a mesh without one gives its vertex colours
        textures, colors = zip(*(mesh_photometry(m) for m in meshes), strict=True)
        result = mo.register_meshes(arrays, colors=colors, textures=textures, fixed=0)
        poses = []
        for member, pose in zip(members, result.poses, strict=True):
            flags = list(pose.flags) + ([] if member.stereo_reliable else [UNRELIABLE_STEREO])
            poses.append(MeshPose(stack_id=member.stack_id, transform=pose.transform.tolist(),
                                  confidence=float(pose.confidence),
                                  uncertainty_um=float(pose.uncertainty_m * 1e6),
                                  reliable=not flags, flags=flags, source=pose.source))
        parameters = {"fixed": members[0].stack_id,
                      "max_uncertainty_um": mo.DEFAULT_MAX_UNCERTAINTY_M * 1e6,
                      "missing": missing}
        provenance = provenance_for(
            "mosaic", [r for m in members for r in (m.mesh, m.stereo_record)], parameters)
        document = {
            "fixed": 0,
            "fixed_stack_id": members[0].stack_id,
            "algorithm_version": mo.ALGORITHM_VERSION,
            "meshes": [{"path": m.mesh.path, **p.model_dump()}
                       for m, p in zip(members, poses, strict=True)],
            "pairs": result.as_dict()["pairs"],
            "missing": missing,
        }
        glb = mo.mosaic_glb(meshes, [np.asarray(p.transform) for p in poses],
                            [m.stack_id for m in members])
        refs = {}
        for name, data, kind in (("poses.json", encode_json(document), "mosaic_poses"),
                                 ("mosaic.glb", glb, "mosaic_glb")):
            refs[name], _ = store_product(paths, f"mosaic/{name}", data, kind=kind,
                                          provenance=provenance, step="mosaic",
                                          catalog=catalog)
    logger = task_logger()
    for pose in poses:
        if not pose.reliable:
            logger.warning("mosaic %s: mesh of pair %s LOW CONFIDENCE (%s)", job.stack_id,
                           pose.stack_id, "; ".join(pose.flags))
    return MosaicProducts(
        stack_id=job.stack_id, rover=job.rover, sol=job.sol, step="mosaic",
        cache_key=f"mitk-mosaic-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        poses=refs["poses.json"], glb=refs["mosaic.glb"], fixed=members[0].stack_id,
        meshes=poses, missing=missing)


@task(name="process-mosaic", persist_result=False, retries=0,
      task_run_name="mosaic-{job.stack_id}")
def run_mosaic(job: MosaicJob, store: StoreSettings, force: bool = False) -> StackOutcome:
    """Record the mosaic in the catalog and run its mosaic step (after its pairs' meshes).

    The outcome's ``flagged_meshes`` are the meshes (by index in `job.members`) whose pose is
    not trusted, with their flags, and the pairs left out.
    """
    catalog = open_catalog(store)
    catalog.upsert_stack(job.stack_id, rover=job.rover, sol=job.sol,
                         n_images=len(job.members), members=job.members, kind="mosaic")

    def body(steps) -> None:
        members, missing = mosaic_members(job, store)
        products: MosaicProducts = steps.run("mosaic", register_mosaic, job=job,
                                             members=members, store=store, missing=missing)
        outcome = steps.outcome
        outcome.flagged_meshes = {
            job.members.index(p.stack_id): f"mesh of pair {p.stack_id}: " + "; ".join(p.flags)
            for p in products.flagged}
        outcome.flagged_meshes.update({
            job.members.index(k): f"pair {k} left out: {v}" for k, v in products.missing.items()})
        outcome.min_confidence = min(p.confidence for p in products.meshes)

    return run_locked(job, store, force, body)

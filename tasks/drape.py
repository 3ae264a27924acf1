"""Drape step: MI images onto a Pancam/Navcam terrain mesh of their site (`mitk_ops.drape`).

A terrain arrives in a downlink as a mesh file and a ``*.terrain.json`` naming its rover, sol
and frame (`mitk_ops.terrain`, docs/mosaic.md). `terrain_jobs` gives it the MI images whose
camera models are in that frame: this downlink's and the store's (stacks' ``raw/`` copies and
held lone images). `run_terrain` records it as a ``terrain`` stack and runs the drape step,
which copies the terrain (``terrain/``) and the images (``raw/``) into the terrain's stack
folder and writes ``drape/draped.glb`` (the terrain with its UV atlas) and ``drape/drape.json``
(per image: vertices textured, blended, occluded, ground resolution), with provenance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from prefect import task

from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from schemas.pipeline import (
    DrapeImage,
    DrapeProducts,
    StackOutcome,
    StoreSettings,
    TerrainJob,
)
from schemas.products import ProductRecord, QuarantineEntry
from schemas.provenance import InputRef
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
from tasks.ingest import source_file
from tasks.stack import run_locked

__all__ = ["terrain_jobs", "drape_terrain", "run_terrain"]


def terrain_jobs(
    folder: str | Path, records: list[ProductRecord]
) -> tuple[list[TerrainJob], list[QuarantineEntry]]:
    """The terrains of a downlink folder, each with the MI images of its frame.

    Parameters
    ----------
    folder : str or Path
        The inbox.
    records : list of ProductRecord
        Every MI product the images may come from (the downlink's and the store's).

    Returns
    -------
    jobs : list of TerrainJob
    quarantine : list of QuarantineEntry
        Terrain JSONs that cannot be used, with the reason.
    """
    from mitk_ops.terrain import frame_key, read_terrain_descriptor, terrain_files

    descriptors, _claimed = terrain_files(folder)
    jobs, quarantine = [], []
    for path in descriptors:
        try:
            terrain = read_terrain_descriptor(path)
        except BadInputError as exc:
            quarantine.append(QuarantineEntry(path=str(path), reason=exc.problem))
            continue
        seen: dict[str, ProductRecord] = {}
        for record in sorted(records, key=lambda r: (r.sclk, r.path)):
            model = record.camera_model
            if (record.camera_family == "MI" and record.rover == terrain.rover
                    and model is not None and record.sha256 not in seen
                    and frame_key(model.reference_frame, model.reference_index) == terrain.frame):
                seen[record.sha256] = record
        members = [source_file(f"{k:02d}_{Path(r.path).name}", r.path, r)
                   for k, r in enumerate(seen.values())]
        jobs.append(TerrainJob(stack_id=terrain.terrain_id, rover=terrain.rover,
                               sol=terrain.sol, descriptor=source_file(path.name, path),
                               mesh=source_file(Path(terrain.mesh).name, terrain.mesh),
                               frame=terrain.frame,
                               camera=terrain.camera, members=members, source=str(folder)))
    return jobs, quarantine


@step_task("drape", run_name="drape-{job.stack_id}")
def drape_terrain(job: TerrainJob, store: StoreSettings) -> DrapeProducts:
    """Drape the job's MI images on its terrain; store the inputs, draped.glb and drape.json.

    Raises
    ------
    BadInputError
        No MI image in the terrain's frame, an image without a camera model, or no vertex
        seen by any image (the terrain and the camera models are not in one frame).
    """
    from mitk_ops import drape as dr
    from mitk_ops.camera import from_record
    from mitk_ops.mesh import read_mesh_file
    from mitk_ops.pds import read_product

    limit_threads()
    digest = step_digest("drape", {"job": job})
    catalog = open_catalog(store)
    paths = stack_paths(store, job.rover, job.sol, job.stack_id)
    with step_status(catalog, job.stack_id, "drape", digest), Timer() as timer:
        if not job.members:
            raise BadInputError(f"no MI image in the terrain's frame {job.frame}",
                                job.descriptor.path)

        def put(relpath: str, data: bytes, kind: str, provenance=None):
            if provenance is None:  # a copy of an input: its provenance is the original
                provenance = provenance_for("drape", [InputRef(path=str(source), sha256=
                                                               sha256_file(source))],
                                            {"copy_of": str(source)})
            ref, _ = store_product(paths, relpath, data, kind=kind, provenance=provenance,
                                   step="drape", catalog=catalog)
            return ref

        source = Path(job.mesh.path)
        terrain = put(f"terrain/{source.name}", source.read_bytes(), "terrain_mesh")
        source = Path(job.descriptor.path)
        descriptor = put(f"terrain/{source.name}", source.read_bytes(), "terrain_record")
        images, cameras, raws = [], [], []
        for member in job.members:
            source = Path(member.path)
            raw = put(f"raw/{member.name}", source.read_bytes(), "raw")
            if member.label_path:
                source = Path(member.label_path)
                put(f"raw/{Path(member.name).stem}{source.suffix}", source.read_bytes(),
                    "raw_label")
            pixels, record = read_product(member.path)
            if record.camera_model is None:
                raise BadInputError("an MI image to drape has no camera model", member.path)
            images.append(np.asarray(pixels, np.float32))
            cameras.append(from_record(record.camera_model))
            raws.append(raw)
        mesh = read_mesh_file(store.root_path / terrain.path)
        vertices = np.asarray(mesh.vertices, np.float64)
        result = dr.drape(vertices, np.asarray(mesh.faces, np.int64), images, cameras)
        textured = int((result.best_view >= 0).sum())
        if textured == 0:
            raise BadInputError(f"no terrain vertex is seen by any of the {len(images)} MI "
                                f"images of frame {job.frame}", job.mesh.path)
        limits = dr.texture_limits(result)
        per_image = [DrapeImage(name=m.name, **{**entry, "ground_resolution_m":
                                                 entry["ground_resolution_m"] or {}})
                     for m, entry in zip(job.members, result.per_image(), strict=True)]
        parameters = {"blend_band": dr.BLEND_BAND, "border_px": dr.BORDER_PX,
                      "feather_px": dr.FEATHER_PX, "frame": job.frame,
                      "texture_stretch_dn": [round(limits[0], 3), round(limits[1], 3)]}
        provenance = provenance_for("drape", [terrain, descriptor, *raws], parameters)
        document = {
            "algorithm_version": dr.ALGORITHM_VERSION,
            "frame": job.frame,
            "terrain": {"path": terrain.path, "vertices": len(vertices),
                        "faces": int(len(mesh.faces)), "vertices_textured": textured,
                        "vertices_untextured": len(vertices) - textured},
            "images": [{"path": r.path, **im.model_dump()}
                       for r, im in zip(raws, per_image, strict=True)],
            "atlas": {"shape": list(result.atlas.shape), "charts": result.charts,
                      "texture_stretch_dn": [float(limits[0]), float(limits[1])]},
        }
        glb = put("drape/draped.glb", dr.export_glb(result, limits), "draped_glb", provenance)
        record = put("drape/drape.json", encode_json(document), "drape_record", provenance)
    unused = [im.name for im in per_image if im.vertices_textured == 0]
    if unused:
        task_logger().info("terrain %s: %d image(s) of its frame texture no vertex: %s",
                           job.stack_id, len(unused), ", ".join(unused))
    return DrapeProducts(
        stack_id=job.stack_id, rover=job.rover, sol=job.sol, step="drape",
        cache_key=f"mitk-drape-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        glb=glb, record=record, terrain=terrain, images=per_image, n_vertices=len(vertices),
        vertices_textured=textured)


@task(name="process-terrain", persist_result=False, retries=0,
      task_run_name="terrain-{job.stack_id}")
def run_terrain(job: TerrainJob, store: StoreSettings, force: bool = False) -> StackOutcome:
    """Record the terrain in the catalog (kind ``terrain``, its MI images as members) and run
    its drape step."""
    catalog = open_catalog(store)
    names = [m.name for m in job.members] or [Path(job.mesh.path).name]
    catalog.upsert_stack(job.stack_id, rover=job.rover, sol=job.sol, n_images=len(names),
                         members=names, kind="terrain")

    def body(steps) -> None:
        products: DrapeProducts = steps.run("drape", drape_terrain, job=job, store=store)
        steps.outcome.flagged_images = {
            k: "textures no terrain vertex" for k, im in enumerate(products.images)
            if im.vertices_textured == 0}

    return run_locked(job, store, force, body)

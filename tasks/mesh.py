"""Mesh step: the textured mesh of a reconstructed stereo pair (`mitk_ops.mesh`).

Writes ``stereo/mesh.glb`` (textured with the left image), ``stereo/mesh.ply`` (vertex
colours) and ``stereo/mesh.obj`` + ``mesh.mtl`` + ``mesh.png``, in the camera models' frame,
metres. The texture is the left image with a linear stretch between its 0.5 and 99.5
percentiles (recorded in the provenance).
"""

from __future__ import annotations

from prefect import task

from schemas.pipeline import IngestedStack, MeshProducts, StereoProducts, StoreSettings
from store.manifest import write_product
from tasks.cache import cache_key_fn, step_digest
from tasks.common import (
    Timer,
    limit_threads,
    load_product,
    open_catalog,
    provenance_for,
    retry_if_transient,
    stack_paths,
    step_status,
)
from tasks.stereo import load_pair, pair_order

__all__ = ["mesh_stereo"]

_KINDS = {"mesh.glb": "mesh_glb", "mesh.ply": "mesh_ply", "mesh.obj": "mesh_obj",
          "mesh.mtl": "mesh_mtl", "mesh.png": "mesh_texture"}


@task(name="mesh", cache_key_fn=cache_key_fn("mesh"), persist_result=True,
      cache_result_in_memory=False, retries=2, retry_delay_seconds=[2, 10],
      retry_condition_fn=retry_if_transient, task_run_name="mesh-{stack.stack_id}")
def mesh_stereo(stack: IngestedStack, stereo: StereoProducts, store: StoreSettings
                ) -> MeshProducts:
    """Build, decimate, texture and export the mesh of a stereo pair's points (to
    `mitk_ops.mesh.DEFAULT_TARGET_TRIANGLES`; a change of it comes with a new
    `mitk_ops.mesh.ALGORITHM_VERSION`)."""
    from mitk_ops import mesh as meshing
    from mitk_ops.stereo import stretch_limits, stretch_to_uint8

    limit_threads()
    target = meshing.DEFAULT_TARGET_TRIANGLES
    digest = step_digest("mesh", {"stack": stack, "stereo": stereo})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    with step_status(catalog, stack.stack_id, "mesh", digest), Timer() as timer:
        images, models = load_pair(stack, store)
        left, _right = pair_order(models)
        xyz = load_product(store, stereo.xyz)
        limits = stretch_limits(images[left])
        mesh = meshing.mesh_from_xyz(xyz, stretch_to_uint8(images[left], limits), models[left],
                                     target_triangles=target)
        files = meshing.export_files(mesh)
        provenance = provenance_for(
            "mesh", [stereo.xyz, stack.raw[left].data],
            {"target_triangles": target, "texture": "left image",
             "texture_stretch_dn": [round(limits[0], 3), round(limits[1], 3)]})
        refs = {}
        for name, data in files.items():
            refs[name], _ = write_product(paths, f"stereo/{name}", data, kind=_KINDS[name],
                                          provenance=provenance, step="mesh", catalog=catalog)
    return MeshProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="mesh",
        cache_key=f"mitk-mesh-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        glb=refs["mesh.glb"], ply=refs["mesh.ply"], obj=refs["mesh.obj"], mtl=refs["mesh.mtl"],
        texture=refs["mesh.png"], n_triangles=len(mesh.faces),
    )

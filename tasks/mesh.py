"""Mesh step: the textured mesh of a reconstructed stereo pair (`mitk_ops.mesh`).

Writes ``stereo/mesh.glb`` (textured), ``stereo/mesh.ply`` (vertex colours) and
``stereo/mesh.obj`` + ``mesh.mtl`` + ``mesh.png``, in the camera models' frame, metres. The
texture is the left image, or, when the left image is also a member of a focus stack of the
store whose merge is done (`find_merged_textures`: the same file, by sha256), that stack's
merged image resampled onto the left image's grid through the member's registration and
parallax map (`mitk_ops.mesh.merged_on_image_grid`); a linear stretch between its 0.5 and
99.5 percentiles makes it 8-bit. The source and the stretch are in the provenance.
"""

from __future__ import annotations

import json

import numpy as np

from schemas.pipeline import (
    IngestedStack,
    MergedTexture,
    MeshProducts,
    StereoProducts,
    StoreSettings,
)
from schemas.provenance import ProductRef
from store.manifest import store_product
from tasks.cache import step_digest
from tasks.common import (
    Timer,
    limit_threads,
    load_map,
    load_product,
    open_catalog,
    provenance_for,
    stack_paths,
    step_status,
    step_task,
)
from tasks.derived import REGISTRATION_RECORD
from tasks.stereo import load_pair, pair_order

__all__ = ["mesh_stereo", "find_merged_textures"]

_KINDS = {"mesh.glb": "mesh_glb", "mesh.ply": "mesh_ply", "mesh.obj": "mesh_obj",
          "mesh.mtl": "mesh_mtl", "mesh.png": "mesh_texture"}


def find_merged_textures(stack: IngestedStack, store: StoreSettings) -> list[MergedTexture]:
    """The merges of the focus stacks of the store (same rover and sol) that hold one of the
    pair's images (by content), where the merge step is done.

    Returns
    -------
    list of MergedTexture
        At most one per pair member.
    """
    catalog = open_catalog(store)
    wanted = {raw.data.sha256: raw.index for raw in stack.raw}
    found: dict[int, MergedTexture] = {}
    for summary in catalog.stacks(stack.rover, stack.sol):
        merge_step = summary.steps.get("merge")
        if (summary.kind != "focus" or summary.stack_id == stack.stack_id
                or merge_step is None or merge_step.status != "done"):
            continue
        products = {p.path: p for p in catalog.products(summary.stack_id)}
        raws = [p for p in products.values() if p.kind == "raw" and p.sha256 in wanted]
        merged = next((p for p in products.values() if p.path.endswith("merge/merged.tif")), None)
        record = next((p for p in products.values() if p.path.endswith(REGISTRATION_RECORD)),
                      None)
        if not raws or merged is None or record is None:
            continue
        paths = [im["path"] for im in json.loads((store.root_path / record.path).read_text())
                 ["images"]]
        for raw in raws:
            if raw.path not in paths or wanted[raw.sha256] in found:
                continue
            index = paths.index(raw.path)
            cmap = next((p for p in products.values() if p.path.endswith(
                (f"parallax/map_{index}.tif", f"parallax/map_{index}.npy"))), None)
            found[wanted[raw.sha256]] = MergedTexture(
                member=wanted[raw.sha256], stack_id=summary.stack_id, index=index,
                merged=_ref(merged), registration=_ref(record),
                correspondence_map=None if cmap is None else _ref(cmap))
    return [found[k] for k in sorted(found)]


def _ref(product) -> ProductRef:
    return ProductRef(path=product.path, sha256=product.sha256, kind=product.kind)


def _texture(store: StoreSettings, image: np.ndarray, source: MergedTexture) -> np.ndarray:
    """The merged image of `source` on the grid of `image` (its member), DN."""
    from mitk_ops.mesh import merged_on_image_grid

    entry = json.loads((store.root_path / source.registration.path).read_text())["images"][
        source.index]
    cmap = None if source.correspondence_map is None else load_map(store,
                                                                   source.correspondence_map)
    return merged_on_image_grid(load_product(store, source.merged).astype(np.float32),
                                np.asarray(entry["homography_ref_to_img"], float), image,
                                correspondence_map=cmap, gain=float(entry["gain"]),
                                offset=float(entry["offset"]))


@step_task("mesh", run_name="mesh-{stack.stack_id}")
def mesh_stereo(stack: IngestedStack, stereo: StereoProducts, store: StoreSettings,
                textures: list[MergedTexture] | None = None) -> MeshProducts:
    """Build, decimate, texture and export the mesh of a stereo pair's points (to
    `mitk_ops.mesh.DEFAULT_TARGET_TRIANGLES`; a change of it comes with a new
    `mitk_ops.mesh.ALGORITHM_VERSION`).

    `textures` (`find_merged_textures`): the merge of the left image's focus stack, if one is
    among them, is the texture; else the left image is."""
    from mitk_ops import mesh as meshing
    from mitk_ops.stereo import stretch_limits, stretch_to_uint8

    limit_threads()
    target = meshing.DEFAULT_TARGET_TRIANGLES
    textures = textures or []
    digest = step_digest("mesh", {"stack": stack, "stereo": stereo, "textures": textures})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    with step_status(catalog, stack.stack_id, "mesh", digest), Timer() as timer:
        images, models = load_pair(stack, store)
        left, _right = pair_order(models)
        xyz = load_product(store, stereo.xyz)
        source = next((t for t in textures if t.member == left), None)
        inputs = [stereo.xyz, stack.raw[left].data]
        if source is None:
            texture, described = images[left], "left image"
        else:
            texture = _texture(store, images[left], source)
            described = f"merge of focus stack {source.stack_id} (member {source.index})"
            inputs += [source.merged, source.registration, *(
                [source.correspondence_map] if source.correspondence_map else [])]
        limits = stretch_limits(texture)
        mesh = meshing.mesh_from_xyz(xyz, stretch_to_uint8(texture, limits), models[left],
                                     target_triangles=target)
        files = meshing.export_files(mesh)
        provenance = provenance_for(
            "mesh", inputs,
            {"target_triangles": target, "texture": described,
             "texture_stretch_dn": [round(limits[0], 3), round(limits[1], 3)]})
        refs = {}
        for name, data in files.items():
            refs[name], _ = store_product(paths, f"stereo/{name}", data, kind=_KINDS[name],
                                          provenance=provenance, step="mesh", catalog=catalog)
    return MeshProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="mesh",
        cache_key=f"mitk-mesh-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        glb=refs["mesh.glb"], ply=refs["mesh.ply"], obj=refs["mesh.obj"], mtl=refs["mesh.mtl"],
        texture=refs["mesh.png"], n_triangles=len(mesh.faces),
    )

"""Stereo step: a stereo pair to disparity and points (`mitk_ops.stereo.reconstruct_pair`).

Writes ``stereo/disparity.tif`` (float32 px, rectified left grid, NaN invalid),
``stereo/xyz.tif`` (float32 (H, W, 3) on the left image's grid, metres, the camera models'
frame) and ``stereo/stereo.json`` (refined pose, baseline and where its length comes from,
coverage, confidence, rectification). The left image is the member whose camera the other one
is to the right of (so that disparities are positive); the camera models come from the labels.
A pair below the reconstruction's confidence is written but flagged (``reliable: false``,
logged as a warning).
"""

from __future__ import annotations

import numpy as np

from mitk_ops.errors import BadInputError
from schemas.pipeline import IngestedStack, StereoProducts, StoreSettings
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

__all__ = ["reconstruct_stereo", "pair_order"]


def pair_order(models: list) -> tuple[int, int]:
    """(left, right) member indices: the right camera lies along the left one's image +x."""
    rotation, _t = models[0].opencv_extrinsics()
    along_x = float((models[1].C - models[0].C) @ rotation[0])
    return (0, 1) if along_x >= 0 else (1, 0)


def load_pair(stack: IngestedStack, store: StoreSettings):
    """Both members' pixels (float32 DN) and camera models, as (images, models)."""
    from mitk_ops.camera import from_record
    from mitk_ops.pds import read_product

    images, models = [], []
    for raw in stack.raw:
        path = store.root_path / raw.data.path
        pixels, record = read_product(path)
        if record.camera_model is None:
            raise BadInputError("a stereo pair member has no camera model", path)
        images.append(np.asarray(pixels, np.float32))
        models.append(from_record(record.camera_model))
    return images, models


@step_task("stereo", run_name="stereo-{stack.stack_id}")
def reconstruct_stereo(stack: IngestedStack, store: StoreSettings) -> StereoProducts:
    """Reconstruct a stereo pair: refined pose, disparity and left-grid points.

    Raises
    ------
    BadInputError
        Not a pair, no camera models, images that do not overlap (the step fails).
    """
    from mitk_ops.stereo import reconstruct_pair

    limit_threads()
    if len(stack.raw) != 2:
        raise BadInputError(f"a stereo pair has 2 images, stack {stack.stack_id} has "
                            f"{len(stack.raw)}")
    digest = step_digest("stereo", {"stack": stack})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    with step_status(catalog, stack.stack_id, "stereo", digest), Timer() as timer:
        images, models = load_pair(stack, store)
        left, right = pair_order(models)
        result = reconstruct_pair(images[left], images[right], models[left], models[right])
        provenance = provenance_for("stereo", [stack.raw[left].data, stack.raw[right].data],
                                    {"left": left, "right": right})
        document = {"left_member": left, "right_member": right, **result.as_dict(),
                    "left_model": models[left].to_record().model_dump(exclude_none=True)}

        def put(relpath, data, kind, units=None):
            ref, _ = store_product(paths, relpath, data, kind=kind, provenance=provenance,
                                   units=units, step="stereo", catalog=catalog)
            return ref

        disparity = put("stereo/disparity.tif", result.disparity.astype(np.float32),
                        "disparity", "px")
        xyz = put("stereo/xyz.tif", result.xyz.astype(np.float32), "xyz", "m")
        record = put("stereo/stereo.json", encode_json(document), "stereo_record")
    if not result.reliable:
        task_logger().warning("stack %s: stereo confidence %.2f is low (coverage %.1f%%, pose "
                              "residual %.2f px)", stack.stack_id, result.confidence,
                              100 * result.coverage, result.pose.residual_rms_px)
    return StereoProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="stereo",
        cache_key=f"mitk-stereo-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        disparity=disparity, xyz=xyz, record=record, coverage=result.coverage,
        confidence=result.confidence, reliable=result.reliable,
        baseline_m=result.pose.baseline_m, scale_uncertainty=result.pose.scale_uncertainty,
        residual_rms_px=result.pose.residual_rms_px,
    )

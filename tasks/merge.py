"""Merge step: the focal section merge of a stack (`mitk_ops.merge.focal_section_merge`).

Writes ``merge/merged.tif`` (uint16, 12-bit DN, reference frame and photometry),
``merge/depth_index.tif`` (uint8 index of the winning image) and, for focus stacks with camera
distances from their CAHVOR models, ``merge/depth_mm.tif`` (float32 depth from focus, mm from
the reference camera along its axis).
"""

from __future__ import annotations

import numpy as np

from schemas.pipeline import (
    IngestedStack,
    MergeProducts,
    ParallaxProducts,
    RegistrationProducts,
    ShadowProducts,
    StoreSettings,
)
from store.manifest import store_product
from tasks.cache import step_digest
from tasks.common import (
    Timer,
    limit_threads,
    load_map,
    open_catalog,
    provenance_for,
    stack_paths,
    step_status,
    step_task,
)
from tasks.shadow import raw_dn_ceiling, shadow_weights, stack_images

__all__ = ["merge_stack"]


@step_task("merge", run_name="merge-{stack.stack_id}")
def merge_stack(
    stack: IngestedStack,
    shadow: ShadowProducts,
    registration: RegistrationProducts,
    parallax: ParallaxProducts,
    store: StoreSettings,
) -> MergeProducts:
    """Merge the stack into one all-in-focus image, with its winner and depth maps."""
    from mitk_ops.imageio import to_uint16_dn
    from mitk_ops.process import merge_trusted, weights_in_reference
    from tasks.register import registrations_of

    limit_threads()
    digest = step_digest("merge", {"stack": stack, "shadow": shadow,
                                   "registration": registration, "parallax": parallax})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    ref = stack.reference_index
    with step_status(catalog, stack.stack_id, "merge", digest), Timer() as timer:
        images = stack_images(stack, shadow, store)
        # the raw images' range, not the corrected ones': 12-bit data stay 12-bit
        ceiling = raw_dn_ceiling(stack, shadow, images, store)
        maps = [load_map(store, product) for product in parallax.maps]
        # Shadow weights, in each image's own grid, are carried to the reference grid by
        # that image's map so that shadow edges do not win the sharpness contest there.
        weights = [
            weights_in_reference(w, cmap)
            for w, cmap in zip(shadow_weights(shadow, store, len(images)), maps, strict=True)
        ]
        result = merge_trusted(
            images, maps, registrations_of(registration), ref,
            # trusted registrations whose parallax maps are trusted too
            [i for i in registration.used if parallax.images[i].trusted],
            camera_distances_mm=stack.camera_distances_mm,
            focus_distance_mm=stack.focus_distance_mm,
            weights_ref=weights,
        )
        provenance = provenance_for(
            "merge", [*(raw.data for raw in stack.raw), registration.record, *parallax.maps],
            {"reference_index": ref, "camera_distances_mm": stack.camera_distances_mm,
             "focus_distance_mm": stack.focus_distance_mm},
        )

        def put(relpath, array, kind, units):
            ref_, _ = store_product(paths, relpath, array, kind=kind, provenance=provenance,
                                    units=units, step="merge", catalog=catalog)
            return ref_

        merged = put("merge/merged.tif", to_uint16_dn(result.merged, ceiling), "merged", "DN")
        index = put("merge/depth_index.tif", result.index.astype(np.uint8), "depth_index",
                    "index")
        depth = depth_range = None
        if result.depth_mm is not None:
            depth = put("merge/depth_mm.tif", result.depth_mm.astype(np.float32), "depth_mm",
                        "mm")
            finite = result.depth_mm[np.isfinite(result.depth_mm)]
            if finite.size:
                depth_range = (float(finite.min()), float(finite.max()))
    return MergeProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="merge",
        cache_key=f"mitk-merge-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        merged=merged, depth_index=index, depth_mm=depth,
        sharpness_gain=float(result.sharpness_gain), depth_range_mm=depth_range,
    )

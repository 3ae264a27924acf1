"""Parallax step: dense correspondence maps after the homographies (`mitk_ops.parallax`).

Writes ``parallax/map_<i>.tif``: the ``(H, W, 2)`` map (reference pixel -> ``(x, y)`` in image
i, NaN where unseen) stored as its parallax field relative to the homography, int16 in 1/256
px, the encoding recorded in the file and in the map's provenance parameters
(`mitk_ops.imageio.encode_correspondence_map`). The maps in memory are snapped to that
precision where they are made (`mitk_ops.process.parallax_of_trusted`), so later steps read
back exactly what was computed.

The de-parallaxed images (image i resampled through its map, in the reference photometry) and
the parallax magnitude (per reference pixel the largest parallax over the stack) are not
stored: they are made on demand from the raw images, the registration and the maps
(`tasks.derived`, ``mitk export --what parallax``), and the browser shows their previews.
"""

from __future__ import annotations

import numpy as np

from schemas.pipeline import (
    IngestedStack,
    ParallaxImage,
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
    open_catalog,
    provenance_for,
    stack_paths,
    step_status,
    step_task,
)
from tasks.register import registrations_of
from tasks.shadow import shadow_weights, stack_images

__all__ = ["estimate_parallax"]


def _stats(index: int, magnitude: np.ndarray, final_update_px: float) -> ParallaxImage:
    seen = magnitude[np.isfinite(magnitude)]
    if seen.size == 0:
        return ParallaxImage(index=index, max_px=0.0, p99_px=0.0, median_px=0.0,
                             final_update_px=float(final_update_px))
    return ParallaxImage(
        index=index,
        max_px=float(seen.max()),
        p99_px=float(np.percentile(seen, 99)),
        median_px=float(np.median(seen)),
        final_update_px=float(final_update_px),
    )


def _encoding_summary(record: dict) -> dict:
    """What a map's manifest entry says of its encoding (the homography is in the file)."""
    keys = ("format", "encoding", "step_px", "precision_px", "unseen_code")
    return {key: record[key] for key in keys}


@step_task("parallax", run_name="parallax-{stack.stack_id}")
def estimate_parallax(
    stack: IngestedStack,
    shadow: ShadowProducts,
    registration: RegistrationProducts,
    store: StoreSettings,
) -> ParallaxProducts:
    """Estimate every image's correspondence map and write the maps."""
    from mitk_ops.imageio import encode_correspondence_map
    from mitk_ops.process import parallax_of_trusted

    threads = limit_threads()
    digest = step_digest("parallax",
                         {"stack": stack, "shadow": shadow, "registration": registration})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    ref = stack.reference_index
    with step_status(catalog, stack.stack_id, "parallax", digest), Timer() as timer:
        images = stack_images(stack, shadow, store)
        weights = shadow_weights(shadow, store, len(images))
        registrations = registrations_of(registration)
        # images left out by the register step's gate get all-NaN maps (they see nothing)
        results = parallax_of_trusted(images, registrations, ref, registration.used,
                                      weights_ref=weights[ref], workers=threads)
        provenance = provenance_for("parallax", [registration.record], {"reference_index": ref})
        maps, stats = [], []
        for i, (reg, result) in enumerate(zip(registrations, results, strict=True)):
            if result is None:
                cmap = np.full((*images[ref].shape, 2), np.nan, np.float32)
                magnitude, final_update = np.full(images[ref].shape, np.nan), 0.0
            else:
                cmap = result.correspondence_map
                magnitude, final_update = result.magnitude, result.final_update_px
            data, encoding = encode_correspondence_map(cmap, reg.homography_ref_to_img)
            # the map's precision goes into its manifest entry with the rest of its provenance
            map_provenance = provenance.model_copy(update={"parameters": {
                **provenance.parameters, "map_encoding": _encoding_summary(encoding)}})
            ref_map, _ = store_product(paths, f"parallax/map_{i}.tif", data,
                                       kind="correspondence_map", provenance=map_provenance,
                                       units="px", step="parallax", catalog=catalog)
            maps.append(ref_map)
            magnitude = np.where(np.isfinite(cmap[..., 0]), magnitude, np.nan)
            stats.append(_stats(i, magnitude, final_update).model_copy(update={
                "residual_dn": 0.0 if result is None else float(result.residual_dn),
                "flags": [] if result is None else list(result.flags)}))
    return ParallaxProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="parallax",
        cache_key=f"mitk-parallax-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        maps=maps, images=stats,
        max_parallax_px=max((s.p99_px for s in stats), default=0.0),
    )

"""Parallax step: dense correspondence maps after the homographies (`mitk_ops.parallax`).

Writes ``parallax/map_<i>.npy`` (float32 ``(H, W, 2)``, reference pixel -> ``(x, y)`` in image
i, NaN where unseen), ``parallax/deparallaxed_<i>.tif`` (image i resampled through its map, in
the reference photometry, float32 DN) and ``parallax/parallax_magnitude.tif`` (per reference
pixel the largest parallax over the stack, px).
"""

from __future__ import annotations

import numpy as np
from prefect import task

from schemas.pipeline import (
    IngestedStack,
    ParallaxImage,
    ParallaxProducts,
    RegistrationProducts,
    ShadowProducts,
    StoreSettings,
)
from store.manifest import write_product
from tasks.cache import cache_key_fn, step_digest
from tasks.common import (
    Timer,
    encode_npy,
    limit_threads,
    open_catalog,
    provenance_for,
    retry_if_transient,
    stack_paths,
    step_status,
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


@task(name="parallax", cache_key_fn=cache_key_fn("parallax"), persist_result=True,
      cache_result_in_memory=False, retries=2, retry_delay_seconds=[2, 10],
      retry_condition_fn=retry_if_transient, task_run_name="parallax-{stack.stack_id}")
def estimate_parallax(
    stack: IngestedStack,
    shadow: ShadowProducts,
    registration: RegistrationProducts,
    store: StoreSettings,
) -> ParallaxProducts:
    """Estimate every image's correspondence map; write maps and de-parallaxed images."""
    from mitk_ops.merge import resample_to_reference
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
        provenance = provenance_for(
            "parallax", [registration.record, *registration.registered], {"reference_index": ref}
        )
        maps, deparallaxed, stats = [], [], []
        largest = np.full(images[ref].shape, np.nan, np.float32)
        for i, (image, reg, result) in enumerate(
            zip(images, registrations, results, strict=True)
        ):
            if result is None:
                cmap = np.full((*images[ref].shape, 2), np.nan, np.float32)
                magnitude_i, final_update = np.full(images[ref].shape, np.nan), 0.0
            else:
                cmap = result.correspondence_map.astype(np.float32)
                magnitude_i, final_update = result.magnitude, result.final_update_px
            ref_map, _ = write_product(paths, f"parallax/map_{i}.npy", encode_npy(cmap),
                                       kind="correspondence_map", provenance=provenance,
                                       units="px", step="parallax", catalog=catalog)
            maps.append(ref_map)
            warped = resample_to_reference(image, cmap, reg.gain, reg.offset)
            ref_dep, _ = write_product(paths, f"parallax/deparallaxed_{i}.tif", warped,
                                       kind="deparallaxed", provenance=provenance, units="DN",
                                       step="parallax", catalog=catalog)
            deparallaxed.append(ref_dep)
            magnitude = np.where(np.isfinite(cmap[..., 0]), magnitude_i, np.nan)
            if i != ref:
                largest = np.fmax(largest, magnitude.astype(np.float32))
            stats.append(_stats(i, magnitude, final_update).model_copy(update={
                "residual_dn": 0.0 if result is None else float(result.residual_dn),
                "flags": [] if result is None else list(result.flags)}))
        ref_mag, _ = write_product(paths, "parallax/parallax_magnitude.tif",
                                   largest.astype(np.float32), kind="parallax_magnitude",
                                   provenance=provenance, units="px", step="parallax",
                                   catalog=catalog)
    return ParallaxProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="parallax",
        cache_key=f"mitk-parallax-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        maps=maps, deparallaxed=deparallaxed, magnitude=ref_mag, images=stats,
        max_parallax_px=max((s.p99_px for s in stats), default=0.0),
    )

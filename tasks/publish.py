"""Publish step: the browser previews of a stack (`store.previews.publish_previews`).

Reads the full-precision products back from the store (so the previews show exactly what is
stored), makes the registered and de-parallaxed frames and the parallax magnitude from the raw
images, the registration and the stored maps (`tasks.derived`: they are not stored), writes the
8-bit previews and ``previews/previews.json``, and records them in the catalog. Marking this
step done is what makes the stack ``done`` in the catalog.
"""

from __future__ import annotations

import numpy as np

from mitk_ops.files import sha256_file
from schemas.pipeline import (
    IngestedStack,
    MergeProducts,
    ParallaxProducts,
    PublishRecord,
    RegistrationProducts,
    ShadowProducts,
    StoreSettings,
)
from schemas.provenance import ProductRef
from store.previews import PREVIEWS_JSON, publish_previews
from tasks.cache import step_digest
from tasks.common import (
    Timer,
    load_image,
    load_map,
    load_product,
    open_catalog,
    provenance_for,
    stack_paths,
    step_status,
    step_task,
)
from tasks.derived import (
    deparallaxed_images_of,
    parallax_magnitude_of,
    registered_images_of,
    sources_of_steps,
)

__all__ = ["PUBLISH_VERSION", "publish_stack", "reference_shadow_mask"]

#: Bump when the previews change for the same products (stretch, sizes, names).
PUBLISH_VERSION = "publish-1"


def reference_shadow_mask(
    shadow: ShadowProducts, parallax: ParallaxProducts, store: StoreSettings
) -> np.ndarray | None:
    """Union of the stack's shadow masks carried to the reference grid by each image's map."""
    from mitk_ops.merge import resample_to_reference

    union = None
    for record in shadow.images:
        if not record.has_shadow or record.mask is None:
            continue
        mask = np.asarray(load_product(store, record.mask), np.float32)
        cmap = load_map(store, parallax.maps[record.index])
        carried = np.nan_to_num(resample_to_reference(mask, cmap), nan=0.0) > 127.5
        union = carried if union is None else union | carried
    return union


@step_task("publish", run_name="publish-{stack.stack_id}")
def publish_stack(
    stack: IngestedStack,
    shadow: ShadowProducts,
    registration: RegistrationProducts,
    parallax: ParallaxProducts,
    merge: MergeProducts,
    store: StoreSettings,
    stretch_from: str = "merged",
) -> PublishRecord:
    """Write the stack's previews and ``previews.json``; the stack is then done."""
    digest = step_digest("publish", {"stack": stack, "shadow": shadow,
                                     "registration": registration, "parallax": parallax,
                                     "merge": merge, "stretch_from": stretch_from})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    with step_status(catalog, stack.stack_id, "publish", digest), Timer() as timer:
        originals = [load_image(store.root_path / raw.data.path) for raw in stack.raw]
        sources = sources_of_steps(stack, shadow, registration, store, parallax)
        provenance = provenance_for(
            "publish",
            [*(raw.data for raw in stack.raw), registration.record, *parallax.maps,
             merge.merged, merge.depth_index] + ([merge.depth_mm] if merge.depth_mm else []),
            {"stretch_from": stretch_from},
        )
        index = publish_previews(
            paths, originals, registered_images_of(sources), deparallaxed_images_of(sources),
            load_product(store, merge.merged), parallax_magnitude_of(sources),
            load_product(store, merge.depth_index),
            depth_mm=load_product(store, merge.depth_mm) if merge.depth_mm else None,
            shadow_mask=reference_shadow_mask(shadow, parallax, store),
            stretch_from=stretch_from, provenance=provenance, catalog=catalog,
        )
        previews_json = paths.previews / PREVIEWS_JSON
        previews = ProductRef(path=paths.relative(previews_json),
                              sha256=sha256_file(previews_json), kind="previews_index")
        catalog.record_product(previews.path, previews.sha256, previews.kind,
                               stack_id=stack.stack_id, step="publish", provenance=provenance)
    return PublishRecord(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="publish",
        cache_key=f"mitk-publish-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        previews=previews, n_previews=len(index.files),
    )

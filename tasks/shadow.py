"""Shadow step: detect and correct cast shadows in every image of a stack (`mitk_ops.shadow`).

For each image with a shadow it writes ``shadow/shadow_mask_<i>.png`` (255 = shadow),
``shadow/shadow_matte_<i>.tif`` (0 lit .. 1 full shadow), ``shadow/corrected_<i>.tif`` (DN),
``shadow/shadow_weights_<i>.tif`` (the trust registration and merge give each pixel: 0 on the
shadow edge) and ``shadow/shadow_<i>.json`` (fitted parameters); ``shadow/shadow.json``
summarises the stack. Later steps use the corrected images and the weights (`stack_images`,
`shadow_weights`), as `mitk_ops.process.process_stack` does.
"""

from __future__ import annotations

import numpy as np

from schemas.pipeline import IngestedStack, ShadowImage, ShadowProducts, StoreSettings
from store.atomic import encode_json, encode_png
from store.manifest import store_product
from tasks.cache import step_digest
from tasks.common import (
    Timer,
    limit_threads,
    load_image,
    load_product,
    open_catalog,
    provenance_for,
    stack_paths,
    step_status,
    step_task,
)

__all__ = ["detect_shadows", "disabled_shadow", "stack_images", "shadow_weights"]


@step_task("shadow", run_name="shadow-{stack.stack_id}")
def detect_shadows(stack: IngestedStack, store: StoreSettings) -> ShadowProducts:
    """Detect and correct cast shadows in every image (`mitk_ops.process.compensate_shadows`).

    Returns
    -------
    ShadowProducts
        ``images[i].has_shadow`` says which images were corrected; the others carry the
        detector's reason for "no shadow".
    """
    from mitk_ops.process import compensate_shadows

    threads = limit_threads()  # images are checked at once, like register's and parallax's
    digest = step_digest("shadow", {"stack": stack})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    images: list[ShadowImage] = []
    with step_status(catalog, stack.stack_id, "shadow", digest), Timer() as timer:
        found = compensate_shadows(
            [load_image(store.root_path / raw.data.path) for raw in stack.raw], workers=threads
        )
        for raw, result, corrected, weights in zip(
            stack.raw, found.results, found.images, found.weights, strict=True
        ):
            i = raw.index
            if not result.has_shadow:
                images.append(ShadowImage(index=i, has_shadow=False,
                                          reason=result.params.get("reason")))
                continue
            provenance = provenance_for("shadow", [raw.data], {"image": i})

            def put(relpath, data, kind, units=None, provenance=provenance):
                ref, _ = store_product(paths, relpath, data, kind=kind, provenance=provenance,
                                       units=units, step="shadow", catalog=catalog)
                return ref

            mask8 = np.where(result.mask, 255, 0).astype(np.uint8)
            images.append(ShadowImage(
                index=i, has_shadow=True,
                shadow_fraction=float(result.mask.mean()),
                mask=put(f"shadow/shadow_mask_{i}.png", encode_png(mask8), "shadow_mask"),
                matte=put(f"shadow/shadow_matte_{i}.tif",
                          result.matte.astype(np.float32), "shadow_matte", "fraction"),
                corrected=put(f"shadow/corrected_{i}.tif",
                              np.asarray(corrected, np.float32), "shadow_corrected", "DN"),
                weights=put(f"shadow/shadow_weights_{i}.tif",
                            np.asarray(weights, np.float32), "shadow_weights", "fraction"),
                params=put(f"shadow/shadow_{i}.json", encode_json(_fitted(result.params)),
                           "shadow_params"),
                seam_visibility=result.params.get("seam", {}).get("visibility"),
                caution=result.caution,
            ))
        provenance = provenance_for("shadow", [r.data for r in stack.raw], {})
        summary = {
            "images": [im.model_dump(mode="json", include={"index", "has_shadow", "reason",
                                                           "shadow_fraction", "seam_visibility",
                                                           "caution"})
                       for im in images],
        }
        summary_ref, _ = store_product(paths, "shadow/shadow.json", encode_json(summary),
                                       kind="shadow_summary", provenance=provenance,
                                       step="shadow", catalog=catalog)
    return ShadowProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="shadow",
        cache_key=f"mitk-shadow-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        enabled=True, images=images, summary=summary_ref,
    )


def _fitted(params: dict) -> dict:
    # The detector's timings change from run to run: a product holds only what was fitted,
    # so the same image always gives the same bytes.
    return {key: value for key, value in params.items() if key != "timings_s"}


def disabled_shadow(stack: IngestedStack) -> ShadowProducts:
    """The shadow record of a run with the step switched off (nothing detected or written)."""
    from schemas.provenance import Provenance

    return ShadowProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="shadow",
        cache_key="mitk-shadow-disabled",
        provenance=Provenance(algorithm_version="disabled", parameters={"shadow": False}),
        enabled=False,
    )


def stack_images(
    stack: IngestedStack, shadow: ShadowProducts, store: StoreSettings
) -> list[np.ndarray]:
    """The images later steps work on (float32 DN): shadow-corrected where a shadow was found."""
    images = []
    for raw in stack.raw:
        record = shadow.image(raw.index)
        if record is not None and record.has_shadow and record.corrected is not None:
            images.append(np.asarray(load_product(store, record.corrected), np.float32))
        else:
            images.append(load_image(store.root_path / raw.data.path))
    return images


def raw_dn_ceiling(
    stack: IngestedStack, shadow: ShadowProducts, images: list[np.ndarray], store: StoreSettings
) -> float:
    """`mitk_ops.imageio.dn_ceiling` of the stack's raw images, given its `stack_images`: only
    the shadow-corrected ones are read again (a correction may leave the sensor's range)."""
    from mitk_ops.imageio import dn_ceiling

    raws = []
    for raw, image in zip(stack.raw, images, strict=True):
        record = shadow.image(raw.index)
        corrected = record is not None and record.has_shadow and record.corrected is not None
        raws.append(load_image(store.root_path / raw.data.path) if corrected else image)
    return dn_ceiling(raws)


def shadow_weights(
    shadow: ShadowProducts, store: StoreSettings, n_images: int
) -> list[np.ndarray | None]:
    """Per image, its shadow weights in its own grid (None: no shadow, full trust)."""
    out: list[np.ndarray | None] = [None] * n_images
    for record in shadow.images:
        if record.has_shadow and record.weights is not None:
            out[record.index] = np.asarray(load_product(store, record.weights), np.float32)
    return out

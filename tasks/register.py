"""Register step: every image of a stack to its reference (`mitk_ops.register.register_stack`).

Writes ``registered/registration.json`` (docs/design.md's shape: ``{"reference", "images": [{"path",
"homography_ref_to_img", "gain", "offset", "rms_dn", ...}]}``). The registered images (image i
resampled on the reference grid by its homography, in the reference's photometry) are not
stored: they are made on demand from the raw images and this record (`tasks.derived`,
``mitk export --what registered``), and the browser shows their previews.
"""

from __future__ import annotations

import numpy as np

from schemas.pipeline import (
    ImageRegistration,
    IngestedStack,
    RegistrationProducts,
    ShadowProducts,
    StoreSettings,
)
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
)
from tasks.shadow import shadow_weights, stack_images

__all__ = ["register_images", "registrations_of"]


@step_task("register", run_name="register-{stack.stack_id}")
def register_images(
    stack: IngestedStack, shadow: ShadowProducts, store: StoreSettings
) -> RegistrationProducts:
    """Register the stack (shadow-corrected images, shadow edges weighted out).

    Raises
    ------
    RegistrationError, BadInputError
        From `mitk_ops.register` (no overlap, flat image, diverged...): bad data, no retry.
    """
    from mitk_ops.process import add_caution, shadow_cautions
    from mitk_ops.register import register_stack, registration_document, trusted_indices

    threads = limit_threads()
    digest = step_digest("register", {"stack": stack, "shadow": shadow})
    catalog = open_catalog(store)
    paths = stack_paths(store, stack.rover, stack.sol, stack.stack_id)
    ref = stack.reference_index
    with step_status(catalog, stack.stack_id, "register", digest), Timer() as timer:
        images = stack_images(stack, shadow, store)
        registrations = register_stack(
            images, ref, weights=shadow_weights(shadow, store, len(images)),
            names=[raw.source.name for raw in stack.raw], workers=threads,
            camera_distances_mm=stack.camera_distances_mm,
        )
        # an untrustworthy stack fails here, naming every doubtful image and why
        used = trusted_indices(registrations, ref, [raw.source.name for raw in stack.raw])
        # a cast shadow the shadow step missed shows against the other registered frames
        cautions = shadow_cautions(images, registrations, used)
        # and a corrected boundary that still shows, as the shadow step found it
        for im in shadow.images:
            if im.index in used:
                add_caution(cautions, im.index, im.caution)
        inputs = [raw.data for raw in stack.raw] + [
            r for im in shadow.images for r in (im.corrected, im.weights) if r is not None
        ]
        provenance = provenance_for("register", inputs, {"reference_index": ref})
        records = [
            ImageRegistration(
                index=i,
                homography_ref_to_img=np.asarray(reg.homography_ref_to_img, float).tolist(),
                gain=float(reg.gain), offset=float(reg.offset), rms_dn=float(reg.rms_dn),
                overlap=float(reg.overlap), converged=bool(reg.converged),
                inlier_fraction=float(reg.inlier_fraction), ncc=float(reg.ncc),
                confidence=float(reg.confidence), flags=list(reg.flags), trusted=i in used,
                shadow_caution=cautions.get(i),
            )
            for i, reg in enumerate(registrations)
        ]
        document = registration_document([raw.data.path for raw in stack.raw], registrations,
                                         ref)
        for i, caution in cautions.items():
            document["images"][i]["shadow_caution"] = caution
        record, _ = store_product(paths, "registered/registration.json", encode_json(document),
                                  kind="registration", provenance=provenance,
                                  step="register", catalog=catalog)
    return RegistrationProducts(
        stack_id=stack.stack_id, rover=stack.rover, sol=stack.sol, step="register",
        cache_key=f"mitk-register-{digest}", provenance=provenance, elapsed_s=timer.elapsed,
        reference_index=ref, record=record, images=records,
    )


def registrations_of(products: RegistrationProducts) -> list:
    """`mitk_ops.register.Registration` objects back from a register descriptor."""
    from mitk_ops.register import Registration

    return [
        Registration(
            homography_ref_to_img=np.asarray(im.homography_ref_to_img, np.float64),
            gain=im.gain, offset=im.offset, rms_dn=im.rms_dn, overlap=im.overlap,
            converged=im.converged, inlier_fraction=im.inlier_fraction, ncc=im.ncc,
            confidence=im.confidence, flags=list(im.flags),
        )
        for im in products.images
    ]

"""``mitk register IMG... [--reference K] --out DIR``: homography, gain and offset per image."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flows.commands._common import StageProgress, add_stack_inputs, warn_untrusted


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "register",
        description="Register every image of a focus stack to the reference by a homography "
        "with gain and offset (I_ref(x) = gain * I_img(H x) + offset). Writes "
        "DIR/registration.json and DIR/registered_<i>.tif (float32 DN, reference frame, NaN "
        "where an image does not reach).",
    )
    add_stack_inputs(parser)
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # the algorithms are imported here, not with the parser: `mitk register --help` stays instant
    from mitk_ops.files import atomic_write_bytes
    from mitk_ops.imageio import write_tiff
    from mitk_ops.process import homography_maps, registered_images
    from mitk_ops.register import register_stack, registration_document, trusted_indices
    from mitk_ops.stackio import load_stack

    progress = StageProgress("register", enabled=not args.quiet)
    stack = load_stack(args.images, args.reference)
    progress("read", len(stack.images), len(stack.images))
    registrations = register_stack(
        stack.images,
        stack.reference_index,
        names=stack.names,
        progress=progress.stage("registered"),
    )
    # an untrustworthy stack is refused (exit 2) with every doubtful image's reason
    used = trusted_indices(registrations, stack.reference_index, stack.names)
    left_out = {
        i: "; ".join(r.flags) or "doubtful" for i, r in enumerate(registrations) if i not in used
    }
    warn_untrusted(progress, stack.names, left_out, "its registered image is NaN")
    # everything is computed before anything is written: a failure leaves no partial output
    maps = homography_maps(registrations, stack.images[stack.reference_index].shape, used)
    resampled = registered_images(stack.images, registrations, maps)
    document = registration_document(stack.names, registrations, stack.reference_index)
    args.out.mkdir(parents=True, exist_ok=True)
    for i, image in enumerate(resampled):
        write_tiff(args.out / f"registered_{i}.tif", image)
    atomic_write_bytes(args.out / "registration.json", json.dumps(document, indent=2).encode())
    progress(f"wrote {args.out}/registration.json and {len(resampled)} registered images")
    return 0

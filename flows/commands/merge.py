"""``mitk merge IMG... --out MERGED.tif``: the focal section merge of a stack."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flows.commands._common import StageProgress, add_stack_inputs, warn_untrusted
from mitk_ops.errors import BadInputError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "merge",
        description="Register the stack, remove parallax and merge it (focal section merge) "
        "into one all-in-focus image in the reference's frame and photometry (uint16 DN).",
    )
    add_stack_inputs(parser)
    parser.add_argument(
        "--no-parallax",
        action="store_true",
        help="align by the homography only (no dense correspondence)",
    )
    parser.add_argument(
        "--no-shadow", action="store_true", help="do not detect and compensate cast shadows"
    )
    parser.add_argument("--out", required=True, type=Path, metavar="MERGED.tif")
    parser.add_argument(
        "--maps",
        type=Path,
        metavar="DIR",
        help="also write DIR/map_<i>.npy correspondence maps and DIR/registration.json",
    )
    parser.add_argument(
        "--depth-index",
        type=Path,
        metavar="PATH",
        help="also write the uint8 index of the winning image per pixel",
    )
    parser.add_argument(
        "--depth-mm",
        type=Path,
        metavar="PATH",
        help="also write depth from focus (float32 mm from the reference camera); "
        "needs PDS3 inputs with camera models",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def _mi_focus_distance_mm() -> float:
    """The MI's best-focus object distance (only PDS3 stacks, with camera models, need it)."""
    from mitk_ops.simulate import MICamera

    return MICamera().focus_distance_mm


def run(args: argparse.Namespace) -> int:
    # the algorithms are imported here, not with the parser: `mitk merge --help` stays instant

    from mitk_ops.files import atomic_write_bytes
    from mitk_ops.imageio import dn_ceiling, to_uint16_dn, write_npy, write_tiff
    from mitk_ops.process import process_stack
    from mitk_ops.register import registration_document
    from mitk_ops.stackio import load_stack

    progress = StageProgress("merge", enabled=not args.quiet)
    stack = load_stack(args.images, args.reference)
    if args.depth_mm is not None and stack.camera_distances_mm is None:
        raise BadInputError(
            "--depth-mm needs camera models to know the distances: give PDS3 products",
            stack.paths[0],
        )
    progress("read", len(stack.images), len(stack.images))
    result = process_stack(
        stack.images,
        stack.reference_index,
        parallax=not args.no_parallax,
        shadow=not args.no_shadow,
        camera_distances_mm=stack.camera_distances_mm,
        focus_distance_mm=_mi_focus_distance_mm() if stack.camera_distances_mm else None,
        names=stack.names,
        progress=progress,
    )
    if result.shadows is not None:
        for name, found in zip(stack.names, result.shadows.results, strict=True):
            if found.has_shadow:
                progress(f"{name}: cast shadow corrected ({found.mask.mean():.0%} of the frame)")
    warn_untrusted(progress, stack.names, result.reasons(), "left out of the merge")
    warn_untrusted(progress, stack.names, result.cautions(), "merged with a caution")
    merged = to_uint16_dn(result.merge.merged, dn_ceiling(stack.images))
    # nothing is written until everything is computed
    write_tiff(args.out, merged)
    if args.depth_index is not None:
        write_tiff(args.depth_index, result.merge.index)
    if args.depth_mm is not None:
        write_tiff(args.depth_mm, result.merge.depth_mm)
    if args.maps is not None:
        args.maps.mkdir(parents=True, exist_ok=True)
        for i, cmap in enumerate(result.correspondence_maps):
            write_npy(args.maps / f"map_{i}.npy", cmap)
        document = registration_document(stack.names, result.registrations, stack.reference_index)
        atomic_write_bytes(args.maps / "registration.json", json.dumps(document, indent=2).encode())
    progress(f"wrote {args.out} (sharpness x{result.merge.sharpness_gain:.2f} over the reference)")
    return 0

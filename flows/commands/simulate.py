"""``mitk simulate --out DIR``: a simulated MI focus stack with its ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flows.commands._common import StageProgress
from mitk_ops.errors import BadInputError
from mitk_ops.files import atomic_write_bytes
from mitk_ops.imageio import write_npy, write_tiff
from mitk_ops.simulate import simulate_stack
from mitk_ops.textures import TEXTURES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate",
        description="Simulate an MI focus stack of a textured rock (real MI camera model, f/15 "
        "thin lens, arm placement error, exposure changes, noise, 12-bit) and write "
        "DIR/image_<i>.tif (uint16, far to near; image_0 is the reference) and the ground truth "
        "in DIR/truth/.",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--n-images", type=int, default=5)
    parser.add_argument(
        "--relief-mm",
        type=float,
        default=10.0,
        help="peak-to-valley relief of the rock (0 = flat target)",
    )
    parser.add_argument(
        "--binning",
        type=int,
        default=1,
        choices=(1, 2, 4, 8),
        help="1 = full 1024x1024 MI frames; 2/4/8 for small, fast stacks",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--shadow",
        type=int,
        nargs="*",
        default=[],
        metavar="I",
        help="images that get a cast shadow of the arm",
    )
    parser.add_argument(
        "--texture",
        choices=sorted(TEXTURES),
        default="rock",
        help="albedo texture (periodic: bricks, tiles, laminated, woven; bimodal: grains; "
        "low texture: dust; four in one: mosaic)",
    )
    parser.add_argument(
        "--period-px", type=float, help="period of a periodic texture (px of this stack)"
    )
    parser.add_argument(
        "--vignetting", type=float, default=0.0, help="corner fall-off of the optics (0..0.6)"
    )
    parser.add_argument("--specular", action="store_true", help="add clipping glints")
    parser.add_argument(
        "--lateral-error-mm", type=float, default=0.5, help="arm placement error, +- mm"
    )
    parser.add_argument(
        "--rotation-error-deg", type=float, default=2.0, help="arm rotation error, +- degrees"
    )
    parser.add_argument("--quiet", action="store_true")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    progress = StageProgress("simulate", enabled=not args.quiet)
    if args.n_images < 1:
        raise BadInputError(f"--n-images must be >= 1, got {args.n_images}")
    outside = [i for i in args.shadow if not 0 <= i < args.n_images]
    if outside:
        raise BadInputError(f"--shadow {outside}: the stack has images 0..{args.n_images - 1}")
    stack = simulate_stack(
        n_images=args.n_images,
        relief_mm=args.relief_mm,
        binning=args.binning,
        seed=args.seed,
        shadow_images=tuple(args.shadow),
        texture=args.texture,
        texture_options={} if args.period_px is None else {"period_px": args.period_px},
        vignetting=args.vignetting,
        specular=args.specular,
        lateral_error_mm=args.lateral_error_mm,
        rotation_error_deg=args.rotation_error_deg,
    )
    progress("simulated", len(stack.images), len(stack.images))
    truth = args.out / "truth"
    for i, image in enumerate(stack.images):
        write_tiff(args.out / f"image_{i}.tif", image)
        write_npy(truth / f"map_{i}.npy", stack.correspondence_maps[i])
        if stack.shadow_mattes[i] is not None:
            write_tiff(truth / f"shadow_matte_{i}.tif", stack.shadow_mattes[i])
    write_tiff(truth / "sharp_reference.tif", stack.sharp_reference)
    write_tiff(truth / "depth_mm.tif", stack.depth_mm)
    document = {
        "parameters": stack.parameters,
        "reference": 0,
        "focus_distance_mm": stack.focus_distance_mm,
        "camera": {
            "fx": stack.camera.fx,
            "fy": stack.camera.fy,
            "cx": stack.camera.cx,
            "cy": stack.camera.cy,
            "shape": list(stack.camera.shape),
        },
        "images": [
            {
                "path": f"image_{i}.tif",
                "homography_ref_to_img": stack.homographies_ref_to_img[i].tolist(),
                "gain": stack.gains[i],
                "offset": stack.offsets[i],
                "camera_distance_mm": stack.camera_distances_mm[i],
                "camera_centre_mm": stack.camera_centres_mm[i].tolist(),
            }
            for i in range(len(stack.images))
        ],
    }
    atomic_write_bytes(truth / "truth.json", json.dumps(document, indent=2).encode())
    progress(f"wrote {len(stack.images)} images to {args.out} and ground truth to {truth}")
    return 0

"""``mitk shadow IMG --out DIR``: detect the cast shadow in one image and correct it.

Writes (docs/design.md, command-line contract), each file atomically:

- ``DIR/shadow_mask.png``: uint8, 255 = shadow (the matte's 0.5 level), 0 = lit;
- ``DIR/shadow_matte.tif``: float32, 0 = lit .. 1 = full shadow;
- ``DIR/corrected.tif``: float32 DN, the image with the shadow removed;
- ``DIR/shadow.json``: the fitted mixture and correction parameters, timings and provenance.

An image without a detectable shadow is not an error: the mask is all 0, the matte all 0,
``corrected.tif`` the input, and ``shadow.json`` says ``"has_shadow": false`` and why.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mitk_ops import __version__
from mitk_ops.errors import BadInputError
from mitk_ops.files import atomic_write_bytes, sha256_file
from mitk_ops.imageio import read_image, write_png, write_tiff
from mitk_ops.shadow import REMOVAL_MATTE_METHODS, remove_shadow

OUTPUTS = ("shadow_mask.png", "shadow_matte.tif", "corrected.tif", "shadow.json")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``shadow`` sub-command."""
    parser = subparsers.add_parser(
        "shadow",
        description="Fit a shadow/lit mixture to the histogram, label the shadow by graph cut, "
        "estimate a soft matte across the penumbra and correct the shadowed pixels linearly. "
        "Writes DIR/shadow_mask.png (255 = shadow), DIR/shadow_matte.tif (float32, 0 lit .. 1 "
        "shadow), DIR/corrected.tif (float32 DN) and DIR/shadow.json. An image without a "
        "shadow gives an empty mask and the input unchanged.",
    )
    parser.add_argument("image", type=Path, metavar="IMG", help="PDS3 .IMG, PNG or TIFF file")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument(
        "--smoothness",
        type=float,
        default=16.0,
        help="strength of the labelling's smoothness prior (default 16; 0 = pixel-wise)",
    )
    parser.add_argument(
        "--border-px",
        type=int,
        default=4,
        help="outer rows/columns not used as evidence (MI edge columns; default 4)",
    )
    parser.add_argument(
        "--matte",
        choices=REMOVAL_MATTE_METHODS,
        default="auto",
        help="auto (default): the band matte on faint textures or where the fitted outline's "
        "corrected boundary shows, else the polygonal outline fit; outline or band: that one",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``mitk shadow``; returns the exit status (BadInputError propagates: exit 2)."""
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise BadInputError("--out exists and is not a folder", out)
    if args.smoothness < 0:
        raise BadInputError(f"--smoothness must be >= 0, got {args.smoothness}")
    image = read_image(args.image)
    result = remove_shadow(image, smoothness=args.smoothness, border_px=args.border_px,
                           matte_method=args.matte)
    document = {
        "input": {"path": str(args.image), "sha256": sha256_file(args.image)},
        "mitk_version": __version__,
        "outputs": list(OUTPUTS),
        **result.params,
    }
    # everything is computed before anything is written: a failure leaves no partial output
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "shadow_mask.png", (result.mask.astype(np.uint8) * 255))
    write_tiff(out / "shadow_matte.tif", result.matte.astype(np.float32))
    write_tiff(out / "corrected.tif", result.corrected.astype(np.float32))
    atomic_write_bytes(out / "shadow.json", (json.dumps(document, indent=2) + "\n").encode())
    if result.has_shadow:
        correction = result.params["correction"]
        matte = correction["matte"]
        # the outline fit's one Gaussian width, or the band matte's median 10-90 % width
        width = (matte["width_10_50_90_px"][1] if result.params["seam"]["matte"] == "band"
                 else matte["penumbra_10_90_px"])
        print(
            f"{args.image}: shadow over {result.params['shadow_fraction']:.1%} of the frame, "
            f"gain {correction['gain']:.3f}, offset {correction['offset_dn']:.1f} DN, "
            f"penumbra {width:.1f} px ({result.params['seam']['matte']} matte) -> {out}"
        )
        if result.caution:
            print(f"CAUTION: {args.image}: {result.caution}", file=sys.stderr)
    else:
        print(f"{args.image}: {result.params['reason']} -> {out}")
    return 0

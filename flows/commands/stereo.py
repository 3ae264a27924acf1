"""``mitk stereo LEFT RIGHT --out DIR``: an MI stereo pair to disparity, points and meshes.

With ``--rectified`` (rows already epipolar lines) it writes ``DIR/disparity.tif`` only.
Otherwise the camera models come from the PDS3 labels or ``--cameras CAMS.json`` (file
basename, or ``"left"`` / ``"right"``, to ``{"C", "A", "H", "V"[, "O", "R"[, "E", ...]]}``) and
it writes ``DIR/disparity.tif`` (rectified left grid, px), ``DIR/xyz.tif`` (float32
(H, W, 3) on the left image's grid, metres, the models' frame), ``DIR/mesh.glb`` (textured),
``DIR/mesh.ply``, ``DIR/mesh.obj`` + ``.mtl`` + ``.png`` and ``DIR/stereo.json`` (refined
relative pose, baseline and where its length comes from, coverage, residuals, provenance).

Everything is computed first and written to a temporary folder beside DIR, then moved in: a
failure leaves no partial output.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from flows.commands._common import StageProgress
from mitk_ops.errors import BadInputError
from mitk_ops.files import process_umask

DISPARITY_FILE = "disparity.tif"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``stereo`` sub-command."""
    parser = subparsers.add_parser(
        "stereo",
        description="Refine the pair's relative pose from image matches (baseline length "
        "from the arm/camera models), rectify, match densely (semi-global matching with a "
        "subpixel refinement and a left-right check) and triangulate on the left image's "
        "grid. Writes DIR/disparity.tif, DIR/xyz.tif, DIR/mesh.glb/.ply/.obj(+.mtl, .png) and "
        "DIR/stereo.json; with --rectified only DIR/disparity.tif.",
    )
    parser.add_argument("left", type=Path, metavar="LEFT", help="PDS3 .IMG, PNG or TIFF")
    parser.add_argument("right", type=Path, metavar="RIGHT", help="PDS3 .IMG, PNG or TIFF")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--cameras", type=Path, metavar="CAMS.json",
                        help="camera models of plain images (basename or left/right -> CAHV*)")
    parser.add_argument("--rectified", action="store_true",
                        help="the pair is already rectified: write DIR/disparity.tif only")
    parser.add_argument("--min-disparity", type=float, default=None, metavar="N",
                        help="smallest disparity x_left - x_right to search, px "
                        "(default: from feature matches)")
    parser.add_argument("--max-disparity", type=float, default=None, metavar="N",
                        help="largest disparity to search, px (default: from feature matches)")
    parser.add_argument("--triangles", type=int, default=None, metavar="N",
                        help="triangles of the decimated mesh (default 50000)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def read_image_and_model(path: Path):
    """Pixels (float32 DN) and the label's camera-model record (None for plain files)."""
    from mitk_ops.imageio import PDS_SUFFIXES, read_image

    if path.suffix.lower() in PDS_SUFFIXES and path.is_file():
        from mitk_ops.pds import read_product

        image = read_image(path)
        _pixels, record = read_product(path)
        return image, record.camera_model
    return read_image(path), None


def camera_model_from_json(entry: Any, source: Path, key: str):
    """A camera model from a ``{"C", "A", "H", "V"[, "O", "R"[, "E", "T", "P"]]}`` object."""
    from mitk_ops.camera import from_record
    from schemas.products import CameraModelRecord

    if not isinstance(entry, dict) or not {"C", "A", "H", "V"} <= set(entry):
        raise BadInputError(f"camera model {key!r} needs at least C, A, H and V", source)
    kind = "CAHVORE" if "E" in entry else "CAHVOR" if {"O", "R"} <= set(entry) else "CAHV"
    fields = {k: entry[k] for k in ("C", "A", "H", "V", "O", "R", "E", "T", "P") if k in entry}
    if kind == "CAHVORE":
        fields.setdefault("T", 1)
    try:
        return from_record(CameraModelRecord(type=kind, **fields))
    except (ValueError, TypeError) as exc:
        raise BadInputError(f"camera model {key!r} is invalid ({exc})", source) from exc


def read_cameras_document(path: Path) -> dict[str, Any]:
    """A CAMS.json: a JSON object mapping image names (or roles) to camera models.

    Raises
    ------
    BadInputError
        Missing, unreadable, not JSON, or not an object (the message names `path`).
    """
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise BadInputError("no such file", path) from exc
    except (OSError, ValueError) as exc:
        raise BadInputError(f"cannot read camera models ({exc})", path) from exc
    if not isinstance(document, dict):
        raise BadInputError("expected a JSON object mapping images to camera models", path)
    return document


def load_cameras(path: Path, left: Path, right: Path):
    """The two models from a CAMS.json (by file basename, else ``"left"`` / ``"right"``)."""
    document = read_cameras_document(path)
    models = []
    for image, side in ((left, "left"), (right, "right")):
        key = image.name if image.name in document else side
        if key not in document:
            raise BadInputError(f"no camera model for {image.name!r} (nor {side!r})", path)
        models.append(camera_model_from_json(document[key], path, key))
    return models


def write_outputs(out: Path, files: dict[str, bytes]) -> None:
    """Write every file into a temporary folder beside `out`, then move them in."""
    if out.exists() and not out.is_dir():
        raise BadInputError("--out exists and is not a folder", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        for name, data in files.items():
            with open(staging / name, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        if not out.exists():
            staging.chmod(0o777 & ~process_umask())  # mkdtemp makes it private
            os.replace(staging, out)
            return
        for name in files:
            os.replace(staging / name, out / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    """Run ``mitk stereo``; BadInputError propagates (exit 2)."""
    import numpy as np

    from mitk_ops import __version__
    from mitk_ops import stereo as st
    from mitk_ops.files import sha256_file
    from store.atomic import encode_tiff

    progress = StageProgress("stereo", enabled=not args.quiet)
    if args.out.exists() and not args.out.is_dir():
        raise BadInputError("--out exists and is not a folder", args.out)
    if args.triangles is not None and args.triangles < 100:
        raise BadInputError(f"--triangles must be >= 100, got {args.triangles}")
    left, left_record = read_image_and_model(args.left)
    right, right_record = read_image_and_model(args.right)
    d_range = (args.min_disparity, args.max_disparity)
    if None not in d_range and d_range[1] <= d_range[0]:
        raise BadInputError(f"--max-disparity {d_range[1]} is not above --min-disparity "
                            f"{d_range[0]}")
    if args.rectified:
        disparity = st.rectified_disparity(left, right, d_range)
        write_outputs(args.out, {DISPARITY_FILE: encode_tiff(disparity)})
        valid = float(np.isfinite(disparity).mean())
        progress(f"disparity valid on {valid:.1%} of the left image -> {args.out}")
        return 0

    if args.cameras is not None:
        left_model, right_model = load_cameras(args.cameras, args.left, args.right)
    elif left_record is not None and right_record is not None:
        from mitk_ops.camera import from_record

        left_model, right_model = from_record(left_record), from_record(right_record)
    else:
        missing = args.left if left_record is None else args.right
        raise BadInputError("no camera model: give --cameras CAMS.json, or --rectified for an "
                            "already rectified pair", missing)
    progress("read")
    result = st.reconstruct_pair(left, right, left_model, right_model, disparity_range=d_range)
    progress("reconstructed")
    from mitk_ops import mesh as meshing

    texture_limits = st.stretch_limits(left)
    mesh = meshing.mesh_from_xyz(
        result.xyz, st.stretch_to_uint8(left, texture_limits), left_model,
        target_triangles=args.triangles or meshing.DEFAULT_TARGET_TRIANGLES,
    )
    files = meshing.export_files(mesh)
    progress("meshed")
    document = {
        "inputs": [{"path": str(p), "sha256": sha256_file(p)} for p in (args.left, args.right)]
        + ([{"path": str(args.cameras), "sha256": sha256_file(args.cameras)}]
           if args.cameras else []),
        "mitk_version": __version__,
        "parameters": {"min_disparity": args.min_disparity,
                       "max_disparity": args.max_disparity,
                       "triangles": args.triangles or meshing.DEFAULT_TARGET_TRIANGLES},
        **result.as_dict(),
        "left_model": left_model.to_record().model_dump(exclude_none=True),
        "mesh": {"vertices": int(len(mesh.vertices)), "triangles": int(len(mesh.faces)),
                 "texture": "left image, linear stretch between DN "
                            f"{texture_limits[0]:.1f} and {texture_limits[1]:.1f}"},
        "outputs": [DISPARITY_FILE, "xyz.tif", *files, "stereo.json"],
    }
    files = {DISPARITY_FILE: encode_tiff(result.disparity), "xyz.tif": encode_tiff(result.xyz),
             **files, "stereo.json": (json.dumps(document, indent=2) + "\n").encode()}
    write_outputs(args.out, files)
    flag = "" if result.reliable else " (LOW CONFIDENCE: check stereo.json)"
    print(f"{args.left.name} + {args.right.name}: {result.coverage:.1%} of the overlap "
          f"reconstructed, baseline {result.pose.baseline_m * 1e3:.2f} mm (from the arm, "
          f"+-{result.pose.scale_uncertainty:.1%} scale), pose residual "
          f"{result.pose.residual_rms_px:.2f} px, {len(mesh.faces)} triangles{flag} -> "
          f"{args.out}")
    return 0

"""``mitk drape TERRAIN IMG... --out DIR [--cameras CAMS.json]``: MI images on a terrain mesh.

Projects every vertex of a Pancam/Navcam terrain mesh (GLB, PLY, OBJ; metres, in the camera
models' frame) into every image through its camera model (the PDS3 label's, or ``--cameras``
mapping each file's basename to ``{"C", "A", "H", "V"[, "O", "R"[, "E", ...]]}``), gives each
vertex its finest unoccluded view, blends across seams and writes ``DIR/draped.glb`` (the
terrain with a UV texture atlas) and ``DIR/drape.json`` (per image: vertices textured, blended
and occluded, ground resolution in metres per pixel; totals; provenance).

Everything is computed first and written to a temporary folder beside DIR, then moved in.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flows.commands._common import StageProgress
from mitk_ops.errors import BadInputError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``drape`` sub-command."""
    parser = subparsers.add_parser(
        "drape",
        description="Each terrain vertex gets the image that sees it finest (ground resolution "
        "and incidence), unoccluded by ray casting; seams are blended; the texture is a UV "
        "atlas of the images. Writes DIR/draped.glb and DIR/drape.json.",
    )
    parser.add_argument("terrain", type=Path, metavar="TERRAIN", help="GLB, PLY or OBJ mesh")
    parser.add_argument("images", nargs="+", type=Path, metavar="IMG",
                        help="PDS3 .IMG (camera model from the label), PNG or TIFF")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--cameras", type=Path, metavar="CAMS.json",
                        help="camera models of plain images (basename -> CAHV*)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def load_cameras(path: Path, images: list[Path]) -> dict[str, object]:
    """Camera models from a CAMS.json, by image basename (only those present)."""
    from flows.commands.stereo import camera_model_from_json, read_cameras_document

    document = read_cameras_document(path)
    return {image.name: camera_model_from_json(document[image.name], path, image.name)
            for image in images if image.name in document}


def run(args: argparse.Namespace) -> int:
    """Run ``mitk drape``; BadInputError propagates (exit 2)."""
    import numpy as np

    from flows.commands.stereo import read_image_and_model, write_outputs
    from mitk_ops import __version__
    from mitk_ops import drape as dr
    from mitk_ops.camera import from_record
    from mitk_ops.files import sha256_file
    from mitk_ops.mesh import read_mesh_file

    progress = StageProgress("drape", enabled=not args.quiet)
    if args.out.exists() and not args.out.is_dir():
        raise BadInputError("--out exists and is not a folder", args.out)
    terrain = read_mesh_file(args.terrain)
    given = load_cameras(args.cameras, args.images) if args.cameras else {}
    images, cameras = [], []
    for path in args.images:
        pixels, record = read_image_and_model(path)
        if path.name in given:
            cameras.append(given[path.name])
        elif record is not None:
            cameras.append(from_record(record))
        else:
            raise BadInputError("no camera model: give --cameras CAMS.json with an entry for "
                                f"{path.name!r}", path)
        images.append(pixels)
    progress("read")
    vertices = np.asarray(terrain.vertices, np.float64)
    result = dr.drape(vertices, np.asarray(terrain.faces, np.int64), images, cameras)
    textured = int((result.best_view >= 0).sum())
    if textured == 0:
        raise BadInputError("no terrain vertex is seen by any image (are the terrain and the "
                            "camera models in one frame, in metres?)", args.terrain)
    progress("draped")
    limits = dr.texture_limits(result)
    per_image = [{"path": str(p), **entry} for p, entry in zip(args.images, result.per_image(),
                                                                 strict=True)]
    document = {
        "algorithm_version": dr.ALGORITHM_VERSION,
        "mitk_version": __version__,
        "inputs": [{"path": str(p), "sha256": sha256_file(p)}
                   for p in [args.terrain, *args.images]]
        + ([{"path": str(args.cameras), "sha256": sha256_file(args.cameras)}]
           if args.cameras else []),
        "parameters": {"blend_band": dr.BLEND_BAND, "border_px": dr.BORDER_PX,
                       "feather_px": dr.FEATHER_PX},
        "terrain": {"vertices": int(len(vertices)), "faces": int(len(terrain.faces)),
                    "vertices_textured": textured,
                    "vertices_untextured": int(len(vertices) - textured)},
        "images": per_image,
        "atlas": {"shape": list(result.atlas.shape), "charts": result.charts,
                  "texture": f"DN stretched linearly between {limits[0]:.1f} and "
                             f"{limits[1]:.1f}"},
        "outputs": ["draped.glb", "drape.json"],
    }
    files = {"draped.glb": dr.export_glb(result, limits),
             "drape.json": (json.dumps(document, indent=2) + "\n").encode()}
    write_outputs(args.out, files)
    print(f"{args.terrain.name}: {textured} of {len(vertices)} vertices textured by "
          f"{sum(1 for e in per_image if e['vertices_textured'])} of {len(images)} images "
          f"-> {args.out}")
    return 0

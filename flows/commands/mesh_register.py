"""``mitk mesh-register MESH... --out DIR [--fixed K] [--manual TRANSFORMS.yaml]``: a mosaic of
MI stereo meshes.

Registers the meshes (GLB, PLY, OBJ: e.g. the ``mesh.glb`` of ``mitk stereo``, each in the
site frame through the arm's camera pose) into the frame of mesh K (`mitk_ops.mosaic`) and
writes ``DIR/poses.json`` (``{"fixed": K, "meshes": [{"path", "transform", "confidence",
"reliable", "flags", "uncertainty_um", "source"}], "pairs": [...]}`` in input order; a
transform is the 4x4 from the mesh's coordinates to the mosaic frame, metres) and
``DIR/mosaic.glb`` (every mesh placed, textures kept, one node per input). A manual transforms
YAML (`mitk_ops.mosaic.read_manual_transforms`) seeds or overrides poses. The pairs of
textured meshes are refined photometrically too (each pair's gain and offset fitted: each
texture has its own 8-bit stretch): a GLB's or OBJ's texture image is sampled itself
(`mitk_ops.mesh.texture_image`), a PLY's vertex colours give each vertex its grey level
(`mitk_ops.mesh.vertex_grey_levels`); ``--geometry-only`` leaves the textures out. Each mesh's
entry says whether it was ``textured``.

Everything is computed first and written to a temporary folder beside DIR, then moved in.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flows.commands._common import StageProgress
from mitk_ops.errors import BadInputError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``mesh-register`` sub-command."""
    parser = subparsers.add_parser(
        "mesh-register",
        description="Pairwise robust point-to-plane ICP from the arm poses (FPFH + RANSAC when "
        "the start is far), a multiway pose graph over loops, a confidence per mesh from the "
        "predicted error of its pose. Writes DIR/poses.json and DIR/mosaic.glb.",
    )
    parser.add_argument("meshes", nargs="+", type=Path, metavar="MESH",
                        help="GLB, PLY or OBJ meshes, metres")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--fixed", type=int, default=0, metavar="K",
                        help="index of the mesh whose pose is kept (default 0)")
    parser.add_argument("--manual", type=Path, default=None, metavar="TRANSFORMS.yaml",
                        help="hand-given poses that seed or override the registration")
    parser.add_argument("--geometry-only", action="store_true",
                        help="ignore the meshes' textures (by default a mesh's texture image, "
                        "or else its vertex colours, refines its overlaps photometrically)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``mitk mesh-register``; BadInputError propagates (exit 2)."""
    import numpy as np

    from flows.commands.stereo import write_outputs
    from mitk_ops import __version__
    from mitk_ops import mosaic as mo
    from mitk_ops.files import sha256_file
    from mitk_ops.mesh import mesh_photometry, read_mesh_file

    progress = StageProgress("mesh-register", enabled=not args.quiet)
    if args.out.exists() and not args.out.is_dir():
        raise BadInputError("--out exists and is not a folder", args.out)
    if len(args.meshes) < 2:
        raise BadInputError("give at least two meshes to register")
    if not 0 <= args.fixed < len(args.meshes):
        raise BadInputError(f"--fixed {args.fixed} is not among the {len(args.meshes)} meshes")
    meshes = [read_mesh_file(path) for path in args.meshes]
    names = [p.name for p in args.meshes]
    manual = mo.read_manual_transforms(args.manual, names) if args.manual else None
    progress("read")
    arrays = []
    for path, mesh in zip(args.meshes, meshes, strict=True):
        vertices = np.asarray(mesh.vertices, np.float64)
        if len(vertices) < 100 or not np.isfinite(vertices).all():
            raise BadInputError("mesh needs at least 100 finite vertices", path)
        arrays.append((vertices, np.asarray(mesh.faces, np.int64)))
    # a texture image where the mesh has one (finer than its vertices), else vertex colours
    photometry = [(None, None) if args.geometry_only else mesh_photometry(mesh)
                  for mesh in meshes]
    textures, colors = zip(*photometry, strict=True)
    result = mo.register_meshes(arrays, colors=colors, textures=textures, fixed=args.fixed,
                                manual=manual, progress=progress.stage("pairs"))
    progress("registered")
    document = {
        "fixed": args.fixed,
        "algorithm_version": mo.ALGORITHM_VERSION,
        "mitk_version": __version__,
        "inputs": [{"path": str(p), "sha256": sha256_file(p)} for p in args.meshes]
        + ([{"path": str(args.manual), "sha256": sha256_file(args.manual)}]
           if args.manual else []),
        "parameters": {"fixed": args.fixed, "manual": str(args.manual) if args.manual else None,
                       "max_uncertainty_um": mo.DEFAULT_MAX_UNCERTAINTY_M * 1e6,
                       "geometry_only": args.geometry_only},
        "meshes": [{"path": str(path), **pose.as_dict(),
                    "textured": texture is not None or color is not None}
                   for path, pose, texture, color in zip(args.meshes, result.poses, textures,
                                                         colors, strict=True)],
        "pairs": result.as_dict()["pairs"],
        "outputs": ["poses.json", "mosaic.glb"],
    }
    files = {"mosaic.glb": mo.mosaic_glb(meshes, [p.transform for p in result.poses], names),
             "poses.json": (json.dumps(document, indent=2) + "\n").encode()}
    write_outputs(args.out, files)
    flagged = [i for i, pose in enumerate(result.poses) if not pose.reliable]
    for i in flagged:
        progress.warn(f"{names[i]}: LOW CONFIDENCE ({'; '.join(result.poses[i].flags)})")
    print(f"{len(meshes)} meshes registered to {names[args.fixed]} over {len(result.pairs)} "
          f"overlapping pairs, {len(meshes) - len(flagged)} confident"
          f"{f', {len(flagged)} flagged (see poses.json)' if flagged else ''} -> {args.out}")
    return 0

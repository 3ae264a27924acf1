"""Pancam/Navcam terrain products in a downlink: a mesh file and a ``*.terrain.json`` beside it.

A terrain arrives as a triangle mesh (PLY, OBJ, GLB, glTF, STL, OFF; metres) in some rover or
site frame, and a small JSON naming it::

    {"rover": "opportunity", "sol": 5104, "mesh": "terrain.ply", "camera": "NAVCAM",
     "reference_frame": "ROVER_FRAME", "reference_index": [12, 35], "terrain_id": "..."}

``mesh`` is relative to the JSON's folder; ``reference_frame`` / ``reference_index`` are
those of the MER camera models (``SITE_FRAME`` needs the site only, ``ROVER_FRAME`` site and
drive); ``camera`` and ``terrain_id`` are optional (default id:
``<rover>-sol<NNNN>-terrain-<json stem>``). The MI images whose camera models are in that frame
are draped on it (`mitk_ops.drape`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from mitk_ops.errors import BadInputError

__all__ = ["TERRAIN_SUFFIX", "MESH_SUFFIXES", "TerrainDescriptor", "frame_key",
           "read_terrain_descriptor", "terrain_files"]

TERRAIN_SUFFIX = ".terrain.json"
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")


@dataclass(frozen=True)
class TerrainDescriptor:
    """A parsed ``*.terrain.json``."""

    path: Path
    mesh: Path
    rover: str
    sol: int
    frame: str
    camera: str | None
    terrain_id: str


def frame_key(reference_frame: str | None, reference_index) -> str:
    """The frame a camera model or terrain is in, as text: ``"ROVER_FRAME(12,35)"``.

    Only the indices that move the frame count: the site for ``SITE_FRAME``, site and drive
    otherwise (as the sorter groups images, `mitk_ops.stacks`).
    """
    name = (reference_frame or "").upper()
    depth = 1 if name == "SITE_FRAME" else 2
    index = [int(k) for k in list(reference_index or [])[:depth]]
    return f"{name}({','.join(str(k) for k in index)})"


def read_terrain_descriptor(path: str | Path) -> TerrainDescriptor:
    """Read and check a ``*.terrain.json``.

    Raises
    ------
    BadInputError
        Not JSON, a field missing or of the wrong type, or the mesh file absent.
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BadInputError(f"not a readable terrain JSON ({exc})", path) from exc
    if not isinstance(document, dict):
        raise BadInputError("a terrain JSON must be an object", path)
    missing = [k for k in ("rover", "sol", "mesh", "reference_frame", "reference_index")
               if k not in document]
    if missing:
        raise BadInputError(f"terrain JSON lacks {', '.join(missing)}", path)
    index = document["reference_index"]
    if not isinstance(index, list) or not index or not all(isinstance(k, int) for k in index):
        raise BadInputError("reference_index must be a list of integers", path)
    if not isinstance(document["sol"], int) or document["sol"] < 0:
        raise BadInputError("sol must be a non-negative integer", path)
    mesh = path.parent / str(document["mesh"])
    if mesh.suffix.lower() not in MESH_SUFFIXES:
        raise BadInputError(f"mesh {mesh.name!r} is not one of {', '.join(MESH_SUFFIXES)}", path)
    if not mesh.is_file():
        raise BadInputError(f"its mesh {mesh.name!r} is not beside it", path)
    rover, sol = str(document["rover"]).lower(), int(document["sol"])
    stem = path.name[: -len(TERRAIN_SUFFIX)]
    terrain_id = str(document.get("terrain_id") or f"{rover}-sol{sol:04d}-terrain-{stem}")
    return TerrainDescriptor(path=path, mesh=mesh, rover=rover, sol=sol,
                             frame=frame_key(document["reference_frame"], index),
                             camera=document.get("camera"), terrain_id=terrain_id)


def terrain_files(folder: str | Path) -> tuple[list[Path], set[Path]]:
    """The ``*.terrain.json`` files of a downlink folder (recursively, hidden ones skipped),
    and every file they claim (themselves and the meshes they name), resolved."""
    folder = Path(folder)
    descriptors = sorted(p for p in folder.rglob(f"*{TERRAIN_SUFFIX}")
                         if not any(part.startswith(".") for part in p.relative_to(folder).parts))
    claimed = set()
    for path in descriptors:
        claimed.add(path.resolve())
        try:
            mesh = json.loads(path.read_text()).get("mesh")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(mesh, str):
            claimed.add((path.parent / mesh).resolve())
    return descriptors, claimed

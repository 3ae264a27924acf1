"""Loading a stack of image files given by a user: pixels, names, reference and distances.

PDS3 products carry a camera model: the camera displacement along the optical axis orders
them and picks the reference (the farthest, docs/design.md). Plain PNG/TIFF files have no
metadata: the first file is the reference unless the caller says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.imageio import PDS_SUFFIXES, read_image


@dataclass
class LoadedStack:
    """Images of one stack as given on the command line (input order kept).

    Attributes
    ----------
    images : list of (H, W) float32
    paths : list of Path
    reference_index : int
    axis_displacement_mm : list of float or None
        Camera displacement towards the target along the reference's axis (reference = 0),
        from the camera models; None for plain image files.
    """

    images: list[np.ndarray]
    paths: list[Path]
    reference_index: int
    axis_displacement_mm: list[float] | None

    @property
    def names(self) -> list[str]:
        return [str(p) for p in self.paths]

    @property
    def camera_distances_mm(self) -> list[float] | None:
        """Camera-to-target distances up to a common constant (only differences matter)."""
        if self.axis_displacement_mm is None:
            return None
        return [-d for d in self.axis_displacement_mm]


def load_stack(paths: list[str | Path], reference: int | None = None) -> LoadedStack:
    """Read every file of a stack and choose its reference.

    Parameters
    ----------
    paths : list of str or Path
        PDS3 products, PNG or TIFF files of one target.
    reference : int, optional
        Index (into `paths`) of the reference image; default: the farthest camera when all
        files carry camera models, else the first file.

    Raises
    ------
    BadInputError
        Unreadable file (named), fewer than 2 images, sizes that differ, bad reference index.
    """
    paths = [Path(p) for p in paths]
    for path in paths:  # before counting: an unmatched shell pattern arrives as itself
        if path.is_dir():
            raise BadInputError("is a folder: name its image files (e.g. DIR/*.tif)", path)
        if not path.exists():
            raise BadInputError("no such file", path)
    if len(paths) < 2:
        raise BadInputError(
            f"a stack needs at least 2 images, got {len(paths)}", paths[0] if paths else None
        )
    images, models = [], []
    for path in paths:
        if path.suffix.lower() in PDS_SUFFIXES:
            from mitk_ops.pds import read_product

            pixels, record = read_product(path)
            images.append(np.asarray(pixels, np.float32))
            models.append(record.camera_model)
        else:
            images.append(read_image(path))
            models.append(None)
    shape = images[0].shape
    for path, image in zip(paths, images, strict=True):
        if image.shape != shape:
            raise BadInputError(
                f"image is {image.shape[1]}x{image.shape[0]} px but {paths[0].name} is "
                f"{shape[1]}x{shape[0]}: a stack must have one size",
                path,
            )
    displacement = None
    if all(m is not None for m in models):
        from mitk_ops.camera import from_record

        cams = [from_record(m) for m in models]
        axis = cams[0].A / np.linalg.norm(cams[0].A)
        # CAHVOR C is in metres; positive = moved towards the target along the axis
        displacement = [float((c.C - cams[0].C) @ axis) * 1000.0 for c in cams]
    if reference is None:
        reference = int(np.argmin(displacement)) if displacement is not None else 0
    if not 0 <= reference < len(paths):
        raise BadInputError(f"--reference {reference} is out of range 0..{len(paths) - 1}")
    if displacement is not None:
        displacement = [d - displacement[reference] for d in displacement]
    return LoadedStack(images, paths, reference, displacement)

"""Simulated downlinks for the 3-D branch's second part: a mosaic of MI stereo pairs and a
terrain with MI images of it, written as a downlink (PDS3 products with camera models in their
labels, a terrain mesh with its ``*.terrain.json``), with their ground truth.

`write_stereo_mosaic` writes `mitk_ops.simulate_stereo.simulate_stereo_mosaic`'s pairs with
the arm's camera models (each station's pose 1 mm / 2 deg off), moved to `MOSAIC_SPOT_M` of
the rover frame; `write_terrain_scene` writes `mitk_ops.simulate_drape.simulate_drape`'s four
MI images and its terrain mesh where a given MI camera looks (docs/mosaic.md).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mitk_ops import names
from mitk_ops.camera import CAHV
from mitk_ops.pds_write import write_product

__all__ = ["MOSAIC_SPOT_M", "SITE", "POSITION", "write_stereo_mosaic", "write_terrain_scene"]

#: Where a simulated mosaic's world origin is put in the rover frame, m.
MOSAIC_SPOT_M = np.array([0.9, 0.4, 0.2])
#: The rover frame's site and drive (position) of the simulated products.
SITE, POSITION = 12, 34


def _write_frame(folder: Path, image: np.ndarray, record: Any, *, rover: str, sol: int,
                 seconds: float, sequence_id: str, position: int, counter: int) -> str:
    """One MI product; its path relative to `folder`."""
    sclk = names.sclk_in_sol(rover, sol, seconds)
    stem = names.format_filename(rover=rover, camera="MI", sclk=sclk, site=SITE,
                                 position=position, sequence_id=sequence_id)
    rel = f"{rover}/sol{sol:04d}/{stem}.IMG"
    write_product(folder / rel, np.asarray(image), rover=rover, sol=sol, sclk=sclk,
                  sequence_id=sequence_id, site=SITE, position=position,
                  idd_counter=counter, camera_model=record)
    return rel


def write_stereo_mosaic(
    folder: str | Path,
    sim: Any = None,
    *,
    stations: list[int] | None = None,
    rover: str = "opportunity",
    sol: int = 5104,
    seed: int = 0,
    overlap: tuple[float, float] = (0.5, 0.25),
    binning: int = 4,
    sequence_id: str = "p2952",
):
    """Write a simulated 2 x 2 mosaic of MI stereo pairs as PDS3 products, the arm's camera
    models in their labels.

    Parameters
    ----------
    folder : str or Path
    sim : SimulatedStereoMosaic, optional
        Write these pairs (e.g. one pair of a mosaic whose others came earlier); default
        simulate one from `seed`, `overlap` and `binning`.
    stations : list of int, optional
        Which stations to write (default all four); a station's clock is fixed by its index,
        so pairs written in separate downlinks sort as if they had come together.
    rover, sol, sequence_id
        Of the products.

    Returns
    -------
    members : list of str
        The files written, relative to `folder`, station by station (left, right).
    sim : SimulatedStereoMosaic
        Its world frame is the rover frame minus `MOSAIC_SPOT_M`.
    """
    from mitk_ops.simulate_stereo import simulate_stereo_mosaic

    folder = Path(folder)
    if sim is None:
        sim = simulate_stereo_mosaic(seed=seed, overlap=overlap, binning=binning)
    stations = list(range(len(sim.pairs))) if stations is None else stations
    members = []
    for k in stations:
        for side, (image, model) in enumerate(zip(sim.pairs[k], sim.reported_models[k],
                                                  strict=True)):
            moved = CAHV(model.C + MOSAIC_SPOT_M, model.A, model.H, model.V)
            counter = 2 * k + side
            record = moved.to_record(reference_frame="ROVER_FRAME",
                                     reference_index=[SITE, POSITION, counter, 0, 0])
            members.append(_write_frame(folder, image, record, rover=rover, sol=sol,
                                        seconds=52000 + 120 * k + 60 * side,
                                        sequence_id=sequence_id, position=POSITION,
                                        counter=counter))
    return members, sim


def write_terrain_scene(
    folder: str | Path,
    camera: Any,
    *,
    rover: str = "opportunity",
    sol: int = 5104,
    seed: int = 0,
    spacing_mm: float = 1.0,
    sequence_id: str = "p2953",
    position: int = POSITION + 1,
):
    """Write a simulated terrain where `camera` looks as a terrain product (``terrain.ply`` +
    ``terrain.terrain.json``, `mitk_ops.terrain`) and its four MI images as PDS3 products whose
    labels carry their CAHVOR models, all in the rover frame of (`SITE`, `position`).

    Parameters
    ----------
    folder : str or Path
    camera : CAHV family
        A real MI model (e.g. from a label of tests/data/mer/); its frame is the terrain's.
    rover, sol, seed, spacing_mm, sequence_id, position

    Returns
    -------
    members : list of str
        The files written, relative to `folder`: the four images, the mesh, the JSON.
    sim : SimulatedDrape
    """
    import trimesh

    from mitk_ops.simulate_drape import simulate_drape

    folder = Path(folder)
    sim = simulate_drape(camera, seed=seed, spacing_mm=spacing_mm)
    members = []
    for k, (image, model) in enumerate(zip(sim.images, sim.cameras, strict=True)):
        record = model.to_record(reference_frame="ROVER_FRAME",
                                 reference_index=[SITE, position, k, 0, 0])
        members.append(_write_frame(folder, image, record, rover=rover, sol=sol,
                                    seconds=53000 + 60 * k, sequence_id=sequence_id,
                                    position=position, counter=k))
    mesh_rel = f"{rover}/sol{sol:04d}/terrain.ply"
    (folder / mesh_rel).write_bytes(trimesh.Trimesh(sim.vertices, sim.faces, process=False)
                                    .export(file_type="ply"))
    descriptor = {"rover": rover, "sol": sol, "mesh": "terrain.ply", "camera": "NAVCAM",
                  "reference_frame": "ROVER_FRAME", "reference_index": [SITE, position]}
    json_rel = f"{rover}/sol{sol:04d}/terrain.terrain.json"
    (folder / json_rel).write_text(json.dumps(descriptor, indent=2) + "\n")
    return members + [mesh_rel, json_rel], sim

"""Simulated downlinks: folders of MER PDS3 products with known stacks, for the demo, the
tests and the benches.

`write_demo_downlink` simulates focus stacks of textured rocks (`mitk_ops.simulate`) and writes
every image as a real MER PDS3 product (`mitk_ops.pds_write`): MER file names, sols and
clocks of Opportunity and Spirit, and a CAHVOR camera model per image whose centre C moves
along the axis A from image to image (with the simulated arm's lateral and pointing error), as
the MI's focus stacks do, so that `mitk_ops.stacks` sorts them into focus stacks and reads the
camera distances from the labels. One product has a corrupted label: it must be quarantined.
`write_stereo_pair` and `write_stereo_stack` add MI stereo pairs (`mitk_ops.simulate_stereo`),
`write_stereo_mosaic` a 2 x 2 mosaic of pairs, and `write_terrain_scene` a terrain mesh with
the MI images that look at it (`mitk_ops.simulate_drape`, docs/mosaic.md).

`write_synthetic_downlink` writes small products of random texture in every arrangement the
sorter must tell apart (focus stacks, singles, stereo pairs, mosaics, Pancam, detached labels,
plain images) and every kind of bad file, with the truth to check the sorter against.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mitk_ops import names
from mitk_ops.camera import CAHVOR
from mitk_ops.imageio import write_png
from mitk_ops.pds_write import mi_like_camera_model, write_product
from mitk_ops.simulate import SimulatedStack, simulate_stack

__all__ = ["DEMO_SOLS", "DemoStack", "DemoDownlink", "write_demo_downlink", "write_stereo_pair",
           "write_stereo_stack", "SyntheticDownlink", "write_synthetic_downlink",
           "write_stereo_mosaic", "write_terrain_scene", "PAIRS_SPOT_M", "mi_file_name",
           "corrupt_label"]

#: First sol of each rover in the demo (real mission sols, so names and clocks are real).
DEMO_SOLS = {"opportunity": 5104, "spirit": 710}
_ROVERS = ("opportunity", "spirit")
_SITE, _POSITION = 12, 34
#: Where the simulated stereo pairs' and mosaics' world origin is put in the rover frame, m.
PAIRS_SPOT_M = np.array([0.9, 0.4, 0.2])


@dataclass
class DemoStack:
    """One simulated stack of the demo downlink.

    Attributes
    ----------
    rover, sol, sequence_id : str, int, str
    members : list of str
        Product paths relative to the downlink folder, far to near (the simulator's order:
        member 0 is the reference).
    shadow_images : tuple of int
        Members with a simulated cast shadow.
    truth : SimulatedStack or None
        The simulation with its ground truth (``keep_truth=True``).
    """

    rover: str
    sol: int
    sequence_id: str
    members: list[str]
    shadow_images: tuple[int, ...] = ()
    truth: SimulatedStack | None = None


@dataclass
class DemoDownlink:
    """What `write_demo_downlink` wrote."""

    folder: Path
    stacks: list[DemoStack] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)

    @property
    def sols(self) -> list[tuple[str, int]]:
        return sorted({(s.rover, s.sol) for s in self.stacks})


def mi_file_name(rover: str, sol: int, seconds: float, sequence_id: str, *,
                 filter: str = "2", ext: str = ".IMG", position: int | None = None) -> str:
    """The MER file name of an MI product taken `seconds` into `sol` at the simulated
    downlinks' site and `position` (default theirs).

    Examples
    --------
    >>> mi_file_name("opportunity", 5104, 30000, "p2901")
    '1M581279073EFF1234P2901M2M1.IMG'
    """
    stem = names.format_filename(
        rover=rover,
        camera="MI",
        sclk=names.sclk_in_sol(rover, sol, seconds),
        site=_SITE,
        position=_POSITION if position is None else position,
        sequence_id=sequence_id,
        filter=filter,
    )
    return stem + ext


def corrupt_label(blob: bytes, rng: np.random.Generator) -> bytes:
    """`blob` (an attached-label PDS3 product) with 300 bytes of its label overwritten by
    noise: a product the reader must quarantine."""
    damaged = bytearray(blob)
    damaged[600:900] = rng.integers(0, 256, 300, dtype=np.uint8).tobytes()
    return bytes(damaged)


def write_demo_downlink(
    folder: str | Path,
    *,
    n_rovers: int = 2,
    n_sols: int = 2,
    n_stacks: int = 5,
    n_images: int = 4,
    binning: int = 2,
    relief_mm: float = 8.0,
    shadow_stacks: int = 1,
    seed: int = 0,
    keep_truth: bool = False,
) -> DemoDownlink:
    """Simulate a downlink of MI focus stacks as MER PDS3 products, plus one corrupt file.

    Parameters
    ----------
    folder : str or Path
        The inbox to write (created; should be empty).
    n_rovers : {1, 2}
        Opportunity, then Spirit.
    n_sols : int
        Consecutive sols per rover, from `DEMO_SOLS`.
    n_stacks : int
        Stacks in all, dealt round-robin over the rovers' sols.
    n_images : int
        Images per stack.
    binning : int
        1 gives full 1024x1024 MI frames; 2 gives 512x512 (the demo's default), 4 256x256.
    relief_mm : float
        Relief of the simulated rocks.
    shadow_stacks : int
        How many stacks (from the second on) have a cast shadow on one image.
    seed : int
        Stack k is simulated with seed ``seed + k``.
    keep_truth : bool
        Keep each `SimulatedStack` (with its ground truth) in the result.

    Returns
    -------
    DemoDownlink
    """
    if not 1 <= n_rovers <= len(_ROVERS):
        raise ValueError(f"n_rovers must be 1 or 2, got {n_rovers}")
    if n_sols < 1 or n_stacks < 1 or n_images < 2:
        raise ValueError("need n_sols >= 1, n_stacks >= 1 and n_images >= 2")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    slots = [(rover, DEMO_SOLS[rover] + s) for s in range(n_sols) for rover in _ROVERS[:n_rovers]]
    demo = DemoDownlink(folder=folder)
    size = 1024 // binning
    for k in range(n_stacks):
        rover, sol = slots[k % len(slots)]
        shadow = (1,) if 1 <= k <= shadow_stacks else ()
        sim = simulate_stack(
            n_images=n_images,
            relief_mm=relief_mm,
            binning=binning,
            seed=seed + k,
            shadow_images=shadow,
        )
        sequence_id = f"p{2901 + k}"
        # Each stack on its own spot of the rover frame, 10 cm apart.
        base_m = np.array([0.9, -0.1 + 0.1 * k, 0.2])
        members = []
        for i, image in enumerate(sim.images):
            # The MI shoots far to near or near to far; write near to far (clock order).
            seconds = 30000 + 900 * k + 60 * (n_images - 1 - i)
            rel = f"{rover}/sol{sol:04d}/{mi_file_name(rover, sol, seconds, sequence_id)}"
            rotation = sim.rotations[i]  # world -> camera; the simulator's world = rover axes
            model = mi_like_camera_model(
                base_m + np.asarray(sim.camera_centres_mm[i]) / 1000.0,
                axis=rotation[2],
                right=rotation[0],
                size=size,
                reference_index=[_SITE, _POSITION, i, 0, 0],
            )
            write_product(
                folder / rel,
                np.asarray(image),
                rover=rover,
                sol=sol,
                sclk=names.sclk_in_sol(rover, sol, seconds),
                sequence_id=sequence_id,
                site=_SITE,
                position=_POSITION,
                idd_counter=i,
                camera_model=model,
            )
            members.append(rel)
        demo.stacks.append(
            DemoStack(
                rover=rover,
                sol=sol,
                sequence_id=sequence_id,
                members=members,
                shadow_images=shadow,
                truth=sim if keep_truth else None,
            )
        )
    demo.corrupt.append(_write_corrupt(folder, demo.stacks[0], seed))
    return demo


def write_stereo_pair(
    folder: str | Path,
    *,
    rover: str = "opportunity",
    sol: int | None = None,
    seed: int = 0,
    binning: int = 2,
    sequence_id: str = "p2950",
):
    """Simulate an MI stereo pair (`mitk_ops.simulate_stereo`) and write it as two PDS3
    products whose labels carry the arm's camera models (right camera 1 mm off).

    Returns
    -------
    members : list of str
        The two files, relative to `folder` (left first, in clock order).
    pair : SimulatedStereoPair
        The pair with its ground truth (world frame = the rover frame shifted by the pair's
        spot, see below).
    """
    from mitk_ops.simulate_stereo import simulate_stereo_pair

    folder = Path(folder)
    sol = DEMO_SOLS[rover] if sol is None else sol
    pair = simulate_stereo_pair(seed=seed, binning=binning)
    frames = [(pair.left, pair.left_model, 50000, 0),
              (pair.right, pair.right_model_arm, 50060, 1)]
    return _write_mi_frames(folder, frames, rover, sol, sequence_id), pair


def write_stereo_stack(
    folder: str | Path,
    *,
    rover: str = "opportunity",
    sol: int | None = None,
    seed: int = 0,
    binning: int = 2,
    n_images: int = 5,
    relief_mm: float = 14.0,
    sequence_id: str = "p2951",
):
    """Simulate a focus stack with a stereo partner (`mitk_ops.simulate_stereo.
    simulate_stereo_stack`) and write it as PDS3 products of one sequence: the stack at the
    left station (near to far in clock order), then the right image (arm's model, 1 mm off).

    Returns
    -------
    members : list of str
        The files, relative to `folder`: the stack far to near, then the right image.
    sim : SimulatedStereoStack
        With its ground truth (world frame = the rover frame shifted as `write_stereo_pair`).
    """
    from mitk_ops.simulate_stereo import simulate_stereo_stack

    folder = Path(folder)
    sol = DEMO_SOLS[rover] if sol is None else sol
    sim = simulate_stereo_stack(seed=seed, n_images=n_images, relief_mm=relief_mm,
                                binning=binning)
    n = len(sim.stack)
    frames = [(image, model, 50000 + 60 * (n - 1 - k), k)
              for k, (image, model) in enumerate(zip(sim.stack, sim.stack_models, strict=True))]
    frames.append((sim.pair.right, sim.pair.right_model_arm, 50000 + 60 * n, n))
    return _write_mi_frames(folder, frames, rover, sol, sequence_id), sim


def _write_mi_frames(folder: Path, frames, rover: str, sol: int, sequence_id: str, *,
                     position: int = _POSITION, spot_m=None) -> list[str]:
    """Write (image, CAHV model in the simulator's frame, clock seconds, arm counter) as PDS3
    products of (`_SITE`, `position`), the models moved by `spot_m` into the rover frame
    (default `PAIRS_SPOT_M`); their paths, relative."""
    spot_m = PAIRS_SPOT_M if spot_m is None else np.asarray(spot_m, float)
    members = []
    for image, model, seconds, counter in frames:
        name = mi_file_name(rover, sol, seconds, sequence_id, position=position)
        rel = f"{rover}/sol{sol:04d}/{name}"
        record = model.to_record(reference_frame="ROVER_FRAME",
                                 reference_index=[_SITE, position, counter, 0, 0])
        record = record.model_copy(update={"C": (model.C + spot_m).tolist()})
        write_product(folder / rel, np.asarray(image), rover=rover, sol=sol,
                      sclk=names.sclk_in_sol(rover, sol, seconds), sequence_id=sequence_id,
                      site=_SITE, position=position, idd_counter=counter,
                      camera_model=record)
        members.append(rel)
    return members


def _write_corrupt(folder: Path, stack: DemoStack, seed: int) -> str:
    """A copy of a stack's first product under a new name, its label overwritten with noise."""
    rel = f"{stack.rover}/sol{stack.sol:04d}/{mi_file_name(stack.rover, stack.sol, 80000, 'p2999')}"
    blob = (folder / stack.members[0]).read_bytes()
    (folder / rel).write_bytes(corrupt_label(blob, np.random.default_rng(seed)))
    return rel


@dataclass
class SyntheticDownlink:
    """What `write_synthetic_downlink` wrote, with the truth to check a sorter against.

    Attributes
    ----------
    folder : Path
    stacks : list of (kind, members)
        Every expected stack: its kind and its member paths (relative to `folder`, in the
        expected order: far to near for focus stacks, clock order otherwise).
    quarantined : dict of str to str
        Relative path of every file that must be quarantined -> a word its reason contains.
    """

    folder: Path
    stacks: list[tuple[str, list[str]]] = field(default_factory=list)
    quarantined: dict[str, str] = field(default_factory=dict)


_AUTO = object()


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    return rng.integers(200, 4000, size=(size, size)).astype(np.uint16)


def write_synthetic_downlink(
    folder: str | Path, seed: int = 0, size: int = 64
) -> SyntheticDownlink:
    """Write a small downlink of MER-style products with known stacks and bad files.

    Contents: an Opportunity MI focus stack (5 images, taken near to far), a dust-cover-closed
    single, a stereo pair (10 mm baseline), a 3-tile mosaic (22 mm steps) on the next sol, a
    Pancam single; a Spirit focus stack with detached upper-case ``.IMG`` + ``.LBL`` labels and,
    on the next sol, two focus stacks 60 mm apart; a folder of plain PNG images. Bad files: a
    corrupt label, a truncated file, a re-sent duplicate, an MI image without camera model, an
    unknown camera letter, wrong SAMPLE_BITS, an image pointer past the end, another mission's
    product, a text file.

    Parameters
    ----------
    folder : str or Path
        Created if needed; should be empty.
    seed : int
        Pixel textures and small arm jitter.
    size : int
        Image side, px.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth = SyntheticDownlink(folder=folder)
    down = np.array([0.0, 0.0, 1.0])
    east = np.array([1.0, 0.0, 0.0])
    north = np.array([0.0, 1.0, 0.0])

    def mi(rel: str, rover: str, sol: int, seconds: float, center, **kw) -> str:
        site, position = kw.pop("site", 12), kw.pop("position", 34)
        rmc = [site, position, kw.pop("idd_counter", 0), 0, 0]
        model = kw.pop("camera_model", _AUTO)
        if model is _AUTO:
            model = mi_like_camera_model(center, down, east, size, reference_index=rmc)
        target = folder / rel
        write_product(
            target,
            _texture(rng, size),
            rover=rover,
            sol=sol,
            sclk=names.sclk_in_sol(rover, sol, seconds),
            site=site,
            position=position,
            idd_counter=rmc[2],
            camera_model=model,
            idd_joint_angles=rng.normal(0, 1, 5),
            **kw,
        )
        return rel

    def name(rover: str, sol: int, seconds: float, seq: str, cover: str = "2", ext=".IMG"):
        return mi_file_name(rover, sol, seconds, seq, filter=cover, ext=ext)

    def jitter() -> np.ndarray:
        return rng.normal(0, 5e-5, 3) * np.array([1, 1, 0])  # 0.05 mm lateral arm noise

    opp, spi = "opportunity", "spirit"
    base = np.array([0.9, -0.1, 0.2])
    # A: focus stack moving 3 mm per step toward the target, taken near to far
    focus = []
    for step in range(5):
        t = 40000 + (4 - step) * 60
        focus.append(
            mi(
                name(opp, 5104, t, "P2907"),
                opp,
                5104,
                t,
                base + step * 0.003 * down + jitter(),
                sequence_id="p2907",
                idd_counter=step,
            )
        )
    truth.stacks.append(("focus", focus))
    # B: dust cover closed, same sequence: a single
    t = 39000
    truth.stacks.append(
        (
            "single",
            [
                mi(
                    name(opp, 5104, t, "P2907", "1"),
                    opp,
                    5104,
                    t,
                    base - 0.003 * down,
                    sequence_id="p2907",
                    filter_name="MI_CLOSED",
                )
            ],
        )
    )
    # C: stereo pair, 10 mm lateral baseline (a third of the field)
    pair = [
        mi(
            name(opp, 5104, 41000 + 30 * k, "P2936"),
            opp,
            5104,
            41000 + 30 * k,
            base + 0.02 * north + k * 0.010 * east,
            sequence_id="p2936",
        )
        for k in range(2)
    ]
    truth.stacks.append(("stereo", pair))
    # D: mosaic of 3 tiles 22 mm apart on the next sol
    tiles = [
        mi(
            name(opp, 5105, 30000 + 30 * k, "P2938").lower(),
            opp,
            5105,
            30000 + 30 * k,
            base + k * 0.022 * east,
            sequence_id="p2938",
        )
        for k in range(3)
    ]
    truth.stacks.append(("mosaic", tiles))
    # G: a Pancam frame
    pancam = CAHVOR.from_pinhole(
        [0.46, -0.15, -1.2],
        np.stack([east, down, -north]),
        3625 * size / 1024,
        3625 * size / 1024,
        (size - 1) / 2,
        (size - 1) / 2,
        R=[0.001, 0.004, -0.057],
    )
    t = 42000
    stem = names.format_filename(
        rover=opp,
        camera="PANCAM",
        sclk=names.sclk_in_sol(opp, 5104, t),
        product_type="RSD",
        site=12,
        position=34,
        sequence_id="P2398",
        eye="L",
        filter="2",
    )
    rel = f"pancam/{stem}.IMG"
    write_product(
        folder / rel,
        _texture(rng, size),
        rover=opp,
        sclk=names.sclk_in_sol(opp, 5104, t),
        instrument="PANCAM_LEFT",
        sequence_id="p2398",
        product_type="RSD",
        site=12,
        position=34,
        filter_name="PANCAM_L2_753NM",
        filter_number=2,
        camera_model=pancam.to_record(
            reference_frame="ROVER_FRAME", reference_index=[12, 34, 0, 0, 0]
        ),
    )
    truth.stacks.append(("single", [rel]))
    # E: Spirit focus stack with detached labels (X.IMG + X.LBL)
    sbase = np.array([1.1, 0.05, 0.15])
    truth.stacks.append(
        (
            "focus",
            [
                mi(
                    "spirit/" + name(spi, 710, 50000 + 60 * k, "P2977"),
                    spi,
                    710,
                    50000 + 60 * k,
                    sbase + k * 0.004 * down + jitter(),
                    sequence_id="p2977",
                    detached=True,
                    idd_counter=k,
                )
                for k in range(4)
            ],
        )
    )
    # F: two focus stacks 60 mm apart (two targets), same sequence and sol
    for station in range(2):
        members = [
            mi(
                "spirit/" + name(spi, 711, 20000 + 600 * station + 60 * k, "P2977"),
                spi,
                711,
                20000 + 600 * station + 60 * k,
                sbase + station * 0.06 * east + k * 0.003 * down + jitter(),
                sequence_id="p2977",
            )
            for k in range(3)
        ]
        truth.stacks.append(("focus", members))
    # P: plain images of one target, in natural name order
    plain = []
    for k in (1, 2, 10):
        rel = f"plain/target_a/img_{k}.png"
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        write_png(folder / rel, _texture(rng, size))
        plain.append(rel)
    truth.stacks.append(("focus", plain))

    # --- bad files ---
    bad = folder / "bad"
    t = 43000
    corrupt = mi("bad/" + name(opp, 5104, t, "P2907"), opp, 5104, t, base, sequence_id="p2907")
    (folder / corrupt).write_bytes(corrupt_label((folder / corrupt).read_bytes(), rng))
    truth.quarantined[corrupt] = "label"
    t += 60
    truncated = mi("bad/" + name(opp, 5104, t, "P2907"), opp, 5104, t, base, sequence_id="p2907")
    blob = (folder / truncated).read_bytes()
    (folder / truncated).write_bytes(blob[: len(blob) - size * size])
    truth.quarantined[truncated] = "truncated"
    duplicate = "resent/" + Path(focus[2]).name
    (folder / duplicate).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(folder / focus[2], folder / duplicate)
    truth.quarantined[duplicate] = "duplicate"
    t += 60
    no_model = mi(
        "bad/" + name(opp, 5104, t, "P2907"),
        opp,
        5104,
        t,
        base,
        sequence_id="p2907",
        camera_model=None,
    )
    truth.quarantined[no_model] = "camera model"
    t += 60
    letter = name(opp, 5104, t, "P2907")
    letter = "bad/" + letter[0] + "X" + letter[2:]
    mi(letter, opp, 5104, t, base, sequence_id="p2907")
    truth.quarantined[letter] = "camera letter"
    t += 60
    bits = mi(
        "bad/" + name(opp, 5104, t, "P2907"),
        opp,
        5104,
        t,
        base,
        sequence_id="p2907",
        image_extra={"SAMPLE_BITS": 12},
    )
    truth.quarantined[bits] = "SAMPLE_BITS"
    t += 60
    past = mi(
        "bad/" + name(opp, 5104, t, "P2907"),
        opp,
        5104,
        t,
        base,
        sequence_id="p2907",
        extra={"^IMAGE": 100000},
    )
    truth.quarantined[past] = "past the end"
    other = "bad/other_mission.IMG"
    write_product(
        folder / other,
        _texture(rng, size),
        rover="sim",
        sol=1,
        sclk=1.0,
        extra={"INSTRUMENT_HOST_ID": "MRO"},
    )
    truth.quarantined[other] = "not a MER product"
    (bad / "README.txt").write_text("notes from the downlink operator\n")
    truth.quarantined["bad/README.txt"] = "not an image"
    return truth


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
        Its world frame is the rover frame minus `PAIRS_SPOT_M`.
    """
    from mitk_ops.simulate_stereo import simulate_stereo_mosaic

    folder = Path(folder)
    if sim is None:
        sim = simulate_stereo_mosaic(seed=seed, overlap=overlap, binning=binning)
    stations = list(range(len(sim.pairs))) if stations is None else stations
    frames = [(image, model, 52000 + 120 * k + 60 * side, 2 * k + side)
              for k in stations
              for side, (image, model) in enumerate(zip(sim.pairs[k], sim.reported_models[k],
                                                        strict=True))]
    return _write_mi_frames(folder, frames, rover, sol, sequence_id), sim


def write_terrain_scene(
    folder: str | Path,
    camera: Any,
    *,
    rover: str = "opportunity",
    sol: int = 5104,
    seed: int = 0,
    spacing_mm: float = 1.0,
    sequence_id: str = "p2953",
    position: int = _POSITION + 1,
):
    """Write a simulated terrain where `camera` looks as a terrain product (``terrain.ply`` +
    ``terrain.terrain.json``, `mitk_ops.terrain`) and its four MI images as PDS3 products whose
    labels carry their CAHVOR models, all in the rover frame of (the downlinks' site, `position`).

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
    frames = [(image, model, 53000 + 60 * k, k)
              for k, (image, model) in enumerate(zip(sim.images, sim.cameras, strict=True))]
    members = _write_mi_frames(folder, frames, rover, sol, sequence_id, position=position,
                               spot_m=np.zeros(3))
    mesh_rel = f"{rover}/sol{sol:04d}/terrain.ply"
    (folder / mesh_rel).write_bytes(trimesh.Trimesh(sim.vertices, sim.faces, process=False)
                                    .export(file_type="ply"))
    descriptor = {"rover": rover, "sol": sol, "mesh": "terrain.ply", "camera": "NAVCAM",
                  "reference_frame": "ROVER_FRAME", "reference_index": [_SITE, position]}
    json_rel = f"{rover}/sol{sol:04d}/terrain.terrain.json"
    (folder / json_rel).write_text(json.dumps(descriptor, indent=2) + "\n")
    return members + [mesh_rel, json_rel], sim

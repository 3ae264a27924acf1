"""The demo: a simulated multi-rover, multi-sol MI downlink, processed by the real flow.

`write_demo_downlink` simulates focus stacks of textured rocks (`mitk_ops.simulate`) and writes
every image as a real MER PDS3 product (`mitk_ops.pds_write`): MER file names, sols and
clocks of Opportunity and Spirit, and a CAHVOR camera model per image whose centre C moves
along the axis A from image to image (with the simulated arm's lateral and pointing error), as
the MI's focus stacks do, so that `mitk_ops.stacks` sorts them into focus stacks and reads the
camera distances from the labels. One product has a corrupted label: it must be quarantined.

`run_demo` writes that downlink next to the store and runs `flows.downlink.downlink_flow` on
it (embedded Prefect server by default), as ``mitk demo`` does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mitk_ops import names
from mitk_ops.pds_write import mi_like_camera_model, write_product
from mitk_ops.simulate import SimulatedStack, simulate_stack

__all__ = ["DEMO_SOLS", "DemoStack", "DemoDownlink", "write_demo_downlink",
           "write_stereo_pair", "write_stereo_stack", "run_demo"]

#: First sol of each rover in the demo (real mission sols, so names and clocks are real).
DEMO_SOLS = {"opportunity": 5104, "spirit": 710}
_ROVERS = ("opportunity", "spirit")
_SITE, _POSITION = 12, 34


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


def _file_name(rover: str, sol: int, seconds: float, sequence_id: str) -> str:
    stem = names.format_filename(
        rover=rover,
        camera="MI",
        sclk=names.sclk_in_sol(rover, sol, seconds),
        site=_SITE,
        position=_POSITION,
        sequence_id=sequence_id,
    )
    return stem + ".IMG"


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
            rel = f"{rover}/sol{sol:04d}/{_file_name(rover, sol, seconds, sequence_id)}"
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
    frames = [(pair.left, pair.left_model, 50000), (pair.right, pair.right_model_arm, 50060)]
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
    frames = [(image, model, 50000 + 60 * (n - 1 - k))
              for k, (image, model) in enumerate(zip(sim.stack, sim.stack_models, strict=True))]
    frames.append((sim.pair.right, sim.pair.right_model_arm, 50000 + 60 * n))
    return _write_mi_frames(folder, frames, rover, sol, sequence_id), sim


def _write_mi_frames(folder: Path, frames, rover: str, sol: int, sequence_id: str) -> list[str]:
    """Write (image, CAHV model in the simulator's frame, clock seconds) as PDS3 products with
    the models moved to the pairs' spot of the rover frame; their paths, relative."""
    from mitk_ops.camera import CAHV

    spot_m = np.array([0.9, 0.4, 0.2])  # the pairs' place in the rover frame
    members = []
    for k, (image, model, seconds) in enumerate(frames):
        rel = f"{rover}/sol{sol:04d}/{_file_name(rover, sol, seconds, sequence_id)}"
        moved = CAHV(model.C + spot_m, model.A, model.H, model.V)
        record = moved.to_record(reference_frame="ROVER_FRAME",
                                 reference_index=[_SITE, _POSITION, k, 0, 0])
        write_product(folder / rel, np.asarray(image), rover=rover, sol=sol,
                      sclk=names.sclk_in_sol(rover, sol, seconds), sequence_id=sequence_id,
                      site=_SITE, position=_POSITION, idd_counter=k, camera_model=record)
        members.append(rel)
    return members


def _write_corrupt(folder: Path, stack: DemoStack, seed: int) -> str:
    """A copy of a stack's first product under a new name, its label overwritten with noise."""
    rng = np.random.default_rng(seed)
    rel = f"{stack.rover}/sol{stack.sol:04d}/{_file_name(stack.rover, stack.sol, 80000, 'p2999')}"
    blob = bytearray((folder / stack.members[0]).read_bytes())
    blob[600:900] = rng.integers(0, 256, 300, dtype=np.uint8).tobytes()
    (folder / rel).write_bytes(bytes(blob))
    return rel


def run_demo(
    store: str | Path,
    *,
    inbox: str | Path | None = None,
    runner: str | None = None,
    workers: int | None = None,
    **sizes: Any,
) -> tuple[DemoDownlink, Any]:
    """Write the demo downlink (unless `inbox` already holds one) and run the downlink flow.

    Parameters
    ----------
    store : str or Path
        The product store to fill.
    inbox : str or Path, optional
        Where to write the simulated downlink; default ``<store>/demo-inbox``.
    runner, workers
        Task runner (`flows.runners.make_task_runner`); default threads.
    **sizes
        Passed to `write_demo_downlink` (``n_stacks``, ``n_images``, ``binning``...).

    Returns
    -------
    demo : DemoDownlink
    state : prefect State
        The flow run's final state; ``state.result(raise_on_failure=False)`` is the RunReport.
    """
    from flows.downlink import downlink_flow
    from flows.runners import make_task_runner, settle_embedded_run, start_embedded_server

    store = Path(store).resolve()
    inbox = Path(inbox) if inbox is not None else store / "demo-inbox"
    demo = write_demo_downlink(inbox, **sizes)
    flow = downlink_flow.with_options(task_runner=make_task_runner(runner, workers))
    start_embedded_server()
    state = flow(inbox=str(inbox), store=str(store), return_state=True)
    settle_embedded_run(state)
    return demo, state

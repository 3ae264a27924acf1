"""The stack zoo: simulated focus stacks over every texture, split into tuning and validation.

Code tuned on one simulator fails on what it never made. The zoo draws stacks over the whole
texture catalogue (`mitk_ops.textures`), with relief 0-15 mm, 4-8 images and the arm's real
placement error (up to +-1 mm laterally, +-2 degrees about the axis), strong vignetting and
clipping glints. Its seeds are split in two: the *tuning* split is what developers look at; the
*validation* split (other seeds, so other textures, periods, reliefs and arm errors) is only
measured, and its figures are the ones reported.

Examples
--------
>>> scenes = zoo_scenes("validation", 3)
>>> [s.split for s in scenes]
['validation', 'validation', 'validation']
>>> zoo_scenes("tuning", 2)[0].seed != zoo_scenes("validation", 2)[0].seed
True
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from mitk_ops.simulate import SimulatedStack, simulate_stack

# First seed of each split: the validation seeds never overlap the tuning ones.
SPLIT_SEED_BASE = {"tuning": 0, "validation": 100_000}

# (category, texture, period range in full-resolution MI pixels or None, vignetting, specular)
CATEGORIES: tuple[tuple[str, str, tuple[float, float] | None, float, bool], ...] = (
    ("bricks", "bricks", (20.0, 120.0), 0.0, False),
    ("tiles", "tiles", (20.0, 120.0), 0.0, False),
    ("laminated", "laminated", (20.0, 60.0), 0.0, False),
    ("woven", "woven", (16.0, 40.0), 0.0, False),
    ("grains", "grains", None, 0.0, False),
    ("dust", "dust", None, 0.0, False),
    ("mosaic", "mosaic", None, 0.0, False),
    ("vignetted", "rock", None, 0.4, False),
    ("specular", "rock", None, 0.0, True),
    ("rock", "rock", None, 0.0, False),
)
PERIODIC_CATEGORIES = ("bricks", "tiles", "laminated", "woven")


@dataclass(frozen=True)
class ZooScene:
    """One stack of the zoo: everything `simulate_stack` needs, drawn from one seed.

    Attributes
    ----------
    name : str
        ``"<split>-<index>-<category>"``, stable.
    split : str
        "tuning" or "validation".
    category : str
        One of `CATEGORIES`' names.
    seed : int
    texture : str
    texture_options : dict
        Periods in full-resolution pixels (``period_px``), converted for binned stacks.
    relief_mm : float
        0 for flat targets.
    n_images : int
    lateral_error_mm, rotation_error_deg, vignetting : float
    specular : bool
    """

    name: str
    split: str
    category: str
    seed: int
    texture: str
    texture_options: dict = field(default_factory=dict)
    relief_mm: float = 0.0
    n_images: int = 5
    lateral_error_mm: float = 1.0
    rotation_error_deg: float = 2.0
    vignetting: float = 0.0
    specular: bool = False

    @property
    def flat(self) -> bool:
        return self.relief_mm == 0.0

    @property
    def periodic(self) -> bool:
        return self.category in PERIODIC_CATEGORIES

    def to_dict(self) -> dict:
        return asdict(self)


def zoo_scenes(split: str, n: int, *, start: int = 0) -> list[ZooScene]:
    """The first `n` scenes (from index `start`) of a split, cycling through every category.

    Parameters
    ----------
    split : {"tuning", "validation"}
    n : int
        Number of scenes.
    start : int
        Index of the first scene (scene k always is the same scene).

    Returns
    -------
    list of ZooScene
    """
    if split not in SPLIT_SEED_BASE:
        raise ValueError(f"split must be one of {sorted(SPLIT_SEED_BASE)}, got {split!r}")
    scenes = []
    for index in range(start, start + n):
        seed = SPLIT_SEED_BASE[split] + index
        rng = np.random.default_rng(seed)
        category, texture, periods, vignetting, specular = CATEGORIES[index % len(CATEGORIES)]
        options = {}
        if periods is not None:
            options["period_px"] = float(np.exp(rng.uniform(*np.log(periods))))
        # a third flat, the rest 2-15 mm of relief
        relief = 0.0 if rng.uniform() < 1 / 3 else float(rng.uniform(2.0, 15.0))
        scenes.append(
            ZooScene(
                name=f"{split}-{index:03d}-{category}",
                split=split,
                category=category,
                seed=seed,
                texture=texture,
                texture_options=options,
                relief_mm=round(relief, 2),
                n_images=int(rng.integers(4, 9)),
                lateral_error_mm=float(rng.uniform(0.5, 1.0)),
                rotation_error_deg=float(rng.uniform(1.0, 2.0)),
                vignetting=vignetting,
                specular=specular,
            )
        )
    return scenes


def simulate_zoo_stack(scene: ZooScene, *, binning: int = 1, noise: bool = True) -> SimulatedStack:
    """Simulate the stack of one zoo scene.

    Parameters
    ----------
    scene : ZooScene
    binning : int
        1 for the MI's 1024x1024 frames; periods are scaled so that the pattern is the same
        on the rock.
    noise : bool

    Returns
    -------
    SimulatedStack
    """
    options = dict(scene.texture_options)
    if "period_px" in options:
        options["period_px"] = options["period_px"] / binning
    return simulate_stack(
        n_images=scene.n_images,
        relief_mm=scene.relief_mm,
        binning=binning,
        seed=scene.seed,
        lateral_error_mm=scene.lateral_error_mm,
        rotation_error_deg=scene.rotation_error_deg,
        texture=scene.texture,
        texture_options=options,
        vignetting=scene.vignetting,
        specular=scene.specular,
        noise=noise,
    )


def seen_by_all(stack: SimulatedStack, border_px: int = 8) -> np.ndarray:
    """Reference pixels that every image of the stack sees, away from the frame's border.

    Returns
    -------
    mask : (H, W) bool
    """
    seen = np.all([np.isfinite(m[..., 0]) for m in stack.correspondence_maps], axis=0)
    b = border_px
    seen[:b], seen[-b:], seen[:, :b], seen[:, -b:] = False, False, False, False
    return seen


def map_end_point_errors(stack: SimulatedStack, maps: list[np.ndarray]) -> list[float]:
    """Median end-point error (px) of each estimated correspondence map on `seen_by_all`."""
    seen = seen_by_all(stack)
    errors = []
    for estimated, truth in zip(maps, stack.correspondence_maps, strict=True):
        epe = np.linalg.norm(estimated - truth, axis=-1)[seen]
        epe = epe[np.isfinite(epe)]
        errors.append(float(np.median(epe)) if epe.size else float("inf"))
    return errors

"""Synthetic product stores for the browser tests and benchmark, made with the store API only.

Until the pipeline's demo flow exists, `build_fixture_store` writes what the publish step will:
full-precision TIFFs with provenance (`store.manifest.store_product`), previews
(`store.previews.publish_previews`) and catalog rows. Each frame k has its own brightness and
texture period, so a test can tell from pixels alone which frame a view displays.

The browser tests only rely on the store's contract (catalog + ``previews.json``), not on
what this module made, so they can be pointed at a store from the real demo flow.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.provenance import InputRef, Provenance
from store.catalog import Catalog
from store.layout import StackPaths
from store.manifest import store_product
from store.previews import publish_previews

__all__ = [
    "FixtureStack",
    "FixtureStore",
    "registered_frame",
    "build_fixture_store",
    "add_done_stack",
]

ALGORITHM_VERSION = "fixture-1"
FAILED_ERROR = "RegistrationError: <b>no overlap</b> between frame 2 and the reference & more"


@dataclass(frozen=True)
class FixtureStack:
    """One stack of a fixture store and the status it was given."""

    rover: str
    sol: int
    stack_id: str
    status: str
    n_images: int
    failed_step: str | None = None
    error: str | None = None

    def paths(self, root: Path) -> StackPaths:
        return StackPaths(root, self.rover, self.sol, self.stack_id)


@dataclass
class FixtureStore:
    """A built store: its root and what is in it."""

    root: Path
    stacks: list[FixtureStack] = field(default_factory=list)

    def first(self, status: str) -> FixtureStack:
        return next(s for s in self.stacks if s.status == status)


def registered_frame(k: int, n: int, shape: tuple[int, int]) -> np.ndarray:
    """Frame k of a synthetic stack in the reference grid (float32 DN).

    Brightness rises with k (600 + 1400 k/(n-1) DN) and each frame has a checkerboard of its
    own period, so frames differ in level and texture.
    """
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    period = 3 + 2 * k
    checker = ((xx // period + yy // period) % 2) * 2 - 1
    level = 600 + 1400 * k / max(n - 1, 1)
    ramp = 60 * xx / max(w - 1, 1)
    return (level + 120 * checker + ramp).astype(np.float32)


def _provenance(step: str, members: list[str], **parameters) -> Provenance:
    inputs = [InputRef(path=f"raw/{m}", sha256=f"{i:064x}") for i, m in enumerate(members)]
    return Provenance(inputs=inputs, parameters=parameters, algorithm_version=ALGORITHM_VERSION)


def add_done_stack(
    root: Path,
    catalog: Catalog,
    rover: str,
    sol: int,
    stack_id: str,
    *,
    n_images: int = 5,
    shape: tuple[int, int] = (96, 128),
    with_shadow: bool = True,
    with_depth_mm: bool = True,
    full_products: bool = True,
) -> FixtureStack:
    """Write one fully processed stack: products, previews, catalog rows (status done)."""
    paths = StackPaths(root, rover, sol, stack_id)
    members = [f"{stack_id}_f{i}.tif" for i in range(n_images)]
    catalog.upsert_stack(stack_id, rover=rover, sol=sol, n_images=n_images, members=members)
    h, w = shape
    registered = [registered_frame(k, n_images, shape) for k in range(n_images)]
    # As taken: shifted copies (the misregistration the register step removes).
    originals = [np.roll(r, (k, 2 * k), axis=(0, 1)) for k, r in enumerate(registered)]
    # Parallax removed: the centre square nudged by one pixel, per frame.
    deparallaxed = []
    for k, r in enumerate(registered):
        d = r.copy()
        d[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = np.roll(r, 1 + k % 2, axis=1)[
            h // 4 : 3 * h // 4, w // 4 : 3 * w // 4
        ]
        deparallaxed.append(d)
    # Each vertical band of the merge comes from one frame, like a real focus merge's winners.
    depth_index = np.minimum(np.arange(w) * n_images // w, n_images - 1)
    depth_index = np.broadcast_to(depth_index, shape).astype(np.uint8)
    merged = np.choose(depth_index, registered).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    magnitude = (0.1 + 2.0 * np.hypot(xx - w / 2, yy - h / 2) / w).astype(np.float32)
    depth_mm = (depth_index * 0.25 + 0.001 * xx).astype(np.float32)
    shadow = ((xx < w // 5) & (yy > h // 2)).astype(np.uint8) * 255 if with_shadow else None

    def product(relpath, data, kind, step, units=None):
        store_product(
            paths,
            relpath,
            data,
            kind=kind,
            provenance=_provenance(step, members),
            units=units,
            step=step,
            catalog=catalog,
        )

    if full_products:
        for k in range(n_images):
            product(f"raw/{members[k]}", originals[k].astype(np.uint16), "raw", "ingest", "DN")
            product(f"registered/registered_{k}.tif", registered[k], "registered", "register", "DN")
            product(
                f"parallax/deparallaxed_{k}.tif", deparallaxed[k], "deparallaxed", "parallax", "DN"
            )
        product(
            "parallax/parallax_magnitude.tif", magnitude, "parallax_magnitude", "parallax", "px"
        )
        product("merge/merged.tif", merged, "merged", "merge", "DN")
        product("merge/depth_index.tif", depth_index.copy(), "depth_index", "merge", "index")
        if with_depth_mm:
            product("merge/depth_mm.tif", depth_mm, "depth_mm", "merge", "mm")
        if with_shadow:
            product("shadow/shadow_mask.tif", shadow, "shadow_mask", "shadow", None)
    publish_previews(
        paths,
        originals,
        registered,
        deparallaxed,
        merged,
        magnitude,
        depth_index,
        depth_mm=depth_mm if with_depth_mm else None,
        shadow_mask=shadow,
        provenance=_provenance("publish", members),
    )
    steps = ["ingest", "register", "parallax", "merge", "publish"]
    if with_shadow:
        steps.insert(1, "shadow")
    for step in steps:
        catalog.set_step(stack_id, step, "done", algorithm_version=ALGORITHM_VERSION)
    return FixtureStack(rover, sol, stack_id, "done", n_images)


def build_fixture_store(
    root: str | Path, *, n_images: int = 5, shape: tuple[int, int] = (96, 128)
) -> FixtureStore:
    """A small store covering every state the browser shows.

    - ``sim`` sol 1: ``sim-0001-a`` done (n_images frames, shadow mask, depth in mm);
      ``sim-0001-b`` failed at register with an error holding HTML characters.
    - ``sim`` sol 2: ``sim-0002-a`` processing (register running), no previews yet.
    - ``opportunity`` sol 1234: ``opp-1234-a`` done with 3 frames, no shadow, no depth in mm;
      ``opp-1234-b`` stale (merge algorithm bumped after it was done).
    - ``spirit``: nothing (a valid rover the catalog does not know).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    store = FixtureStore(root)
    with Catalog(root) as catalog:
        store.stacks.append(
            add_done_stack(root, catalog, "sim", 1, "sim-0001-a", n_images=n_images, shape=shape)
        )

        catalog.upsert_stack("sim-0001-b", rover="sim", sol=1, n_images=4, members=list("abcd"))
        catalog.set_step("sim-0001-b", "ingest", "done", algorithm_version=ALGORITHM_VERSION)
        catalog.set_step("sim-0001-b", "register", "failed", error=FAILED_ERROR)
        store.stacks.append(
            FixtureStack("sim", 1, "sim-0001-b", "failed", 4, "register", FAILED_ERROR)
        )

        catalog.upsert_stack("sim-0002-a", rover="sim", sol=2, n_images=3, members=list("xyz"))
        catalog.set_step("sim-0002-a", "ingest", "done", algorithm_version=ALGORITHM_VERSION)
        catalog.set_step("sim-0002-a", "register", "running")
        store.stacks.append(FixtureStack("sim", 2, "sim-0002-a", "running", 3))

        store.stacks.append(
            add_done_stack(
                root,
                catalog,
                "opportunity",
                1234,
                "opp-1234-a",
                n_images=3,
                shape=shape,
                with_shadow=False,
                with_depth_mm=False,
            )  # fmt: skip
        )
        add_done_stack(root, catalog, "opportunity", 1234, "opp-1234-b", n_images=2, shape=shape)
        catalog.set_step("opp-1234-b", "merge", "done", algorithm_version="fixture-0")
        catalog.mark_stale("merge", ALGORITHM_VERSION)
        store.stacks.append(FixtureStack("opportunity", 1234, "opp-1234-b", "stale", 2))
    return store

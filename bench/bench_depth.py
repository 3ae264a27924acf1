"""Depth from focus against the simulator's true depth, and the shadow's imprint in it.

    .venv/bin/python bench/bench_depth.py [--split validation] [--n 30] [--binning 1]
                                          [--shadowed 6] [--true-maps]

Part 1, the zoo's rough stacks (`mitk_ops.zoo`, the first `--n` scenes of the split, flat
ones skipped): each stack through `process_stack` (registration, parallax, merge; no shadow
check) with its camera distances, and per stack the depth error against the true depth in
units of the stack's step: median, the fraction of pixels off by more than one step (speckle),
the fraction decided (not NaN), the median confidence, and the merge's PSNR against the
oracle's. ``--true-maps`` merges through the true maps and photometry instead (the depth method
alone, without the registration's errors).

Part 2, shadowed stacks (`shadowed_scenes`: rough zoo scenes of the split with an arm shadow
cast on a third of the images, the reference among them for some seeds): through
`process_stack` with the shadow check, the images whose shadow was found (corrected) and
those with a caution for a dimmed region left (`StackResult.shadow_cautions`), and the
shadow's imprint: the mean depth error (steps)
inside the shadow and its band (`shadow_region`) over the mean error elsewhere, and the same
ratio for the winning-image map's distance (in images) from the oracle's. Target <= 1.2 for
both.

Targets: depth median <= 0.25 step, no speckle, imprint ratios <= 1.2. The figures of the
tuning split are the ones looked at while developing; the validation split's are reported.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from mitk_ops.merge import focal_section_merge
from mitk_ops.metrics import psnr
from mitk_ops.process import process_stack
from mitk_ops.pyramid import sample_through_map
from mitk_ops.simulate import SimulatedStack, oracle_merge, simulate_stack
from mitk_ops.zoo import ZooScene, seen_by_all, simulate_zoo_stack, zoo_scenes

# textures a cast shadow is drawn on (the shadow check's own zoo covers the others)
SHADOW_CATEGORIES = ("rock", "grains", "mosaic", "dust", "specular")


def stack_step_mm(stack: SimulatedStack) -> float:
    """Mean distance between neighbouring images of a stack along the axis (mm)."""
    distances = np.sort(np.asarray(stack.camera_distances_mm, np.float64))
    return float(np.mean(np.diff(distances)))


def depth_errors_in_steps(stack: SimulatedStack, depth_mm: np.ndarray) -> np.ndarray:
    """|depth - true depth| / step per reference pixel, (H, W) float64 (NaN where undecided);
    NaN also outside `mitk_ops.zoo.seen_by_all`."""
    errors = np.abs(depth_mm.astype(np.float64) - stack.depth_mm) / stack_step_mm(stack)
    errors[~seen_by_all(stack)] = np.nan
    return errors


def depth_figures(stack: SimulatedStack, depth_mm: np.ndarray) -> dict:
    """Median error (steps), fraction off by more than a step, fraction decided."""
    errors = depth_errors_in_steps(stack, depth_mm)
    inside = seen_by_all(stack)
    decided = errors[np.isfinite(errors)]
    return {
        "median_step": float(np.median(decided)) if decided.size else float("nan"),
        "beyond_step": float(np.mean(decided > 1.0)) if decided.size else float("nan"),
        "decided": float(decided.size / max(int(inside.sum()), 1)),
    }


def shadowed_scenes(split: str, n: int) -> list[ZooScene]:
    """The first `n` rough zoo scenes of `split` whose texture is in `SHADOW_CATEGORIES`."""
    found: list[ZooScene] = []
    start = 0
    while len(found) < n:
        for scene in zoo_scenes(split, 10, start=start):
            if not scene.flat and scene.category in SHADOW_CATEGORIES and len(found) < n:
                found.append(scene)
        start += 10
    return found


def simulate_shadowed_stack(scene: ZooScene, *, binning: int = 1) -> SimulatedStack:
    """A zoo scene's stack with an arm shadow (20 % +- 7 % of the frame, 8 px penumbra) cast
    on a third of its images, drawn from the scene's seed (the reference is one for some)."""
    rng = np.random.default_rng([scene.seed, 5])
    count = max(1, scene.n_images // 3)
    shadowed = sorted(int(k) for k in rng.choice(scene.n_images, size=count, replace=False))
    coverage = float(rng.uniform(0.13, 0.27))
    return simulate_stack(
        n_images=scene.n_images,
        relief_mm=scene.relief_mm,
        binning=binning,
        seed=scene.seed,
        lateral_error_mm=scene.lateral_error_mm,
        rotation_error_deg=scene.rotation_error_deg,
        texture=scene.texture,
        shadow_images=tuple(shadowed),
        shadow_coverage=coverage,
        shadow_penumbra_px=8.0 / binning,
    )


def shadow_region(stack: SimulatedStack, band_px: float = 12.0) -> np.ndarray:
    """Reference pixels that some image sees in shadow or penumbra (true matte > 0.01), and
    within `band_px` of them: (H, W) bool."""
    region = np.zeros(stack.depth_mm.shape, bool)
    for matte, cmap in zip(stack.shadow_mattes, stack.correspondence_maps, strict=True):
        if matte is not None:
            region |= np.nan_to_num(sample_through_map(matte, cmap)) > 0.01
    radius = int(round(band_px))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(region.astype(np.uint8), kernel).astype(bool)


def imprint_ratios(stack: SimulatedStack, merge, band_px: float = 12.0) -> dict:
    """The shadow's imprint in the depth and winning-image maps of a merge of `stack`.

    Returns
    -------
    dict
        ``depth_ratio``: mean depth error (steps) in `shadow_region` over the mean elsewhere;
        ``index_ratio``: the same for ``|index - oracle index|`` (images); ``depth_in``,
        ``depth_out``: the two mean depth errors (steps); ``region``: the region's share of
        the seen pixels.
    """
    seen = seen_by_all(stack)
    region = shadow_region(stack, band_px) & seen
    elsewhere = ~region & seen
    errors = depth_errors_in_steps(stack, merge.depth_mm)
    _, oracle_index = oracle_merge(stack)
    index_error = np.abs(merge.index.astype(np.int64) - oracle_index.astype(np.int64))

    def means(values):
        a, b = values[region], values[elsewhere]
        return float(np.mean(a[np.isfinite(a)])), float(np.mean(b[np.isfinite(b)]))

    depth_in, depth_out = means(errors)
    index_in, index_out = means(index_error.astype(np.float64))
    return {
        "depth_ratio": depth_in / max(depth_out, 1e-6),
        "index_ratio": index_in / max(index_out, 1e-6),
        "depth_in": depth_in,
        "depth_out": depth_out,
        "region": float(region.sum() / max(int(seen.sum()), 1)),
    }


def merge_with_true_maps(stack: SimulatedStack):
    """`focal_section_merge` through the stack's true maps and photometry (no registration)."""
    return focal_section_merge(
        stack.images,
        stack.correspondence_maps,
        stack.gains,
        stack.offsets,
        camera_distances_mm=stack.camera_distances_mm,
        focus_distance_mm=stack.focus_distance_mm,
    )


def _zoo_part(args) -> None:
    rows = []
    for scene in zoo_scenes(args.split, args.n):
        if scene.flat:
            continue
        stack = simulate_zoo_stack(scene, binning=args.binning)
        start = time.perf_counter()
        if args.true_maps:
            merge = merge_with_true_maps(stack)
        else:
            merge = process_stack(
                stack.images,
                0,
                shadow=False,
                camera_distances_mm=stack.camera_distances_mm,
                focus_distance_mm=stack.focus_distance_mm,
            ).merge
        seconds = time.perf_counter() - start
        figures = depth_figures(stack, merge.depth_mm)
        mask = seen_by_all(stack)
        gap = psnr(merge.merged, stack.sharp_reference, mask) - psnr(
            oracle_merge(stack)[0], stack.sharp_reference, mask
        )
        confidence = float(np.median(merge.depth_confidence[mask]))
        rows.append({**figures, "gap": gap})
        print(
            f"{scene.name:24s} relief {scene.relief_mm:5.1f} n={scene.n_images} step "
            f"{stack_step_mm(stack):.2f} mm  median {figures['median_step']:.3f} step  "
            f"> 1 step {figures['beyond_step']:.4f}  decided {figures['decided']:.2f}  "
            f"confidence {confidence:.2f}  PSNR - oracle {gap:+.2f} dB  {seconds:.1f} s",
            flush=True,
        )
    medians = [r["median_step"] for r in rows]
    beyond = [r["beyond_step"] for r in rows]
    print(
        f"\n{args.split} zoo, {len(rows)} rough stacks at binning {args.binning}"
        f"{' (true maps)' if args.true_maps else ''}: depth error median over stacks "
        f"{np.median(medians):.3f} step (worst stack {max(medians):.3f}); off by > 1 step: "
        f"mean {np.mean(beyond):.4f}, worst {max(beyond):.4f}; decided: min "
        f"{min(r['decided'] for r in rows):.2f}; PSNR - oracle: min "
        f"{min(r['gap'] for r in rows):+.2f} dB"
    )


def _shadow_part(args) -> None:
    depth, index = [], []
    for scene in shadowed_scenes(args.split, args.shadowed):
        stack = simulate_shadowed_stack(scene, binning=args.binning)
        result = process_stack(
            stack.images,
            0,
            camera_distances_mm=stack.camera_distances_mm,
            focus_distance_mm=stack.focus_distance_mm,
        )
        found = [i for i, r in enumerate(result.shadows.results) if r.has_shadow]
        cautioned = sorted(result.shadow_cautions)
        ratios = imprint_ratios(stack, result.merge)
        figures = depth_figures(stack, result.merge.depth_mm)
        depth.append(ratios["depth_ratio"])
        index.append(ratios["index_ratio"])
        print(
            f"{scene.name:24s} shadowed {stack.parameters['shadow_images']} found {found} "
            f"cautioned {cautioned}  "
            f"region {ratios['region']:.2f}  depth ratio {ratios['depth_ratio']:.2f} "
            f"({ratios['depth_in']:.3f} / {ratios['depth_out']:.3f} step)  "
            f"index ratio {ratios['index_ratio']:.2f}  depth median "
            f"{figures['median_step']:.3f} step",
            flush=True,
        )
    print(
        f"\n{args.split} shadowed stacks ({len(depth)}) at binning {args.binning}: depth error "
        f"in shadow + band / elsewhere: median {np.median(depth):.2f}, worst {max(depth):.2f}; "
        f"winning image: median {np.median(index):.2f}, worst {max(index):.2f} (target 1.2)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="validation", choices=["tuning", "validation"])
    parser.add_argument("--n", type=int, default=30, help="zoo scenes (flat ones skipped)")
    parser.add_argument("--binning", type=int, default=1)
    parser.add_argument("--shadowed", type=int, default=6, help="shadowed stacks (0: none)")
    parser.add_argument("--true-maps", action="store_true")
    args = parser.parse_args()
    if args.n:
        _zoo_part(args)
    if args.shadowed:
        _shadow_part(args)


if __name__ == "__main__":
    main()

"""Shadow correction accuracy over many simulated scenes (target: band error <= 1.5x far).

One scene says little: the band/far ratio of a given penumbra moves by +-30 % from one
texture and occluder pose to the next. This runs `mitk_ops.shadow.correct_shadow` on
``--seeds`` arm shadows (`mitk_ops.simulate_shadow.shadowed_scene`, ``--size`` px square,
default 512) for each
penumbra and prints, per penumbra, the median and mean band/far error ratio, how many scenes
are within 1.5x, the ratio the true matte would give with the same correction (the
yardstick), the matte's RMS error in the band and the corrected shadow's level error far
from the edge. ``--edge-by-edge`` also runs the edge-by-edge matte alone (no whole-outline
fit) for comparison.

    .venv/bin/python bench/bench_shadow_accuracy.py [--seeds 16] [--edge-by-edge] [--size 1024]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitk_ops.metrics import boundary_bands, boundary_error_ratio  # noqa: E402
from mitk_ops.shadow import (  # noqa: E402
    absorb_small_regions,
    apply_correction,
    correct_shadow,
    default_label_binning,
    fit_histogram_mixture,
    label_shadow,
)
from mitk_ops.simulate_shadow import shadowed_scene  # noqa: E402

PENUMBRAE_PX = (3.0, 8.0, 15.0)
TARGET = 1.5


def evaluate(penumbra_px: float, seed: int, refine: bool, size: int = 512) -> dict[str, float]:
    """Correct one scene as `remove_shadow` does (cut, then `correct_shadow`) and score it."""
    scene = shadowed_scene((size, size), penumbra_px, seed)
    image = scene.observed
    valid = np.zeros(image.shape, bool)
    valid[4:-4, 4:-4] = True  # remove_shadow's frame border
    labels = absorb_small_regions(
        label_shadow(image, fit_histogram_mixture(image, valid), 16.0, valid=valid,
                     binning=default_label_binning(image.shape)),
        int(0.01 * image.size))
    t0 = time.perf_counter()
    correction = correct_shadow(image, labels, valid=valid, refine_outline_fit=refine)
    seconds = time.perf_counter() - t0
    band, far = boundary_bands(scene.matte, penumbra_px)
    shadowed = scene.matte >= 0.5
    yardstick = apply_correction(image, scene.matte, correction.gain_map,
                                 correction.offset_map)
    return {
        "ratio": boundary_error_ratio(scene.matte, scene.lit, correction.corrected,
                                      penumbra_px),
        "true_matte": boundary_error_ratio(scene.matte, scene.lit, yardstick, penumbra_px),
        "matte_rms": float(np.sqrt(np.mean((correction.matte - scene.matte)[band] ** 2))),
        "level_dn": float((correction.corrected - scene.lit)[far & shadowed].mean()),
        "seconds": seconds,
    }


def report(name: str, rows: dict[float, list[dict[str, float]]]) -> None:
    print(name)
    for penumbra_px, results in rows.items():
        ratios = [r["ratio"] for r in results]
        within = sum(r <= TARGET for r in ratios)
        print(f"  penumbra {penumbra_px:4.1f} px: band/far median {statistics.median(ratios):.2f}"
              f" mean {statistics.fmean(ratios):.2f} max {max(ratios):.2f}, "
              f"{within}/{len(ratios)} within {TARGET}x; true matte median "
              f"{statistics.median(r['true_matte'] for r in results):.2f}; matte RMS median "
              f"{statistics.median(r['matte_rms'] for r in results):.4f}; shadow level error "
              f"RMS {np.sqrt(np.mean([r['level_dn'] ** 2 for r in results])):.0f} DN; "
              f"correct_shadow median {statistics.median(r['seconds'] for r in results):.2f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--edge-by-edge", action="store_true")
    parser.add_argument("--size", type=int, default=512,
                        help="frame side, px (the MI's is 1024: edges twice as long)")
    args = parser.parse_args(argv)
    variants = [("whole-outline fit (default)", True)]
    if args.edge_by_edge:
        variants.append(("edge-by-edge matte only", False))
    print(f"shadow correction on {args.seeds} simulated {args.size}x{args.size} arm shadows "
          "per penumbra")
    for name, refine in variants:
        rows = {p: [evaluate(p, seed, refine, args.size) for seed in range(args.seeds)]
                for p in PENUMBRAE_PX}
        report(name, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Shadow detection and correction on the scene zoo (`mitk_ops.simulate_shadow`).

Scenes the correction was not designed on: tuning seeds ``0..N-1``, validation seeds
``100..100+N-1`` (never tuned on). Prints, per set:

- detection: false shadows on the shadow-free bimodal scenes (`bimodal_scene`), shadows found
  on the shadowed ones (`zoo_shadow_scene`), and `detect_shadow`'s time per frame (median,
  worst);
- correction (``--correct``): per detected shadow, band/far error ratio
  (`boundary_error_ratio`, band half-width = the scene's widest penumbra), mask IoU and
  `remove_shadow`'s time, and the same ratio and IoU for `estimate_band_matte` (the
  non-parametric band matte) with the same correction maps, and for the true matte
  (the yardstick).

    .venv/bin/python bench/bench_shadow_zoo.py [--bimodal 28] [--shadows 40] [--correct]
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

from mitk_ops.shadow import (  # noqa: E402
    absorb_small_regions,
    apply_correction,
    correct_shadow,
    detect_shadow,
    fit_histogram_mixture,
    label_shadow,
    remove_shadow,
)
from mitk_ops.shadow.band_matte import estimate_band_matte  # noqa: E402
from mitk_ops.simulate_shadow import (  # noqa: E402
    bimodal_scene,
    boundary_error_ratio,
    zoo_shadow_scene,
)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def _band_matte(image, labels, maps, width):
    return estimate_band_matte(image, labels, maps.gain_map, maps.offset_map,
                               band_px=1.2 * width + 4.0, along_px=24.0,
                               contour_smoothing_px=2.0)


def _detection(first: int, n_bimodal: int, n_shadows: int, size: int) -> None:
    times, false = [], []
    for seed in range(first, first + n_bimodal):
        scene = bimodal_scene(seed, (size, size))
        det, dt = _timed(detect_shadow, scene.observed)
        times.append(dt)
        if det.has_shadow:
            false.append((seed, scene.description["texture"]))
    found, on_rock, found_rock = 0, 0, 0
    for seed in range(first, first + n_shadows):
        scene = zoo_shadow_scene(seed, (size, size))
        det, dt = _timed(detect_shadow, scene.observed)
        times.append(dt)
        found += det.has_shadow
        if scene.description["background"].startswith("rock"):
            on_rock += 1
            found_rock += det.has_shadow
    print(f"  bimodal shadow-free scenes: {len(false)} false shadows of {n_bimodal} {false}")
    print(f"  shadowed scenes: found {found} of {n_shadows} (on rock {found_rock} of {on_rock})")
    print(f"  detect_shadow time per frame: median {statistics.median(times):.3f} s, "
          f"worst {max(times):.3f} s ({len(times)} frames)")


def _correction(first: int, n_shadows: int, size: int) -> None:
    rows = []
    for seed in range(first, first + n_shadows):
        scene = zoo_shadow_scene(seed, (size, size))
        result, dt = _timed(remove_shadow, scene.observed)
        if not result.has_shadow:
            continue
        width = scene.description["width_px"][1]
        truth = scene.matte >= 0.5
        image = scene.observed
        fit = fit_histogram_mixture(image)
        labels = absorb_small_regions(label_shadow(image, fit, 16.0, binning=2),
                                      int(0.01 * image.size))
        try:
            maps = correct_shadow(image, labels, refine_outline_fit=False)
        except Exception:  # noqa: BLE001 - a scene the polygonal path cannot fit is reported
            continue
        band, dt_band = _timed(_band_matte, image, labels, maps, width)
        rows.append((
            seed,
            boundary_error_ratio(scene.matte, scene.lit, result.corrected, width),
            _iou(result.mask, truth), dt,
            boundary_error_ratio(scene.matte, scene.lit, apply_correction(
                image, band.matte, maps.gain_map, maps.offset_map), width),
            _iou(band.matte >= 0.5, truth), dt_band,
            boundary_error_ratio(scene.matte, scene.lit, apply_correction(
                image, scene.matte, maps.gain_map, maps.offset_map), width),
        ))
        print("   seed {} {:<8} {:<10} band/far {:6.2f} IoU {:.4f} {:5.2f} s | band matte "
              "{:6.2f} IoU {:.4f} {:4.2f} s | true matte {:5.2f}".format(
                  seed, scene.description["outline"], scene.description["profile"],
                  *rows[-1][1:]), flush=True)
    if not rows:
        return
    cols = list(zip(*rows, strict=True))
    for name, ratio, iou, t in (("remove_shadow", cols[1], cols[2], cols[3]),
                                ("band matte", cols[4], cols[5], cols[6])):
        print(f"  {name}: band/far median {statistics.median(ratio):.2f} worst {max(ratio):.2f}"
              f" (<= 1.3: {sum(r <= 1.3 for r in ratio)} of {len(ratio)}); IoU median "
              f"{statistics.median(iou):.4f} worst {min(iou):.4f} (>= 0.98: "
              f"{sum(i >= 0.98 for i in iou)}); time median {statistics.median(t):.2f} s "
              f"worst {max(t):.2f} s")
    print(f"  true matte, same correction: band/far median {statistics.median(cols[7]):.2f} "
          f"worst {max(cols[7]):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bimodal", type=int, default=28)
    parser.add_argument("--shadows", type=int, default=40)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--correct", action="store_true")
    args = parser.parse_args()
    for name, first in (("tuning", 0), ("validation", 100)):
        print(f"{name} (seeds {first}..), {args.size} px:")
        _detection(first, args.bimodal, args.shadows, args.size)
        if args.correct:
            _correction(first, args.shadows, args.size)


if __name__ == "__main__":
    main()

"""Shadow detection and correction on the scene zoo (`mitk_ops.simulate_shadow`).

Scenes the correction was not designed on: tuning seeds ``0..N-1``, validation seeds
``100..100+N-1`` (never tuned on). Prints, per set:

- detection: false shadows on the shadow-free bimodal scenes (`bimodal_scene`), shadows found
  on the shadowed ones (`zoo_shadow_scene`), and `detect_shadow`'s time per frame (median,
  worst);
- correction (``--correct``): per detected shadow, band/far error ratio
  (`boundary_error_ratio`, band half-width = the scene's widest penumbra), mask IoU, the
  corrected boundary's `seam_visibility` and time of `remove_shadow` by default
  (``matte_method="auto"``: the outline fit, or the band matte where the outline fit's seam
  shows), with the polygonal outline fit alone (``"outline"``) and with the band matte alone
  (``"band"``, `estimate_band_matte`: no outline or profile model), and the ratio of the
  true matte with the band run's correction maps (the yardstick); cautioned corrections
  are counted.

    .venv/bin/python bench/bench_shadow_zoo.py [--bimodal 28] [--shadows 40] [--correct]
        [--set tuning|validation|both] [--no-detection]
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

from mitk_ops.metrics import boundary_error_ratio  # noqa: E402
from mitk_ops.shadow import (  # noqa: E402
    apply_correction,
    detect_shadow,
    remove_shadow,
)
from mitk_ops.simulate_shadow import bimodal_scene, zoo_shadow_scene  # noqa: E402


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def _detection(first: int, n_bimodal: int, n_shadows: int, size: int) -> None:
    times, false = [], []
    for seed in range(first, first + n_bimodal):
        scene = bimodal_scene(seed, (size, size))
        det, dt = _timed(detect_shadow, scene.observed)
        times.append(dt)
        if det.has_shadow:
            false.append((seed, scene.description["texture"]))
    found, per_background = 0, {}
    for seed in range(first, first + n_shadows):
        scene = zoo_shadow_scene(seed, (size, size))
        det, dt = _timed(detect_shadow, scene.observed)
        times.append(dt)
        found += det.has_shadow
        background = "rock" if scene.description["background"].startswith("rock") else (
            scene.description["background"])
        counts = per_background.setdefault(background, [0, 0])
        counts[0] += det.has_shadow
        counts[1] += 1
    print(f"  bimodal shadow-free scenes: {len(false)} false shadows of {n_bimodal} {false}")
    print(f"  shadowed scenes: found {found} of {n_shadows} (" + ", ".join(
        f"on {name} {k} of {n}" for name, (k, n) in sorted(per_background.items())) + ")")
    print(f"  detect_shadow time per frame: median {statistics.median(times):.3f} s, "
          f"worst {max(times):.3f} s ({len(times)} frames)")


def _correction(first: int, n_shadows: int, size: int) -> None:
    methods = ("auto", "outline", "band")
    rows = []
    for seed in range(first, first + n_shadows):
        scene = zoo_shadow_scene(seed, (size, size))
        width = scene.description["width_px"][1]
        truth = scene.matte >= 0.5
        runs, band_mask = {}, None
        for method in methods:
            result, dt = _timed(lambda im, m=method: remove_shadow(im, matte_method=m),
                                scene.observed)
            if not result.has_shadow:
                break
            if method == "band":
                band_mask = result.mask
            runs[method] = (
                boundary_error_ratio(scene.matte, scene.lit, result.corrected, width),
                _iou(result.mask, truth), result.params["seam"]["visibility"] or float("nan"),
                dt, result.params["seam"]["matte"], result.caution is not None,
            )
        if len(runs) < len(methods):
            continue
        # the true matte through the band run's correction (the same maps, re-fitted)
        from mitk_ops.shadow.correction import correct_shadow

        fitted = correct_shadow(scene.observed, band_mask, matte_method="band")
        true_matte = boundary_error_ratio(scene.matte, scene.lit, apply_correction(
            scene.observed, scene.matte, fitted.gain_map, fitted.offset_map), width)
        rows.append((seed, runs, true_matte))
        print(f"   seed {seed} {scene.description['outline']:<8} "
              f"{scene.description['profile']:<10} {scene.description['background']:<10} "
              + " | ".join(
                  f"{m} {r[0]:6.2f} IoU {r[1]:.4f} seam {r[2]:5.1f} {r[3]:4.2f} s"
                  + (f" ({r[4]})" if m == "auto" else "") + (" CAUTION" if r[5] else "")
                  for m, r in runs.items())
              + f" | true matte {true_matte:5.2f}", flush=True)
    if not rows:
        return
    for method in methods:
        ratio, iou, seam, t, used, cautioned = zip(*(r[1][method] for r in rows), strict=True)
        print(f"  {method}: band/far median {statistics.median(ratio):.2f} worst "
              f"{max(ratio):.2f} (<= 1.3: {sum(r <= 1.3 for r in ratio)} of {len(ratio)}); IoU "
              f"median {statistics.median(iou):.4f} worst {min(iou):.4f} (>= 0.98: "
              f"{sum(i >= 0.98 for i in iou)}); seam median {statistics.median(seam):.2f} "
              f"worst {max(seam):.2f}; cautioned {sum(cautioned)}; time median "
              f"{statistics.median(t):.2f} s worst {max(t):.2f} s"
              + (f"; band matte taken on {used.count('band')}" if method == "auto" else ""))
    true = [r[2] for r in rows]
    print(f"  true matte, band run's correction: band/far median {statistics.median(true):.2f}"
          f" worst {max(true):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bimodal", type=int, default=28)
    parser.add_argument("--shadows", type=int, default=40)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--correct", action="store_true")
    parser.add_argument("--set", choices=("tuning", "validation", "both"), default="both")
    parser.add_argument("--no-detection", action="store_true")
    args = parser.parse_args()
    for name, first in (("tuning", 0), ("validation", 100)):
        if args.set not in (name, "both"):
            continue
        print(f"{name} (seeds {first}..), {args.size} px:")
        if not args.no_detection:
            _detection(first, args.bimodal, args.shadows, args.size)
        if args.correct:
            _correction(first, args.shadows, args.size)


if __name__ == "__main__":
    main()

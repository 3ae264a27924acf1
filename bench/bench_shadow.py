"""Shadow removal time on 1024x1024 frames (target: labelling + correction <= 0.5 s).

Times `mitk_ops.shadow.remove_shadow` (mixture fit, graph-cut labelling, matte fit,
correction) on the real MI frame ``1m581290805ilfd2fcp2907m2m1.img`` (read once, outside the
timing) and on a simulated 1024x1024 frame with an arm shadow, and prints the median of each
stage. The default cut runs on 2x2-binned pixels for full frames; ``--full-res-cut`` times
the full-resolution cut as well. ``--figure PATH`` also draws the README's comparison figure
(docs/shadow_comparison.png). ``--scenes N`` also times one run on each of N arm shadows
(`shadowed_scene`, seeds 0..N-1) per penumbra of 3, 8 and 15 px: the time depends on the
outline (how many lines the whole-outline fit has to place and prune).

    .venv/bin/python bench/bench_shadow.py [--repeat 9] [--full-res-cut] [--figure PATH]
        [--scenes 8]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitk_ops.imageio import read_image  # noqa: E402
from mitk_ops.shadow import apply_correction, remove_shadow  # noqa: E402
from mitk_ops.simulate_sensor import add_sensor_noise  # noqa: E402
from mitk_ops.simulate_shadow import (  # noqa: E402
    apply_shadow,
    cast_shadow_matte,
    shadowed_scene,
    textured_scene,
)

MI_FRAME = ROOT / "tests" / "data" / "mer" / "1m581290805ilfd2fcp2907m2m1.img"
TARGET_S = 0.5
STAGES = ("mixture", "labelling", "correction", "total")


def simulated_frame() -> np.ndarray:
    shape = (1024, 1024)
    matte = cast_shadow_matte(shape, coverage=0.25, penumbra_px=8.0, seed=1)
    lit = textured_scene(shape, 2000.0, 300.0, seed=11)
    return add_sensor_noise(apply_shadow(lit, matte, 0.35, 40.0),
                            np.random.default_rng(1)).astype(np.float32)


def time_frame(image: np.ndarray, repeat: int, **kwargs) -> dict[str, float]:
    remove_shadow(image, **kwargs)  # warm up
    samples: dict[str, list[float]] = {k: [] for k in STAGES}
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = remove_shadow(image, **kwargs)
        wall = time.perf_counter() - t0
        for k in STAGES[:-1]:
            samples[k].append(result.params["timings_s"][k])
        samples["total"].append(wall)
    return {k: statistics.median(v) for k, v in samples.items()}


def time_scenes(n_scenes: int) -> None:
    """One `remove_shadow` run on each of `n_scenes` 1024 px arm shadows per penumbra."""
    print(f"remove_shadow on {n_scenes} simulated 1024x1024 arm shadows per penumbra "
          "(one run each; seconds)")
    for penumbra_px in (3.0, 8.0, 15.0):
        seconds = []
        for seed in range(n_scenes):
            image = shadowed_scene((1024, 1024), penumbra_px, seed).observed
            t0 = time.perf_counter()
            remove_shadow(image)
            seconds.append(time.perf_counter() - t0)
        within = sum(t <= TARGET_S for t in seconds)
        print(f"  penumbra {penumbra_px:4.1f} px: median {statistics.median(seconds):.2f} "
              f"min {min(seconds):.2f} max {max(seconds):.2f}; {within}/{n_scenes} within "
              f"{TARGET_S} s")


def _panel(image, lo, hi, size, label):
    """8-bit panel with a linear stretch lo..hi DN and a caption strip above it."""
    scaled = np.clip((np.asarray(image, np.float32) - lo) * (255.0 / (hi - lo)), 0, 255)
    if scaled.shape[0] != size:
        scaled = cv2.resize(scaled, (size, size), interpolation=cv2.INTER_AREA)
    strip = np.full((22, size), 255, np.uint8)
    cv2.putText(strip, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 0, 1, cv2.LINE_AA)
    return np.vstack([strip, scaled.astype(np.uint8)])


def _row(panels, title, width):
    strip = np.full((26, width), 255, np.uint8)
    cv2.putText(strip, title, (4, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 0, 1, cv2.LINE_AA)
    gap = np.full((panels[0].shape[0], 6), 255, np.uint8)
    body = np.hstack([x for p in panels for x in (p, gap)][:-1])
    return np.vstack([strip, body])


def draw_figure(path: Path, real: np.ndarray) -> None:
    """Simulated (1:1 crop at a shadow corner) and real frame: binary vs soft correction."""
    size = 300
    shape = (512, 512)
    matte = cast_shadow_matte(shape, coverage=0.25, penumbra_px=8.0, seed=0)
    lit = textured_scene(shape, 2000.0, 300.0, seed=10)
    observed = add_sensor_noise(apply_shadow(lit, matte, 0.35, 40.0),
                                np.random.default_rng(0)).astype(np.float32)
    res = remove_shadow(observed)
    c = res.params["correction"]
    binary = apply_correction(observed, res.mask.astype(np.float32), c["gain"], c["offset_dn"])
    # the crop holds a corner of the arm's turret and two of its edges
    ys, xs = np.nonzero(np.abs(np.diff(res.mask.astype(np.int8), axis=1)))
    y0 = int(np.clip(np.median(ys) - size / 2, 0, shape[0] - size))
    x0 = int(np.clip(np.median(xs) - size / 2, 0, shape[1] - size))
    crop = (slice(y0, y0 + size), slice(x0, x0 + size))
    lo, hi = 900.0, 3100.0
    sim = [
        _panel(observed[crop], 300.0, 3100.0, size, "observed"),
        _panel(binary[crop], lo, hi, size, "binary mask (original toolkit)"),
        _panel(res.corrected[crop], lo, hi, size, "soft matte (mitk)"),
        _panel(lit[crop], lo, hi, size, "truth (no shadow)"),
    ]
    real_res = remove_shadow(real)
    rc = real_res.params["correction"]
    real_binary = apply_correction(real, real_res.mask.astype(np.float32), rc["gain"],
                                   rc["offset_dn"])
    rlo, rhi = 300.0, 2600.0
    real_panels = [
        _panel(real, rlo, rhi, size, "raw (1024 px, shown at 300)"),
        _panel(real_binary, rlo, rhi, size, "binary mask, one gain/offset"),
        _panel(real_res.corrected, rlo, rhi, size, "soft matte + local fit (mitk)"),
        _panel(real_res.matte * 2300.0 + rlo, rlo, rhi, size, "matte (white = shadow)"),
    ]
    width = 4 * size + 3 * 6
    figure = np.vstack([
        _row(sim, "Simulated arm shadow, penumbra 8 px, MI noise: 1:1 crop "
             "(stretch 900-3100 DN; observed 300-3100)", width),
        np.full((10, width), 255, np.uint8),
        _row(real_panels, "Real MI frame 1M581290805 (Opportunity, sol 5104), "
             "stretch 300-2600 DN", width),
    ])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), figure, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"figure: {path} ({path.stat().st_size / 1000:.0f} kB)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=9)
    parser.add_argument("--full-res-cut", action="store_true")
    parser.add_argument("--figure", type=Path, default=None, metavar="PATH")
    parser.add_argument("--scenes", type=int, default=0, metavar="N")
    args = parser.parse_args(argv)
    frames = [("real MI frame 1M581290805", read_image(MI_FRAME)),
              ("simulated arm shadow", simulated_frame())]
    variants = [("default", {})]
    if args.full_res_cut:
        variants.append(("full-res cut", {"label_binning": 1}))
    print(f"remove_shadow on 1024x1024, median of {args.repeat} runs "
          f"({', '.join(STAGES)}; seconds)")
    worst = 0.0
    for name, image in frames:
        for variant, kwargs in variants:
            medians = time_frame(image, args.repeat, **kwargs)
            row = "  ".join(f"{k} {medians[k]:.3f}" for k in STAGES)
            print(f"  {name:26s} {variant:13s} {row}")
            if variant == "default":
                worst = max(worst, medians["total"])
    if args.figure:
        draw_figure(args.figure, frames[0][1])
    if args.scenes:
        time_scenes(args.scenes)
    verdict = "meets" if worst <= TARGET_S else "MISSES"
    print(f"labelling + correction (whole remove_shadow): median {worst:.3f} s "
          f"({verdict} the {TARGET_S} s target)")
    return 0 if worst <= TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())

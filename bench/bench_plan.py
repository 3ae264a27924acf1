"""Speed of `mitk plan compression` on a 5 x 1024x1024 stack, and the recommendation's spread.

    .venv/bin/python bench/bench_plan.py [--repeats 1] [--seeds 201,202,203] [--size 1024]

1. Simulates a 5-image MI stack (12 mm relief), writes it as TIFFs and times
   ``mitk plan compression IMG... --rates 0.5,1,2,4,8`` (JPEG 2000 and JPEG, shadows and
   parallax on: the full path) in a fresh process, median of the repeats; the peer timed in the
   same run is ``mitk merge`` on the same files (one register -> parallax -> merge), so the
   ratio says how many merges' worth the study costs (the uncompressed run + 2 codecs x 5
   rates, less the rates where JPEG 2000 is lossless). Also with ``--codecs jpeg2000``.
   Target: <= 60 s on this 2-core machine.
2. The recommended JPEG 2000 rate on stacks of other seeds (validation seeds, never looked
   at while building), with the registration difference and merge PSNR at each rate: the
   spread is the recommendation's reproducibility.
3. `mitk plan stack` for 2, 6, 12 and 20 mm: advice and time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RATES = "0.5,1,2,4,8"


def write_stack(folder: Path, seed: int, binning: int) -> list[str]:
    import tifffile

    from mitk_ops.simulate import simulate_stack

    stack = simulate_stack(n_images=5, relief_mm=12.0, seed=seed, binning=binning)
    paths = []
    for i, image in enumerate(stack.images):
        paths.append(str(folder / f"image_{i}.tif"))
        tifffile.imwrite(paths[-1], image)
    return paths


def timed(argv: list[str]) -> float:
    """Wall time (s) of one ``mitk`` command in a fresh process."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "flows.cli", *argv], check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--seeds", default="201,202,203", help="stacks for the spread")
    parser.add_argument("--size", type=int, default=1024, choices=(256, 512, 1024))
    args = parser.parse_args()
    binning = 1024 // args.size
    root = Path(__file__).resolve().parents[1]
    import os

    os.chdir(root)  # `python -m flows.cli` runs this checkout

    variants = {"both codecs": [], "JPEG 2000 only": ["--codecs", "jpeg2000"]}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        paths = write_stack(folder, seed=13, binning=binning)
        times: dict[str, list[float]] = {name: [] for name in ["merge", *variants]}
        for _ in range(args.repeats):
            for name, extra in variants.items():
                # a merge right before each study: the ratio compares like with like
                times["merge"].append(
                    timed(["merge", *paths, "--out", str(folder / "m.tif"), "--quiet"])
                )
                out = folder / name.replace(" ", "_")
                times[name].append(
                    timed(
                        ["plan", "compression", *paths, "--rates", RATES, "--out", str(out)]
                        + extra
                        + ["--quiet"]
                    )
                )
        study = json.loads((folder / "both_codecs" / "plan.json").read_text())
    merge_s = statistics.median(times["merge"])
    print(
        f"plan compression, 5 x {args.size}^2, rates {RATES} (target <= 60 s), median of "
        f"{args.repeats}; mitk merge {merge_s:.1f} s (timed before each study)"
    )
    for name in variants:
        study_s = statistics.median(times[name])
        print(f"  {name:15s} {study_s:6.1f} s = {study_s / merge_s:4.1f} merges")
    print(
        f"  inside (both codecs): compress {study['timings_s']['compress']:.1f} s, process "
        f"{study['timings_s']['process']:.1f} s; recommended "
        f"{study['recommended_bits_per_pixel']} bpp (JPEG "
        f"{study['jpeg_recommended_bits_per_pixel']}), borderline {study['borderline']}"
    )

    from mitk_ops.compression import compression_study
    from mitk_ops.simulate import simulate_stack

    seeds = [int(s) for s in args.seeds.split(",") if s]
    recommended = []
    print(f"recommendation spread over seeds {seeds} (JPEG 2000, {args.size}^2, 5 images):")
    for seed in seeds:
        stack = simulate_stack(n_images=5, relief_mm=12.0, seed=seed, binning=binning)
        result = compression_study(
            stack.images, rates=[float(r) for r in RATES.split(",")], codecs=["jpeg2000"]
        )
        recommended.append(result.recommended_bits_per_pixel)
        cells = ", ".join(
            f"{r.target_bits_per_pixel:g}: {r.registration_diff_px:.4f} px "
            f"{r.merge_psnr_db:.1f} dB {r.high_frequency_loss:+.2f} hf"
            for r in result.rates
        )
        flag = " (borderline)" if result.borderline else ""
        print(f"  seed {seed}: {cells} -> {result.recommended_bits_per_pixel} bpp{flag}")
    valid = [r for r in recommended if r is not None]
    spread = f"{min(valid):g}..{max(valid):g}" if valid else "none"
    print(f"  recommended: {recommended} (spread {spread} bpp)")

    from mitk_ops.planning import plan_stack

    print("plan stack (placement 1 mm RMS, 0.2 mm RMS per image, every point, P >= 0.95):")
    for relief in (2.0, 6.0, 12.0, 20.0):
        start = time.perf_counter()
        plan = plan_stack(relief)
        print(
            f"  {relief:4.0f} mm: {plan.n_images} images x {plan.step_mm:.2f} mm, "
            f"P {plan.in_focus_probability:.3f}, one fewer P "
            f"{plan.options[plan.n_images - 2].in_focus_probability:.3f}, "
            f"{plan.downlink_uncompressed_mbit:.0f} Mbit raw, frame "
            f"{plan.frame_in_focus_fraction:.2f} ({time.perf_counter() - start:.1f} s)"
        )


if __name__ == "__main__":
    main()

"""Speed, memory and accuracy of the 2-D core on a 5 x 1024x1024 simulated MI stack.

    .venv/bin/python bench/bench_stack.py [--repeats 3]

Simulates a rough-rock stack (written to a temporary folder), then runs register + parallax +
merge in a fresh process so that its peak RSS is the processing's own, and prints wall time
per stage (median of the repeats), peak RSS, accuracy against the ground truth and the
comparison with the reference image alone and the ECC + Laplacian-energy baseline.
Targets (this 2-core machine): total <= 2 s, peak RSS <= 1 GB. `process_stack` is the
library call that runs the same three steps (shadow handling off, as above).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_once(folder: Path) -> dict:
    """Process the stack in `folder` once; returns stage times (s) and products."""
    import tifffile

    from mitk_ops.merge import focal_section_merge
    from mitk_ops.parallax import estimate_stack_parallax
    from mitk_ops.register import register_stack

    images = [tifffile.imread(folder / f"image_{i}.tif") for i in range(5)]
    truth = json.loads((folder / "truth.json").read_text())
    times = {}
    start = time.perf_counter()
    registrations = register_stack(images)
    times["register"] = time.perf_counter() - start
    start = time.perf_counter()
    parallax = estimate_stack_parallax(images, registrations)
    times["parallax"] = time.perf_counter() - start
    start = time.perf_counter()
    merge = focal_section_merge(
        images,
        [p.correspondence_map for p in parallax],
        [r.gain for r in registrations],
        [r.offset for r in registrations],
        camera_distances_mm=truth["camera_distances_mm"],
        focus_distance_mm=truth["focus_distance_mm"],
    )
    times["merge"] = time.perf_counter() - start
    times["total"] = sum(times.values())
    from mitk_ops.process import process_stack

    start = time.perf_counter()
    process_stack(
        images,
        0,
        shadow=False,
        camera_distances_mm=truth["camera_distances_mm"],
        focus_distance_mm=truth["focus_distance_mm"],
    )
    times["process_stack"] = time.perf_counter() - start
    np.save(folder / "merged.npy", merge.merged)
    for i, p in enumerate(parallax):
        np.save(folder / f"est_map_{i}.npy", p.correspondence_map)
    (folder / "est.json").write_text(
        json.dumps([r.homography_ref_to_img.tolist() for r in registrations])
    )
    return times


def child(folder: Path, repeats: int) -> None:
    runs = [run_once(folder) for _ in range(repeats)]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stages = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(json.dumps({"stages": stages, "peak_rss_mb": peak_mb, "runs": runs}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.repeats)
        return

    import tifffile

    from bench.baselines import laplacian_energy_merge
    from mitk_ops.metrics import psnr
    from mitk_ops.simulate import oracle_merge, simulate_stack

    stack = simulate_stack(n_images=5, relief_mm=12.0, seed=13)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for i, image in enumerate(stack.images):
            tifffile.imwrite(folder / f"image_{i}.tif", image)
        (folder / "truth.json").write_text(
            json.dumps(
                {
                    "camera_distances_mm": stack.camera_distances_mm,
                    "focus_distance_mm": stack.focus_distance_mm,
                }
            )
        )
        out = subprocess.run(
            [sys.executable, __file__, "--child", str(folder), "--repeats", str(args.repeats)],
            capture_output=True,
            text=True,
            check=True,
        )
        report = json.loads(out.stdout.strip().splitlines()[-1])
        merged = np.load(folder / "merged.npy")
        maps = [np.load(folder / f"est_map_{i}.npy") for i in range(5)]
        homographies = [np.array(h) for h in json.loads((folder / "est.json").read_text())]

    from mitk_ops.metrics import homography_error_rms

    seen = np.all([np.isfinite(m[..., 0]) for m in stack.correspondence_maps], axis=0)
    seen[:8], seen[-8:], seen[:, :8], seen[:, -8:] = False, False, False, False
    epe = [np.linalg.norm(maps[i] - stack.correspondence_maps[i], axis=-1)[seen] for i in range(5)]
    epe_all = np.concatenate(epe[1:])
    oracle, _ = oracle_merge(stack)
    baseline_start = time.perf_counter()
    baseline = laplacian_energy_merge(stack.images[0].astype(np.float32), list(stack.images))
    baseline_s = time.perf_counter() - baseline_start
    truth = stack.sharp_reference
    stages = report["stages"]
    print(
        f"stack: 5 x {stack.images[0].shape[1]}x{stack.images[0].shape[0]}, relief 12 mm, "
        f"median of {args.repeats} runs in a fresh process"
    )
    for name in ("register", "parallax", "merge", "total"):
        print(f"  {name:9s} {stages[name]:6.2f} s")
    print(f"  process_stack (the library call doing the same): {stages['process_stack']:.2f} s")
    print(f"  peak RSS  {report['peak_rss_mb']:6.0f} MB (processing process, incl. Python+libs)")
    print("accuracy:")
    plane_errors = [
        homography_error_rms(h, t, truth.shape)
        for h, t in zip(homographies, stack.homographies_ref_to_img, strict=True)
    ]
    print(
        f"  homography vs mean-plane truth (rough rock, informative): "
        f"{max(plane_errors):.3f} px max"
    )
    print(
        f"  correspondence EPE: median {np.nanmedian(epe_all):.3f} px, "
        f"RMS {np.sqrt(np.nanmean(epe_all**2)):.3f} px, "
        f"worst image median {max(np.nanmedian(e) for e in epe[1:]):.3f} px"
    )
    print("merge PSNR vs true sharp image (dB):")
    for label, image in (
        ("mitk", merged),
        ("oracle", oracle),
        ("reference alone", stack.images[0]),
        ("ECC + max Laplacian", baseline),
    ):
        print(f"  {label:20s} {psnr(image, truth, seen):6.2f}")
    print(f"  (baseline took {baseline_s:.2f} s)")


if __name__ == "__main__":
    main()

"""Registration over the stack zoo: within spec, flagged, or silently wrong, per split.

    .venv/bin/python bench/bench_zoo.py [--split validation] [--n 30] [--start 0] [--binning 2]

Prints one line per stack (worst image error, the worst noise-predicted homography error,
merge PSNR against the oracle's, confidence, images left out, time) and a summary: the share
within spec (flat <= 0.01 px homography RMS, rough <= 0.05 px map end-point median, PSNR >=
oracle - 1 dB), flagged stacks (an image left out, or a registration flagged, e.g. as less
precise than the target), the share within spec or flagged, silent outputs with more than 1 px
error (must be zero), and the confidence ranges of registrations within 0.05 px and beyond
1 px.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mitk_ops.errors import RegistrationError
from mitk_ops.metrics import homography_error_rms, psnr
from mitk_ops.process import process_stack
from mitk_ops.simulate import oracle_merge
from mitk_ops.zoo import map_end_point_errors, seen_by_all, simulate_zoo_stack, zoo_scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="validation", choices=["tuning", "validation"])
    parser.add_argument("--n", type=int, default=30)
    parser.add_argument("--start", type=int, default=0, help="index of the first scene")
    parser.add_argument("--binning", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write per-stack figures to this file")
    args = parser.parse_args()
    rows: list[dict] = []
    within = flagged = accounted = silent = 0
    good_conf, bad_conf, times = [], [], []
    periodic = periodic_ok = 0
    for scene in zoo_scenes(args.split, args.n, start=args.start):
        stack = simulate_zoo_stack(scene, binning=args.binning)
        start = time.perf_counter()
        try:
            result = process_stack(
                stack.images, 0, shadow=False, camera_distances_mm=stack.camera_distances_mm
            )
        except RegistrationError as exc:
            flagged += 1
            accounted += 1
            print(f"{scene.name:26s} REFUSED {str(exc)[:90]}")
            continue
        times.append(time.perf_counter() - start)
        shape = stack.images[0].shape
        if scene.flat:
            errors = [
                homography_error_rms(r.homography_ref_to_img, h, shape)
                for r, h in zip(result.registrations, stack.homographies_ref_to_img, strict=True)
            ]
        else:
            errors = map_end_point_errors(stack, result.correspondence_maps)
        errors, regs = errors[1:], result.registrations[1:]
        for err, reg in zip(errors, regs, strict=True):
            if err <= 0.05:
                good_conf.append(reg.confidence)
            elif err > 1.0:
                bad_conf.append(reg.confidence)
                silent += reg.trusted
        mask = seen_by_all(stack)
        ours = psnr(result.merge.merged, stack.sharp_reference, mask)
        oracle = psnr(oracle_merge(stack)[0], stack.sharp_reference, mask)
        limit = 0.01 if scene.flat else 0.05
        ok = not result.excluded and max(errors) <= limit and ours >= oracle - 1.0
        is_flagged = bool(result.excluded) or any(r.flags for r in result.registrations)
        within += ok
        flagged += is_flagged
        accounted += ok or is_flagged
        predicted = max((r.predicted_error_px or 0.0) for r in regs)
        if scene.periodic:
            periodic += 1
            periodic_ok += max(errors) <= 0.05
        rows.append(
            {
                "scene": scene.name,
                "flat": scene.flat,
                "worst_px": float(max(errors)),
                "predicted_px": float(predicted),
                "flagged": is_flagged,
                "psnr_db": float(ours),
                "oracle_db": float(oracle),
                "seconds": times[-1],
            }
        )
        print(
            f"{scene.name:26s} relief {scene.relief_mm:5.1f} n={scene.n_images} worst "
            f"{max(errors):6.3f} px (predicted H {predicted:.3f})  PSNR {ours:5.1f} (oracle "
            f"{oracle:5.1f})  min conf {min(r.confidence for r in regs):.2f}  left out "
            f"{result.excluded}  {times[-1]:.1f} s  "
            f"{'ok' if ok else 'FLAGGED' if is_flagged else 'OUT OF SPEC'}",
            flush=True,
        )
    n = args.n
    last = args.start + n - 1
    print(f"\n{args.split} {args.start}..{last}, {n} stacks at binning {args.binning}:")
    print(
        f"  within spec {within}/{n} ({within / n:.0%}), flagged or refused {flagged}, "
        f"within spec or flagged {accounted}/{n} ({accounted / n:.0%}), silent > 1 px: {silent}"
    )
    print(f"  periodic within 0.05 px: {periodic_ok}/{periodic}")
    if good_conf:
        print(
            f"  confidence of registrations <= 0.05 px: {min(good_conf):.2f}..{max(good_conf):.2f}"
        )
    print(
        "  confidence of registrations > 1 px: "
        + (f"{min(bad_conf):.2f}..{max(bad_conf):.2f}" if bad_conf else "none occurred")
    )
    rough = [r["worst_px"] for r in rows if not r["flat"]]
    flat = [r["worst_px"] for r in rows if r["flat"]]
    gaps = [r["psnr_db"] - r["oracle_db"] for r in rows]
    if rough:
        print(
            f"  rough stacks: median of the worst image's map EPE median {np.median(rough):.4f} px"
        )
    if flat:
        print(f"  flat stacks: median of the worst homography RMS {np.median(flat):.4f} px")
    if gaps:
        print(f"  PSNR - oracle PSNR: median {np.median(gaps):+.2f} dB, min {min(gaps):+.2f} dB")
    print(f"  process_stack time: median {np.median(times):.2f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

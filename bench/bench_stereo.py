"""Speed and accuracy of ``mitk stereo`` on a simulated 1024 x 1024 MI stereo pair.

    .venv/bin/python bench/bench_stereo.py [--repeats 3] [--seed 201]

Simulates a pair (15 mm baseline, 2-5 mm relief, right camera reported 1 mm off), writes it as
TIFF files with a CAMS.json, then:

* runs ``mitk stereo LEFT RIGHT --cameras CAMS.json --out DIR`` in a fresh process (imports,
  reading, pose refinement, matching, triangulation, meshing, GLB/PLY/OBJ export and writing
  all included) and prints the median wall time (target: <= 10 s on this 2-core machine);
* times OpenCV's SGBM alone (8 paths, the same rectified pair and search range) in the same run,
  and prints the ratio;
* prints coverage and accuracy against the ground truth: height RMSE with exact cameras, shape
  RMSE after a depth scale + offset fit with the arm's cameras (and the fitted scale), for the
  full pipeline and for SGBM + left-right check alone (no subpixel refinement);
* checks that the GLB opens in trimesh with its texture.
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def figures(xyz: np.ndarray, pair) -> dict:
    """Coverage of the true overlap, height RMSE and shape RMSE (um) after scale + offset."""
    z = xyz[..., 2].astype(np.float64)
    z_true = pair.xyz[..., 2].astype(np.float64)
    ok = pair.overlap & np.isfinite(z)
    design = np.column_stack([z[ok], np.ones(int(ok.sum()))])
    coef, *_ = np.linalg.lstsq(design, z_true[ok], rcond=None)
    return {
        "coverage": float(ok.sum() / pair.overlap.sum()),
        "rmse_um": float(np.sqrt(np.mean((z[ok] - z_true[ok]) ** 2)) * 1e6),
        "shape_rmse_um": float(np.sqrt(np.mean((design @ coef - z_true[ok]) ** 2)) * 1e6),
        "scale": float(coef[0]),
    }


def write_pair(folder: Path, seed: int):
    from mitk_ops.imageio import write_tiff
    from mitk_ops.simulate_stereo import simulate_stereo_pair

    pair = simulate_stereo_pair(seed=seed)
    write_tiff(folder / "left.tif", pair.left)
    write_tiff(folder / "right.tif", pair.right)
    cams = {name: {k: getattr(model, k).tolist() for k in "CAHV"}
            for name, model in (("left.tif", pair.left_model),
                                ("right.tif", pair.right_model_arm))}
    (folder / "cams.json").write_text(json.dumps(cams))
    return pair


def time_cli(folder: Path, out: Path) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "flows.cli", "stereo", str(folder / "left.tif"),
                    str(folder / "right.tif"), "--cameras", str(folder / "cams.json"),
                    "--out", str(out), "--quiet"], check=True,
                   cwd=Path(__file__).resolve().parents[1], stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def time_sgbm_alone(pair, repeats: int) -> tuple[float, tuple[int, int], int]:
    """OpenCV SGBM (HH, both directions as the pipeline's left-right check needs) on the
    pipeline's own rectified pair."""
    import cv2

    from mitk_ops import stereo as st

    points_l, points_r = st.match_features(pair.left, pair.right)
    pose = st.refine_relative_pose(pair.left_model, pair.right_model_arm, points_l, points_r)
    focal = pair.left_model.focal_length_px
    sparse = st.triangulate_points(pair.left_model, pose.right_model, pose.inlier_left,
                                   pose.inlier_right)
    d_range = st.disparity_range_from_points(sparse, pair.left_model, pose.right_model, focal)
    rect = st.rectify(pair.left_model, pose.right_model, pair.left.shape, pair.right.shape,
                      d_range)
    left = st.stretch_to_uint8(st.fill_outside(st.resample(pair.left, rect.map_left)))
    right = st.stretch_to_uint8(st.fill_outside(st.resample(pair.right, rect.map_right)))
    block = 5
    matcher = cv2.StereoSGBM.create(0, rect.num_disparities, block, P1=8 * block**2,
                                    P2=32 * block**2, mode=cv2.STEREO_SGBM_MODE_HH)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        matcher.compute(left, right)
        matcher.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
        times.append(time.perf_counter() - start)
    return statistics.median(times), rect.shape, rect.num_disparities


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=201)
    args = parser.parse_args()
    from mitk_ops import mesh as meshing
    from mitk_ops import stereo as st

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        pair = write_pair(folder, args.seed)
        cli_times = [time_cli(folder, folder / f"out{k}") for k in range(args.repeats)]
        sgbm_time, rect_shape, num = time_sgbm_alone(pair, args.repeats)
        glb = meshing.load_glb((folder / "out0" / "mesh.glb").read_bytes())
        texture = glb.visual.material.baseColorTexture
        document = json.loads((folder / "out0" / "stereo.json").read_text())
    cli = statistics.median(cli_times)
    print(f"1024 x 1024 pair (seed {args.seed}, relief {pair.parameters['relief_mm']:.2f} mm) "
          f"to GLB, `mitk stereo` in a fresh process: median {cli:.2f} s over {args.repeats} "
          f"({', '.join(f'{t:.2f}' for t in cli_times)}); target <= 10 s")
    print(f"OpenCV SGBM HH alone, both directions, rectified {rect_shape[1]} x {rect_shape[0]} "
          f"px, {num} disparities: median {sgbm_time:.2f} s; pipeline / SGBM = "
          f"{cli / sgbm_time:.1f}")
    print(f"GLB: {len(glb.faces)} triangles, texture {texture.size if texture else None}, "
          f"pose residual {document['pose']['residual_rms_px']:.3f} px, baseline "
          f"{document['pose']['baseline_m'] * 1e3:.3f} mm from the arm (true 15.000)")
    rows = []
    for cameras, right_model, refine_pose in (("exact", pair.right_model, False),
                                             ("arm 1 mm off", pair.right_model_arm, True)):
        for label, refine in (("pipeline", True), ("SGBM + LR check only", False)):
            result = st.reconstruct_pair(pair.left, pair.right, pair.left_model, right_model,
                                         refine_pose=refine_pose, refine=refine)
            rows.append((cameras, label, figures(result.xyz, pair)))
    print(f"{'cameras':<14}{'matcher':<24}{'coverage':>9}{'RMSE um':>9}{'shape um':>9}"
          f"{'scale':>8}")
    for cameras, label, fig in rows:
        print(f"{cameras:<14}{label:<24}{fig['coverage']:>9.1%}{fig['rmse_um']:>9.1f}"
              f"{fig['shape_rmse_um']:>9.1f}{fig['scale']:>8.4f}")


if __name__ == "__main__":
    main()

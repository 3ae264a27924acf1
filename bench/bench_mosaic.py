"""Speed and accuracy of mesh mosaics (``mitk_ops.mosaic``) and draping (``mitk_ops.drape``).

    .venv/bin/python bench/bench_mosaic.py [--repeats 3] [--seeds 1 11] [--vertices 100000]

Mosaics: simulated 2 x 2 mosaics of MI meshes (25 % overlap, 8 um noise, 1 mm / 2 deg arm
error; seed 1 was used while developing, 11 is a validation seed). For each it prints the
median wall time of `register_meshes` on the four meshes with their texture images (target:
<= 20 s for ~100k vertices each on this 2-core machine), with per-vertex colours instead,
without either, and, timed in the same run, of the peer: Open3D point-to-plane ICP
from the arm poses (each mesh onto the union of those placed before it, 2 mm correspondence
distance), with the ratio; and each mesh's vertex RMS error vs truth for each (target <= 3 um),
with mitk's predicted error and confidence flags.

Draping: a simulated terrain of about 200k vertices where the real MI CAHVOR model of
tests/data/mer/ looks, four MI images from four arm positions (seeds 1-3). Prints the median
wall time of `drape` (target: <= 15 s), and against the truth: texture error (RMS and 99.9th
percentile, % of the DN range; target <= 2 %), occluded vertices textured by the view they
are hidden from (target 0), vertices not given their finest view (target 0); and the same for
the mission's rule, "the first image that sees the vertex", timed in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MI = (Path(__file__).resolve().parents[1] / "tests" / "data" / "mer"
      / "1m581290805ilfd2fcp2907m2m1.img")


def timed(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def open3d_icp_peer(meshes):
    """Open3D point-to-plane ICP from the arm poses: each mesh onto the union of the previous."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = []
    for vertices, _ in meshes:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vertices))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        clouds.append(cloud)
    poses = [np.eye(4)]
    placed = o3d.geometry.PointCloud(clouds[0])
    for cloud in clouds[1:]:
        result = reg.registration_icp(cloud, placed, 2e-3, np.eye(4),
                                      reg.TransformationEstimationPointToPlane(),
                                      reg.ICPConvergenceCriteria(max_iteration=50))
        pose = np.asarray(result.transformation)
        poses.append(pose)
        moved = o3d.geometry.PointCloud(cloud)
        moved.transform(pose)
        placed += moved
    return poses


def bench_mosaic(seed, vertices, repeats):
    from mitk_ops.mosaic import register_meshes
    from mitk_ops.simulate_mosaic import simulate_mesh_mosaic, vertex_rms_error

    sim = simulate_mesh_mosaic(seed=seed, vertices_per_mesh=vertices)
    n_vertices = [len(v) for v, _ in sim.meshes]
    t_mitk, result = timed(lambda: register_meshes(sim.meshes, textures=sim.textures), repeats)
    t_colors, colored = timed(lambda: register_meshes(sim.meshes, colors=sim.colors), repeats)
    t_geometric, geometric = timed(lambda: register_meshes(sim.meshes), repeats)
    t_peer, peer = timed(lambda: open3d_icp_peer(sim.meshes), repeats)

    def errors(transforms):
        gauge = transforms[0] @ np.linalg.inv(sim.true_transforms[0])
        return [vertex_rms_error(t, sim.true_transforms[i], sim.clean_vertices[i], gauge) * 1e6
                for i, t in enumerate(transforms)]

    mine = errors([p.transform for p in result.poses])
    vertex_colors = errors([p.transform for p in colored.poses])
    shapes_only = errors([p.transform for p in geometric.poses])
    theirs = errors(peer)
    print(f"mosaic seed {seed}: 4 meshes of {min(n_vertices)}-{max(n_vertices)} vertices")
    print(f"  mitk register_meshes {t_mitk:.1f} s (median of {repeats}), Open3D point-to-plane "
          f"ICP from the arm poses {t_peer:.1f} s: ratio {t_mitk / t_peer:.1f}x; with vertex "
          f"colours instead of the textures {t_colors:.1f} s, by the geometry alone "
          f"{t_geometric:.1f} s")
    for i, pose in enumerate(result.poses):
        print(f"  mesh {i}: mitk {mine[i]:7.2f} um (predicted {pose.uncertainty_m * 1e6:5.2f}, "
              f"{'confident' if pose.reliable else 'FLAGGED'}; vertex colours "
              f"{vertex_colors[i]:6.2f}, predicted {colored.poses[i].uncertainty_m * 1e6:5.2f}; "
              f"geometry alone {shapes_only[i]:6.2f}), Open3D ICP {theirs[i]:9.1f} um")
    for i, pose in enumerate(result.poses):
        if pose.flags:
            print(f"  mesh {i} flagged: {'; '.join(pose.flags)}")
    # each textured pair's joint pose against its geometric fit (flagged above 22.5, 6 dof)
    print("  texture vs geometry chi2: " + ", ".join(
        f"{e.source}-{e.target} {e.texture_chi2:.1f}" for e in result.pairs
        if e.texture_chi2 is not None))
    print(f"  worst mitk {max(mine):.2f} um (target <= 3; vertex colours "
          f"{max(vertex_colors):.2f}, geometry alone {max(shapes_only):.2f}), worst Open3D ICP "
          f"{max(theirs):.1f} um")


def first_view(samples):
    """The mission's rule: each vertex to the first image that sees it."""
    visible = samples.visible
    first = np.where(visible.any(axis=1), np.argmax(visible, axis=1), -1)
    dn = np.full(len(first), np.nan, np.float32)
    ok = first >= 0
    dn[ok] = samples.values[np.flatnonzero(ok), first[ok]]
    return first, dn


def drape_figures(sim, best, dn, footprint):
    textured = np.isfinite(dn)
    error = np.abs(dn[textured] - sim.true_dn[textured]) / sim.dn_range * 100
    # the analytic boulder and its grid mesh part by up to about two vertex spacings
    margin = max(0.3e-3, 2 * sim.parameters["spacing_mm"] * 1e-3)
    hidden_textured = sum(int((best[sim.occluded_by_boulder(c, margin)] == k).sum())
                          for k, c in enumerate(sim.cameras))
    seen = np.isfinite(footprint).any(axis=1)
    finest = np.argmin(footprint, axis=1)
    chosen = footprint[seen, np.maximum(best[seen], 0)]
    coarser = int((chosen > 1.02 * footprint[seen, finest[seen]]).sum())
    return (f"{textured.sum()} textured, error RMS {np.sqrt(np.mean(error ** 2)):.2f} % / "
            f"99.9th pct {np.percentile(error, 99.9):.2f} % / max {error.max():.1f} % of the DN "
            f"range, {hidden_textured} hidden vertices textured, {coarser} not the finest view")


def bench_drape(seed, repeats):
    from mitk_ops import drape as dr
    from mitk_ops.camera import from_record
    from mitk_ops.pds import read_product
    from mitk_ops.simulate_drape import simulate_drape

    _, record = read_product(MI)
    sim = simulate_drape(from_record(record), seed=seed, spacing_mm=80.0 / 447)
    t_mitk, result = timed(lambda: dr.drape(sim.vertices, sim.faces, sim.images, sim.cameras),
                           repeats)

    def mission():
        scene = dr.terrain_scene(sim.vertices, sim.faces, sim.cameras)
        depths = [dr.view_depth(scene, c, im.shape) for c, im in zip(sim.cameras, sim.images,
                                                                     strict=True)]
        samples = dr.sample_views(scene.vertices, scene.normals, sim.images, sim.cameras,
                                  depths, 0.5 * scene.spacing_m)
        return first_view(samples)

    t_first, (first, first_dn) = timed(mission, repeats)
    print(f"drape seed {seed}: {len(sim.vertices)} terrain vertices, 4 MI images (real CAHVOR)")
    print(f"  mitk drape {t_mitk:.1f} s (median of {repeats}; atlas baking included), "
          f"first-view rule {t_first:.1f} s: ratio {t_mitk / t_first:.1f}x")
    mine = drape_figures(sim, result.best_view, result.vertex_dn, result.footprint_m)
    print(f"  mitk:       {mine}")
    print(f"  first view: {drape_figures(sim, first, first_dn, result.footprint_m)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, nargs="*", default=[1, 11])
    parser.add_argument("--drape-seeds", type=int, nargs="*", default=[1, 2, 3])
    parser.add_argument("--vertices", type=int, default=100_000)
    args = parser.parse_args()
    import open3d  # noqa: F401  (imported once, outside the timings)

    for seed in args.seeds:
        bench_mosaic(seed, args.vertices, args.repeats)
    for seed in args.drape_seeds:
        bench_drape(seed, args.repeats)


if __name__ == "__main__":
    main()

"""Draping MI images on terrain against simulated truth: texture error, occlusion, finest view.

The real MI CAHVOR model of tests/data/mer/ places the terrain and its four arm positions;
seed 1 was used while developing, seed 2 is the validation scene here (bench/bench_mosaic.py
prints the figures of seeds 1-3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mitk_ops import drape as dr
from mitk_ops.camera import CAHV, from_record
from mitk_ops.mesh import grid_triangles, load_glb
from mitk_ops.pds import read_product
from mitk_ops.simulate_drape import simulate_drape

DATA = Path(__file__).parent / "data" / "mer"
MI = DATA / "1m581290805ilfd2fcp2907m2m1.img"


def plane(z=0.07, half=0.01, n=81, bump=None):
    g = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(g, g)
    gz = np.full_like(gx, z) if bump is None else bump(gx, gy)
    return grid_triangles(np.dstack([gx, gy, gz]))[:2]


def pinhole(centre, f=400.0, size=96):
    return CAHV.from_pinhole(centre, np.eye(3), f, f, (size - 1) / 2, (size - 1) / 2)


@pytest.mark.slow
def test_finest_view_wins_not_the_first():
    vertices, faces = plane()
    far, near = pinhole([0, 0, -0.03]), pinhole([0.002, 0, 0.02])
    images = [np.full((96, 96), 1000.0), np.full((96, 96), 2000.0)]
    result = dr.drape(vertices, faces, images, [far, near])
    both = (result.footprint_m < np.inf).all(axis=1)
    assert both.sum() > 100
    assert (result.best_view[both] == 1).all()
    # the near view is 2x finer: no blending there, its DN only
    assert np.allclose(result.vertex_dn[both], 2000.0)


def test_occluded_vertices_get_no_texture_from_the_hidden_view():
    # a 3 mm tall block in the middle of the plane, a camera looking past it obliquely
    def bump(gx, gy):
        return 0.07 - 0.003 * ((np.abs(gx) < 0.002) & (np.abs(gy) < 0.002))

    vertices, faces = plane(bump=bump, n=161)
    camera = CAHV.from_pinhole([0.02, 0, 0.0], _look_rotation([0.02, 0, 0], [0, 0, 0.07]),
                               300.0, 300.0, 63.5, 63.5)
    result = dr.drape(vertices, faces, [np.full((128, 128), 1500.0)], [camera])
    # ground (z = 0.07) whose line of sight crosses the block's top (z = 0.067) inside it
    margin = 2.5e-4
    ground = (vertices[:, 2] > 0.0699) & (np.abs(vertices[:, :2]).max(axis=1) > 0.002 + margin)
    t = (0.067 - camera.C[2]) / (vertices[:, 2] - camera.C[2])
    crossing = camera.C + t[:, None] * (vertices - camera.C)
    behind = ground & (np.abs(crossing[:, :2]).max(axis=1) < 0.002 - margin)
    assert behind.sum() > 20
    assert result.occluded[behind, 0].all()
    assert np.isnan(result.vertex_dn[behind]).all() and (result.best_view[behind] == -1).all()


def _look_rotation(centre, target):
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0, 1.0, 0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def test_glb_round_trip_keeps_geometry_and_texture():
    vertices, faces = plane()
    image = np.tile(np.linspace(500, 3500, 96, dtype=np.float32), (96, 1))
    result = dr.drape(vertices, faces, [image], [pinhole([0, 0, 0])])
    glb = dr.export_glb(result, (500.0, 3500.0))
    mesh = load_glb(glb)
    assert len(mesh.faces) == len(faces)
    assert np.allclose(np.sort(mesh.vertices[:, 0]), np.sort(result.uv_vertices[:, 0]))
    # the texture at each vertex's UV is the image's DN there (8-bit stretch)
    tex = np.asarray(mesh.visual.material.baseColorTexture.convert("L"), float)
    rows, cols = tex.shape
    x = np.clip(mesh.visual.uv[:, 0] * cols - 0.5, 0, cols - 1).round().astype(int)
    y = np.clip((1 - mesh.visual.uv[:, 1]) * rows - 0.5, 0, rows - 1).round().astype(int)
    dn = 500 + tex[y, x] / 255 * 3000
    pix = pinhole([0, 0, 0]).project(mesh.vertices)
    truth = np.interp(pix[:, 0], np.arange(96), image[0])
    inside = (pix > 3).all(axis=1) & (pix < 92).all(axis=1)
    assert inside.sum() > 1000
    # 8 bits (12 DN a step) and a chart at every 2nd pixel of a 32 DN/px ramp
    assert np.abs(dn - truth)[inside].max() < 40


@pytest.fixture(scope="module", params=[2])
def scene(request):
    _, record = read_product(MI)
    sim = simulate_drape(from_record(record), seed=request.param)
    return sim, dr.drape(sim.vertices, sim.faces, sim.images, sim.cameras)


@pytest.mark.slow
def test_texture_error_within_2_percent_of_the_dn_range(scene):
    sim, result = scene
    textured = np.isfinite(result.vertex_dn)
    assert textured.sum() > 10_000
    error = np.abs(result.vertex_dn[textured] - sim.true_dn[textured]) / sim.dn_range
    assert np.sqrt(np.mean(error ** 2)) < 0.005
    assert error.max() <= 0.02, f"max {error.max():.1%}"


@pytest.mark.slow
def test_no_occluded_vertex_is_textured_by_the_view_it_is_hidden_from(scene):
    sim, result = scene
    hidden_any = 0
    for k, camera in enumerate(sim.cameras):
        hidden = sim.occluded_by_boulder(camera, margin_m=0.3e-3)
        hidden_any += hidden.sum()
        assert (result.weights[hidden, k] == 0).all()
        assert (result.best_view[hidden] != k).all()
    assert hidden_any > 50  # the scene has occlusions to test


@pytest.mark.slow
def test_every_vertex_gets_the_finest_view_that_sees_it(scene):
    sim, result = scene
    normals = dr.terrain_scene(sim.vertices, sim.faces, sim.cameras).normals
    footprints, every = [], []
    for camera, image in zip(sim.cameras, sim.images, strict=True):
        pix = camera.project(sim.vertices)
        rows, cols = image.shape
        inside = ((pix[:, 0] > 4) & (pix[:, 1] > 4) & (pix[:, 0] < cols - 5)
                  & (pix[:, 1] < rows - 5))
        ray = sim.vertices - camera.C
        distance = np.linalg.norm(ray, axis=1)
        ray /= distance[:, None]
        # in the field of view: the pixel's own ray (the model's backprojection) comes back
        # through the vertex (the distortion polynomial folds far-off points into the frame)
        _, back = camera.backproject(np.nan_to_num(pix))
        inside &= np.einsum("ij,ij->i", back, ray) > np.cos(1.0 / camera.focal_length_px)
        cosine = -np.einsum("ij,ij->i", ray, normals)
        ok = inside & (cosine > 0.2) & sim.clear_of_boulder(camera, margin_m=0.5e-3)
        size = distance / (camera.focal_length_px * np.maximum(cosine, 1e-6))
        every.append(np.where(cosine > 0, size, np.inf))
        footprints.append(np.where(ok, size, np.inf))
    footprints, every = np.stack(footprints, axis=1), np.stack(every, axis=1)
    seen = np.isfinite(footprints).any(axis=1)
    assert seen.sum() > 10_000
    assert (result.best_view[seen] >= 0).all(), "a visible vertex left untextured"
    # the chosen view is as fine as the finest view that truly sees the vertex
    chosen = every[seen, result.best_view[seen]]
    worse = chosen > 1.02 * footprints[seen].min(axis=1)
    assert not worse.any(), f"{worse.sum()} of {seen.sum()} vertices got a coarser view"
    # and the finest view keeps the largest blend weight
    w = result.weights[seen]
    assert (w[np.arange(len(w)), result.best_view[seen]] >= w.max(axis=1)).all()


@pytest.mark.slow
def test_ground_resolution_is_reported_per_image(scene):
    sim, result = scene
    per_image = result.per_image()
    assert len(per_image) == 4
    assert sum(p["vertices_textured"] for p in per_image) == int((result.best_view >= 0).sum())
    # the real model at 70 mm: about 30 um per pixel
    assert 25e-6 < per_image[0]["ground_resolution_m"]["median"] < 35e-6

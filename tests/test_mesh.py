"""Meshes from xyz grids: depth jumps, holes, decimation to a stated size, textured exports."""

from __future__ import annotations

import io

import numpy as np
import pytest

from mitk_ops import mesh as meshing
from mitk_ops.camera import CAHV


@pytest.fixture()
def camera() -> CAHV:
    return CAHV.from_pinhole([0, 0, 0], np.eye(3), 500.0, 500.0, 63.5, 47.5)


def plane_grid(camera: CAHV, shape=(96, 128), depth=0.07) -> np.ndarray:
    """xyz of a fronto-parallel plane at `depth` m seen by `camera`, on its pixel grid."""
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    origins, rays = camera.backproject(np.column_stack([xs.ravel(), ys.ravel()]))
    points = origins + rays * (depth / rays[:, 2:3])
    return points.reshape(shape + (3,)).astype(np.float32)


def test_no_faces_across_a_depth_jump(camera):
    xyz = plane_grid(camera)
    xyz[:, 64:, 2] += 0.005  # a 5 mm step between columns 63 and 64
    vertices, faces, pixels = meshing.grid_triangles(xyz)
    columns = pixels[faces][..., 0]
    assert len(faces) == 2 * 95 * 126  # every quad except the 95 that straddle the step
    assert not ((columns.min(axis=1) <= 63) & (columns.max(axis=1) >= 64)).any()


def test_holes_stay_open(camera):
    xyz = plane_grid(camera)
    xyz[40:50, 60:70] = np.nan
    vertices, faces, pixels = meshing.grid_triangles(xyz)
    assert len(vertices) == 96 * 128 - 100
    inside = (pixels[:, 0] >= 60) & (pixels[:, 0] < 70) & (pixels[:, 1] >= 40) & (pixels[:, 1] < 50)
    assert not inside.any()
    # every triangle's vertices are real points, none is made up inside the hole
    centroids = pixels[faces].mean(axis=1)
    in_hole = ((centroids[:, 0] > 59.5) & (centroids[:, 0] < 69.5)
               & (centroids[:, 1] > 39.5) & (centroids[:, 1] < 49.5))
    assert not in_hole.any()


def test_decimation_to_stated_size_keeps_the_surface(camera):
    xyz = plane_grid(camera, shape=(200, 260))
    ys, xs = np.mgrid[0:200, 0:260]
    xyz[..., 2] += 0.002 * np.sin(xs / 25.0) * np.cos(ys / 30.0)
    texture = (np.indices((200, 260)).sum(axis=0) % 256).astype(np.uint8)
    mesh = meshing.mesh_from_xyz(xyz, texture, camera, target_triangles=5000)
    assert 4500 <= len(mesh.faces) <= 5000
    # decimated vertices stay on the surface z(X, Y) the grid sampled
    xs = mesh.vertices[:, 0] * 500.0 / 0.07 + 63.5
    ys = mesh.vertices[:, 1] * 500.0 / 0.07 + 47.5
    surface = 0.07 + 0.002 * np.sin(xs / 25.0) * np.cos(ys / 30.0)
    error = np.abs(mesh.vertices[:, 2] - surface)
    p95 = np.percentile(error, 95)
    print(f"\n5000-triangle decimation of a 2 mm relief: 95th percentile {p95 * 1e6:.1f} um")
    assert p95 < 3e-5


def test_exports_carry_the_texture(camera):
    import trimesh

    xyz = plane_grid(camera)
    texture = np.tile(np.arange(128, dtype=np.uint8) * 2, (96, 1))
    mesh = meshing.mesh_from_xyz(xyz, texture, camera, target_triangles=2000)
    files = meshing.export_files(mesh)
    assert set(files) == set(meshing.MESH_FILES)
    glb = meshing.load_glb(files["mesh.glb"])
    image = glb.visual.material.baseColorTexture
    assert image is not None and image.size == (128, 96)
    assert glb.visual.uv.shape == (len(glb.vertices), 2)
    # metres, the camera's frame, no axis swap
    assert np.allclose(glb.vertices[:, 2], 0.07, atol=1e-6)
    # the UV of a vertex points at the texture column it projects to (gradient texture)
    pix = camera.project(glb.vertices)
    assert np.allclose(glb.visual.uv[:, 0] * 128 - 0.5, pix[:, 0], atol=1e-3)
    mtl = files["mesh.mtl"].decode()
    assert "map_Kd mesh.png" in mtl and b"mtllib mesh.mtl" in files["mesh.obj"]
    ply = trimesh.load(io.BytesIO(files["mesh.ply"]), file_type="ply")
    assert len(ply.faces) == len(mesh.faces)

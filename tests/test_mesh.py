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


@pytest.mark.slow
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


def test_texture_image_reads_the_exports_texture_the_right_way_up(camera, tmp_path):
    """`texture_image` gives a GLB's and an OBJ's image with its rows down and UVs whose
    pixels (`uv_to_pixels`) are where each vertex projects; a PLY has vertex colours only."""
    from scipy.ndimage import map_coordinates

    xyz = plane_grid(camera)
    ys, xs = np.mgrid[0:96, 0:128]
    texture = np.rint(xs + 1.3 * ys).astype(np.uint8)  # a ramp along both axes: a flip shows
    mesh = meshing.mesh_from_xyz(xyz, texture, camera, target_triangles=2000)
    for name, data in meshing.export_files(mesh).items():
        (tmp_path / name).write_bytes(data)
    for name in ("mesh.glb", "mesh.obj"):
        read = meshing.read_mesh_file(tmp_path / name)
        image, uv = meshing.texture_image(read)
        assert image.dtype == np.float64 and np.array_equal(image, texture)
        xy = meshing.uv_to_pixels(uv, image.shape)
        assert np.allclose(xy, camera.project(np.asarray(read.vertices)), atol=1e-3)
        sampled = map_coordinates(image, [xy[:, 1], xy[:, 0]], order=1, mode="nearest")
        assert np.allclose(sampled, xy[:, 0] + 1.3 * xy[:, 1], atol=0.5)  # the rounding
    ply = meshing.read_mesh_file(tmp_path / "mesh.ply")
    assert meshing.texture_image(ply) is None and meshing.vertex_grey_levels(ply) is not None


@pytest.mark.parametrize("mode", ["I;16", "RGBA"])
def test_texture_image_of_a_16_bit_or_rgba_glb(mode, tmp_path):
    """A 16-bit grey texture keeps its levels (Pillow's RGB conversion clips it at 255); an
    RGBA one is the mean of its colour channels, its alpha left out."""
    import trimesh
    from PIL import Image

    gy, gx = np.mgrid[0:20, 0:20] * 1e-4
    v, f, _ = meshing.grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    ramp = np.tile(np.arange(20), (10, 1))
    if mode == "I;16":
        levels = ramp * 3000.0
        picture = Image.fromarray(levels.astype(np.uint16))
    else:
        levels = ramp * 8.0
        rgb = np.dstack([ramp * 4, ramp * 8, ramp * 12]).astype(np.uint8)
        picture = Image.fromarray(np.dstack([rgb, np.full(ramp.shape, 77, np.uint8)]), "RGBA")
    uv = meshing.pixels_to_uv(np.column_stack([v[:, 0] / 1e-4, v[:, 1] / 2e-4]), ramp.shape)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=picture)
    glb = tmp_path / "mesh.glb"
    glb.write_bytes(trimesh.Trimesh(v, f, visual=visual, process=False).export(file_type="glb"))
    image, _ = meshing.texture_image(meshing.read_mesh_file(glb))
    assert np.array_equal(image, levels)


def test_texture_at_vertices_blurs_by_the_footprint_in_pixels_at_any_width():
    """`texture_at_vertices` (the one home of a texture's vertex grey levels, for
    `vertex_grey_levels` and `mitk_ops.mosaic.prepare_mesh`): the blur is `footprint` times
    the median edge in texture pixels, and a width of a fraction of a pixel still blurs (no
    step where a threshold would start it)."""
    from scipy.ndimage import gaussian_filter, map_coordinates

    gy, gx = np.mgrid[0:20, 0:20] * 1e-4
    v, f, _ = meshing.grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    image = np.random.default_rng(0).uniform(0, 255, (60, 60))
    xy = v[:, :2] / 1e-4 * 3 + 1  # 3 pixels a side
    uv = meshing.pixels_to_uv(xy, image.shape)
    edge_px = np.median(np.linalg.norm(xy[f[:, 0]] - xy[f[:, 1]], axis=1))  # sides, diagonals
    for footprint in (0.5, 0.07):  # 1.8 px and 0.25 px
        blurred = gaussian_filter(image, footprint * edge_px, mode="nearest")
        expected = map_coordinates(blurred, [xy[:, 1], xy[:, 0]], order=1, mode="nearest")
        got = meshing.texture_at_vertices(image, uv, f, footprint=footprint)
        assert np.allclose(got, expected, rtol=0, atol=1e-9)
    sharp = meshing.texture_at_vertices(image, uv, f, footprint=0)
    assert np.allclose(sharp, map_coordinates(image, [xy[:, 1], xy[:, 0]], order=1), atol=1e-9)
    assert 0 < np.abs(got - sharp).max() < 0.05 * np.ptp(image)  # slightly, not a step
    rgb = np.dstack([image, image + 10, image + 20])
    assert np.allclose(meshing.texture_at_vertices(rgb, uv, f), 10 + meshing.texture_at_vertices(
        image, uv, f))


@pytest.mark.slow
def test_merged_texture_is_sharper_than_the_left_image():
    """A stereo pair whose left image is the middle of a 5-image focus stack over 14 mm of
    relief (validation seed; seed 1 was used while developing): the stack's merge, put on the
    left image's grid through the member's registration and parallax map, is closer to the
    all-in-focus truth than the left image, by far where the left image is out of focus
    (defocus blur sigma > 0.6 px, a third of it), and no worse where it is in focus; through
    the homography alone it is not (the parallax of 14 mm of relief matters)."""
    from mitk_ops.mesh import merged_on_image_grid
    from mitk_ops.metrics import psnr
    from mitk_ops.process import process_stack
    from mitk_ops.sharpness import local_variation
    from mitk_ops.simulate import MICamera
    from mitk_ops.simulate_stereo import simulate_stereo_stack

    sim = simulate_stereo_stack(seed=101, n_images=5, relief_mm=14.0, binning=1)
    result = process_stack(sim.stack, 0, shadow=False)
    k = sim.left_index
    reg = result.registrations[k]
    left = sim.stack[k].astype(np.float32)
    through_map = merged_on_image_grid(result.merge.merged, reg.homography_ref_to_img, left,
                                       correspondence_map=result.correspondence_maps[k],
                                       gain=reg.gain, offset=reg.offset)
    homography_only = merged_on_image_grid(result.merge.merged, reg.homography_ref_to_img,
                                           left, gain=reg.gain, offset=reg.offset)
    truth = sim.all_in_focus
    blur = MICamera().blur_sigma_px(sim.pair.xyz[..., 2] * 1e3)  # the left image's defocus
    inner = np.zeros(truth.shape, bool)
    inner[32:-32, 32:-32] = True
    regions = {"all": inner, "defocused": inner & (blur > 0.6), "in focus": inner & (blur < 0.3)}

    def scores(image):
        design = np.column_stack([image[inner], np.ones(int(inner.sum()))])
        coef, *_ = np.linalg.lstsq(design, truth[inner], rcond=None)  # photometry aside
        fitted = image * coef[0] + coef[1]
        sharp = local_variation(fitted)
        return {name: (psnr(fitted, truth, m), float(np.mean(sharp[m])))
                for name, m in regions.items()}

    ours, own, homography = scores(through_map), scores(left), scores(homography_only)
    sharp_truth = float(np.mean(local_variation(truth)[regions["defocused"]]))
    print(f"\ndefocused {regions['defocused'][inner].mean():.0%} of the image; PSNR vs "
          "all-in-focus (dB) and sharpness, merge through the map / left image / merge "
          "through the homography:")
    for name in regions:
        print(f"  {name}: {ours[name][0]:.2f} / {own[name][0]:.2f} / {homography[name][0]:.2f}"
              f" dB; sharpness {ours[name][1]:.0f} / {own[name][1]:.0f} (truth defocused "
              f"{sharp_truth:.0f})")
    assert ours["all"][0] > own["all"][0] + 2.0
    assert ours["defocused"][0] > own["defocused"][0] + 5.0
    assert ours["in focus"][0] > own["in focus"][0] - 1.0
    assert abs(ours["defocused"][1] - sharp_truth) < abs(own["defocused"][1] - sharp_truth)
    assert homography["all"][0] < ours["all"][0] - 3.0

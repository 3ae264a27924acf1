"""Mesh mosaics against simulated truth: pairs from far arm starts, 2 x 2 grids, a 10-mesh loop,
small overlaps (within spec or flagged, never a confident wrong pose), similarity onto terrain
and the manual transforms file.

Seeds 1 and 2 were used while developing; the targets are asserted on validation seeds
11-13 (2 x 2), 21-23 (loop) and 31-32 (15 % overlap), never tuned on, with meshes as dense as
the stereo step makes them (`PRODUCT_VERTICES`).
"""

from __future__ import annotations

import numpy as np
import pytest

from mitk_ops import mosaic
from mitk_ops.errors import BadInputError
from mitk_ops.mosaic import apply_transform
from mitk_ops.simulate_mosaic import simulate_mesh_mosaic, terrain_mesh, vertex_rms_error

UM = 1e-6
# The stereo step's mesh of a full-resolution MI pair: 50k triangles (the mesh module's
# default), 25.4k vertices over 15.5 x 30.4 mm on a simulated 1024 x 1024 pair.
PRODUCT_VERTICES = 25_000


def mesh_errors(sim, result) -> list[float]:
    """Vertex RMS error (m) of every mesh vs truth, in the fixed mesh's gauge."""
    k = result.fixed
    gauge = result.poses[k].transform @ np.linalg.inv(sim.true_transforms[k])
    return [vertex_rms_error(p.transform, sim.true_transforms[i], sim.clean_vertices[i], gauge)
            for i, p in enumerate(result.poses)]


def assert_never_confidently_wrong(sim, result, limit_m):
    errors = mesh_errors(sim, result)
    for i, (pose, error) in enumerate(zip(result.poses, errors, strict=True)):
        if error > limit_m:
            assert not pose.reliable, f"mesh {i}: {error / UM:.1f} um off but not flagged"
    return errors


@pytest.mark.slow
def test_pair_registers_from_a_far_arm_start():
    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=8000)
    source, target = (mosaic.prepare_mesh(*m) for m in (sim.meshes[1], sim.meshes[0]))
    truth = np.linalg.inv(sim.true_transforms[0]) @ sim.true_transforms[1]
    start_error = vertex_rms_error(np.eye(4), truth, sim.clean_vertices[1])
    result = mosaic.register_pair(source, target)
    error = vertex_rms_error(result.transform, truth, sim.clean_vertices[1])
    assert start_error > 1e-3  # the arm leaves millimetres
    assert result.correspondences > 1000
    assert abs(result.rms_m - result.noise_m) < 0.5 * result.noise_m
    # the error is what the Hessian predicts (within 3 sigma), tens of um at most
    assert error < max(3 * result.uncertainty_m, 5 * UM)
    assert error < 30 * UM


def test_texture_fixes_a_pair_along_its_overlap():
    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=8000)
    truth = np.linalg.inv(sim.true_transforms[0]) @ sim.true_transforms[1]
    errors, predicted = [], []
    for colors in (None, sim.colors):
        source, target = (mosaic.prepare_mesh(*sim.meshes[i], colors=None if colors is None
                                              else colors[i]) for i in (1, 0))
        result = mosaic.register_pair(source, target)
        assert not result.flags
        errors.append(vertex_rms_error(result.transform, truth, sim.clean_vertices[1]))
        predicted.append(result.uncertainty_m)
    assert errors[1] < errors[0] and predicted[1] < predicted[0]
    assert errors[1] < max(3 * predicted[1], 5 * UM)


def test_a_texture_stretch_of_its_own_does_not_move_the_pair():
    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=8000)
    truth = np.linalg.inv(sim.true_transforms[0]) @ sim.true_transforms[1]
    target = mosaic.prepare_mesh(*sim.meshes[0], colors=sim.colors[0])
    results = []
    # the source's colours as another 8-bit stretch would give them
    for colors in (sim.colors[1], np.round(np.clip(255 * (0.6 * sim.colors[1] + 0.3), 0, 255))):
        source = mosaic.prepare_mesh(*sim.meshes[1], colors=colors)
        results.append(mosaic.register_pair(source, target))
    errors = [vertex_rms_error(r.transform, truth, sim.clean_vertices[1]) for r in results]
    apart = vertex_rms_error(results[1].transform, results[0].transform, sim.clean_vertices[1])
    assert not results[1].flags
    # target = gain * source + offset: the stretch undone
    assert results[1].color_gain == pytest.approx(1 / (255 * 0.6), rel=0.03)
    assert results[1].color_offset == pytest.approx(-0.5, abs=0.02)
    assert results[0].color_gain == pytest.approx(1.0, rel=0.03)
    assert apart < 0.2 * results[0].uncertainty_m
    assert errors[1] < max(3 * results[1].uncertainty_m, 5 * UM)


def test_simulated_texture_is_the_albedo_at_the_vertices():
    from scipy.ndimage import map_coordinates

    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=8000)
    for (image, uv), colors in zip(sim.textures, sim.colors, strict=True):
        rows, cols = image.shape
        x, y = uv[:, 0] * cols - 0.5, (1.0 - uv[:, 1]) * rows - 0.5
        assert 0 < x.min() and x.max() < cols - 1 and 0 < y.min() and y.max() < rows - 1
        seen = map_coordinates(image.astype(np.float64), [y, x], order=1)
        # the same albedo at the same surface point, each with its own 1 % noise
        assert np.std(seen - colors) < 0.02 < 0.1 < np.std(colors)


def test_texture_images_fix_a_pair_better_than_vertex_colours():
    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=8000)
    truth = np.linalg.inv(sim.true_transforms[0]) @ sim.true_transforms[1]
    results = {}
    for kind in ("colors", "textures", "stretched textures"):
        source, target = (mosaic.prepare_mesh(
            *sim.meshes[i], colors=sim.colors[i] if kind == "colors" else None,
            texture=None if kind == "colors" else sim.textures[i]) for i in (1, 0))
        if kind == "stretched textures":  # the source's image as another 8-bit stretch gives it
            image, uv = sim.textures[1]
            stretched = np.round(np.clip(255 * (0.6 * image + 0.3), 0, 255)).astype(np.uint8)
            source = mosaic.prepare_mesh(*sim.meshes[1], texture=(stretched, uv))
        results[kind] = mosaic.register_pair(source, target)
    errors = {k: vertex_rms_error(r.transform, truth, sim.clean_vertices[1])
              for k, r in results.items()}
    textured = results["textures"]
    assert not textured.flags and not results["stretched textures"].flags
    assert errors["textures"] < errors["colors"]
    assert textured.uncertainty_m < results["colors"].uncertainty_m
    assert errors["textures"] < max(3 * textured.uncertainty_m, 2 * UM)
    # target = gain * source + offset: the stretch undone, the pose where it was
    assert results["stretched textures"].color_gain == pytest.approx(1 / (255 * 0.6), rel=0.03)
    apart = vertex_rms_error(results["stretched textures"].transform, textured.transform,
                             sim.clean_vertices[1])
    assert apart < 0.2 * textured.uncertainty_m


def test_a_pose_the_colours_contradict_is_flagged():
    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=8000)
    shuffled = np.random.default_rng(0).permutation(sim.colors[1])
    source = mosaic.prepare_mesh(*sim.meshes[1], colors=shuffled)
    target = mosaic.prepare_mesh(*sim.meshes[0], colors=sim.colors[0])
    result = mosaic.register_pair(source, target)
    assert any("colours disagree" in flag for flag in result.flags)


def _half_size_texture(texture):
    """A texture image halved as ``cv2.resize(fx=0.5)`` halves it, its UVs kept: on an odd
    size (1087 rows) the image scale is 0.5 but the UVs' is 544/1087, so the texture slides
    over its mesh by up to half a pixel (about 30 um on the rock) from one edge to the other."""
    import cv2

    image, uv = texture
    assert image.shape[0] % 2 == 1  # the odd size the mismatch needs
    return cv2.resize(image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA), uv


def test_a_texture_that_does_not_fit_its_mesh_is_flagged_and_left_out():
    """The joint pose, pulled tens of um by a texture whose UVs do not fit its image, is far
    outside the geometric fit's covariance: the pair is flagged and keeps its geometric pose,
    whose prediction is honest (the joint one claimed about 1.5 um)."""
    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=PRODUCT_VERTICES)
    truth = np.linalg.inv(sim.true_transforms[0]) @ sim.true_transforms[1]
    source = mosaic.prepare_mesh(*sim.meshes[1], texture=sim.textures[1])
    target = mosaic.prepare_mesh(*sim.meshes[0], texture=_half_size_texture(sim.textures[0]))
    result = mosaic.register_pair(source, target)
    assert result.texture_chi2 > mosaic.TEXTURE_GEOMETRY_CHI2
    assert any(flag.startswith(mosaic.TEXTURE_CONFLICT) for flag in result.flags)
    assert not result.reliable and result.usable
    # the textures' photometric relation is still recorded: a halved image keeps its levels
    # but averages 2 x 2 texels, so its contrast (and the gain matching it) is a little lower
    assert 0.85 < result.color_gain < 1.0
    error = vertex_rms_error(result.transform, truth, sim.clean_vertices[1])
    assert error < 3 * result.uncertainty_m  # not confidently wrong
    # in a mosaic both meshes' poses carry the flag, the pair its geometric pose
    mosaic_result = mosaic.register_meshes(
        sim.meshes[:2], textures=[_half_size_texture(sim.textures[0]), sim.textures[1]])
    pose = mosaic_result.poses[1]
    assert not pose.reliable and pose.source == "registered"
    assert any(mosaic.TEXTURE_CONFLICT in flag for flag in pose.flags)
    assert mesh_errors(sim, mosaic_result)[1] < 3 * pose.uncertainty_m
    pair = mosaic_result.as_dict()["pairs"][0]
    assert pair["texture_chi2"] > mosaic.TEXTURE_GEOMETRY_CHI2 and pair["flags"]


def test_textures_that_fit_their_meshes_agree_with_the_geometry():
    """Validation seed 11's pair with its own textures: the joint pose is within the geometric
    covariance (chi2 well under the threshold), nothing flagged."""
    from scipy.stats import chi2

    sim = simulate_mesh_mosaic(seed=11, vertices_per_mesh=PRODUCT_VERTICES)
    source, target = (mosaic.prepare_mesh(*sim.meshes[i], texture=sim.textures[i])
                      for i in (1, 0))
    result = mosaic.register_pair(source, target)
    assert result.texture_chi2 < mosaic.TEXTURE_GEOMETRY_CHI2 and not result.flags
    assert mosaic.TEXTURE_GEOMETRY_CHI2 == pytest.approx(
        chi2.isf(mosaic.TEXTURE_GEOMETRY_P, 6), abs=0.01)


def test_rgba_texture_is_its_colours_grey_and_grey_alpha_is_refused():
    """An RGBA texture's alpha is left out of its grey level; an (H, W, 2) one (grey and
    alpha) is not taken for colours (its mean would mix the alpha in)."""
    from mitk_ops.mesh import grid_triangles, pixels_to_uv

    gy, gx = np.mgrid[0:10, 0:10] * 1e-4
    v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    grey = np.tile(np.arange(50.0), (50, 1))
    uv = pixels_to_uv(v[:, :2] / 1e-4 * 5, grey.shape)
    rgba = np.dstack([grey, grey, grey, np.full_like(grey, 255.0)])
    assert np.array_equal(mosaic.prepare_texture(v, f, rgba, uv).image,
                          mosaic.prepare_texture(v, f, grey, uv).image)
    with pytest.raises(BadInputError, match="H, W, 4"):
        mosaic.prepare_texture(v, f, rgba[:, :, 2:], uv)


def test_noise_estimate_matches_the_simulated_noise():
    sim = simulate_mesh_mosaic(seed=12, vertices_per_mesh=8000, noise_um=8.0)
    cloud = mosaic.prepare_mesh(*sim.meshes[0])
    assert 6.5 * UM < cloud.noise_m < 10 * UM


def test_border_band_covers_the_edges_only():
    sim = simulate_mesh_mosaic(seed=12, vertices_per_mesh=8000)
    cloud = mosaic.prepare_mesh(*sim.meshes[0])
    assert cloud.border.any() and 0.05 < cloud.border.mean() < 0.25
    centre = cloud.points.mean(axis=0)
    inner = np.linalg.norm(cloud.points[:, :2] - centre[:2], axis=1) < 5e-3
    assert not cloud.border[inner].any()


@pytest.fixture(scope="module")
def mosaics_2x2():
    """Validation 2 x 2 mosaics (25 % overlap, 8 um noise, 1 mm / 2 deg arm error)."""
    out = {}
    for seed in (11, 12, 13):
        sim = simulate_mesh_mosaic(seed=seed, layout="2x2", overlap=0.25,
                                   vertices_per_mesh=PRODUCT_VERTICES)
        out[seed] = (sim, mosaic.register_meshes(sim.meshes, colors=sim.colors))
    return out


@pytest.mark.slow
def test_2x2_mosaic_never_confidently_wrong(mosaics_2x2):
    for sim, result in mosaics_2x2.values():
        errors = assert_never_confidently_wrong(sim, result, 5 * UM)
        assert max(errors) < 50 * UM  # from millimetres at the arm poses
        assert result.poses[0].source == "fixed" and errors[0] < 1e-12


@pytest.mark.slow
def test_2x2_mosaic_within_3um(mosaics_2x2):
    errors = [e for sim, result in mosaics_2x2.values() for e in mesh_errors(sim, result)]
    assert max(errors) <= 3 * UM, f"worst {max(errors) / UM:.1f} um"


def test_2x2_mosaic_with_texture_images_within_3um():
    # validation seed 13: the worst of 11-13 with vertex colours (2.8 um)
    sim = simulate_mesh_mosaic(seed=13, layout="2x2", overlap=0.25,
                               vertices_per_mesh=PRODUCT_VERTICES)
    result = mosaic.register_meshes(sim.meshes, textures=sim.textures)
    errors = assert_never_confidently_wrong(sim, result, 3 * UM)
    assert max(errors) <= 3 * UM, f"worst {max(errors) / UM:.1f} um"
    for pose, error in zip(result.poses[1:], errors[1:], strict=True):
        assert error <= 3 * pose.uncertainty_m  # the prediction honest


def _loop_closure(sim, result) -> float:
    """Error (m) of the closing pair's relative placement (last mesh vs first), vertex RMS."""
    last, first = len(sim.meshes) - 1, 0
    estimate = np.linalg.inv(result.poses[first].transform) @ result.poses[last].transform
    truth = np.linalg.inv(sim.true_transforms[first]) @ sim.true_transforms[last]
    return vertex_rms_error(estimate, truth, sim.clean_vertices[last])


@pytest.fixture(scope="module")
def loop_mosaics():
    out = []
    for seed in (21, 22, 23):
        sim = simulate_mesh_mosaic(seed=seed, layout="loop", vertices_per_mesh=PRODUCT_VERTICES)
        out.append((sim, mosaic.register_meshes(sim.meshes, colors=sim.colors)))
    return out


@pytest.mark.slow
def test_loop_never_confidently_wrong(loop_mosaics):
    for sim, result in loop_mosaics:
        assert len(result.pairs) >= 10  # the ring and its corner chords
        errors = assert_never_confidently_wrong(sim, result, 5 * UM)
        assert max(errors) < 100 * UM


@pytest.mark.slow
def test_loop_closure_within_5um(loop_mosaics):
    closures = [_loop_closure(sim, result) for sim, result in loop_mosaics]
    assert max(closures) <= 5 * UM, f"loop closures {[round(c / UM, 1) for c in closures]} um"


@pytest.mark.slow
@pytest.mark.parametrize("textured", [False, True])
@pytest.mark.parametrize("seed", [31, 32])
def test_15_percent_overlap_within_5um_or_flagged(seed, textured):
    sim = simulate_mesh_mosaic(seed=seed, overlap=0.15, vertices_per_mesh=PRODUCT_VERTICES)
    result = mosaic.register_meshes(sim.meshes, colors=sim.colors if textured else None)
    assert_never_confidently_wrong(sim, result, 5 * UM)


@pytest.mark.slow
def test_similarity_onto_terrain_recovers_scale():
    sim = simulate_mesh_mosaic(seed=13, vertices_per_mesh=8000, scale_error=0.02)
    terrain = terrain_mesh(sim, spacing_mm=0.5)
    result = mosaic.register_to_terrain(sim.meshes[0], terrain)
    truth = sim.true_transforms[0]
    true_scale = float(np.cbrt(np.linalg.det(truth[:3, :3])))
    assert abs(true_scale - 1) > 0.003
    assert abs(result.scale - true_scale) < 0.002
    placed = apply_transform(result.transform, sim.clean_vertices[0])
    error = np.sqrt(np.mean(np.sum((placed - apply_transform(truth, sim.clean_vertices[0])) ** 2,
                                   axis=1)))
    assert error < 40 * UM


def write_yaml(path, text):
    path.write_text(text)
    return path


@pytest.mark.slow
def test_manual_transforms_seed_and_override(tmp_path):
    sim = simulate_mesh_mosaic(seed=12, vertices_per_mesh=6000)
    names = [f"m{i}.glb" for i in range(4)]
    t = sim.true_transforms
    override = np.linalg.inv(t[0]) @ t[3]  # in mesh 0's frame
    rows = "[" + ", ".join("[" + ", ".join(f"{x:.12g}" for x in r) + "]" for r in override) + "]"
    path = write_yaml(tmp_path / "manual.yaml",
                      f"transforms:\n  m3.glb: {{matrix: {rows}, mode: override}}\n"
                      "  1: {translation_mm: [0.1, 0, 0]}\n")
    manual = mosaic.read_manual_transforms(path, names)
    assert manual[3].mode == "override" and manual[1].mode == "seed"
    assert np.allclose(manual[1].transform[:3, 3], [1e-4, 0, 0])
    result = mosaic.register_meshes(sim.meshes, manual=manual)
    assert result.poses[3].source == "manual override"
    assert np.allclose(result.poses[3].transform, override, rtol=0, atol=1e-10)
    assert all(3 not in (p.source, p.target) for p in result.pairs)


@pytest.mark.parametrize("text, problem", [
    ("transforms: [1, 2]\n", "mapping"),
    ("transforms:\n  nope.glb: {translation_mm: [1, 2, 3]}\n", "no such mesh"),
    ("transforms:\n  0: {matrix: [[1, 0], [0, 1]]}\n", "4x4"),
    ("transforms:\n  0: {mode: sideways}\n", "mode"),
    ("transforms: {0: [\n", "cannot read"),
])
def test_bad_manual_transforms_name_the_file(tmp_path, text, problem):
    path = write_yaml(tmp_path / "bad.yaml", text)
    with pytest.raises(BadInputError, match=problem) as info:
        mosaic.read_manual_transforms(path, ["a.glb", "b.glb"])
    assert str(path) in str(info.value)

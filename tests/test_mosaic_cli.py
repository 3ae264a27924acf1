"""``mitk mesh-register`` and ``mitk drape``: outputs on simulated inputs, real MI labels, and bad
input (exit 2, one line naming the file, nothing written)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from flows.cli import main
from mitk_ops.camera import CAHV, from_record
from mitk_ops.imageio import write_tiff
from mitk_ops.mesh import grid_triangles, read_mesh_file
from mitk_ops.pds import read_product
from mitk_ops.simulate_mosaic import simulate_mesh_mosaic, vertex_rms_error

MI = Path(__file__).parent / "data" / "mer" / "1m581290805ilfd2fcp2907m2m1.img"


@pytest.fixture(scope="module")
def mesh_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    sim = simulate_mesh_mosaic(seed=14, vertices_per_mesh=6000)
    paths = []
    for i, (vertices, faces) in enumerate(sim.meshes):
        path = folder / f"mesh{i}.ply"
        trimesh.Trimesh(vertices, faces, process=False).export(path)
        paths.append(path)
    return paths, sim


def run(*argv) -> int:
    return main([*map(str, argv), "--quiet"])


def textured_glb(vertices, faces, image, uv, path):
    """A mesh as a GLB textured like the stereo step's: its camera's image with its own 8-bit
    stretch (the image's 0.5 and 99.5 percentiles to 0 and 255) and the vertices' UVs."""
    from mitk_ops.mesh import GridMesh, to_trimesh
    from mitk_ops.stereo import stretch_to_uint8

    mesh = GridMesh(vertices=vertices, faces=faces, uv=uv, texture=stretch_to_uint8(image))
    path.write_bytes(to_trimesh(mesh).export(file_type="glb"))
    return path


@pytest.fixture(scope="module")
def textured_files(tmp_path_factory):
    """Four simulated meshes at the stereo step's density (about 25k vertices, its 50k
    triangles) as textured GLBs: each texture the simulator's image of the mesh's camera
    (`render_texture`, about 5 pixels per vertex spacing) with its own 8-bit stretch (seed 14:
    neither tuning nor validation of the mosaic module)."""
    folder = tmp_path_factory.mktemp("textured")
    sim = simulate_mesh_mosaic(seed=14, vertices_per_mesh=25000)
    paths = [textured_glb(vertices, faces, image, uv, folder / f"mesh{i}.glb")
             for i, ((vertices, faces), (image, uv))
             in enumerate(zip(sim.meshes, sim.textures, strict=True))]
    return paths, sim


@pytest.mark.slow
def test_mesh_register_writes_poses_and_mosaic(mesh_files, tmp_path, capsys):
    paths, sim = mesh_files
    out = tmp_path / "out"
    assert run("mesh-register", *paths, "--fixed", 1, "--out", out) == 0
    assert {p.name for p in out.iterdir()} == {"poses.json", "mosaic.glb"}
    document = json.loads((out / "poses.json").read_text())
    assert document["fixed"] == 1
    assert [m["path"] for m in document["meshes"]] == [str(p) for p in paths]
    assert np.allclose(document["meshes"][1]["transform"], np.eye(4))
    gauge = np.linalg.inv(sim.true_transforms[1])
    for i, entry in enumerate(document["meshes"]):
        assert set(entry) >= {"path", "transform", "confidence", "flags", "reliable"}
        error = vertex_rms_error(np.array(entry["transform"]), sim.true_transforms[i],
                                 sim.clean_vertices[i], gauge)
        assert error < 5e-6 or not entry["reliable"]
        assert error < 100e-6
    assert len(document["inputs"]) == 4 and all(len(i["sha256"]) == 64
                                                for i in document["inputs"])
    mosaic = trimesh.load(out / "mosaic.glb")
    assert len(mosaic.geometry) == 4
    assert "meshes registered" in capsys.readouterr().out


@pytest.mark.slow
def test_mesh_register_uses_the_textures(textured_files, tmp_path):
    paths, sim = textured_files
    worst, predicted = {}, {}
    for mode in ("textured", "geometry"):
        out = tmp_path / mode
        extra = ["--geometry-only"] if mode == "geometry" else []
        assert run("mesh-register", *paths, *extra, "--out", out) == 0
        document = json.loads((out / "poses.json").read_text())
        assert [m["textured"] for m in document["meshes"]] == [mode == "textured"] * 4
        gauge = np.linalg.inv(sim.true_transforms[0])
        errors = []
        for i, entry in enumerate(document["meshes"]):
            error = vertex_rms_error(np.array(entry["transform"]), sim.true_transforms[i],
                                     sim.clean_vertices[i], gauge)
            assert error < 5e-6 or not entry["reliable"]  # never confidently wrong
            errors.append(error)
        worst[mode] = max(errors)
        predicted[mode] = np.array([m["uncertainty_um"] for m in document["meshes"][1:]])
    print(f"\nmesh-register, seed 14, 25k vertices: worst mesh {worst['textured'] * 1e6:.2f} um "
          f"textured (predicted {predicted['textured'].round(2)}), "
          f"{worst['geometry'] * 1e6:.2f} um geometry only ({predicted['geometry'].round(2)})")
    # the textures, each with its own stretch, add information to every overlap ...
    assert np.all(predicted["textured"] < 0.7 * predicted["geometry"])
    # ... and the poses are within the mosaic target (3 um worst mesh)
    assert worst["textured"] <= 3e-6


@pytest.mark.slow
def test_mesh_register_manual_override(mesh_files, tmp_path):
    paths, sim = mesh_files
    manual = tmp_path / "manual.yaml"
    manual.write_text("transforms:\n  mesh2.ply: {translation_mm: [0.5, 0, 0], mode: override}\n")
    out = tmp_path / "out"
    assert run("mesh-register", *paths, "--manual", manual, "--out", out) == 0
    entry = json.loads((out / "poses.json").read_text())["meshes"][2]
    assert entry["source"] == "manual override"
    assert np.allclose(np.array(entry["transform"])[:3, 3], [5e-4, 0, 0])


@pytest.mark.parametrize("case", ["missing", "fixed", "yaml", "one", "not-a-mesh"])
def test_mesh_register_bad_input_exits_2(mesh_files, tmp_path, capsys, case):
    paths, _ = mesh_files
    out = tmp_path / "out"
    argv, named = list(paths), None
    if case == "missing":
        argv[0], named = tmp_path / "nope.ply", "nope.ply"
    elif case == "fixed":
        argv += ["--fixed", 7]
    elif case == "yaml":
        bad = tmp_path / "bad.yaml"
        bad.write_text("transforms:\n  elsewhere.ply: {translation_mm: [1, 2, 3]}\n")
        argv += ["--manual", bad]
        named = "bad.yaml"
    elif case == "one":
        argv = argv[:1]
    else:
        junk = tmp_path / "junk.ply"
        junk.write_bytes(b"ply\nformat nonsense\n")
        argv[1], named = junk, "junk.ply"
    assert run("mesh-register", *argv, "--out", out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mitk mesh-register: error:")
    if named:
        assert named in err[0]
    assert not out.exists()


def _plane_terrain(origin, east, north, half=0.02, n=81):
    g = np.linspace(-half, half, n)
    ge, gn = np.meshgrid(g, g)
    points = origin + ge[..., None] * east + gn[..., None] * north
    return grid_triangles(points)[:2]


@pytest.mark.slow
def test_drape_real_mi_label_onto_terrain(tmp_path, capsys):
    _, record = read_product(MI)
    camera = from_record(record)
    # a ground plane 70 mm along the MI's axis, perpendicular to it
    axis = camera.A
    east = np.cross(camera.V, axis)
    east /= np.linalg.norm(east)
    north = np.cross(axis, east)
    vertices, faces = _plane_terrain(camera.C + 0.07 * axis, east, north)
    terrain = tmp_path / "terrain.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(terrain)
    out = tmp_path / "out"
    assert run("drape", terrain, MI, "--out", out) == 0
    document = json.loads((out / "drape.json").read_text())
    image = document["images"][0]
    assert image["path"] == str(MI) and image["vertices_textured"] > 3000
    # 0.42 mrad per pixel at 70 mm: about 30 um per pixel
    assert 27e-6 < image["ground_resolution_m"]["median"] < 33e-6
    draped = read_mesh_file(out / "draped.glb")
    assert len(draped.faces) == len(faces)
    assert "vertices textured" in capsys.readouterr().out


def test_drape_plain_images_with_cameras_json(tmp_path):
    vertices, faces = _plane_terrain(np.array([0, 0, 0.07]), np.array([1.0, 0, 0]),
                                     np.array([0, 1.0, 0]), half=0.01)
    terrain = tmp_path / "terrain.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(terrain)
    cams = {}
    for name, z in (("far.tif", -0.03), ("near.tif", 0.02)):
        model = CAHV.from_pinhole([0, 0, z], np.eye(3), 400.0, 400.0, 47.5, 47.5)
        cams[name] = {k: getattr(model, k).tolist() for k in "CAHV"}
        write_tiff(tmp_path / name, np.full((96, 96), 1000 if z < 0 else 2000, np.uint16))
    (tmp_path / "cams.json").write_text(json.dumps(cams))
    out = tmp_path / "out"
    assert run("drape", terrain, tmp_path / "far.tif", tmp_path / "near.tif", "--cameras",
               tmp_path / "cams.json", "--out", out) == 0
    far, near = json.loads((out / "drape.json").read_text())["images"]
    assert near["vertices_textured"] > 0
    # the far view only textures what the near one cannot see
    assert far["ground_resolution_m"]["min"] > 1.9 * near["ground_resolution_m"]["max"]


@pytest.mark.parametrize("case", ["no-camera", "bad-terrain", "elsewhere"])
def test_drape_bad_input_exits_2(tmp_path, capsys, case):
    vertices, faces = _plane_terrain(np.array([0, 0, 0.07]), np.array([1.0, 0, 0]),
                                     np.array([0, 1.0, 0]), half=0.01)
    if case == "elsewhere":
        vertices = vertices + [5.0, 0, 0]
    terrain = tmp_path / "terrain.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(terrain)
    if case == "bad-terrain":
        terrain.write_bytes(b"\x00\x01 not a mesh")
    image = tmp_path / "img.tif"
    write_tiff(image, np.full((96, 96), 1000, np.uint16))
    model = CAHV.from_pinhole([0, 0, 0], np.eye(3), 400.0, 400.0, 47.5, 47.5)
    cams = tmp_path / "cams.json"
    cams.write_text(json.dumps({"img.tif": {k: getattr(model, k).tolist() for k in "CAHV"}}))
    argv = [terrain, image] + ([] if case == "no-camera" else ["--cameras", cams])
    out = tmp_path / "out"
    assert run("drape", *argv, "--out", out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mitk drape: error:")
    assert ("img.tif" if case == "no-camera" else "terrain.ply") in err[0]
    assert not out.exists()

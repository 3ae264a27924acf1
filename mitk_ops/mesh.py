"""Textured triangle meshes from a stereo point grid, decimated, exported as GLB, PLY and OBJ.

The mesh is built on the LEFT image's pixel grid (`mitk_ops.stereo` xyz): every 2 x 2 block of
reconstructed pixels gives two triangles, except across depth jumps (an edge much longer than
the grid's typical edge) so occluding edges are not bridged, and holes stay open. Open3D's
quadric decimation (Garland & Heckbert) reduces it to a stated triangle count; texture
coordinates come from projecting the final vertices into the left camera model, so they are
exact after decimation too. The texture is the left image or, where the left image belongs to a
focus stack, the stack's merge put onto its grid (`merged_on_image_grid`). Coordinates stay in
the camera models' frame, metres (no axis swap, also in the GLB).

References
----------
.. [1] M. Garland and P. Heckbert, "Surface Simplification Using Quadric Error Metrics",
   SIGGRAPH 1997.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from mitk_ops.camera import CAHV

# Bump when the results change for the same inputs (caches and the catalog key on it).
ALGORITHM_VERSION = "mesh-1.0"
DEFAULT_TARGET_TRIANGLES = 50_000
MESH_FILES = ("mesh.glb", "mesh.ply", "mesh.obj", "mesh.mtl", "mesh.png")


@dataclass
class GridMesh:
    """A triangle mesh and the texture that goes with it.

    Attributes
    ----------
    vertices : (N, 3) float64
        Model-frame points, m.
    faces : (M, 3) int64
        Vertex indices, counter-clockwise seen from the left camera.
    uv : (N, 2) float64
        Texture coordinates, 0..1, origin at the texture's bottom-left (glTF/OpenGL as
        trimesh expects).
    texture : (H, W) uint8
        The left image stretched to 8 bits.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray


def grid_triangles(
    xyz: np.ndarray, *, stride: int = 1, max_edge_ratio: float = 4.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate the reconstructed pixels of an xyz grid, not across depth jumps.

    Parameters
    ----------
    xyz : (H, W, 3) float array
        Points, NaN where nothing was reconstructed.
    stride : int
        Use every `stride`-th row and column.
    max_edge_ratio : float
        Triangles with an edge longer than this times the median grid edge are dropped.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (M, 3) int64
    pixels : (N, 2) float64
        ``(x, y)`` of each vertex on the input grid.

    Examples
    --------
    >>> ys, xs = np.mgrid[0:3, 0:4].astype(float)
    >>> grid = np.dstack([xs, ys, np.ones_like(xs)])
    >>> v, f, _ = grid_triangles(grid)
    >>> len(v), len(f)
    (12, 12)
    """
    sub = np.asarray(xyz, np.float64)[::stride, ::stride]
    rows, cols = sub.shape[:2]
    valid = np.isfinite(sub).all(axis=-1)
    index = np.full((rows, cols), -1, np.int64)
    index[valid] = np.arange(int(valid.sum()))
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    # (a, c, b) and (b, c, d): counter-clockwise seen from a camera looking along the grid
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                           np.stack([b, c, d], -1).reshape(-1, 3)])
    tris = tris[(tris >= 0).all(axis=1)]
    vertices = sub[valid]
    if len(tris):
        edges = np.stack([np.linalg.norm(vertices[tris[:, i]] - vertices[tris[:, (i + 1) % 3]],
                                         axis=1) for i in range(3)], axis=1)
        typical = float(np.median(edges))
        tris = tris[edges.max(axis=1) <= max_edge_ratio * max(typical, 1e-12)]
    ys, xs = np.nonzero(valid)
    pixels = np.column_stack([xs * stride, ys * stride]).astype(np.float64)
    return vertices, tris.astype(np.int64), pixels


def decimate(
    vertices: np.ndarray, faces: np.ndarray, target_triangles: int
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (Open3D) to about `target_triangles` triangles.

    Returns the input unchanged when it is already small enough.
    """
    if len(faces) <= target_triangles:
        return vertices, faces
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(faces.astype(np.int32)))
    simple = mesh.simplify_quadric_decimation(target_number_of_triangles=int(target_triangles))
    simple.remove_unreferenced_vertices()
    simple.remove_degenerate_triangles()
    return np.asarray(simple.vertices), np.asarray(simple.triangles, np.int64)


def texture_coordinates(
    vertices: np.ndarray, camera: CAHV, shape: tuple[int, int]
) -> np.ndarray:
    """UVs of vertices in an image of `shape` seen through `camera` (origin bottom-left).

    Each vertex's projection through `pixels_to_uv`, clipped to 0..1 (0 where it does not
    project).
    """
    uv = pixels_to_uv(camera.project(vertices), shape)
    return np.clip(np.nan_to_num(uv, nan=0.0), 0.0, 1.0)


def pixels_to_uv(xy: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Texture coordinates of pixel positions in an image of `shape` (`uv_to_pixels` undone).

    Parameters
    ----------
    xy : (N, 2) float array
        Pixel positions ``(x, y)`` (column, row; integers at pixel centres, row 0 on top).
    shape : tuple
        The image's shape ``(H, W[, channels])``.

    Returns
    -------
    (N, 2) float64
        ``(u, v)``: ``u`` 0..1 from the left edge along the columns, ``v`` 0..1 from the
        bottom edge up (glTF's convention as trimesh reads and writes it).

    Examples
    --------
    >>> pixels_to_uv(np.array([[0.0, 0.0], [3.0, 1.0]]), (2, 4)).tolist()
    [[0.125, 0.75], [0.875, 0.25]]
    """
    rows, cols = shape[:2]
    xy = np.asarray(xy, np.float64)
    return np.column_stack([(xy[:, 0] + 0.5) / cols, 1.0 - (xy[:, 1] + 0.5) / rows])


def uv_to_pixels(uv: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Pixel positions of texture coordinates in an image of `shape`.

    The one place mitk turns a mesh's UVs into image pixels: ``u`` runs along the columns
    from the image's left edge, ``v`` up from its bottom edge (glTF's convention as trimesh
    reads it), while image rows run down and integer positions are pixel centres
    (docs/design.md).

    Parameters
    ----------
    uv : (N, 2) float array
        Texture coordinates, 0..1.
    shape : tuple
        The image's shape ``(H, W[, channels])``.

    Returns
    -------
    (N, 2) float64
        ``(x, y)`` = (column, row).

    Examples
    --------
    >>> uv_to_pixels(np.array([[0.125, 0.75], [1.0, 0.0]]), (2, 4)).tolist()
    [[0.0, 0.0], [3.5, 1.5]]
    """
    rows, cols = shape[:2]
    uv = np.asarray(uv, np.float64)
    return np.column_stack([uv[:, 0] * cols - 0.5, (1.0 - uv[:, 1]) * rows - 0.5])


def merged_on_image_grid(
    merged: np.ndarray,
    homography_ref_to_img: np.ndarray,
    image: np.ndarray,
    *,
    correspondence_map: np.ndarray | None = None,
    gain: float = 1.0,
    offset: float = 0.0,
    iterations: int = 6,
) -> np.ndarray:
    """A focus stack's merged image resampled onto one member's pixel grid.

    The merge lives on the stack's reference grid; the registration maps reference pixels to
    the member's (docs/design.md: ``I_ref(x) = gain * I_img(H x) + offset``), and the
    parallax step refines that map per pixel (``correspondence_map``: the member's ``(x, y)``
    of every reference pixel). Member pixel ``p`` shows the merge at the reference pixel that
    maps to ``p``: ``H^-1 p`` for the homography, for a correspondence map found by
    fixed-point iterations from there (Newton steps with the homography's Jacobian).
    Where the merge does not reach, the member's own pixels are used, brought to the
    reference photometry by the same gain and offset.

    Parameters
    ----------
    merged : (Hr, Wr) array
        The merge, DN, reference grid and photometry.
    homography_ref_to_img : (3, 3) array
        The member's registration.
    image : (H, W) array
        The member, DN (the fallback, and the output grid).
    correspondence_map : (Hr, Wr, 2) float array, optional
        The member's correspondence map (homography + parallax), NaN where unseen.
    gain, offset : float
        The member's photometric registration.
    iterations : int
        Fixed-point iterations of the map's inversion.

    Returns
    -------
    (H, W) float32
        DN in the reference photometry.

    Examples
    --------
    >>> merged = np.arange(64, dtype=np.float32).reshape(8, 8)
    >>> shift = np.array([[1, 0, 2], [0, 1, 0], [0, 0, 1]], float)  # image x = ref x + 2
    >>> merged_on_image_grid(merged, shift, np.full((8, 8), 100.0))[3].tolist()
    [100.0, 100.0, 100.0, 25.0, 26.0, 27.0, 28.0, 29.0]
    """
    import cv2

    rows, cols = np.shape(image)
    homography = np.asarray(homography_ref_to_img, np.float64)
    ys, xs = np.mgrid[0:rows, 0:cols].astype(np.float64)
    target = np.stack([xs, ys], axis=-1)
    flat = np.column_stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]) @ np.linalg.inv(homography).T
    ref = (flat[:, :2] / flat[:, 2:3]).reshape(rows, cols, 2).astype(np.float32)
    if correspondence_map is not None:
        inverse_jacobian = np.linalg.inv(homography[:2, :2] - np.outer(homography[:2, 2],
                                                                       homography[2, :2]))
        cmap = np.asarray(correspondence_map, np.float32)
        for _ in range(iterations):
            seen = cv2.remap(cmap, ref[..., 0], ref[..., 1], cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
            step = (seen - target) @ inverse_jacobian.T
            ref = (ref - np.nan_to_num(step)).astype(np.float32)
        ref[~np.isfinite(seen).all(axis=-1)] = -1e6  # not seen: the member's own pixels
    merged = np.asarray(merged, np.float32)
    warped = cv2.remap(merged, ref[..., 0], ref[..., 1], cv2.INTER_CUBIC,
                       borderMode=cv2.BORDER_REPLICATE)
    # the merge is used where the bicubic kernel (4 x 4 pixels) lies inside it
    m_rows, m_cols = merged.shape
    inside = ((ref[..., 0] >= 1) & (ref[..., 0] <= m_cols - 3) & (ref[..., 1] >= 1)
              & (ref[..., 1] <= m_rows - 3) & np.isfinite(warped))
    fallback = gain * np.asarray(image, np.float32) + offset
    return np.where(inside, warped, fallback).astype(np.float32)


def mesh_from_xyz(
    xyz: np.ndarray,
    texture: np.ndarray,
    camera: CAHV,
    *,
    target_triangles: int = DEFAULT_TARGET_TRIANGLES,
    max_edge_ratio: float = 4.0,
) -> GridMesh:
    """Textured, decimated mesh of a left-grid point cloud.

    Parameters
    ----------
    xyz : (H, W, 3) float array
        Points (m), NaN where nothing was reconstructed.
    texture : (H, W) uint8
        The image to drape (the left image, or its focus stack's merge), on the same grid.
    camera : CAHV family
        The left camera model (for the texture coordinates).
    target_triangles : int
        Size of the decimated mesh.
    max_edge_ratio : float
        Depth-jump threshold of `grid_triangles`.

    Returns
    -------
    GridMesh

    Examples
    --------
    A flat patch 70 mm in front of a pinhole camera, meshed to 500 triangles:

    >>> from mitk_ops.camera import CAHV
    >>> camera = CAHV.from_pinhole([0, 0, 0], np.eye(3), 2370.0, 2370.0, 31.5, 31.5)
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> xyz = np.stack([(cols - 31.5) / 2370 * 0.07, (rows - 31.5) / 2370 * 0.07,
    ...                 np.full(cols.shape, 0.07)], axis=-1)
    >>> mesh = mesh_from_xyz(xyz, np.full((64, 64), 128, np.uint8), camera, target_triangles=500)
    >>> len(mesh.faces), bool(0 <= mesh.uv.min() and mesh.uv.max() <= 1)
    (500, True)
    """
    if texture.shape != xyz.shape[:2]:
        raise ValueError(f"texture shape {texture.shape} differs from the grid {xyz.shape[:2]}")
    # start from a grid with 1-4 times the target's triangles (a grid of n pixels has ~2n):
    # decimation has room to choose, and its cost (growing with the input) stays bounded
    valid = int(np.isfinite(xyz).all(axis=-1).sum())
    stride = max(1, int(np.floor(np.sqrt(valid / max(target_triangles, 1)))))
    vertices, faces, _ = grid_triangles(xyz, stride=stride, max_edge_ratio=max_edge_ratio)
    vertices, faces = decimate(vertices, faces, target_triangles)
    uv = texture_coordinates(vertices, camera, xyz.shape[:2])
    return GridMesh(vertices=vertices, faces=faces, uv=uv, texture=np.asarray(texture, np.uint8))


def to_trimesh(mesh: GridMesh):
    """The mesh as a `trimesh.Trimesh` with its texture (a PIL image) and UVs."""
    import trimesh
    from PIL import Image

    visual = trimesh.visual.TextureVisuals(
        uv=mesh.uv, image=Image.fromarray(mesh.texture).convert("RGB")
    )
    return trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, visual=visual,
                           process=False)


def export_files(mesh: GridMesh, stem: str = "mesh") -> dict[str, bytes]:
    """Encode the mesh as ``{stem}.glb`` (textured), ``.ply`` (vertex colours from the texture),
    ``.obj`` + ``.mtl`` + ``.png`` (textured).

    Returns
    -------
    dict of file name -> bytes
        Nothing is written: the caller writes them (atomically).
    """
    import trimesh
    from trimesh.exchange.obj import export_obj

    tm = to_trimesh(mesh)
    files: dict[str, bytes] = {f"{stem}.glb": tm.export(file_type="glb")}
    coloured = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False,
                               vertex_colors=_vertex_colours(mesh))
    files[f"{stem}.ply"] = coloured.export(file_type="ply")
    text, extras = export_obj(tm, include_texture=True, return_texture=True,
                              mtl_name=f"{stem}.mtl")
    files[f"{stem}.obj"] = text.encode()
    textures = [name for name in extras if not name.lower().endswith(".mtl")]
    for name in textures:
        files[f"{stem}.png"] = extras[name]
    # trimesh names the texture after the material: point the MTL at {stem}.png instead
    mtl = extras[f"{stem}.mtl"].decode()
    for name in textures:
        mtl = mtl.replace(f"map_Kd {name}", f"map_Kd {stem}.png")
    files[f"{stem}.mtl"] = mtl.encode()
    return files


def _vertex_colours(mesh: GridMesh) -> np.ndarray:
    """RGBA uint8 per vertex sampled from the texture at its UV."""
    rows, cols = mesh.texture.shape
    xy = np.rint(uv_to_pixels(mesh.uv, mesh.texture.shape))
    x = np.clip(xy[:, 0], 0, cols - 1).astype(int)
    y = np.clip(xy[:, 1], 0, rows - 1).astype(int)
    grey = mesh.texture[y, x]
    return np.column_stack([grey, grey, grey, np.full_like(grey, 255)])


def load_glb(data: bytes):
    """Read GLB bytes back with trimesh (one geometry), e.g. to check the texture survived."""
    import trimesh

    scene = trimesh.load(io.BytesIO(data), file_type="glb")
    geometries = list(scene.geometry.values()) if hasattr(scene, "geometry") else [scene]
    return geometries[0]


MESH_SUFFIXES = (".glb", ".gltf", ".ply", ".obj", ".stl", ".off")


def read_mesh_file(path):
    """A triangle mesh file (GLB, glTF, PLY, OBJ, STL, OFF) as one `trimesh.Trimesh`.

    Scene node transforms are applied; a single geometry keeps its texture.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    trimesh.Trimesh

    Raises
    ------
    BadInputError
        Missing, unreadable or without triangles, naming the file.
    """
    from pathlib import Path

    import trimesh

    from mitk_ops.errors import BadInputError

    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such file", path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise BadInputError(f"not a mesh file (expected one of {', '.join(MESH_SUFFIXES)})",
                            path)
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many kinds on corrupt files
        raise BadInputError(f"cannot read the mesh ({type(exc).__name__}: {exc})"
                            .replace("\n", " "), path) from exc
    if isinstance(loaded, trimesh.Scene):
        geometries = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if len(geometries) == 1 and len(loaded.graph.nodes_geometry) == 1:
            node = loaded.graph.nodes_geometry[0]
            matrix, _ = loaded.graph[node]
            loaded = geometries[0].copy()
            loaded.apply_transform(matrix)
        else:
            loaded = loaded.to_geometry() if geometries else None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise BadInputError("the file holds no triangle mesh", path)
    return loaded


# Pillow's single-channel modes wider than 8 bits (16-bit PNGs, 32-bit integer or float):
# converting them to RGB clips them at 255
_WIDE_GREY_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I", "F")


def texture_grey_levels(image: np.ndarray) -> np.ndarray:
    """A texture image's grey levels: the image itself, or RGB's mean (RGBA: alpha left out).

    The one grey-level convention of the textures (`texture_image`, `texture_at_vertices` and
    `mitk_ops.mosaic.prepare_texture`); the scale and stretch are kept.

    Parameters
    ----------
    image : (H, W), (H, W, 3) or (H, W, 4) array
        Any dtype and scale.

    Returns
    -------
    (H, W) float64

    Raises
    ------
    BadInputError
        Any other shape; (H, W, 2), grey and alpha, is not taken as colours.

    Examples
    --------
    >>> texture_grey_levels(np.array([[[30, 60, 90, 255]]], np.uint8)).tolist()
    [[60.0]]
    """
    from mitk_ops.errors import BadInputError

    pixels = np.asarray(image, np.float64)
    if pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        pixels = pixels[:, :, :3].mean(axis=2)
    if pixels.ndim != 2:
        raise BadInputError("a texture image must be (H, W), (H, W, 3) or (H, W, 4), not "
                            f"{pixels.shape}")
    return pixels


def texture_at_vertices(image: np.ndarray, uv: np.ndarray, faces: np.ndarray, *,
                        footprint: float = 0.5) -> np.ndarray:
    """Each vertex's grey level from a texture image, averaged over the vertex's footprint.

    The image (`texture_grey_levels`) is blurred by a Gaussian of standard deviation
    `footprint` times the median edge length in texture pixels (each face's first edge, as
    the UVs place it), then sampled bilinearly at the vertices' UVs: a vertex's value is an
    average over its neighbourhood, not a point sample of texture much finer than the vertex
    grid (which would alias differently in two meshes). The width is measured in the image,
    where the blur acts, from the UVs alone. Any width above 0 blurs (a sampled Gaussian of
    a fraction of a pixel is all but the identity: no step where it starts).

    Parameters
    ----------
    image : (H, W), (H, W, 3) or (H, W, 4) array
        The texture, row 0 on top (as trimesh reads it), on any scale.
    uv : (N, 2) float array
        Each vertex's texture coordinates, glTF's convention (`uv_to_pixels`).
    faces : (M, 3) int array
    footprint : float
        Standard deviation of the blur, median edge lengths.

    Returns
    -------
    (N,) float64
        On the image's scale (grey levels; RGB's mean).

    Examples
    --------
    >>> gy, gx = np.mgrid[0:20, 0:20] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> ramp = np.tile(np.arange(40.0), (40, 1))  # 1 per pixel along the columns
    >>> uv = pixels_to_uv(v[:, :2] / 1e-4 * 2, ramp.shape)  # vertex (i, j) at pixel (2i, 2j)
    >>> float(texture_at_vertices(ramp, uv, f)[5])  # a blur keeps a ramp (away from edges)
    10.0
    """
    from scipy.ndimage import gaussian_filter, map_coordinates

    pixels = texture_grey_levels(image)
    xy = uv_to_pixels(np.asarray(uv, np.float64), pixels.shape)
    faces = np.asarray(faces)
    edge_px = float(np.median(np.linalg.norm(xy[faces[:, 0]] - xy[faces[:, 1]], axis=1)))
    if footprint * edge_px > 0:
        pixels = gaussian_filter(pixels, footprint * edge_px, mode="nearest")
    return map_coordinates(pixels, [xy[:, 1], xy[:, 0]], order=1, mode="nearest")


def texture_image(mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """A mesh's texture image as grey levels and its vertices' texture coordinates.

    The form `mitk_ops.mosaic.register_meshes` takes (``textures=``): the image as trimesh
    reads it (row 0 on top), RGB made grey as the mean of its channels (alpha left out), on
    its own scale and stretch (8 bits, or 16 for a 16-bit grey PNG: read as it is, not
    through 8-bit RGB, which would saturate it); the UVs as trimesh reads them
    (`uv_to_pixels` gives their pixels).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        As read (`read_mesh_file`), e.g. a GLB's or OBJ's `TextureVisuals`.

    Returns
    -------
    (image (H, W) float64, uv (N, 2) float64) or None
        None for a mesh without a texture image and a UV per vertex (a PLY's vertex colours:
        `vertex_grey_levels`), or whose image is one grey level.

    Examples
    --------
    >>> import trimesh
    >>> gy, gx = np.mgrid[0:20, 0:20] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> texture_image(trimesh.Trimesh(v, f, process=False)) is None
    True
    >>> grey = np.tile(np.arange(20, dtype=np.uint8), (10, 1))  # a ramp along the columns
    >>> uv = pixels_to_uv(np.column_stack([v[:, 0] / 1e-4, v[:, 1] / 2e-4]), grey.shape)
    >>> image, uv_read = texture_image(to_trimesh(GridMesh(vertices=v, faces=f, uv=uv,
    ...                                                    texture=grey)))
    >>> image.shape, float(image[3, 7]), np.allclose(uv_read, uv)
    ((10, 20), 7.0, True)
    """
    visual = getattr(mesh, "visual", None)
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return None
    material = visual.material
    picture = getattr(material, "baseColorTexture", None)
    if picture is None:
        picture = getattr(material, "image", None)
    uv = np.asarray(visual.uv, np.float64)
    if picture is None or uv.shape != (len(mesh.vertices), 2):
        return None
    # a wide grey image is read as it is; any other mode through RGB (palette, LA, CMYK, ...)
    image = texture_grey_levels(np.asarray(
        picture if picture.mode in _WIDE_GREY_MODES else picture.convert("RGB")))
    if min(image.shape) < 2 or np.ptp(image) == 0:
        return None
    return image, uv


def mesh_photometry(mesh) -> tuple[tuple[np.ndarray, np.ndarray] | None, np.ndarray | None]:
    """What a mesh gives the mosaic's photometric term: its texture image, else its colours.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        As read (`read_mesh_file`).

    Returns
    -------
    texture : (image, uv) or None
        `texture_image`: a texture image is finer than the mesh's vertices.
    colors : (N,) float64 or None
        `vertex_grey_levels`, only for a mesh without a texture image (a PLY's colours).
        Both None for an untextured mesh: its pairs are registered by their geometry.
    """
    texture = texture_image(mesh)
    return texture, (vertex_grey_levels(mesh) if texture is None else None)


def vertex_grey_levels(mesh, *, footprint: float = 0.5) -> np.ndarray | None:
    """Each vertex's grey level from a mesh's texture image (or its vertex colours).

    A textured mesh's image (`texture_image`) is sampled at the vertices' UVs after a
    Gaussian blur of `footprint` times the median edge length in texture pixels
    (`texture_at_vertices`, as `mitk_ops.mosaic.prepare_mesh` takes a texture's vertex
    colours). Values keep the texture's 8-bit scale and stretch (a mosaic's photometric term
    fits each pair's gain and offset).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        As read (`read_mesh_file`): a `TextureVisuals` with UVs and an image, or per-vertex
        colours.
    footprint : float
        Standard deviation of the blur, median edge lengths.

    Returns
    -------
    (N,) float64 or None
        None for a mesh without texture or vertex colours, or whose colours are all equal.

    Examples
    --------
    >>> import trimesh
    >>> gy, gx = np.mgrid[0:20, 0:20] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> plain = trimesh.Trimesh(v, f, process=False)
    >>> vertex_grey_levels(plain) is None
    True
    >>> grey = np.tile(np.linspace(0, 255, 20), (20, 1)).astype(np.uint8)
    >>> uv = pixels_to_uv(v[:, :2] / 1e-4, grey.shape)  # vertex (i, j) at pixel (i, j)
    >>> textured = to_trimesh(GridMesh(vertices=v, faces=f, uv=uv, texture=grey))
    >>> float(vertex_grey_levels(textured, footprint=0)[5].round(1))  # column 5 of 20
    67.0
    """
    visual = getattr(mesh, "visual", None)
    values = None
    texture = texture_image(mesh)
    if texture is not None:
        values = texture_at_vertices(*texture, mesh.faces, footprint=footprint)
    elif getattr(visual, "kind", None) == "vertex":
        values = np.asarray(visual.vertex_colors, np.float64)[:, :3].mean(axis=1)
    if values is None or len(values) != len(mesh.vertices) or np.ptp(values) == 0:
        return None
    return values

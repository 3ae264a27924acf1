"""Draping MI images onto a Pancam/Navcam terrain mesh through the camera models.

When an MI target has no MI stereo, its images can still be put in 3-D on the terrain mesh of
the site from Pancam or Navcam stereo. Every terrain vertex is projected into every MI camera
(CAHV/CAHVOR/CAHVORE, `mitk_ops.camera`), and a view counts for a vertex when the vertex is
inside the image, faces the camera and nothing lies between them (a ray cast with Open3D's
`RaycastingScene`, in float32, so coordinates are re-centred on the mesh first). Among the
views that see a vertex the *best* one wins, not the first: the one whose pixel covers the
least ground there, ``distance / (f cos(incidence))`` (finest ground resolution, and so the most
frontal of views at one range). Views whose footprint is within `BLEND_BAND` of the best are
blended in, tapering to zero at the band's end and near their image borders, so seams between
views are smooth while the finest view always keeps the largest weight.

The texture atlas has one chart per image: the image's crop that its faces project to. Each
chart pixel is cast into the scene through its camera and gets the same blended value as a
vertex at that point would, so the atlas carries the blend too. GLB export by trimesh, in the
terrain's frame (metres, no axis swap).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mitk_ops.camera import CAHV
from mitk_ops.errors import BadInputError
from mitk_ops.mesh import pixels_to_uv

# Bump when the results change for the same inputs (caches and the catalog key on it).
ALGORITHM_VERSION = "drape-1.3"
BLEND_BAND = 0.15  # views within 15 % of the finest footprint are blended in
BORDER_PX = 2.0  # vertices closer than this to an image edge are not textured by it
FEATHER_PX = 24.0  # a non-best view's weight tapers to zero over this many pixels at its edge
ATLAS_WIDTH = 4096
# views more grazing than ~78 deg from the normal are not used: there a pixel smears a ground
# strip several times its width
MIN_COSINE = 0.2


@dataclass
class TerrainScene:
    """A terrain mesh ready for ray casting: re-centred float32 copy and vertex normals.

    Attributes
    ----------
    vertices : (N, 3) float64
        m, the terrain's frame.
    faces : (M, 3) int64
    normals : (N, 3) float64
        Unit vertex normals (area-weighted), pointing toward the cameras' side.
    face_normals : (M, 3) float64
    centre : (3,) float64
        Subtracted before the float32 ray casting.
    spacing_m : float
        Median edge length.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    face_normals: np.ndarray
    centre: np.ndarray
    spacing_m: float
    _scene: object = None

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (m, inf when nothing) and face index (-1) of the first hit of unit rays."""
        import open3d as o3d

        if self._scene is None:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles((self.vertices - self.centre).astype(np.float32),
                                      self.faces.astype(np.uint32))
        rays = np.hstack([origins - self.centre, directions]).astype(np.float32)
        answer = self._scene.cast_rays(o3d.core.Tensor(rays))
        face = answer["primitive_ids"].numpy().astype(np.int64)
        face[face == np.iinfo(np.uint32).max] = -1
        return answer["t_hit"].numpy().astype(np.float64), face


def terrain_scene(vertices: np.ndarray, faces: np.ndarray, cameras: Sequence[CAHV]) -> TerrainScene:
    """Prepare a terrain mesh (`TerrainScene`), normals oriented toward the cameras.

    Parameters
    ----------
    vertices : (N, 3) float array
        m.
    faces : (M, 3) int array
    cameras : sequence of CAHV
        Used to orient the normals (the side the cameras are on is "up").

    Returns
    -------
    TerrainScene
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(faces) == 0 or len(vertices) < 3:
        raise BadInputError("the terrain mesh has no triangles")
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], cross)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    face_normals = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-30)
    eye = np.mean([c.C for c in cameras], axis=0)
    if np.median(np.einsum("ij,ij->i", eye - vertices, normals)) < 0:
        normals, face_normals = -normals, -face_normals
    spacing = float(np.median(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)))
    return TerrainScene(vertices, faces, normals, face_normals, vertices.mean(axis=0), spacing)


def sample_bilinear(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(P,)`` float32 of an image at ``(x, y)`` pixel coordinates ``(P, 2)``
    (edges replicated)."""
    from scipy.ndimage import map_coordinates

    return map_coordinates(np.asarray(image, np.float32), [pixels[:, 1], pixels[:, 0]],
                           order=1, mode="nearest").astype(np.float32)


@dataclass
class ViewSamples:
    """What each view says about a set of surface points.

    Attributes
    ----------
    values : (P, V) float32
        Bilinear DN samples (NaN where the view does not see the point).
    footprint_m : (P, V) float64
        Ground size of one pixel at the point, m (inf where not seen).
    visible : (P, V) bool
        Inside the image, facing the camera, unoccluded.
    occluded : (P, V) bool
        Inside the image and facing the camera, but something lies in between.
    edge_px : (P, V) float64
        Distance to the nearest image edge, px.
    pixels : (P, V, 2) float64
    """

    values: np.ndarray
    footprint_m: np.ndarray
    visible: np.ndarray
    occluded: np.ndarray
    edge_px: np.ndarray
    pixels: np.ndarray


@dataclass
class ViewDepth:
    """What one camera sees of the terrain: a ray cast through every pixel centre.

    Attributes
    ----------
    depth : (H, W) float64
        Distance (m) from the camera centre to the first surface hit, inf where none.
    face : (H, W) int64
        The face hit (-1: none).
    rays : (H, W, 3) float32
        Unit ray directions.
    origins : (H, W, 3) float64
        Ray origins (the camera centre, except for CAHVORE).
    """

    depth: np.ndarray
    face: np.ndarray
    rays: np.ndarray
    origins: np.ndarray


def view_depth(scene: TerrainScene, camera: CAHV, shape: tuple[int, int]) -> ViewDepth:
    """Cast the ray of every pixel centre of an image of `shape` onto the terrain."""
    rows, cols = shape
    ys, xs = np.mgrid[0:rows, 0:cols]
    origins, rays = camera.backproject(np.column_stack([xs.ravel(), ys.ravel()]))
    hit, face = scene.cast(origins, rays)
    return ViewDepth(hit.reshape(shape), face.reshape(shape),
                     rays.reshape(shape + (3,)).astype(np.float32), origins.reshape(shape + (3,)))


def sample_views(
    points: np.ndarray, normals: np.ndarray, images: Sequence[np.ndarray],
    cameras: Sequence[CAHV], depths: Sequence[ViewDepth], tolerance_m: float,
) -> ViewSamples:
    """Project surface points into every view, test visibility, sample the images.

    A point is visible in a view when it is inside the frame (`BORDER_PX`), faces the camera
    (incidence cosine above `MIN_COSINE`), its pixel's ray comes back through it (a distortion
    polynomial can fold points far outside the field of view into the frame), and the view's
    ray-cast depth at the four pixels around it agrees with its distance: nearer at the
    nearest pixel means occluded, a spread means a depth edge, where bilinear samples would mix
    two surfaces.

    Parameters
    ----------
    points, normals : (P, 3) float arrays
        Surface points (m) and their unit normals.
    images : sequence of (H, W) float arrays
        DN.
    cameras : sequence of CAHV
    depths : sequence of ViewDepth
        From `view_depth`, one per view.
    tolerance_m : float
        How much nearer than the point a hit may be and still count as the point itself.

    Returns
    -------
    ViewSamples
    """
    n, v = len(points), len(cameras)
    values = np.full((n, v), np.nan, np.float32)
    footprint = np.full((n, v), np.inf)
    visible = np.zeros((n, v), bool)
    occluded = np.zeros((n, v), bool)
    edge = np.full((n, v), -np.inf)
    pixels = np.full((n, v, 2), np.nan)
    for k, (image, camera, depth) in enumerate(zip(images, cameras, depths, strict=True)):
        rows, cols = image.shape
        pix = camera.project(points)
        pixels[:, k] = pix
        edge[:, k] = np.nan_to_num(np.minimum.reduce([pix[:, 0], pix[:, 1], cols - 1 - pix[:, 0],
                                                      rows - 1 - pix[:, 1]]), nan=-np.inf)
        ray = points - camera.C
        distance = np.linalg.norm(ray, axis=1)
        ray /= np.maximum(distance[:, None], 1e-30)
        cosine = -np.einsum("ij,ij->i", ray, normals)
        cand = np.flatnonzero((edge[:, k] >= BORDER_PX) & (cosine > MIN_COSINE))
        xi = np.rint(pix[cand, 0]).astype(int)
        yi = np.rint(pix[cand, 1]).astype(int)
        back = depth.rays[yi, xi].astype(np.float64)
        keep = np.einsum("ij,ij->i", back, ray[cand]) > np.cos(2.0 / camera.focal_length_px)
        cand, xi, yi = cand[keep], xi[keep], yi[keep]
        # the distance of the point along the nearest pixel's ray, and the depths around it
        reach = np.linalg.norm(points[cand] - depth.origins[yi, xi], axis=1)
        nearest = depth.depth[yi, xi]
        x0 = np.floor(pix[cand, 0]).astype(int)
        y0 = np.floor(pix[cand, 1]).astype(int)
        support = np.stack([depth.depth[y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)],
                           axis=1)
        blocked = nearest < reach - tolerance_m
        spread = np.abs(support - reach[:, None]).max(axis=1) > 4.0 * tolerance_m
        seen = cand[~blocked & ~spread]
        occluded[cand[blocked], k] = True
        visible[seen, k] = True
        footprint[seen, k] = distance[seen] / (camera.focal_length_px * cosine[seen])
        values[seen, k] = sample_bilinear(image, pix[seen])
    return ViewSamples(values, footprint, visible, occluded, edge, pixels)


def blend_weights(samples: ViewSamples) -> np.ndarray:
    """Per-point view weights ``(P, V)``: 1 for the finest view, tapering for the others.

    A view within `BLEND_BAND` of the finest footprint gets ``1 - excess / BLEND_BAND`` times
    its edge feather (0 at `BORDER_PX`, 1 beyond `FEATHER_PX`); the finest view keeps weight 1,
    so it always dominates. Rows of points no view sees are all zero.
    """
    best = samples.footprint_m.min(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        excess = samples.footprint_m / best - 1.0
    taper = np.clip(1.0 - excess / BLEND_BAND, 0.0, 1.0)
    feather = np.clip((samples.edge_px - BORDER_PX) / (FEATHER_PX - BORDER_PX), 0.0, 1.0)
    weights = np.where(samples.visible, taper * feather, 0.0)
    finest = np.argmin(samples.footprint_m, axis=1)
    seen = np.isfinite(best[:, 0])
    weights[seen, finest[seen]] = 1.0
    return weights


def blend(samples: ViewSamples, weights: np.ndarray) -> np.ndarray:
    """Weighted mean DN ``(P,)`` float32, NaN where no view sees the point."""
    total = weights.sum(axis=1)
    mixed = np.nansum(np.nan_to_num(samples.values) * weights, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, mixed / total, np.nan).astype(np.float32)


@dataclass
class DrapeResult:
    """A terrain draped with MI images.

    Attributes
    ----------
    vertex_dn : (N,) float32
        Blended DN of each vertex, NaN where no image sees it.
    best_view : (N,) int64
        Index of the finest view of each vertex (-1: none).
    weights : (N, V) float64
        The blend weights.
    footprint_m : (N, V) float64
        Ground size of a pixel of each view at each vertex (inf: not seen).
    occluded : (N, V) bool
        Vertices in a view's frame and facing it but hidden from it.
    atlas : (H, W) float32
        The texture atlas, DN (NaN where nothing).
    uv_vertices : (K, 3) float64, uv : (K, 2) float64, uv_faces : (M, 3) int64
        The mesh as exported: vertices duplicated where faces of different charts meet, UVs
        (origin bottom-left, glTF).
    charts : list of dict
        Per image: ``view``, atlas ``offset`` (x, y) and ``size`` (w, h), ``crop``
        (x0, y0, x1, y1) in the image.
    """

    vertex_dn: np.ndarray
    best_view: np.ndarray
    weights: np.ndarray
    footprint_m: np.ndarray
    occluded: np.ndarray
    atlas: np.ndarray
    uv_vertices: np.ndarray
    uv: np.ndarray
    uv_faces: np.ndarray
    charts: list

    def per_image(self) -> list[dict]:
        """Per image: vertices it textures (as the finest view), vertices it sees, occluded,
        and its ground resolution over the vertices it textures (m per pixel)."""
        out = []
        for k in range(self.weights.shape[1]):
            mine = self.best_view == k
            fp = self.footprint_m[mine, k]
            out.append({
                "vertices_textured": int(mine.sum()),
                "vertices_blended": int((self.weights[:, k] > 0).sum()),
                "vertices_occluded": int(self.occluded[:, k].sum()),
                "ground_resolution_m": ({"median": float(np.median(fp)),
                                         "min": float(fp.min()), "max": float(fp.max())}
                                        if len(fp) else None),
            })
        return out


def _chart_faces(scene: TerrainScene, best_view: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """View of each face: among the views that see all three of its vertices, the most common
    finest view of them; the most common one if no view sees all three (-1: none sees it).

    A face's UVs are its vertices' pixels in its chart's view: a vertex that view does not see
    (occluded, off the frame) would take whatever the view sees there instead.
    """
    views = best_view[scene.faces]
    counts = np.stack([(views == k).sum(axis=1) for k in range(visible.shape[1])], axis=1)
    whole = visible[scene.faces].all(axis=1)
    chart = np.argmax(counts + 4 * whole, axis=1)
    chart[(counts.max(axis=1) == 0) & ~whole.any(axis=1)] = -1
    return chart


def _pack(sizes: list[tuple[int, int]], width: int) -> tuple[list[tuple[int, int]], int, int]:
    """Shelf packing of ``(w, h)`` boxes into rows of at most `width`; offsets, W, H."""
    offsets, x, y, shelf, used = [], 0, 0, 0, 0
    for w, h in sizes:
        if x + w > width and x > 0:
            x, y, shelf = 0, y + shelf, 0
        offsets.append((x, y))
        x += w
        shelf = max(shelf, h)
        used = max(used, x)
    return offsets, max(used, 1), max(y + shelf, 1)


def _bake_chart(depth: ViewDepth, scene: TerrainScene, crop, step: int, samples_fn):
    """Blended DN of the chart of one view: every `step`-th pixel of its crop, NaN where the
    pixel's ray meets no surface."""
    x0, y0, x1, y1 = crop
    hit = depth.depth[y0:y1:step, x0:x1:step]
    face = depth.face[y0:y1:step, x0:x1:step]
    rays = depth.rays[y0:y1:step, x0:x1:step].astype(np.float64)
    origins = depth.origins[y0:y1:step, x0:x1:step]
    ok = np.isfinite(hit)
    values = np.full(hit.shape, np.nan, np.float32)
    if ok.any():
        points = origins[ok] + rays[ok] * hit[ok, None]
        samples = samples_fn(points, scene.face_normals[face[ok]])
        values[ok] = blend(samples, blend_weights(samples))
    return values


def drape(
    vertices: np.ndarray,
    faces: np.ndarray,
    images: Sequence[np.ndarray],
    cameras: Sequence[CAHV],
    *,
    atlas_step: int = 2,
) -> DrapeResult:
    """Drape MI images onto a terrain mesh: best view per vertex, blended seams, UV atlas.

    Parameters
    ----------
    vertices : (N, 3) float array
        Terrain vertices, m, in the cameras' frame.
    faces : (M, 3) int array
    images : sequence of (H, W) float arrays
        DN.
    cameras : sequence of CAHV, CAHVOR or CAHVORE
        One per image, same frame as the terrain.
    atlas_step : int
        Image pixels per chart pixel (1: full resolution; the default 2 keeps the atlas and
        its baking four times smaller).

    Returns
    -------
    DrapeResult

    Examples
    --------
    >>> from mitk_ops.camera import CAHV
    >>> from mitk_ops.mesh import grid_triangles
    >>> cam = CAHV.from_pinhole([0, 0, 0], np.eye(3), 500.0, 500.0, 31.5, 31.5)
    >>> gy, gx = np.mgrid[-20:21, -20:21] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> result = drape(v, f, [np.full((64, 64), 1000.0)], [cam])
    >>> bool(np.nanmax(np.abs(result.vertex_dn - 1000.0)) < 1e-3)
    True
    """
    if len(images) != len(cameras) or not images:
        raise BadInputError(f"{len(images)} images but {len(cameras)} camera models")
    images = [np.asarray(im, np.float32) for im in images]
    scene = terrain_scene(vertices, faces, cameras)
    depths = [view_depth(scene, camera, image.shape) for camera, image in zip(cameras, images,
                                                                              strict=True)]
    tolerance = 0.5 * scene.spacing_m
    samples = sample_views(scene.vertices, scene.normals, images, cameras, depths, tolerance)
    weights = blend_weights(samples)
    vertex_dn = blend(samples, weights)
    seen = samples.visible.any(axis=1)
    best_view = np.where(seen, np.argmin(samples.footprint_m, axis=1), -1)

    def samples_fn(points, normals):
        return sample_views(points, normals, images, cameras, depths, tolerance)

    chart_of_face = _chart_faces(scene, best_view, samples.visible)
    charts, crops, sizes = [], [], []
    for k in range(len(images)):
        mine = chart_of_face == k
        if not mine.any():
            continue
        pix = samples.pixels[np.unique(scene.faces[mine]), k]
        pix = pix[np.isfinite(pix).all(axis=1)]
        rows, cols = images[k].shape
        x0, y0 = np.clip(np.floor(pix.min(axis=0)).astype(int) - 1, 0, None)
        x1 = int(min(cols, np.ceil(pix[:, 0].max()) + 2))
        y1 = int(min(rows, np.ceil(pix[:, 1].max()) + 2))
        crops.append((k, (int(x0), int(y0), x1, y1)))
        sizes.append((len(range(x0, x1, atlas_step)), len(range(y0, y1, atlas_step))))
    sizes.append((2, 2))  # a blank chart for faces no image sees
    offsets, width, height = _pack(sizes, ATLAS_WIDTH)
    atlas = np.full((height, width), np.nan, np.float32)
    for (k, crop), (w, h), (ox, oy) in zip(crops, sizes, offsets, strict=False):
        atlas[oy:oy + h, ox:ox + w] = _bake_chart(depths[k], scene, crop, atlas_step, samples_fn)
        charts.append({"view": k, "offset": [ox, oy], "size": [w, h], "crop": list(crop)})
    blank = offsets[-1]

    uv_vertices, uv, uv_faces = [], [], np.zeros_like(scene.faces)
    count = 0
    chart_views = [c["view"] for c in charts]
    for k in [*chart_views, -1]:
        mine = np.flatnonzero(chart_of_face == k)
        if not len(mine):
            continue
        used, local = np.unique(scene.faces[mine], return_inverse=True)
        if k >= 0:
            chart = charts[chart_views.index(k)]
            x0, y0 = chart["crop"][:2]
            ox, oy = chart["offset"]
            pix = np.nan_to_num(samples.pixels[used, k])
            # chart pixel i is image pixel x0 + i * step (centres)
            ax = ox + (pix[:, 0] - x0) / atlas_step
            ay = oy + (pix[:, 1] - y0) / atlas_step
        else:  # the blank chart's middle (the corner its 2 x 2 pixels share)
            ax = np.full(len(used), blank[0] + 0.5)
            ay = np.full(len(used), blank[1] + 0.5)
        uv.append(pixels_to_uv(np.column_stack([ax, ay]), (height, width)))
        uv_vertices.append(scene.vertices[used])
        uv_faces[mine] = local.reshape(-1, 3) + count
        count += len(used)
    return DrapeResult(vertex_dn=vertex_dn, best_view=best_view, weights=weights,
                       footprint_m=samples.footprint_m, occluded=samples.occluded, atlas=atlas,
                       uv_vertices=np.vstack(uv_vertices), uv=np.clip(np.vstack(uv), 0, 1),
                       uv_faces=uv_faces, charts=charts)


def fill_chart_holes(atlas: np.ndarray, charts: Sequence[dict]) -> np.ndarray:
    """The atlas with every NaN pixel of a chart set to its nearest seen pixel of that chart.

    A vertex's UV may fall next to a chart pixel whose ray met no surface (the foot of an
    occluder, a chart's edge): bilinear sampling would mix in the texture's blank value. The
    fill stays within each chart, so no view's texture bleeds into another's; outside the
    charts (the blank chart of unseen faces) the atlas stays NaN.

    Parameters
    ----------
    atlas : (H, W) float array
        DN, NaN where nothing (`DrapeResult.atlas`).
    charts : sequence of dict
        `DrapeResult.charts` (``offset``, ``size``).

    Returns
    -------
    (H, W) float32 ndarray

    Examples
    --------
    >>> atlas = np.array([[1.0, np.nan, 3.0, np.nan]], np.float32)
    >>> fill_chart_holes(atlas, [{"offset": [0, 0], "size": [3, 1]}]).tolist()
    [[1.0, 1.0, 3.0, nan]]
    """
    from scipy.ndimage import distance_transform_edt

    filled = np.array(atlas, np.float32)
    for chart in charts:
        (ox, oy), (w, h) = chart["offset"], chart["size"]
        tile = filled[oy:oy + h, ox:ox + w]
        holes = np.isnan(tile)
        if holes.any() and not holes.all():
            _, (iy, ix) = distance_transform_edt(holes, return_indices=True)
            tile[holes] = tile[iy[holes], ix[holes]]
    return filled


def texture_limits(result: DrapeResult) -> tuple[float, float]:
    """The DN mapped to 0 and 255 in the draped texture: the atlas' least and greatest.

    Not a display stretch (percentiles clip the brightest and darkest grains: up to 14 % of
    the DN range off at those vertices): the 8-bit texture keeps every draped DN to within
    half a level of the atlas' range.

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> texture_limits(SimpleNamespace(atlas=np.array([[np.nan, 500.0], [3100.0, 900.0]])))
    (500.0, 3100.0)
    """
    finite = np.asarray(result.atlas, np.float32)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0, 1.0
    return float(finite.min()), float(max(finite.max(), finite.min() + 1.0))


def export_glb(result: DrapeResult, limits: tuple[float, float]) -> bytes:
    """The draped terrain as GLB bytes (texture: the atlas, its charts' holes filled
    (`fill_chart_holes`), stretched to 8 bits by `limits`)."""
    import trimesh
    from PIL import Image

    from mitk_ops.stereo import stretch_to_uint8

    texture = stretch_to_uint8(fill_chart_holes(result.atlas, result.charts), limits)
    visual = trimesh.visual.TextureVisuals(uv=result.uv,
                                           image=Image.fromarray(texture).convert("RGB"))
    mesh = trimesh.Trimesh(vertices=result.uv_vertices, faces=result.uv_faces, visual=visual,
                           process=False)
    return mesh.export(file_type="glb")

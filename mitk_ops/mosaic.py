"""Registering MI stereo meshes into one mosaic frame, and MI meshes to Pancam/Navcam terrain.

Each MI stereo mesh is placed in the site frame by the arm's reported camera pose, off by about
a millimetre and a couple of degrees, so neighbouring meshes misfit where they overlap, and
they overlap little. The registration:

1. Every mesh gets vertex normals (Open3D, from a neighbourhood of a few vertex spacings), a
   *border band* (vertices near a boundary edge) and an estimate of its own depth noise (the
   scatter of its vertices about local planes).
2. Pairs that may overlap at the start are registered pairwise by point-to-plane ICP [1]_
   written out here because its details are the point: correspondences whose target point is
   in the target's border band are rejected (there a point beyond the other mesh's edge finds
   a false nearest neighbour), as are those whose normals disagree; residuals are weighted by
   Tukey's biweight; the correspondence threshold steps down from millimetres to a few noise
   standard deviations. When the start is far (few inliers or a residual well above the
   noise), FPFH features and RANSAC [2]_ (Open3D) give a second start, and the better result
   wins; two results far apart with similar fits mark the pair ambiguous.
3. A confidence per pair that does not rest on the fit alone: the point-to-plane Hessian over
   the overlap gives the pose covariance ``sigma^2 H^-1``, propagated to the predicted RMS
   error of the source mesh's vertices, and its condition number (rotations scaled by the
   overlap's radius): a flat or featureless overlap cannot fix the pose along it, whatever its
   residual.
4. Open3D's multiway pose graph [3]_ (Levenberg-Marquardt with line processes on the edges
   that close loops) when the overlaps form loops; a spanning tree from the fixed mesh starts
   it, and a Gauss-Newton over all poses then weights every edge by its full information
   (`_refine_pose_graph`). Each edge's disagreement with the optimised poses is checked
   against its predicted uncertainty.
5. MI-to-terrain: the same ICP with a seventh unknown, the scale (a similarity), since a
   stereo mesh's scale rests on the arm's baseline.

A manual transforms file (YAML) seeds or overrides any mesh's pose (`read_manual_transforms`).

A transform is a 4x4 float64 matrix from a mesh's coordinates to the mosaic frame, metres
(docs/design.md).

References
----------
.. [1] Y. Chen and G. Medioni, "Object modelling by registration of multiple range images",
   Image and Vision Computing 10(3), 1992.
.. [2] R. B. Rusu, N. Blodow and M. Beetz, "Fast Point Feature Histograms (FPFH) for 3D
   registration", ICRA 2009.
.. [3] S. Choi, Q.-Y. Zhou and V. Koltun, "Robust Reconstruction of Indoor Scenes", CVPR 2015.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.mesh import texture_at_vertices, texture_grey_levels, uv_to_pixels
from mitk_ops.robust import mad_sigma
from mitk_ops.simulate import rotation_from_rotvec

# Bump when the results change for the same inputs (caches and the catalog key on it).
ALGORITHM_VERSION = "mosaic-1.4"
# Correspondence thresholds of the coarse stage (on subsampled vertices), m.
COARSE_THRESHOLDS_M = (3e-3, 1.5e-3, 0.7e-3)
# Fine thresholds in units of the pair's noise (the last one stops at a few sigma).
FINE_THRESHOLDS_SIGMA = (40.0, 12.0, 4.0)
# A pose whose predicted vertex error (1 sigma, RMS over the mesh) exceeds this is flagged.
DEFAULT_MAX_UNCERTAINTY_M = 1.5e-6
MAX_CONDITION = 1e4  # scaled point-to-plane Hessian: beyond this the overlap is degenerate
MIN_CORRESPONDENCES = 300
MAX_NORMAL_ANGLE_DEG = 30.0
COLOR_SMOOTHING = 0.7  # standard deviation of the vertex colours' smoothing, vertex spacings
# Standard deviation of the Gaussian blur of a texture image before it is sampled, its pixels
TEXTURE_BLUR_PX = 1.0
PHOTOMETRIC_ITERATIONS = 20
MIN_COLOR_CORRELATION = 0.5
# The joint pose of a textured pair may differ from its geometric fit only within the
# geometry's covariance: beyond chi2 (6 dof) at this false-alarm probability the texture
# disagrees with the geometry (`_texture_geometry_chi2`).
TEXTURE_GEOMETRY_P = 1e-3
TEXTURE_GEOMETRY_CHI2 = 22.46  # scipy.stats.chi2.isf(TEXTURE_GEOMETRY_P, 6)
TEXTURE_CONFLICT = "texture and geometry disagree"


def apply_transform(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points through a 4x4 (similarity) transform.

    Examples
    --------
    >>> t = np.eye(4); t[:3, 3] = [1.0, 0.0, 0.0]
    >>> apply_transform(t, np.zeros((1, 3))).tolist()
    [[1.0, 0.0, 0.0]]
    """
    return points @ transform[:3, :3].T + transform[:3, 3]


@dataclass
class MeshTexture:
    """A mesh's texture image prepared for the photometric term: blurred, with its gradient.

    Attributes
    ----------
    image : (H, W) float64
        Grey levels blurred by `blur_px` (Gaussian standard deviation, pixels).
    gradient : (2, H, W) float64
        ``d image / dx`` and ``d image / dy`` (columns, rows), per pixel.
    vertex_xy : (N, 2) float64
        Each vertex's pixel position ``(x, y)`` (column, row; pixel centres at integers).
    vertex_values : (N,) float64
        The blurred image at the vertices.
    face_jacobians : (M, 3, 2) float64
        Per face, the map from the image gradient (per pixel) to the gradient in the face's
        plane (per m): the inverse of the face's 3-D to pixel map.
    blur_px : float
        The blur, pixels.
    pixel_m : float
        A pixel's size on the surface: the median edge in m over the median edge in pixels.
    """

    image: np.ndarray
    gradient: np.ndarray
    vertex_xy: np.ndarray
    vertex_values: np.ndarray
    face_jacobians: np.ndarray
    blur_px: float
    pixel_m: float

    @property
    def blur_m(self) -> float:
        """The blur on the surface, m."""
        return self.blur_px * self.pixel_m

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear samples of the blurred image and its gradient at pixel positions.

        Parameters
        ----------
        xy : (N, 2) float array
            Pixel positions ``(x, y)`` (column, row; pixel centres at integers, as
            `vertex_xy`). Positions off the image take the nearest edge pixel's value.

        Returns
        -------
        values : (N,) float64
            The blurred image (`image`), on the texture's grey-level scale.
        gradient : (N, 2) float64
            ``(d image / dx, d image / dy)`` there, grey levels per pixel.
        """
        from scipy.ndimage import map_coordinates

        where = [xy[:, 1], xy[:, 0]]
        values = map_coordinates(self.image, where, order=1, mode="nearest")
        gradient = np.column_stack([map_coordinates(g, where, order=1, mode="nearest")
                                    for g in self.gradient])
        return values, gradient


def _grey_image_and_vertex_xy(image: np.ndarray, uv: np.ndarray, n_vertices: int
                              ) -> tuple[np.ndarray, np.ndarray]:
    """A texture's grey levels ``(H, W)`` float64 (`mitk_ops.mesh.texture_grey_levels`) and
    the vertices' pixel positions ``(N, 2)`` ``(x, y)`` from glTF texture coordinates, checked
    (`BadInputError`)."""
    pixels = texture_grey_levels(image)
    if min(pixels.shape) < 2:
        raise BadInputError(f"a texture image of {pixels.shape} pixels")
    uv = np.asarray(uv, np.float64)
    if uv.shape != (n_vertices, 2):
        raise BadInputError(f"{uv.shape} texture coordinates for {n_vertices} vertices")
    return pixels, uv_to_pixels(uv, pixels.shape)


def prepare_texture(
    points: np.ndarray, faces: np.ndarray, image: np.ndarray, uv: np.ndarray,
    blur_px: float = TEXTURE_BLUR_PX,
) -> MeshTexture:
    """A mesh's texture image for the photometric term (see `MeshTexture`).

    Parameters
    ----------
    points : (N, 3) float array
        The mesh's vertices, m.
    faces : (M, 3) int array
    image : (H, W), (H, W, 3) or (H, W, 4) array
        The texture (any scale: RGB or RGBA is taken as its grey level, the mean of the colour
        channels; alpha is left out).
    uv : (N, 2) float array
        Each vertex's texture coordinates, glTF's convention (as trimesh reads them): ``u``
        0..1 left to right along the columns, ``v`` 0..1 from the bottom row up.
    blur_px : float
        Gaussian blur (standard deviation, pixels) before sampling: the two meshes' images
        sample the albedo on pixel grids of their own, and a bilinear sample of an image
        blurred by about a pixel no longer depends on where its grid falls.

    Returns
    -------
    MeshTexture

    Examples
    --------
    >>> from mitk_ops.mesh import grid_triangles, pixels_to_uv
    >>> gy, gx = np.mgrid[0:10, 0:10] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> image = np.tile(np.arange(50.0), (50, 1))  # a ramp along the columns, 1 per pixel
    >>> uv = pixels_to_uv(v[:, :2] / 1e-4 * 5, image.shape)  # vertex (i, j) at pixel (5i, 5j)
    >>> texture = prepare_texture(v, f, image, uv, blur_px=0)
    >>> texture.face_jacobians[0] @ [1.0, 0.0]  # 5 pixels per 0.1 mm: 5e4 per m along x
    array([50000.,     0.,     0.])
    """
    from scipy.ndimage import gaussian_filter

    pixels, xy = _grey_image_and_vertex_xy(image, uv, len(points))
    if blur_px > 0:
        pixels = gaussian_filter(pixels, blur_px, mode="nearest")
    gradient = np.stack(np.gradient(pixels)[::-1])  # (d/dx, d/dy)
    # per face: p = P0 + E (a, b), xy = X0 + M (a, b); so on the face's plane
    # grad_p = E (E^T E)^-1 M^T grad_xy
    edges = points[faces[:, 1:]] - points[faces[:, :1]]  # (M, 2, 3): E^T
    pixel_edges = xy[faces[:, 1:]] - xy[faces[:, :1]]  # (M, 2, 2): M^T
    gram = np.einsum("mai,mbi->mab", edges, edges)
    gram += 1e-30 * np.eye(2)  # degenerate faces: a zero gradient, not a failure
    jacobians = np.einsum("mai,mab,mbc->mic", edges, np.linalg.inv(gram), pixel_edges)
    edge_m = np.linalg.norm(edges[:, 0], axis=1)
    edge_px = np.linalg.norm(pixel_edges[:, 0], axis=1)
    pixel_m = float(np.median(edge_m) / max(np.median(edge_px), 1e-12))
    texture = MeshTexture(image=pixels, gradient=gradient, vertex_xy=xy,
                          vertex_values=np.zeros(len(points)), face_jacobians=jacobians,
                          blur_px=float(blur_px), pixel_m=pixel_m)
    texture.vertex_values = texture.sample(xy)[0]
    return texture


@dataclass
class MeshCloud:
    """A mesh's vertices prepared for registration.

    Attributes
    ----------
    points : (N, 3) float64
        Vertices, mesh coordinates, m.
    normals : (N, 3) float64
        Unit normals (`smooth_vertex_normals`).
    border : (N,) bool
        Vertices within the border band of a boundary edge.
    spacing_m : float
        Median edge length.
    noise_m : float
        Estimated depth noise (scatter about local planes), m.
    colors : (N,) float64 or None
        Per-vertex albedo smoothed over about a vertex spacing (`smooth_vertex_colors`), or
        None for an untextured mesh.
    color_gradients : (N, 3) float64 or None
        Gradient of `colors` in each vertex's tangent plane, per m.
    texture : MeshTexture or None
        The mesh's texture image (`prepare_texture`): a pair of textured meshes samples it
        at the closest point instead of interpolating `colors`.
    """

    points: np.ndarray
    normals: np.ndarray
    border: np.ndarray
    spacing_m: float
    noise_m: float
    faces: np.ndarray
    face_normals: np.ndarray
    face_border: np.ndarray
    colors: np.ndarray | None = None
    color_gradients: np.ndarray | None = None
    texture: MeshTexture | None = None
    _tree: object = None
    _scene: object = None

    def _closest(self, points: np.ndarray):
        """Closest points on the triangles, their faces and barycentric ``(u, v)``."""
        import open3d as o3d

        centre = self.points.mean(axis=0)
        if self._scene is None:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles((self.points - centre).astype(np.float32),
                                      self.faces.astype(np.uint32))
        query = o3d.core.Tensor((points - centre).astype(np.float32))
        answer = self._scene.compute_closest_points(query)
        closest = answer["points"].numpy().astype(np.float64) + centre
        face = answer["primitive_ids"].numpy().astype(np.int64)
        uv = answer["primitive_uvs"].numpy().astype(np.float64)
        return closest, face, uv

    def interpolate(self, values: np.ndarray, face: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Per-vertex `values` interpolated at barycentric `uv` in triangles `face`."""
        corner = values[self.faces[face]]
        w0 = 1.0 - uv.sum(axis=1)
        if corner.ndim == 3:
            return w0[:, None] * corner[:, 0] + uv[:, :1] * corner[:, 1] + uv[:, 1:] * corner[:, 2]
        return w0 * corner[:, 0] + uv[:, 0] * corner[:, 1] + uv[:, 1] * corner[:, 2]

    def texture_at(self, face: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The blurred texture image at points on the mesh's faces, and its gradient there.

        The points' pixel positions are their faces' vertex positions (`MeshTexture.vertex_xy`)
        interpolated at the barycentric coordinates; the gradient per pixel is carried into
        the face's plane by its `MeshTexture.face_jacobians`. Needs `texture`.

        Parameters
        ----------
        face : (N,) int array
            Face index of each point.
        uv : (N, 2) float array
            Barycentric coordinates in the face (weights of its second and third vertices,
            as Open3D's ``primitive_uvs``; not texture coordinates).

        Returns
        -------
        values : (N,) float64
            The blurred image (`MeshTexture.image`), on the texture's grey-level scale.
        gradient : (N, 3) float64
            Its gradient in each face's plane, mesh coordinates, grey levels per m.
        """
        xy = self.interpolate(self.texture.vertex_xy, face, uv)
        values, gradient_xy = self.texture.sample(xy)
        return values, np.einsum("nic,nc->ni", self.texture.face_jacobians[face], gradient_xy)

    def closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points ``(N, 3)`` on the triangles, their face indices ``(N,)`` and the
        vertex normals interpolated there ``(N, 3)`` (smooth, unlike the noisy facets').

        Open3D's `RaycastingScene` works in float32: coordinates are re-centred on the mesh.
        """
        closest, face, uv = self._closest(points)
        normals = self.interpolate(self.normals, face, uv)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
        return closest, face, normals

    @property
    def tree(self):
        """A `scipy.spatial.cKDTree` of the points (built once)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points)
        return self._tree


def _boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices on an edge used by one face only."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    keys = edges[:, 0] * np.int64(n_vertices) + edges[:, 1]  # one integer per edge: fast unique
    unique, counts = np.unique(keys, return_counts=True)
    single = unique[counts == 1]
    mask = np.zeros(n_vertices, bool)
    mask[single // n_vertices] = True
    mask[single % n_vertices] = True
    return mask


def _noise_estimate(points: np.ndarray, tree, rng: np.random.Generator, k: int = 16) -> float:
    """Median scatter (m) of vertices about the plane of their `k` nearest neighbours."""
    sample = points[rng.choice(len(points), size=min(2000, len(points)), replace=False)]
    _, idx = tree.query(sample, k=k)
    patches = points[idx] - points[idx].mean(axis=1, keepdims=True)
    smallest = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", patches, patches) / k)[:, 0]
    # k points about a fitted plane keep (k - 3) / k of the noise variance
    return float(np.sqrt(np.median(np.maximum(smallest, 0.0)) * k / (k - 3)))


def smooth_vertex_normals(vertices: np.ndarray, faces: np.ndarray, passes: int = 3) -> np.ndarray:
    """Area-weighted vertex normals averaged `passes` times over each vertex's 1-ring.

    The averaging keeps a vertex's normal from following its own depth noise (a normal that
    does would bias point-to-plane residuals). Oriented toward the coordinate origin's side
    (the camera, for a mesh in its camera's frame).

    Returns
    -------
    normals : (N, 3) float64
        Unit vectors.

    Examples
    --------
    >>> from mitk_ops.mesh import grid_triangles
    >>> gy, gx = np.mgrid[0:5, 0:5] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> smooth_vertex_normals(v, f)[12].round(6).tolist()  # toward the origin's side
    [0.0, 0.0, -1.0]
    """
    from scipy.sparse import coo_matrix

    n = len(vertices)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], cross)
    rows = np.concatenate([faces[:, [0, 1, 2, 0, 1, 2]].ravel(), np.arange(n)])
    cols = np.concatenate([faces[:, [1, 2, 0, 2, 0, 1]].ravel(), np.arange(n)])
    ring = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    for _ in range(passes):
        normals = ring @ (normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True),
                                               1e-30))
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    flip = np.einsum("ij,ij->i", normals, vertices) > 0  # facing away from the origin
    if flip.mean() > 0.5:
        normals = -normals
    return normals


def smooth_vertex_colors(points: np.ndarray, colors: np.ndarray, tree, sigma_m: float,
                         k: int = 32) -> np.ndarray:
    """Gaussian average (standard deviation `sigma_m`) of per-vertex `colors` over the `k`
    nearest vertices.

    Two meshes sample the albedo at different points; texture finer than their vertex spacing
    aliases differently in each, and the average keeps the part both see alike.
    """
    distance, index = tree.query(points, k=k)
    weight = np.exp(-0.5 * (distance / sigma_m) ** 2)
    return np.sum(weight * colors[index], axis=1) / np.sum(weight, axis=1)


def color_gradients(points: np.ndarray, normals: np.ndarray, colors: np.ndarray, tree,
                    k: int = 16) -> np.ndarray:
    """Least-squares gradient ``(N, 3)`` (per m) of `colors` in each vertex's tangent plane,
    from its `k` nearest vertices."""
    _, index = tree.query(points, k=k)
    offset = points[index] - points[:, None, :]
    offset -= np.einsum("nkj,nj->nk", offset, normals)[:, :, None] * normals[:, None, :]
    change = colors[index] - colors[:, None]
    normal_eq = np.einsum("nki,nkj->nij", offset, offset)
    normal_eq += np.einsum("ni,nj->nij", normals, normals) * np.trace(
        normal_eq, axis1=1, axis2=2)[:, None, None]  # pins the normal component to 0
    rhs = np.einsum("nki,nk->ni", offset, change)
    return np.linalg.solve(normal_eq + 1e-30 * np.eye(3), rhs[:, :, None])[:, :, 0]


def prepare_mesh(
    vertices: np.ndarray, faces: np.ndarray, *, colors: np.ndarray | None = None,
    texture: tuple[np.ndarray, np.ndarray] | None = None, border_band: float = 1.5,
    seed: int = 0, normal_passes: int = 3,
) -> MeshCloud:
    """Normals, border band and noise estimate of a mesh (see `MeshCloud`).

    Parameters
    ----------
    vertices : (N, 3) float array
        m.
    faces : (M, 3) int array
    colors : (N,) float array, optional
        Per-vertex albedo (the image the mesh is textured with, at each vertex): photometric
        refinement of the pairs that both have colours.
    texture : (image, uv), optional
        The mesh's texture image ``(H, W)``, ``(H, W, 3)`` or ``(H, W, 4)`` and its vertices'
        texture coordinates ``(N, 2)`` (glTF's convention; `prepare_texture`): pairs of textured
        meshes sample the image itself in the photometric term. Without `colors`, the vertex colours
        (for pairs with an untextured mesh, and the colours' agreement check) are taken from it by
        `mitk_ops.mesh.texture_at_vertices` (blurred by half a median edge, as
        `mitk_ops.mesh.vertex_grey_levels` does).
    border_band : float
        Width of the border band in median edge lengths.
    normal_passes : int
        1-ring averaging passes of the vertex normals (`smooth_vertex_normals`).
    seed : int
        For the noise estimate's vertex sample.

    Returns
    -------
    MeshCloud

    Examples
    --------
    >>> from mitk_ops.mesh import grid_triangles
    >>> gy, gx = np.mgrid[0:40, 0:40] * 1e-4
    >>> v, f, _ = grid_triangles(np.dstack([gx, gy, np.full_like(gx, 0.07)]))
    >>> cloud = prepare_mesh(v, f)
    >>> bool(cloud.border[0]), bool(cloud.border[20 * 40 + 20]), cloud.noise_m < 1e-9
    (True, False, True)
    """
    points = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(points) < 10 or len(faces) < 1:
        raise BadInputError(f"mesh has too few vertices or faces ({len(points)}, {len(faces)})")
    edge = np.linalg.norm(points[faces[:, 0]] - points[faces[:, 1]], axis=1)
    spacing = float(np.median(edge))
    normals = smooth_vertex_normals(points, faces, passes=normal_passes)
    tri = points[faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_normals /= np.maximum(np.linalg.norm(face_normals, axis=1, keepdims=True), 1e-30)
    # orient like the (camera-facing) vertex normals
    agree = np.einsum("ij,ij->i", face_normals, normals[faces].sum(axis=1)) >= 0
    face_normals[~agree] *= -1
    mesh = MeshCloud(points=points, normals=normals, border=np.zeros(len(points), bool),
                     spacing_m=spacing, noise_m=0.0, faces=faces, face_normals=face_normals,
                     face_border=np.zeros(len(faces), bool))
    boundary = _boundary_vertices(faces, len(points))
    if boundary.any():
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(points[boundary]).query(points, distance_upper_bound=border_band
                                                      * spacing)
        mesh.border = np.isfinite(distance)
        mesh.face_border = mesh.border[faces].any(axis=1)
    mesh.noise_m = _noise_estimate(points, mesh.tree, np.random.default_rng(seed))
    if texture is not None:
        mesh.texture = prepare_texture(points, faces, *texture)
        if colors is None:
            colors = texture_at_vertices(*texture, faces, footprint=0.5)
    if colors is not None:
        colors = np.asarray(colors, np.float64)
        if len(colors) != len(points):
            raise BadInputError(f"{len(colors)} vertex colours for {len(points)} vertices")
        colors = colors.reshape(len(points), -1).mean(axis=1)  # RGB: the grey level
        mesh.colors = smooth_vertex_colors(points, colors, mesh.tree, COLOR_SMOOTHING * spacing)
        mesh.color_gradients = color_gradients(points, normals, mesh.colors, mesh.tree)
    return mesh


@dataclass
class PairwiseResult:
    """One pairwise registration: source mesh coordinates -> target mesh coordinates.

    Attributes
    ----------
    source, target : int
    transform : (4, 4) float64
    information : (6, 6) float64
        Point-to-plane Hessian (rotation first, about the target's origin; Open3D's order).
    rms_m : float
        Weighted RMS point-to-plane residual at the last threshold.
    noise_m : float
        Expected residual from the two meshes' noise estimates.
    correspondences : int
    fitness : float
        Fraction of the source's overlap vertices with an inlier correspondence.
    uncertainty_m : float
        Predicted RMS error of the source's vertices (1 sigma) from ``sigma^2 H^-1``.
    condition : float
        Condition number of the Hessian, rotations scaled by the overlap radius.
    scale : float
        Similarity scale (1 for rigid).
    method : str
        ``"icp"`` (from the start) or ``"fpfh+icp"``.
    flags : list of str
    color_gain, color_offset : float or None
        The photometric term's fit of the target's colours as ``gain * source + offset`` (the
        two textures' stretches), None for a pair refined by its geometry alone.
    texture_chi2 : float or None
        Mahalanobis distance of the joint (geometric + photometric) pose from the geometric
        fit under the geometric covariance (`_texture_geometry_chi2`); None without colours.
    texture_conflict : str or None
        The flag (also in `flags`) when that distance exceeds ``TEXTURE_GEOMETRY_CHI2`` and the
        colours still match at the geometric fit: the result is then the geometric fit, whose
        covariance is still honest, and the pair stays `usable` in a pose graph. (When they
        do not match there, the geometric fit is the doubtful one: the joint pose is kept,
        flagged, and the pair is not `usable`.)
    """

    source: int
    target: int
    transform: np.ndarray
    information: np.ndarray
    rms_m: float
    noise_m: float
    correspondences: int
    fitness: float
    uncertainty_m: float
    condition: float
    scale: float = 1.0
    method: str = "icp"
    flags: list = field(default_factory=list)
    color_gain: float | None = None
    color_offset: float | None = None
    texture_chi2: float | None = None
    texture_conflict: str | None = None

    @property
    def reliable(self) -> bool:
        return not self.flags

    @property
    def usable(self) -> bool:
        """No flag but the texture's: the (geometric) pose and its information stand."""
        return all(flag == self.texture_conflict for flag in self.flags)

    def as_dict(self) -> dict:
        return {"source": self.source, "target": self.target,
                "transform": self.transform.tolist(), "rms_um": self.rms_m * 1e6,
                "noise_um": self.noise_m * 1e6, "correspondences": self.correspondences,
                "fitness": self.fitness, "uncertainty_um": self.uncertainty_m * 1e6,
                "condition": self.condition, "scale": self.scale, "method": self.method,
                "flags": list(self.flags), "color_gain": self.color_gain,
                "color_offset": self.color_offset, "texture_chi2": self.texture_chi2}


def _tukey(residual: np.ndarray, c: float) -> np.ndarray:
    return np.where(np.abs(residual) < c, (1.0 - (residual / c) ** 2) ** 2, 0.0)


def _forward_query(source: MeshCloud, subset: np.ndarray, target: MeshCloud,
                   transform: np.ndarray):
    """The moved source vertices `subset` (target coordinates), their closest points on the
    target's triangles, the faces and barycentric ``(u, v)`` there: one query that the
    geometric and photometric matches of an iteration share."""
    moved = apply_transform(transform, source.points[subset])
    return (moved, *target._closest(moved))


def _correspondences(source: MeshCloud, subset: np.ndarray, target: MeshCloud,
                     transform: np.ndarray, threshold: float, query=None):
    """Accepted correspondences: source indices, closest points on the target's triangles,
    their face normals and the moved source points (target coordinates). `query`: the
    `_forward_query` of `subset`, if made already."""
    moved, closest, face, uv = (_forward_query(source, subset, target, transform)
                                if query is None else query)
    target_normals = target.interpolate(target.normals, face, uv)
    target_normals /= np.maximum(np.linalg.norm(target_normals, axis=1, keepdims=True), 1e-30)
    ok = np.linalg.norm(moved - closest, axis=1) <= threshold
    ok &= ~target.face_border[face]
    normals = source.normals[subset] @ transform[:3, :3].T
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # |cos|: meshes from different sources may wind their faces differently
    ok &= np.abs(np.einsum("ij,ij->i", normals, target_normals)) > np.cos(
        np.deg2rad(MAX_NORMAL_ANGLE_DEG))
    return subset[ok], closest[ok], target_normals[ok], moved[ok]


def _jacobian(moved: np.ndarray, normals: np.ndarray, centre: np.ndarray, similarity: bool):
    """Rows of d(n.(p - q)) / d(rotation, translation[, log scale]) about `centre`."""
    rel = moved - centre
    columns = [np.cross(rel, normals), normals]
    if similarity:
        columns.append(np.einsum("ij,ij->i", rel, normals)[:, None])
    return np.hstack(columns)


def _increment(delta: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """4x4 update of a (rotation, translation[, log scale]) step about `centre`."""
    step = np.eye(4)
    scale = float(np.exp(delta[6])) if len(delta) > 6 else 1.0
    rot = scale * rotation_from_rotvec(delta[:3])
    step[:3, :3] = rot
    step[:3, 3] = centre + delta[3:6] - rot @ centre
    return step


def _matches(source, subset, target, reverse, transform, threshold, query=None):
    """Point-to-plane matches both ways, in target coordinates: points on the moved source,
    points on the target, unit normals, and the source vertex indices of the forward ones.

    Forward: source vertices against the target's triangles. Reverse (when `reverse`, target
    vertex indices, is given): target vertices against the source's triangles, so both meshes'
    overlap vertices count.
    """
    src, closest, normals, moved = _correspondences(source, subset, target, transform,
                                                    threshold, query)
    if reverse is None or not len(reverse):
        return moved, closest, normals, src
    back = np.linalg.inv(transform)
    tgt, on_source, source_normals, _ = _correspondences(target, reverse, source, back,
                                                         threshold)
    turned = source_normals @ transform[:3, :3].T
    turned /= np.linalg.norm(turned, axis=1, keepdims=True)
    return (np.vstack([moved, apply_transform(transform, on_source)]),
            np.vstack([closest, target.points[tgt]]), np.vstack([normals, turned]), src)


def _icp_stage(source, subset, target, transform, threshold, similarity, iterations=30,
               reverse=None):
    """Robust point-to-plane ICP at one threshold; returns the transform and last state."""
    state = None
    for _ in range(iterations):
        moved, closest, normals, src = _matches(source, subset, target, reverse, transform,
                                                threshold)
        if len(moved) < 12:
            return transform, None
        residual = np.einsum("ij,ij->i", moved - closest, normals)
        weight = _tukey(residual, threshold)
        centre = np.average(moved, axis=0, weights=weight + 1e-12)
        jac = _jacobian(moved, normals, centre, similarity)
        hessian = (jac * weight[:, None]).T @ jac
        gradient = (jac * weight[:, None]).T @ residual
        try:
            delta = -np.linalg.solve(hessian + 1e-12 * np.trace(hessian) * np.eye(len(hessian)),
                                     gradient)
        except np.linalg.LinAlgError:
            return transform, None
        transform = _increment(delta, centre) @ transform
        state = (src, normals, moved, residual, weight, centre, reverse is not None)
        # converged: the step moves points by a small fraction of the threshold
        if np.linalg.norm(delta[:3]) * 0.02 + np.linalg.norm(delta[3:6]) < 0.01 * threshold:
            break
    return transform, state


def _overlap_subset(source: MeshCloud, target: MeshCloud, transform: np.ndarray,
                    reach_m: float) -> np.ndarray:
    """Source vertices within `reach_m` of the target at `transform`."""
    distance, _ = target.tree.query(apply_transform(transform, source.points),
                                    distance_upper_bound=reach_m, workers=-1)
    return np.flatnonzero(np.isfinite(distance))


def _icp(source, target, start, *, subset, similarity, noise):
    """Coarse-to-fine ICP from `start`; returns (transform, final state, final threshold,
    geometric), `geometric` the geometric fit's (transform, state) that the photometric stage
    started from (None when there was none: the result is the geometric fit)."""
    transform = start
    coarse = subset[:: max(1, len(subset) // 4000)]
    for threshold in COARSE_THRESHOLDS_M:
        transform, _ = _icp_stage(source, coarse, target, transform, threshold, similarity,
                                  iterations=15)
    state, threshold = None, None
    # the fine stages need only the vertices that now land near the target
    reach = COARSE_THRESHOLDS_M[-1]
    subset = np.intersect1d(subset, _overlap_subset(source, target, transform, reach))
    reverse = _overlap_subset(target, source, np.linalg.inv(transform), reach)
    for k in FINE_THRESHOLDS_SIGMA:
        threshold = max(k * noise, 1e-7)
        # the wide thresholds only bring the pose near: a subsample of the vertices will do
        step = 4 if k > 20 else 2 if k > 6 else 1
        transform, state = _icp_stage(source, subset[::step], target, transform, threshold,
                                      similarity, reverse=reverse[::step])
    geometric = None
    if state is not None and source.colors is not None and target.colors is not None:
        # the geometric state at the last threshold holds every overlap vertex (step 1)
        geometric = (transform, state)
        transform, state = _photometric_stage(source, subset, target, transform, threshold,
                                              similarity, noise, reverse)
    return transform, state, threshold, geometric


def _color_matches(source, subset, target, transform, threshold, query=None, textured=False):
    """Forward matches off both borders: moved source points, the target's colour at the
    closest point, the source's own colour, the target's tangent colour gradient there and
    the colours the target's moments are taken from (`_color_transfer`): its closest face's
    corners ``(N, 3)``, or with `textured` (both meshes have a texture image: the target's
    is sampled at the closest point, the source's at its vertices) the samples themselves
    ``(N, 1)``. `query`: the `_forward_query` of `subset`, if made already."""
    inner = ~source.border[subset]
    subset = subset[inner]
    if query is None:
        moved, closest, face, uv = _forward_query(source, subset, target, transform)
    else:
        moved, closest, face, uv = (a[inner] for a in query)
    ok = (np.linalg.norm(moved - closest, axis=1) <= threshold) & ~target.face_border[face]
    moved, face, uv, subset = moved[ok], face[ok], uv[ok], subset[ok]
    normals = target.interpolate(target.normals, face, uv)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    if textured:
        # both are point samples of the same blurred albedo: alike in spread
        seen, gradient = target.texture_at(face, uv)
        own, corners = source.texture.vertex_values[subset], seen[:, None]
    else:
        gradient = target.interpolate(target.color_gradients, face, uv)
        seen = target.interpolate(target.colors, face, uv)
        own, corners = source.colors[subset], target.colors[target.faces[face]]
    gradient -= np.einsum("ij,ij->i", gradient, normals)[:, None] * normals
    return moved, seen, own, gradient, corners


def _color_transfer(seen: np.ndarray, own: np.ndarray, corners: np.ndarray
                    ) -> tuple[float, float]:
    """Gain and offset taking the source's colours to the target's over matched points:
    the two meshes' textures may carry different stretches (an 8-bit stretch per pair).

    Matched moments (mean and standard deviation), not a regression: both sides are noisy,
    and a regression's gain would shrink toward 0 by the source's noise. The target's
    moments are those of its vertices' colours at the matched faces' corners (`corners`,
    ``(N, 3)``), not of the colours interpolated between them, whose spread is less: both
    sides are then vertex colours. Recomputed over the matches within 4 robust sigmas of the
    fit, so that a few mismatches do not pull it.
    """
    keep = np.ones(len(seen), bool)
    gain, offset = 1.0, 0.0
    for _ in range(3):
        spread = float(np.std(own[keep]))
        if keep.sum() < 12 or spread <= 0:
            return 1.0, 0.0
        gain = float(np.std(corners[keep])) / spread
        offset = float(np.mean(corners[keep]) - gain * np.mean(own[keep]))
        residual = seen - (gain * own + offset)
        keep = np.abs(residual) <= 4.0 * _robust_sigma(residual)
    return gain, offset


def _color_agreement(source, subset, target, transform, threshold) -> float:
    """Correlation of the two meshes' colours over the overlap at `transform` (1 when there
    are no colours): near 0 for a pose that matches the shapes but not the texture."""
    if source.colors is None or target.colors is None:
        return 1.0
    subset = subset[~source.border[subset]]
    moved = apply_transform(transform, source.points[subset])
    closest, face, uv = target._closest(moved)
    ok = (np.linalg.norm(moved - closest, axis=1) <= threshold) & ~target.face_border[face]
    if ok.sum() < MIN_CORRESPONDENCES:
        return 1.0  # too few to judge: the other checks decide
    seen = target.interpolate(target.colors, face[ok], uv[ok])
    return float(np.corrcoef(seen, source.colors[subset[ok]])[0, 1])


def _robust_sigma(residual: np.ndarray) -> float:
    """1.4826 x the median absolute deviation (a normal's sigma), floored above 0."""
    return max(mad_sigma(residual), 1e-12)


def _photometric_stage(source, subset, target, transform, threshold, similarity, noise,
                       reverse, iterations=PHOTOMETRIC_ITERATIONS):
    """Joint point-to-plane and photometric ICP (Park, Zhou and Koltun's colour term: the
    target's colour at the closest point, linearised along its tangent plane) from a
    geometric result; returns the transform and the geometric state at it with the colour
    term's rows appended (moved points, tangent gradients, weights), for `_summarise`.

    The source's colours are first taken to the target's by a gain and offset fitted over
    the overlap at each iteration (`_color_transfer`): each mesh's texture has its own
    stretch. Each term is weighted by its inverse variance: the geometric by the pair's noise,
    the photometric by its residuals' robust spread, divided by the number of vertices a
    colour average spans (their residuals are not independent).

    When both meshes have a texture image (`MeshTexture`), the target's colour and its
    gradient come from its image at the closest point (the face's texture coordinates
    interpolated there; the gradient taken into the face's plane) and the source's from its
    image at each vertex: both point samples of the same albedo blurred alike, finer than the
    vertex grid, and not averages over each mesh's own vertices (which alias differently).
    """
    sigma_g = max(noise, 1e-9)
    share = 0.5 if reverse is not None and len(reverse) else 1.0  # as in `_summarise`
    textured = source.texture is not None and target.texture is not None
    _, seen, own, _, corners = _color_matches(source, subset, target, transform, threshold,
                                              textured=textured)
    if len(seen) < MIN_CORRESPONDENCES:
        return transform, _icp_stage(source, subset, target, transform, threshold, similarity,
                                     iterations=1, reverse=reverse)[1]
    gain, offset = _color_transfer(seen, own, corners)
    sigma_c = _robust_sigma(seen - (gain * own + offset))
    if textured:
        # vertices within a blur's reach of each other share its noise
        blur_m = max(source.texture.blur_m, target.texture.blur_m)
        span = max(1.0, 2.0 * np.pi * (blur_m / source.spacing_m) ** 2)
    else:
        span = 2.0 * np.pi * COLOR_SMOOTHING ** 2
    for _ in range(iterations):
        query = _forward_query(source, subset, target, transform)
        moved, closest, normals, _ = _matches(source, subset, target, reverse, transform,
                                              threshold, query)
        moved_c, seen, own, gradient, corners = _color_matches(source, subset, target,
                                                               transform, threshold, query,
                                                               textured)
        if len(moved) < 12 or len(moved_c) < 12:
            break
        gain, offset = _color_transfer(seen, own, corners)
        residual_c = seen - (gain * own + offset)
        residual = np.einsum("ij,ij->i", moved - closest, normals)
        weight = share * _tukey(residual, threshold) / sigma_g ** 2
        weight_c = _tukey(residual_c, 4.0 * sigma_c) / (span * sigma_c ** 2)
        centre = np.average(moved, axis=0, weights=weight + 1e-30)
        jac = _jacobian(moved, normals, centre, similarity)
        jac_c = _jacobian(moved_c, gradient, centre, similarity)
        hessian = (jac * weight[:, None]).T @ jac + (jac_c * weight_c[:, None]).T @ jac_c
        gradient_sum = ((jac * weight[:, None]).T @ residual
                        + (jac_c * weight_c[:, None]).T @ residual_c)
        try:
            delta = -np.linalg.solve(hessian + 1e-12 * np.trace(hessian) * np.eye(len(hessian)),
                                     gradient_sum)
        except np.linalg.LinAlgError:
            break
        transform = _increment(delta, centre) @ transform
        if np.linalg.norm(delta[:3]) * 0.02 + np.linalg.norm(delta[3:6]) < 1e-3 * threshold:
            break
    # the information the colours add, at the result, with their spread re-estimated there:
    # weights per colour unit^2, as the geometric term's are per m^2 once divided by sigma^2
    moved_c, seen, own, gradient, corners = _color_matches(source, subset, target, transform,
                                                           threshold, textured=textured)
    _, state = _icp_stage(source, subset, target, transform, threshold, similarity,
                          iterations=1, reverse=reverse)
    if state is None or len(moved_c) < MIN_CORRESPONDENCES:
        return transform, state
    gain, offset = _color_transfer(seen, own, corners)
    residual_c = seen - (gain * own + offset)
    sigma_c = _robust_sigma(residual_c)
    weight_c = _tukey(residual_c, 4.0 * sigma_c) / (span * sigma_c ** 2)
    return transform, state + ((moved_c, gradient, weight_c, gain, offset),)


def _fpfh_start(source: MeshCloud, target: MeshCloud, start: np.ndarray, subset: np.ndarray,
                seed: int) -> np.ndarray | None:
    """Global registration by FPFH features and RANSAC (Open3D) of the overlap region."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = max(4.0 * max(source.spacing_m, target.spacing_m), 2e-4)
    moved = apply_transform(start, source.points[subset])
    tgt_subset = _overlap_subset(target, source, np.linalg.inv(start), 4e-3)
    clouds = []
    for points in (moved, target.points[tgt_subset]):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
        feature = reg.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=6.0 * voxel, max_nn=100))
        clouds.append((cloud, feature))
    if min(len(c.points) for c, _ in clouds) < 30:
        return None
    o3d.utility.random.seed(seed)
    distance = 1.5 * voxel
    # quiet: Open3D warns on stdout when the mutual filter leaves few matches (it then falls
    # back to all matches, which is what is wanted here)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        result = reg.registration_ransac_based_on_feature_matching(
            clouds[0][0], clouds[1][0], clouds[0][1], clouds[1][1], True, distance,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             reg.CorrespondenceCheckerBasedOnDistance(distance)],
            reg.RANSACConvergenceCriteria(200_000, 0.999))
    if result.fitness <= 0:
        return None
    return np.asarray(result.transformation) @ start


def _summarise(source, target, transform, state, threshold, subset, similarity, noise):
    """Residual, fitness, information, predicted uncertainty and condition of a result."""
    if state is None:
        return dict(rms=np.inf, n=0, fitness=0.0, information=np.zeros((6, 6)),
                    uncertainty=np.inf, condition=np.inf)
    src, normals, moved, residual, weight, centre, both_ways = state[:7]
    photometric = state[7] if len(state) > 7 else None
    inlier = weight > 0
    n = int(inlier.sum())
    rms = float(np.sqrt(np.sum(weight * residual ** 2) / max(weight.sum(), 1e-12)))
    # the overlap at the result: source vertices (off its own border band) landing within a
    # few vertex spacings of the target's interior
    interior = subset[~source.border[subset]]
    distance, index = target.tree.query(apply_transform(transform, source.points[interior]),
                                        distance_upper_bound=3.0 * target.spacing_m)
    landed = np.isfinite(distance)
    landed[landed] &= ~target.border[index[landed]]
    overlap = interior[landed]
    fitness = float(np.isin(overlap, src[inlier[:len(src)]]).sum() / max(len(overlap), 1))
    # matches both ways share the meshes' noise: count them as one way's worth of information
    share = 0.5 if both_ways else 1.0
    jac = _jacobian(moved, normals, centre, similarity)[:, :6]
    hessian = share * (jac * weight[:, None]).T @ jac
    sigma = max(rms, noise)
    if photometric is not None:  # in the geometric term's units (residual variance sigma^2)
        moved_c, gradient_c, weight_c = photometric[:3]
        jac_c = _jacobian(moved_c, gradient_c, centre, False)
        hessian = hessian + sigma ** 2 * (jac_c * weight_c[:, None]).T @ jac_c
    radius = float(np.sqrt(np.mean(np.sum((moved[inlier] - centre) ** 2, axis=1)))) if n else 1.0
    scaling = np.r_[np.full(3, radius), np.ones(3)]
    scaled = hessian / np.outer(scaling, scaling)
    eig = np.linalg.eigvalsh(scaled)
    condition = float(eig[-1] / max(eig[0], eig[-1] * 1e-15))
    try:
        covariance = sigma ** 2 * np.linalg.inv(hessian)
    except np.linalg.LinAlgError:
        covariance = np.full((6, 6), np.inf)
    # predicted displacement of the source's vertices (target coordinates) under that
    # covariance: d = w x r + t = [-[r]x, I] (w, t), r = p - c
    rel = apply_transform(transform, source.points[:: max(1, len(source.points) // 2000)]) - centre
    jp = np.concatenate([-_skew_rows(rel), np.broadcast_to(np.eye(3), (len(rel), 3, 3))], axis=2)
    sq = np.einsum("nij,jk,nik->n", jp, covariance, jp)
    uncertainty = float(np.sqrt(max(np.mean(sq), 0.0))) if np.isfinite(sq).all() else np.inf
    # the information about the target's origin (Open3D's pose-graph convention)
    jac0 = _jacobian(moved, normals, np.zeros(3), False)
    information = share * (jac0 * weight[:, None]).T @ jac0
    if photometric is not None:
        jac0_c = _jacobian(moved_c, gradient_c, np.zeros(3), False)
        information = information + sigma ** 2 * (jac0_c * weight_c[:, None]).T @ jac0_c
    transfer = tuple(photometric[3:5]) if photometric is not None else None
    return dict(rms=rms, n=n, fitness=fitness, information=information,
                uncertainty=uncertainty, condition=condition, color_transfer=transfer,
                hessian=hessian, centre=centre, sigma=sigma)


def _skew_rows(vectors: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` cross-product matrices ``[v]x`` of ``(N, 3)`` vectors."""
    out = np.zeros(vectors.shape[:1] + (3, 3))
    x, y, z = vectors.T
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -z, y, -x
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = z, -y, x
    return out


def _rotation_angle(transform: np.ndarray) -> float:
    rot = transform[:3, :3] / np.cbrt(max(np.linalg.det(transform[:3, :3]), 1e-30))
    return float(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)))


def _vertex_distance(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> float:
    """RMS distance (m) between `points` moved by transforms `a` and `b`."""
    return float(np.sqrt(np.mean(np.sum((apply_transform(a, points)
                                         - apply_transform(b, points)) ** 2, axis=1))))


def _texture_geometry_chi2(joint: np.ndarray, geometric: np.ndarray, summary: dict) -> float:
    """Mahalanobis distance ``d^T H d / sigma^2`` of the joint (geometric + photometric) pose
    from the geometric one under the geometric fit's covariance ``sigma^2 H^-1``.

    ``d`` is the rigid twist (rotation vector, translation) of ``joint geometric^-1`` about the
    geometric fit's centre, where `summary` (the geometric fit's `_summarise`) holds ``H``.
    With textures that fit their meshes, the joint pose is the geometric one refined within
    what the geometry allows: ``d`` has the covariance ``sigma^2 (H^-1 - H_joint^-1)``, smaller
    than ``sigma^2 H^-1``, so the distance is stochastically below chi2 over 6 dof. A scale
    (a similarity) is left out of ``d``: the rigid part is tested at the scale found.
    """
    step = joint @ np.linalg.inv(geometric)  # target coordinates
    linear = step[:3, :3] / np.cbrt(max(np.linalg.det(step[:3, :3]), 1e-30))
    centre = summary["centre"]
    # the step as x -> R (x - c) + c + t (`_increment`'s convention, the Hessian's)
    shift = step[:3, :3] @ centre + step[:3, 3] - centre
    d = np.r_[_rotvec(linear), shift]
    return float(d @ summary["hessian"] @ d / summary["sigma"] ** 2)


def register_pair(
    source: MeshCloud,
    target: MeshCloud,
    start: np.ndarray | None = None,
    *,
    similarity: bool = False,
    reach_m: float = 5e-3,
    max_uncertainty_m: float | None = None,
    indices: tuple[int, int] = (1, 0),
    seed: int = 0,
) -> PairwiseResult:
    """Register `source` onto `target` (mesh coordinates of each), robust to small overlap.

    Parameters
    ----------
    source, target : MeshCloud
        From `prepare_mesh`.
    start : (4, 4) float array, optional
        Source -> target coordinates to start from (the arm poses); identity by default.
    similarity : bool
        Also solve for a scale (an MI mesh onto Pancam/Navcam terrain).
    reach_m : float
        How far (m) from the target a source vertex may be at the start to count as overlap:
        the start's error budget.
    max_uncertainty_m : float, optional
        Predicted vertex error beyond which the result is flagged (in a mosaic the pose graph
        combines pairs, so a pair is not flagged for it alone: None).
    indices : (int, int)
        The source's and target's indices, recorded in the result.
    seed : int
        RANSAC's seed.

    Returns
    -------
    PairwiseResult
        ``flags`` say why a result is not to be trusted (none when it is).

    Examples
    --------
    >>> from mitk_ops.simulate_mosaic import simulate_mesh_mosaic
    >>> sim = simulate_mesh_mosaic(seed=3, vertices_per_mesh=5000)
    >>> a, b = (prepare_mesh(*m) for m in sim.meshes[:2])
    >>> result = register_pair(b, a)
    >>> result.correspondences > 300
    True
    """
    start = np.eye(4) if start is None else np.asarray(start, np.float64)
    noise = float(np.hypot(source.noise_m, target.noise_m))
    subset = _overlap_subset(source, target, start, reach_m)
    flags: list[str] = []
    if len(subset) < MIN_CORRESPONDENCES:
        return PairwiseResult(indices[0], indices[1], start, np.zeros((6, 6)), np.inf, noise, 0,
                              0.0, np.inf, np.inf, flags=["no overlap at the start"])

    def summarised(transform, state, geometric):
        """A candidate's summary, and its geometric fit's (transform, summary) or None."""
        summary = _summarise(source, target, transform, state, threshold, subset, similarity,
                             noise)
        if geometric is not None:
            geometric = (geometric[0], _summarise(source, target, *geometric, threshold, subset,
                                                  similarity, noise))
        return summary, geometric

    candidates = []
    transform, state, threshold, geometric = _icp(source, target, start, subset=subset,
                                                  similarity=similarity, noise=noise)
    summary, geometric = summarised(transform, state, geometric)
    candidates.append(("icp", transform, summary, geometric))
    if summary["fitness"] < 0.6 or summary["rms"] > 1.5 * noise:
        global_start = _fpfh_start(source, target, start, subset, seed)
        if global_start is not None:
            transform2, state2, _, geometric2 = _icp(source, target, global_start,
                                                     subset=subset, similarity=similarity,
                                                     noise=noise)
            summary2, geometric2 = summarised(transform2, state2, geometric2)
            candidates.append(("fpfh+icp", transform2, summary2, geometric2))
            # two fits of similar quality far apart: the overlap does not decide the pose
            apart = _vertex_distance(transform, transform2, source.points[subset])
            similar = abs(summary2["n"] - summary["n"]) < 0.1 * max(summary["n"], summary2["n"])
            if apart > 3 * max(summary["uncertainty"], summary2["uncertainty"]) and similar:
                flags.append(f"ambiguous: two fits {apart * 1e6:.1f} um apart")
    # the arm bounds how far a mesh can be from its start (both meshes' errors add up to
    # twice the reach): farther fits are false matches
    budget = 2.0 * reach_m
    plausible = [c for c in candidates
                 if _vertex_distance(c[1], start, source.points[subset]) <= budget]
    if not plausible:
        moved = min(_vertex_distance(c[1], start, source.points[subset]) for c in candidates)
        flags.append(f"every fit moves the mesh {moved * 1e3:.1f} mm from its start, beyond "
                     f"the start's {budget * 1e3:.0f} mm error budget")
    method, transform, summary, geometric = max(plausible or candidates,
                                                key=lambda c: (c[2]["n"], -c[2]["rms"]))
    texture_chi2, texture_conflict, agreement = None, None, None
    # the textures' photometric relation, recorded even when the geometric pose is kept
    gain, offset = summary.get("color_transfer") or (None, None)
    if geometric is not None and summary["n"] and geometric[1]["n"]:
        texture_chi2 = _texture_geometry_chi2(transform, geometric[0], geometric[1])
        if texture_chi2 > TEXTURE_GEOMETRY_CHI2:
            # the texture pulled the pose where the geometry does not allow it
            apart = _vertex_distance(transform, geometric[0], source.points[subset])
            conflict = (f"{TEXTURE_CONFLICT}: the joint pose is {apart * 1e6:.1f} um from the "
                        f"geometric one, chi2 {texture_chi2:.0f} over 6 dof under the "
                        f"geometry's covariance (> {TEXTURE_GEOMETRY_CHI2:.1f}, p = "
                        f"{TEXTURE_GEOMETRY_P:g})")
            at_geometric = _color_agreement(source, subset, target, geometric[0], threshold)
            if at_geometric >= MIN_COLOR_CORRELATION:
                # the colours match at the geometric fit too: a texture that does not fit its
                # mesh slid the pose within its albedo; that pull is no measurement, the
                # geometric fit is, with its own (larger) covariance
                texture_conflict = (f"{conflict}; the geometric pose is kept (predicted error "
                                    f"{geometric[1]['uncertainty'] * 1e6:.2f} um)")
                flags.append(texture_conflict)
                transform, summary, agreement = geometric[0], geometric[1], at_geometric
            else:
                # the colours do not match at the geometric fit: it is the doubtful one (a
                # false minimum the texture led out of); neither covariance is to be trusted
                flags.append(f"{conflict}; the colours do not match at the geometric fit "
                             f"(correlation {at_geometric:.2f}): the joint pose is kept")
    if summary["n"] < MIN_CORRESPONDENCES:
        flags.append(f"only {summary['n']} correspondences")
    if summary["rms"] > 1.5 * noise:
        flags.append(f"residual {summary['rms'] * 1e6:.1f} um above the noise "
                     f"{noise * 1e6:.1f} um")
    if summary["condition"] > MAX_CONDITION:
        flags.append(f"degenerate overlap (condition {summary['condition']:.3g})")
    if agreement is None:  # (measured already where the geometric pose was kept)
        agreement = _color_agreement(source, subset, target, transform, threshold)
    if agreement < MIN_COLOR_CORRELATION:
        flags.append(f"the colours disagree (correlation {agreement:.2f})")
    if max_uncertainty_m is not None and summary["uncertainty"] > max_uncertainty_m:
        flags.append(f"predicted error {summary['uncertainty'] * 1e6:.2f} um")
    scale = float(np.cbrt(np.linalg.det(transform[:3, :3])))
    return PairwiseResult(indices[0], indices[1], transform, summary["information"],
                          summary["rms"], noise, summary["n"], summary["fitness"],
                          summary["uncertainty"], summary["condition"], scale, method, flags,
                          color_gain=gain, color_offset=offset, texture_chi2=texture_chi2,
                          texture_conflict=texture_conflict)


# --- manual transforms ---------------------------------------------------------------------
@dataclass
class ManualTransform:
    """A pose given by hand: ``mode`` ``"seed"`` (start from it) or ``"override"`` (final)."""

    transform: np.ndarray
    mode: str = "seed"


def _manual_matrix(entry: dict, path, key) -> np.ndarray:
    if "matrix" in entry:
        matrix = np.asarray(entry["matrix"], np.float64)
        if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
            raise BadInputError(f"transform {key!r}: matrix must be 4x4 numbers", path)
        return matrix
    matrix = np.eye(4)
    rotvec = np.deg2rad(np.asarray(entry.get("rotation_deg", [0, 0, 0]), np.float64))
    translation = np.asarray(entry.get("translation_mm", [0, 0, 0]), np.float64) * 1e-3
    if rotvec.shape != (3,) or translation.shape != (3,):
        raise BadInputError(f"transform {key!r}: rotation_deg and translation_mm take 3 "
                            "numbers", path)
    matrix[:3, :3] = float(entry.get("scale", 1.0)) * rotation_from_rotvec(rotvec)
    matrix[:3, 3] = translation
    return matrix


def read_manual_transforms(path: str | Path, names: Sequence[str]) -> dict[int, ManualTransform]:
    """Read a manual transforms YAML file.

    The file maps a mesh (its file name, or its index in the input order) to either a 4x4
    ``matrix`` (mesh coordinates -> mosaic frame, m) or ``rotation_deg`` (a rotation vector,
    degrees), ``translation_mm`` and ``scale``, and a ``mode``: ``seed`` (default; the
    registration starts there) or ``override`` (the pose is final, not registered)::

        transforms:
          mesh_b.glb: {translation_mm: [0.8, -0.2, 0.0], mode: seed}
          2: {matrix: [[1, 0, 0, 0.001], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
              mode: override}

    Parameters
    ----------
    path : str or Path
    names : sequence of str
        The meshes' file names, in input order.

    Returns
    -------
    dict of mesh index -> ManualTransform

    Raises
    ------
    BadInputError
        Unreadable file, unknown mesh, malformed transform.

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "transforms.yaml"
    >>> _ = path.write_text("transforms:\\n"
    ...                     "  b.glb: {translation_mm: [0.8, -0.2, 0.0]}\\n"
    ...                     "  0: {rotation_deg: [0, 0, 90], mode: override}\\n")
    >>> manual = read_manual_transforms(path, ["a.glb", "b.glb"])
    >>> manual[0].mode, manual[1].mode, (manual[1].transform[:3, 3] * 1000).round(3).tolist()
    ('override', 'seed', [0.8, -0.2, 0.0])
    """
    import yaml

    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except FileNotFoundError as exc:
        raise BadInputError("no such file", path) from exc
    except (OSError, yaml.YAMLError) as exc:
        raise BadInputError(f"cannot read the manual transforms ({exc})".replace("\n", " "),
                            path) from exc
    entries = document.get("transforms") if isinstance(document, dict) else None
    if not isinstance(entries, dict):
        raise BadInputError("expected a 'transforms:' mapping of meshes to transforms", path)
    basenames = [Path(n).name for n in names]
    out: dict[int, ManualTransform] = {}
    for key, entry in entries.items():
        if isinstance(key, int) and 0 <= key < len(names):
            index = key
        elif str(key) in basenames:
            index = basenames.index(str(key))
        else:
            raise BadInputError(f"transform for {key!r}: no such mesh among the inputs", path)
        if not isinstance(entry, dict):
            raise BadInputError(f"transform {key!r} must be a mapping", path)
        mode = str(entry.get("mode", "seed"))
        if mode not in ("seed", "override"):
            raise BadInputError(f"transform {key!r}: mode must be seed or override, not "
                                f"{mode!r}", path)
        try:
            out[index] = ManualTransform(_manual_matrix(entry, path, key), mode)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, BadInputError):
                raise
            raise BadInputError(f"transform {key!r} is malformed ({exc})", path) from exc
    return out


# --- the mosaic ----------------------------------------------------------------------------
@dataclass
class MeshPose:
    """A mesh's place in the mosaic.

    Attributes
    ----------
    transform : (4, 4) float64
        Mesh coordinates -> mosaic frame.
    confidence : float
        0..1; below `reliable`'s threshold the pose is flagged.
    uncertainty_m : float
        Predicted RMS vertex error relative to the fixed mesh (1 sigma), m.
    flags : list of str
    source : str
        ``"fixed"``, ``"registered"``, ``"manual override"`` or ``"arm (unregistered)"``.
    """

    transform: np.ndarray
    confidence: float
    uncertainty_m: float
    flags: list = field(default_factory=list)
    source: str = "registered"

    @property
    def reliable(self) -> bool:
        return not self.flags

    def as_dict(self) -> dict:
        return {"transform": self.transform.tolist(), "confidence": self.confidence,
                "uncertainty_um": self.uncertainty_m * 1e6, "flags": list(self.flags),
                "reliable": self.reliable, "source": self.source}


@dataclass
class MosaicResult:
    """Poses of every mesh (input order), the pairwise results and the loop consistency."""

    fixed: int
    poses: list
    pairs: list
    edge_residuals_m: dict

    def as_dict(self) -> dict:
        return {"fixed": self.fixed, "algorithm_version": ALGORITHM_VERSION,
                "meshes": [p.as_dict() for p in self.poses],
                "pairs": [dict(p.as_dict(), consistency_um=self.edge_residuals_m.get(
                    (p.source, p.target), float("nan")) * 1e6) for p in self.pairs]}


def _spanning_tree(n: int, fixed: int, edges: list[PairwiseResult]):
    """Parent edge of each node on the most certain paths from `fixed` (Dijkstra)."""
    import heapq

    best = {fixed: 0.0}
    parent: dict[int, PairwiseResult] = {}
    queue = [(0.0, fixed)]
    while queue:
        cost, node = heapq.heappop(queue)
        if cost > best.get(node, np.inf):
            continue
        for edge in edges:
            if node not in (edge.source, edge.target):
                continue
            other = edge.target if node == edge.source else edge.source
            new = cost + edge.uncertainty_m ** 2
            if new < best.get(other, np.inf):
                best[other], parent[other] = new, edge
                heapq.heappush(queue, (new, other))
    return parent, {k: float(np.sqrt(v)) for k, v in best.items()}


def _chain_poses(n, fixed, parent, poses):
    """Poses from the fixed mesh's along the tree (breadth first)."""
    out = {fixed: poses[fixed]}
    todo = deque([fixed])
    children: dict[int, list] = {}
    for node, edge in parent.items():
        other = edge.target if node == edge.source else edge.source
        children.setdefault(other, []).append((node, edge))
    while todo:
        node = todo.popleft()
        for child, edge in children.get(node, []):
            if child == edge.source:  # source -> target: P_s = P_t T
                out[child] = out[node] @ edge.transform
            else:
                out[child] = out[node] @ np.linalg.inv(edge.transform)
            todo.append(child)
    return out


def _pose_graph(n, fixed, initial, edges, tree_edges, threshold_m):
    """Open3D multiway optimisation; loop-closing edges are 'uncertain' (line process)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    graph = reg.PoseGraph()
    for i in range(n):
        graph.nodes.append(reg.PoseGraphNode(initial[i]))
    for edge in edges:
        loop = id(edge) not in tree_edges
        graph.edges.append(reg.PoseGraphEdge(edge.source, edge.target, edge.transform,
                                             edge.information, uncertain=loop))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=threshold_m,
                                          edge_prune_threshold=0.25, preference_loop_closure=1.0,
                                          reference_node=fixed)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    return [np.asarray(node.pose) for node in graph.nodes]


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, radians) of a 3x3 rotation."""
    import cv2

    rotvec, _ = cv2.Rodrigues(np.asarray(rotation, np.float64))
    return rotvec.ravel()


def _adjoint(transform: np.ndarray) -> np.ndarray:
    """6x6 map of a (rotation, translation) twist about the origin through a rigid
    `transform` ``A``: ``A exp(xi) A^-1 = exp(Ad xi)``."""
    rotation, shift = transform[:3, :3], transform[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = out[3:, 3:] = rotation
    out[3:, :3] = _skew_rows(shift[None])[0] @ rotation
    return out


def _refine_pose_graph(fixed: int, start: list[np.ndarray], edges: list[PairwiseResult],
                       iterations: int = 10, robust_chi2: float = 50.0) -> list[np.ndarray]:
    """Poses minimising the pairs' quadratic costs together (Gauss-Newton on SE(3)).

    An edge ``s -> t`` measured ``T`` with information ``Lambda / sigma^2`` (about the target's
    origin, `_summarise`) costs ``d^T Lambda d / sigma^2``, ``d`` the twist of
    ``P_t^-1 P_s T^-1``: exactly what the pair's own least squares said about the relative
    pose, in its own frame. Poses move by left twists in the mosaic frame (taken to the
    target's by the adjoint); the fixed mesh stays. An edge whose cost stays far above its
    degrees of freedom is down-weighted (Cauchy, scale `robust_chi2`): a pair that found
    another minimum does not drag the rest; it is flagged by the residual check after.
    """
    poses = [np.asarray(p, np.float64).copy() for p in start]
    nodes = sorted({i for e in edges for i in (e.source, e.target)} - {fixed})
    if not nodes:
        return poses
    slot = {node: k for k, node in enumerate(nodes)}
    for _ in range(iterations):
        normal = np.zeros((6 * len(nodes), 6 * len(nodes)))
        rhs = np.zeros(6 * len(nodes))
        for e in edges:
            info = e.information / max(e.rms_m, e.noise_m, 1e-12) ** 2
            inverse_t = np.linalg.inv(poses[e.target])
            misfit = inverse_t @ poses[e.source] @ np.linalg.inv(e.transform)
            d = np.r_[_rotvec(misfit[:3, :3]), misfit[:3, 3]]
            chi2 = float(d @ info @ d)
            info = info / (1.0 + chi2 / robust_chi2)
            ad = _adjoint(inverse_t)
            for node, sign in ((e.source, 1.0), (e.target, -1.0)):
                if node not in slot:
                    continue
                a = 6 * slot[node]
                rhs[a:a + 6] -= sign * ad.T @ info @ d
                for other, sign_o in ((e.source, 1.0), (e.target, -1.0)):
                    if other in slot:
                        b = 6 * slot[other]
                        normal[a:a + 6, b:b + 6] += sign * sign_o * ad.T @ info @ ad
        try:
            step = np.linalg.solve(normal + 1e-12 * np.trace(normal) * np.eye(len(normal)), rhs)
        except np.linalg.LinAlgError:
            break
        for node in nodes:
            xi = step[6 * slot[node]:6 * slot[node] + 6]
            update = np.eye(4)
            update[:3, :3] = rotation_from_rotvec(xi[:3])
            update[:3, 3] = xi[3:]
            poses[node] = update @ poses[node]
        if np.abs(step[3::6]).max(initial=0) < 1e-9 and np.abs(step[::6]).max(initial=0) < 1e-8:
            break
    return poses


def _graph_uncertainty(fixed: int, nodes: list[int], edges: list[PairwiseResult],
                       points: list[np.ndarray]) -> list[float]:
    """Predicted RMS vertex error (m, 1 sigma) of each node's mesh relative to the fixed one.

    The pose graph linearised about the result: an edge's information ``Lambda / sigma^2``
    constrains the difference of its two meshes' twists (the poses are near identity, so both
    twists are in one frame), the fixed mesh's twist is zero, and the joint covariance is the
    inverse of the summed information.
    """
    if not nodes:
        return []
    slot = {node: k for k, node in enumerate(nodes)}
    info = np.zeros((6 * len(nodes), 6 * len(nodes)))
    for e in edges:
        weighted = e.information / max(e.rms_m, e.noise_m, 1e-12) ** 2
        for a, sign_a in ((e.source, 1.0), (e.target, -1.0)):
            for b, sign_b in ((e.source, 1.0), (e.target, -1.0)):
                if a in slot and b in slot:
                    ia, ib = 6 * slot[a], 6 * slot[b]
                    info[ia:ia + 6, ib:ib + 6] += sign_a * sign_b * weighted
    try:
        covariance = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return [float("inf")] * len(nodes)
    out = []
    for node, pts in zip(nodes, points, strict=True):
        k = 6 * slot[node]
        rel = pts[:: max(1, len(pts) // 2000)]
        jp = np.concatenate([-_skew_rows(rel), np.broadcast_to(np.eye(3), (len(rel), 3, 3))],
                            axis=2)
        sq = np.einsum("nij,jk,nik->n", jp, covariance[k:k + 6, k:k + 6], jp)
        out.append(float(np.sqrt(max(np.mean(sq), 0.0))))
    return out


def _candidate_pairs(clouds, poses, reach_m, min_overlap):
    """Pairs of meshes of which at least `min_overlap` of one's vertices lie within `reach_m`
    of the other at the start poses."""
    pairs = []
    for i in range(len(clouds)):
        for j in range(i + 1, len(clouds)):
            relative = np.linalg.inv(poses[i]) @ poses[j]  # j coordinates -> i coordinates
            step = max(1, len(clouds[j].points) // 3000)
            probe = clouds[j].points[::step]
            distance, _ = clouds[i].tree.query(apply_transform(relative, probe),
                                               distance_upper_bound=reach_m)
            if np.isfinite(distance).mean() >= min_overlap:
                pairs.append((j, i, relative))
    return pairs


def register_meshes(
    meshes: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    colors: Sequence[np.ndarray | None] | None = None,
    textures: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    initial: Sequence[np.ndarray] | None = None,
    fixed: int = 0,
    manual: dict[int, ManualTransform] | None = None,
    reach_m: float = 5e-3,
    min_overlap: float = 0.03,
    max_uncertainty_m: float = DEFAULT_MAX_UNCERTAINTY_M,
    progress: Callable[[int, int], None] | None = None,
) -> MosaicResult:
    """Register N meshes into the frame of mesh `fixed`.

    Parameters
    ----------
    meshes : sequence of (vertices (N, 3) float, faces (M, 3) int)
        Each in its own coordinates (an MI stereo mesh: the site frame through the arm's
        reported camera pose), m.
    colors : sequence of (N,) float arrays or None, optional
        Each mesh's per-vertex albedo (None for an untextured one): pairs that both have
        colours are refined photometrically too, which fixes the pose along a smooth overlap
        that the geometry leaves free.
    textures : sequence of (image, uv) or None, optional
        Each mesh's texture image ``(H, W)``, ``(H, W, 3)`` or ``(H, W, 4)`` and its vertices'
        texture coordinates ``(N, 2)`` (glTF's convention, as trimesh reads them), None for a mesh
        without one (`prepare_texture`). A pair of textured meshes takes its photometric term from
        the images (the target's sampled at each source vertex's closest point, through the face's
        texture coordinates), which carry the albedo finer than the vertex grid; a mesh with a
        texture and no `colors` gets its vertex colours from it.
    initial : sequence of (4, 4) float arrays, optional
        Start poses (mesh -> mosaic); identity (the arm poses already in the vertices) by
        default.
    fixed : int
        The mesh whose pose is kept: the mosaic frame.
    manual : dict of int -> ManualTransform, optional
        Hand-given poses: ``seed`` ones replace the start, ``override`` ones are final and the
        mesh takes no part in the registration.
    reach_m : float
        Start error budget: how far apart overlapping surfaces may be at the start.
    min_overlap : float
        Fraction of a mesh's vertices near another's for the pair to be registered.
    max_uncertainty_m : float
        Predicted vertex error beyond which a pose is flagged.
    progress : callable, optional
        ``progress(done, total)`` after each pair.

    Returns
    -------
    MosaicResult

    Examples
    --------
    >>> from mitk_ops.simulate_mosaic import simulate_mesh_mosaic
    >>> sim = simulate_mesh_mosaic(seed=3, vertices_per_mesh=5000)
    >>> result = register_meshes(sim.meshes)
    >>> len(result.poses), result.poses[0].source
    (4, 'fixed')
    """
    n = len(meshes)
    if not 0 <= fixed < n:
        raise BadInputError(f"--fixed {fixed} is not among the {n} meshes")
    manual = dict(manual or {})
    if manual.get(fixed) is not None and manual[fixed].mode == "override":
        manual[fixed] = ManualTransform(manual[fixed].transform, "seed")  # it is fixed anyway
    poses = [np.eye(4) if initial is None else np.asarray(initial[i], np.float64)
             for i in range(n)]
    for i, entry in manual.items():
        poses[i] = entry.transform.copy()
    overridden = {i for i, entry in manual.items() if entry.mode == "override"}
    colors = list(colors) if colors is not None else [None] * n
    if len(colors) != n:
        raise BadInputError(f"{len(colors)} colour arrays for {n} meshes")
    textures = list(textures) if textures is not None else [None] * n
    if len(textures) != n:
        raise BadInputError(f"{len(textures)} textures for {n} meshes")
    clouds = [prepare_mesh(v, f, colors=colors[i], texture=textures[i], seed=i)
              for i, (v, f) in enumerate(meshes)]
    active = [i for i in range(n) if i not in overridden]
    candidates = [(s, t, rel) for s, t, rel in _candidate_pairs(clouds, poses, reach_m,
                                                                  min_overlap)
                  if s in active and t in active]
    edges: list[PairwiseResult] = []
    for k, (s, t, relative) in enumerate(candidates):
        result = register_pair(clouds[s], clouds[t], relative, reach_m=reach_m,
                               indices=(s, t), seed=k)
        edges.append(result)
        if progress is not None:
            progress(k + 1, len(candidates))
    # a pair flagged only for its texture holds its geometric fit and information: an honest
    # measurement the graph may use (its meshes' poses are flagged below)
    good = [e for e in edges if e.usable]
    parent, _ = _spanning_tree(n, fixed, good)
    chained = _chain_poses(n, fixed, parent, poses)
    start = [chained.get(i, poses[i]) for i in range(n)]
    tree_ids = {id(e) for e in parent.values()}
    noise = max((e.noise_m for e in good), default=1e-5)
    if len(good) > len(parent):  # loops: the multiway optimisation
        optimised = _pose_graph(n, fixed, start, good, tree_ids, 4.0 * noise)
        # Open3D's line processes set the loop edges aside when they disagree; its result
        # then only starts the exact weighting of every edge's information
        optimised = _refine_pose_graph(fixed, optimised, good)
    else:
        optimised = start
    residuals = {}
    for e in good:
        relative = np.linalg.inv(optimised[e.target]) @ optimised[e.source]
        residuals[(e.source, e.target)] = _vertex_distance(
            relative, e.transform, clouds[e.source].points[::50])
    connected = [i for i in range(n) if i in chained and i != fixed]
    vertex_uncertainty = dict(zip(connected, _graph_uncertainty(
        fixed, connected, good, [clouds[i].points for i in connected]), strict=True))
    result_poses = []
    for i in range(n):
        if i == fixed:
            result_poses.append(MeshPose(optimised[i], 1.0, 0.0, [], "fixed"))
            continue
        if i in overridden:
            result_poses.append(MeshPose(poses[i], 1.0, float("nan"), [], "manual override"))
            continue
        flags = []
        mine = [e for e in edges if i in (e.source, e.target)]
        if i not in chained:
            bad = "; ".join(f"{e.source}-{e.target}: {', '.join(e.flags)}" for e in mine)
            flags.append("not registered to the fixed mesh" + (f" ({bad})" if bad else
                                                               " (no overlap)"))
            result_poses.append(MeshPose(poses[i], 0.0, float("inf"), flags,
                                         "arm (unregistered)"))
            continue
        uncertainty = float(vertex_uncertainty[i])
        # either mesh's texture may be the one that does not fit: both poses are flagged, and
        # the other pairs of the one at fault are as suspect as this one (a pair flagged for
        # more is out of the graph, and its flags are the pair's own)
        flags += [f"pair {e.source}-{e.target}: {e.texture_conflict}" for e in mine
                  if e.texture_conflict and e.usable]
        for e in mine:
            r = residuals.get((e.source, e.target))
            if r is not None and r > max(3.0 * e.uncertainty_m, 0.5 * max_uncertainty_m):
                flags.append(f"pair {e.source}-{e.target} disagrees with the mosaic by "
                             f"{r * 1e6:.1f} um")
        if uncertainty > max_uncertainty_m:
            flags.append(f"predicted error {uncertainty * 1e6:.2f} um")
        confidence = float(1.0 / (1.0 + (uncertainty / max_uncertainty_m) ** 2))
        if flags:
            confidence = min(confidence, 0.49)
        result_poses.append(MeshPose(optimised[i], confidence, uncertainty, flags))
    return MosaicResult(fixed=fixed, poses=result_poses, pairs=edges, edge_residuals_m=residuals)


def register_to_terrain(
    mesh: tuple[np.ndarray, np.ndarray],
    terrain: tuple[np.ndarray, np.ndarray],
    start: np.ndarray | None = None,
    *,
    reach_m: float = 5e-3,
    max_uncertainty_m: float = 20e-6,
) -> PairwiseResult:
    """Similarity (rotation, translation, scale) of an MI mesh onto a Pancam/Navcam terrain mesh.

    Parameters
    ----------
    mesh, terrain : (vertices (N, 3) float, faces (M, 3) int)
        m; the terrain is the target.
    start : (4, 4) float array, optional
        MI mesh coordinates -> terrain coordinates to start from; identity by default.
    reach_m, max_uncertainty_m : float
        As in `register_pair` (terrain meshes are coarser and noisier: a looser default).

    Returns
    -------
    PairwiseResult
        ``scale`` is the recovered scale; ``transform`` includes it.
    """
    source, target = prepare_mesh(*mesh), prepare_mesh(*terrain, border_band=2.0)
    return register_pair(source, target, start, similarity=True, reach_m=reach_m,
                         max_uncertainty_m=max_uncertainty_m)


def mosaic_glb(meshes: Sequence, transforms: Sequence[np.ndarray], names: Sequence[str]) -> bytes:
    """One GLB of every mesh placed in the mosaic frame, one node per mesh (textures kept).

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
        As read (`mitk_ops.mesh.read_mesh_file`), each in its own coordinates, m.
    transforms : sequence of (4, 4) float arrays
        Mesh -> mosaic frame (`MeshPose.transform`).
    names : sequence of str
        Node names, unique.

    Returns
    -------
    bytes
        The binary glTF.
    """
    import trimesh

    scene = trimesh.Scene()
    for mesh, transform, name in zip(meshes, transforms, names, strict=True):
        placed = mesh.copy()
        placed.apply_transform(np.asarray(transform, np.float64))
        scene.add_geometry(placed, node_name=name, geom_name=name)
    return scene.export(file_type="glb")

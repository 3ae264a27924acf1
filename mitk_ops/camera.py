"""CAHV, CAHVOR and CAHVORE camera models (Yakimovsky & Cunningham; Gennery), vectorised.

The equations follow JPL's ``cmod_cahv.c``, ``cmod_cahvor.c`` and ``cmod_cahvore.c``
(NASA-AMMOS/VICAR). A model maps a 3-D point ``P`` in its reference frame (for MER products
usually ROVER_FRAME, metres) to pixel coordinates ``(x, y)`` = (sample, line), 0-based with
the centre of the top-left pixel at ``(0, 0)`` as in docs/design.md:

* CAHV: ``x = (P - C).H / (P - C).A``, ``y = (P - C).V / (P - C).A``.
* CAHVOR first moves ``P - C`` radially away from the optical axis ``O`` by
  ``mu = R0 + R1 tau + R2 tau^2`` (``tau`` = tan^2 of the angle off ``O``), then applies CAHV.
* CAHVORE adds a fish-eye "linearity" and an entrance pupil that slides along ``O`` with the
  angle of the incoming ray (``E`` terms), so back-projected rays have different origins.

Every function takes ``(N, 3)`` points or ``(N, 2)`` pixels (float64) and works on all at once.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.products import CameraModelRecord, ProductRecord

_NEWTON_MAX_ITER = 100
_NEWTON_TOL = 1e-13
_SMALL_ANGLE = 1e-8


@dataclass(frozen=True)
class OpenCVApproximation:
    """A pinhole + Brown-Conrady approximation of a CAHV-family model, usable with OpenCV.

    Unpacks as ``K, dist, error_px = model.to_opencv(width, height)``.

    Attributes
    ----------
    K : (3, 3) float64 ndarray
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, px (OpenCV ignores skew, so
        the fit has none; a non-orthogonal CAHV pixel grid shows up in `error_px`).
    dist : (5,) float64 ndarray
        OpenCV distortion coefficients ``(k1, k2, p1, p2, k3)``.
    error_px : float
        Largest distance, over a lattice covering the image, between the model's pixel and
        ``cv2.projectPoints`` of the same ray with `K`, `dist`, `R`, `t`.
    R : (3, 3) float64 ndarray
        Rotation from the model frame to the OpenCV camera frame (``X_cam = R X + t``).
    t : (3,) float64 ndarray
        Translation, m.
    """

    K: np.ndarray
    dist: np.ndarray
    error_px: float
    R: np.ndarray
    t: np.ndarray

    def __iter__(self):
        return iter((self.K, self.dist, self.error_px))


def _vec(value: Any, name: str) -> np.ndarray:
    out = np.asarray(value, dtype=np.float64).reshape(-1)
    if out.shape != (3,) or not np.isfinite(out).all():
        raise ValueError(f"camera-model vector {name} must be 3 finite numbers, got {value!r}")
    return out


def _as_points(points: Any) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"expected (N, 3) points, got shape {np.shape(points)}")
    return pts


def _as_pixels(pixels: Any) -> np.ndarray:
    pix = np.asarray(pixels, dtype=np.float64)
    if pix.ndim == 1:
        pix = pix[None, :]
    if pix.ndim != 2 or pix.shape[1] != 2:
        raise ValueError(f"expected (N, 2) pixels, got shape {np.shape(pixels)}")
    return pix


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


class CAHV:
    """Linear (pinhole) CAHV model.

    Parameters
    ----------
    C, A, H, V : array_like, shape (3,)
        Centre (m), unit axis, horizontal and vertical vectors (px), all in one frame.
    """

    type = "CAHV"

    def __init__(self, C: Any, A: Any, H: Any, V: Any):
        self.C = _vec(C, "C")
        self.A = _vec(A, "A")
        self.H = _vec(H, "H")
        self.V = _vec(V, "V")
        norm = np.linalg.norm(self.A)
        if not 0.99 < norm < 1.01:
            raise ValueError(f"A must be a unit vector, |A| = {norm:.4f}")
        self.A = self.A / norm
        # Sign of the image-plane orientation: rays must come out toward +A (cmod_cahv).
        self._sign = 1.0 if np.dot(np.cross(self.V, self.H), self.A) >= 0 else -1.0

    # --- internal parameters -------------------------------------------------------------
    @property
    def principal_point(self) -> tuple[float, float]:
        """``(hc, vc) = (A.H, A.V)``: the pixel that the axis ``A`` projects to, px."""
        return float(self.A @ self.H), float(self.A @ self.V)

    @property
    def focal_lengths_px(self) -> tuple[float, float]:
        """``(hs, vs) = (|A x H|, |A x V|)``: horizontal and vertical focal lengths, px."""
        return float(np.linalg.norm(np.cross(self.A, self.H))), float(
            np.linalg.norm(np.cross(self.A, self.V))
        )

    @property
    def focal_length_px(self) -> float:
        """Mean of the horizontal and vertical focal lengths, px."""
        hs, vs = self.focal_lengths_px
        return 0.5 * (hs + vs)

    @property
    def ifov_rad(self) -> float:
        """Angle subtended by one pixel at the principal point, rad."""
        return 1.0 / self.focal_length_px

    # --- geometry --------------------------------------------------------------------------
    def _distort(self, pc: np.ndarray) -> np.ndarray:
        """Map ``P - C`` to the vector that the linear CAHV part projects (identity here)."""
        return pc

    def project(self, points_xyz: Any, return_range: bool = False):
        """Project 3-D points to pixel coordinates.

        Parameters
        ----------
        points_xyz : (N, 3) array_like
            Points in the model's frame, m.
        return_range : bool
            Also return the distance of each point along ``A``, m.

        Returns
        -------
        pixels : (N, 2) float64 ndarray
            ``(x, y)``; NaN for points on or behind the camera plane.
        range : (N,) float64 ndarray, optional
        """
        pts = _as_points(points_xyz)
        pp = self._distort(pts - self.C)
        alpha = pp @ self.A
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = np.stack([(pp @ self.H) / alpha, (pp @ self.V) / alpha], axis=1)
        pixels[~(alpha > 0)] = np.nan
        return (pixels, alpha) if return_range else pixels

    def _linear_rays(self, pix: np.ndarray) -> np.ndarray:
        """Unit rays of the linear CAHV part for pixels ``(N, 2)`` (cmod_cahv_2d_to_3d)."""
        f = self.V[None, :] - pix[:, 1:2] * self.A[None, :]
        g = self.H[None, :] - pix[:, 0:1] * self.A[None, :]
        return self._sign * _unit_rows(np.cross(f, g))

    def backproject(self, pixels: Any) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixel coordinates.

        Parameters
        ----------
        pixels : (N, 2) array_like
            ``(x, y)`` pixel coordinates.

        Returns
        -------
        origins : (N, 3) float64 ndarray
            Ray origins, m (all ``C`` except for CAHVORE).
        directions : (N, 3) float64 ndarray
            Unit direction vectors, pointing into the scene.
        """
        pix = _as_pixels(pixels)
        rays = self._undistort_rays(self._linear_rays(pix))
        return np.broadcast_to(self.C, rays.shape).copy(), rays

    def _undistort_rays(self, rays: np.ndarray) -> np.ndarray:
        return rays

    def project_jacobian(self, points_xyz: Any) -> np.ndarray:
        """Partial derivatives of the pixel coordinates with respect to the 3-D point.

        Returns
        -------
        jacobian : (N, 2, 3) float64 ndarray
            ``d(x, y) / d(X, Y, Z)``, px per m.
        """
        pts = _as_points(points_xyz)
        pc = pts - self.C
        pp = self._distort(pc)
        alpha = pp @ self.A
        x = (pp @ self.H) / alpha
        y = (pp @ self.V) / alpha
        d_pix_d_pp = np.stack(
            [
                (self.H[None, :] - x[:, None] * self.A[None, :]) / alpha[:, None],
                (self.V[None, :] - y[:, None] * self.A[None, :]) / alpha[:, None],
            ],
            axis=1,
        )
        return np.einsum("nij,njk->nik", d_pix_d_pp, self._distort_jacobian(pc))

    def _distort_jacobian(self, pc: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.eye(3), (len(pc), 3, 3))

    # --- conversions -----------------------------------------------------------------------
    def opencv_extrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation and translation from the model frame to the OpenCV camera frame.

        The camera frame has z along ``A``, y along the vertical image direction (down the
        image) and x = y cross z; a point maps as ``X_cam = R @ X + t``.

        Returns
        -------
        R : (3, 3) float64 ndarray
        t : (3,) float64 ndarray, m
        """
        _hc, vc = self.principal_point
        y_axis = self.V - vc * self.A
        y_axis /= np.linalg.norm(y_axis)
        x_axis = np.cross(y_axis, self.A)
        R = np.stack([x_axis, y_axis, self.A])
        return R, -R @ self.C

    def opencv_intrinsics(self) -> np.ndarray:
        """The camera matrix of the linear part (exact for CAHV), see `opencv_extrinsics`."""
        hc, vc = self.principal_point
        hs, vs = self.focal_lengths_px
        R, _t = self.opencv_extrinsics()
        h_prime = (self.H - hc * self.A) / hs
        return np.array(
            [[hs * (h_prime @ R[0]), hs * (h_prime @ R[1]), hc], [0.0, vs, vc], [0.0, 0.0, 1.0]]
        )

    def to_opencv(self, width: int, height: int, grid: int = 33) -> OpenCVApproximation:
        """Fit OpenCV's pinhole + ``(k1, k2, p1, p2, k3)`` model to this model.

        Starting from the exact linear part, focal lengths, principal point, a roll about the
        axis and the five distortion coefficients are fitted (least squares on pixel error)
        to the rays of a ``grid x grid`` lattice of pixels covering the image; the stated
        error compares ``cv2.projectPoints`` with this model on that lattice. Rays more than
        ~84 degrees off the axis are left out (a pinhole cannot image them). For CAHVORE the
        moving entrance pupil is ignored: rays are compared as directions (distant points).

        Parameters
        ----------
        width, height : int
            Image size, px (LINE_SAMPLES, LINES).
        grid : int
            Lattice points per image side.

        Returns
        -------
        OpenCVApproximation
        """
        import cv2
        from scipy.optimize import least_squares

        K0 = self.opencv_intrinsics()
        R0, _t = self.opencv_extrinsics()
        xs, ys = np.meshgrid(np.linspace(0, width - 1, grid), np.linspace(0, height - 1, grid))
        pixels = np.stack([xs.ravel(), ys.ravel()], axis=1)
        _origins, rays = self.backproject(pixels)
        cam0 = rays @ R0.T
        ok = cam0[:, 2] > 0.1 * np.linalg.norm(cam0, axis=1)
        pixels, cam0 = pixels[ok], cam0[ok]

        def project(params: np.ndarray) -> np.ndarray:
            fx, fy, cx, cy, roll = params[:5]
            c, s = np.cos(roll), np.sin(roll)
            xc = c * cam0[:, 0] - s * cam0[:, 1]
            yc = s * cam0[:, 0] + c * cam0[:, 1]
            xd, yd = _brown_conrady(xc / cam0[:, 2], yc / cam0[:, 2], params[5:])
            return np.stack([fx * xd + cx, fy * yd + cy], axis=1)

        start = np.array([K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2], 0.0, 0, 0, 0, 0, 0])
        fit = least_squares(
            lambda p: (project(p) - pixels).ravel(), start, method="lm", x_scale="jac"
        )
        fx, fy, cx, cy, roll = fit.x[:5]
        dist = fit.x[5:].copy()
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R0
        t = -R @ self.C
        projected, _ = cv2.projectPoints(
            (cam0 @ R0 @ R.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist.reshape(1, 5)
        )
        error = float(np.max(np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1)))
        return OpenCVApproximation(K=K, dist=dist, error_px=error, R=R, t=t)

    def to_record(self, **extra: Any) -> CameraModelRecord:
        """This model as a `schemas.products.CameraModelRecord` (`extra`: frame fields)."""
        return CameraModelRecord(type=self.type, **self._vectors(), **extra)

    def _vectors(self) -> dict[str, Any]:
        return {name: getattr(self, name).tolist() for name in ("C", "A", "H", "V")}

    @classmethod
    def from_pinhole(
        cls,
        center: Any,
        rotation: Any,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        **distortion: Any,
    ) -> CAHV:
        """Build a model from a pinhole camera pose.

        Parameters
        ----------
        center : (3,) array_like
            Camera centre in the model frame, m.
        rotation : (3, 3) array_like
            Rows are the camera's x (image right), y (image down) and z (viewing direction)
            axes expressed in the model frame.
        fx, fy, cx, cy : float
            Focal lengths and principal point, px.
        **distortion
            ``O``, ``R`` (CAHVOR) and ``E``, ``T``, ``P`` (CAHVORE); ``O`` defaults to the
            axis and ``R``/``E`` to zeros.
        """
        rot = np.asarray(rotation, dtype=np.float64)
        axis = rot[2] / np.linalg.norm(rot[2])
        h = fx * rot[0] + cx * axis
        v = fy * rot[1] + cy * axis
        return cls(center, axis, h, v, **_distortion_defaults(cls, axis, distortion))

    def __repr__(self) -> str:
        hc, vc = self.principal_point
        return (
            f"{self.type}(C={self.C.round(6).tolist()}, f={self.focal_length_px:.1f} px, "
            f"pp=({hc:.1f}, {vc:.1f}))"
        )


def _brown_conrady(xn: np.ndarray, yn: np.ndarray, coeffs: np.ndarray) -> tuple:
    """OpenCV's ``(k1, k2, p1, p2, k3)`` distortion of normalised coordinates."""
    k1, k2, p1, p2, k3 = coeffs
    r2 = xn * xn + yn * yn
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    return xd, yd


def _distortion_defaults(cls: type, axis: np.ndarray, given: dict[str, Any]) -> dict[str, Any]:
    if cls is CAHV:
        if given:
            raise TypeError(f"CAHV takes no distortion terms, got {sorted(given)}")
        return {}
    out = {"O": given.pop("O", axis), "R": given.pop("R", np.zeros(3))}
    if cls is CAHVORE:
        out.update(E=given.pop("E", np.zeros(3)), T=given.pop("T", 1), P=given.pop("P", 1.0))
    if given:
        raise TypeError(f"unexpected distortion terms {sorted(given)} for {cls.type}")
    return out


class CAHVOR(CAHV):
    """CAHV plus radial distortion about the optical axis ``O`` (Gennery).

    Parameters
    ----------
    C, A, H, V : array_like, shape (3,)
    O : array_like, shape (3,)
        Unit vector of the distortion (optical) axis.
    R : array_like, shape (3,)
        Radial distortion terms ``(R0, R1, R2)``.
    """

    type = "CAHVOR"

    def __init__(self, C: Any, A: Any, H: Any, V: Any, O: Any, R: Any):
        super().__init__(C, A, H, V)
        self.O = _vec(O, "O")
        self.O = self.O / np.linalg.norm(self.O)
        self.R = _vec(R, "R")

    def _distort(self, pc: np.ndarray) -> np.ndarray:
        omega = pc @ self.O
        lam = pc - omega[:, None] * self.O
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.einsum("ij,ij->i", lam, lam) / (omega * omega)
        mu = self.R[0] + (self.R[1] + self.R[2] * tau) * tau
        return pc + mu[:, None] * lam

    def _distort_jacobian(self, pc: np.ndarray) -> np.ndarray:
        o = self.O
        omega = pc @ o
        lam = pc - omega[:, None] * o
        tau = np.einsum("ij,ij->i", lam, lam) / (omega * omega)
        mu = self.R[0] + (self.R[1] + self.R[2] * tau) * tau
        dmu_dtau = self.R[1] + 2 * self.R[2] * tau
        # d tau / d pc = 2 lam / omega^2 - 2 tau O / omega   (lam is perpendicular to O)
        dtau = 2 * lam / (omega * omega)[:, None] - 2 * (tau / omega)[:, None] * o[None, :]
        perp = np.eye(3) - np.outer(o, o)
        return (
            np.eye(3)[None]
            + mu[:, None, None] * perp[None]
            + np.einsum("ni,nj->nij", lam, dmu_dtau[:, None] * dtau)
        )

    def _undistort_rays(self, rays: np.ndarray) -> np.ndarray:
        # Solve k1 u + k3 u^3 + k5 u^5 = 1 for the factor u that shrinks the distorted
        # component off O back to the undistorted one (cmod_cahvor_2d_to_3d).
        omega = rays @ self.O
        lam = rays - omega[:, None] * self.O
        tau = np.einsum("ij,ij->i", lam, lam) / (omega * omega)
        k1 = 1.0 + self.R[0]
        k3 = self.R[1] * tau
        k5 = self.R[2] * tau * tau
        u = 1.0 - (self.R[0] + k3 + k5)
        for _ in range(_NEWTON_MAX_ITER):
            u2 = u * u
            poly = ((k5 * u2 + k3) * u2 + k1) * u - 1.0
            deriv = (5 * k5 * u2 + 3 * k3) * u2 + k1
            du = poly / deriv
            u = u - du
            if np.all(np.abs(du) < _NEWTON_TOL):
                break
        return _unit_rows(rays - (1.0 - u)[:, None] * lam)

    def _vectors(self) -> dict[str, Any]:
        return {**super()._vectors(), "O": self.O.tolist(), "R": self.R.tolist()}


class CAHVORE(CAHVOR):
    """CAHVOR plus fish-eye linearity and a moving entrance pupil (Gennery 2006).

    Parameters
    ----------
    C, A, H, V, O, R : array_like, shape (3,)
    E : array_like, shape (3,)
        Entrance-pupil terms ``(E0, E1, E2)``, m.
    T : int
        Model type: 1 perspective (linearity 1), 2 fisheye (linearity 0), 3 general (`P`).
    P : float
        Linearity parameter, used when ``T == 3``.
    """

    type = "CAHVORE"

    def __init__(self, C: Any, A: Any, H: Any, V: Any, O: Any, R: Any, E: Any, T: int, P: float):
        super().__init__(C, A, H, V, O, R)
        self.E = _vec(E, "E")
        self.T = int(T)
        self.P = float(P)
        if self.T == 1:
            self.linearity = 1.0
        elif self.T == 2:
            self.linearity = 0.0
        elif self.T == 3:
            self.linearity = self.P
        else:
            raise ValueError(f"CAHVORE model type T must be 1, 2 or 3, got {T!r}")

    def _pupil_terms(self, theta: np.ndarray) -> np.ndarray:
        t2 = theta * theta
        return self.E[0] + (self.E[1] + self.E[2] * t2) * t2

    def project(self, points_xyz: Any, return_range: bool = False):
        pts = _as_points(points_xyz)
        pc = pts - self.C
        zeta = pc @ self.O
        lam3 = pc - zeta[:, None] * self.O
        lam = np.linalg.norm(lam3, axis=1)
        e0, e1, e2 = self.E
        # Newton's method for the angle theta of the incoming ray off O, seen from the
        # entrance pupil, which itself moves along O with theta.
        theta = np.arctan2(lam, zeta)
        for _ in range(_NEWTON_MAX_ITER):
            c, s = np.cos(theta), np.sin(theta)
            t2 = theta * theta
            pupil = e0 + (e1 + e2 * t2) * t2
            d_pupil = 2 * e1 * theta + 4 * e2 * t2 * theta
            upsilon = zeta * c + lam * s - (1 - c) * pupil - (theta - s) * d_pupil
            residual = zeta * s - lam * c - (theta - s) * pupil
            with np.errstate(divide="ignore", invalid="ignore"):
                dtheta = np.where(np.abs(upsilon) > 1e-15, residual / upsilon, 0.0)
            theta = theta - dtheta
            if np.all(np.abs(dtheta) < _NEWTON_TOL):
                break
        lin = self.linearity
        with np.errstate(divide="ignore", invalid="ignore"):
            if lin < -1e-15:
                chi = np.sin(lin * theta) / lin
            elif lin > 1e-15:
                chi = np.tan(lin * theta) / lin
            else:
                chi = theta
            zetap = lam / chi
            mu = self.R[0] + (self.R[1] + self.R[2] * chi * chi) * chi * chi
            rp = zetap[:, None] * self.O + (1 + mu)[:, None] * lam3
        small = theta < _SMALL_ANGLE
        rp[small] = pc[small]
        alpha = rp @ self.A
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = np.stack([(rp @ self.H) / alpha, (rp @ self.V) / alpha], axis=1)
        invalid = ~(alpha > 0) | (theta * abs(lin) >= np.pi / 2 - 1e-15)
        pixels[invalid] = np.nan
        return (pixels, alpha) if return_range else pixels

    def backproject(self, pixels: Any) -> tuple[np.ndarray, np.ndarray]:
        pix = _as_pixels(pixels)
        u3 = self.V[None, :] - pix[:, 1:2] * self.A[None, :]
        v3 = self.H[None, :] - pix[:, 0:1] * self.A[None, :]
        rp = np.cross(u3, v3) / (self.A @ np.cross(self.V, self.H))
        zetap = rp @ self.O
        lambdap3 = rp - zetap[:, None] * self.O
        lambdap = np.linalg.norm(lambdap3, axis=1)
        chip = lambdap / zetap
        r0, r1, r2 = self.R
        # Newton's method for chi, the undistorted radial coordinate.
        chi = chip.copy()
        for _ in range(_NEWTON_MAX_ITER):
            c2 = chi * chi
            deriv = (1 + r0) + 3 * r1 * c2 + 5 * r2 * c2 * c2
            dchi = ((1 + r0) * chi + r1 * c2 * chi + r2 * c2 * c2 * chi - chip) / deriv
            chi = chi - dchi
            if np.all(np.abs(dchi) < _NEWTON_TOL):
                break
        lin = self.linearity
        if lin < -1e-15:
            theta = np.arcsin(lin * chi) / lin
        elif lin > 1e-15:
            theta = np.arctan(lin * chi) / lin
        else:
            theta = chi
        small = chip < _SMALL_ANGLE
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = (theta / np.sin(theta) - 1) * self._pupil_terms(theta)
            radial = lambdap3 / lambdap[:, None]
        shift[small] = 0.0
        origins = self.C[None, :] + shift[:, None] * self.O[None, :]
        rays = np.sin(theta)[:, None] * radial + np.cos(theta)[:, None] * self.O[None, :]
        rays[small] = self.O
        return origins, rays

    def project_jacobian(self, points_xyz: Any, step_m: float = 1e-6) -> np.ndarray:
        """Partial derivatives of the pixel coordinates, by central differences (px per m)."""
        pts = _as_points(points_xyz)
        columns = []
        for k in range(3):
            delta = np.zeros(3)
            delta[k] = step_m
            columns.append((self.project(pts + delta) - self.project(pts - delta)) / (2 * step_m))
        return np.stack(columns, axis=2)

    def _vectors(self) -> dict[str, Any]:
        return {**super()._vectors(), "E": self.E.tolist(), "T": self.T, "P": self.P}


_CLASSES: dict[str, type[CAHV]] = {"CAHV": CAHV, "CAHVOR": CAHVOR, "CAHVORE": CAHVORE}


def from_record(record: CameraModelRecord | ProductRecord) -> CAHV:
    """Build the camera model of a record.

    Parameters
    ----------
    record : CameraModelRecord or ProductRecord
        A product record must carry a camera model.

    Returns
    -------
    model : CAHV, CAHVOR or CAHVORE
    """
    if isinstance(record, ProductRecord):
        if record.camera_model is None:
            raise ValueError(f"{record.path}: the product has no camera model")
        record = record.camera_model
    cls = _CLASSES[record.type]
    kwargs: dict[str, Any] = {"C": record.C, "A": record.A, "H": record.H, "V": record.V}
    if cls is not CAHV:
        kwargs.update(O=record.O, R=record.R)
    if cls is CAHVORE:
        kwargs.update(E=record.E, T=record.T, P=record.P if record.P is not None else 1.0)
    return cls(**kwargs)


def camera_model_from_label(group: Mapping[str, Any]) -> CameraModelRecord:
    """Read a PDS3 GEOMETRIC_CAMERA_MODEL group (as parsed by pvl) into a record.

    Components are matched to letters through MODEL_COMPONENT_ID when present (else the
    standard order C, A, H, V, O, R, E, T, P).

    Raises
    ------
    ValueError
        Unknown MODEL_TYPE, missing or malformed components.
    """
    model_type = str(group.get("MODEL_TYPE", "")).upper()
    if model_type not in _CLASSES:
        raise ValueError(f"unsupported camera MODEL_TYPE {group.get('MODEL_TYPE')!r}")
    ids = group.get("MODEL_COMPONENT_ID")
    letters = [str(x).upper() for x in ids] if isinstance(ids, list | tuple) else list("CAHVORETP")
    components: dict[str, Any] = {}
    for index, letter in enumerate(letters, start=1):
        value = group.get(f"MODEL_COMPONENT_{index}")
        if value is not None:
            components[letter] = value
    vectors = {}
    for letter in ("C", "A", "H", "V", "O", "R", "E"):
        if letter in components:
            value = components[letter]
            if not isinstance(value, list | tuple):
                raise ValueError(f"MODEL_COMPONENT for {letter} is not a vector: {value!r}")
            vectors[letter] = [float(getattr(x, "value", x)) for x in value]
    extra: dict[str, Any] = {}
    if "T" in components:
        extra["T"] = int(float(components["T"]))
    if "P" in components:
        extra["P"] = float(components["P"])
    index = group.get("REFERENCE_COORD_SYSTEM_INDEX")
    if index is not None:
        extra["reference_index"] = [int(x) for x in (index if isinstance(index, list) else [index])]
    if group.get("REFERENCE_COORD_SYSTEM_NAME") is not None:
        extra["reference_frame"] = str(group["REFERENCE_COORD_SYSTEM_NAME"])
    if group.get("CALIBRATION_SOURCE_ID") is not None:
        extra["calibration_source_id"] = str(group["CALIBRATION_SOURCE_ID"])
    return CameraModelRecord(type=model_type, **vectors, **extra)

"""Rigid and similarity transforms: SE3, Sim3 (with Umeyama alignment) and the
2D similarity T = (s, R(theta), t) of the cross-view registration (seed 3.3).

Convention: a transform maps points, y = s * R @ x + t. A camera pose is stored
as `cam_from_world` (COLMAP's convention); its centre is `inverse().t`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _as_points(x: np.ndarray, dim: int) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.shape[-1] != dim:
        raise ValueError(f"points must have shape (..., {dim}), got {x.shape}")
    return x


def rotation_from_axis_angle(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (same as cv2.Rodrigues, without the OpenCV dependency here)."""
    rvec = np.asarray(rvec, np.float64).reshape(3)
    theta = np.linalg.norm(rvec)
    if theta < 1e-12:
        return np.eye(3)
    k = rvec / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def axis_angle_from_rotation(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    if theta < 1e-12:
        return np.zeros(3)
    if np.pi - theta < 1e-6:
        # Near pi the antisymmetric part vanishes: take the axis from R + I.
        M = (R + np.eye(3)) / 2
        axis = M[np.argmax(np.diag(M))]
        axis = axis / np.linalg.norm(axis)
        return axis * theta
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(theta))
    return w * theta


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """(w, x, y, z) -> 3x3 rotation; the quaternion need not be normalised."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class Sim3:
    """y = s * R @ x + t. `SE3` is the s = 1 case."""

    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "R", np.asarray(self.R, np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, np.float64).reshape(3))
        object.__setattr__(self, "s", float(self.s))

    @classmethod
    def identity(cls):
        return cls(np.eye(3), np.zeros(3), 1.0)

    def apply(self, x: np.ndarray) -> np.ndarray:
        x = _as_points(x, 3)
        return self.s * x @ self.R.T + self.t

    __call__ = apply

    def rotate(self, v: np.ndarray) -> np.ndarray:
        """Directions (normals, view vectors): rotation only."""
        return _as_points(v, 3) @ self.R.T

    def inverse(self):
        Ri = self.R.T
        return type(self)._make(Ri, -(Ri @ self.t) / self.s, 1.0 / self.s)

    def compose(self, other: "Sim3"):
        """(self ∘ other)(x) = self(other(x))."""
        return type(self)._make(self.R @ other.R, self.s * self.R @ other.t + self.t, self.s * other.s)

    __matmul__ = compose

    @classmethod
    def _make(cls, R, t, s):
        return cls(R, t, s)

    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    @classmethod
    def from_matrix(cls, M: np.ndarray) -> "Sim3":
        M = np.asarray(M, np.float64)
        A = M[:3, :3]
        s = float(np.cbrt(np.linalg.det(A)))
        return cls(A / s, M[:3, 3], s)

    def to_dict(self) -> dict:
        return {"s": self.s, "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Sim3":
        return cls(np.array(d["R"]), np.array(d["t"]), float(d.get("s", 1.0)))


@dataclass(frozen=True)
class SE3(Sim3):
    """Rigid transform (s fixed to 1)."""

    def __post_init__(self):
        super().__post_init__()
        if abs(self.s - 1.0) > 1e-12:
            raise ValueError("SE3 has unit scale; use Sim3")

    @classmethod
    def _make(cls, R, t, s):
        if abs(s - 1.0) > 1e-9:
            return Sim3(R, t, s)
        return cls(R, t, 1.0)

    @classmethod
    def from_Rt(cls, R, t) -> "SE3":
        return cls(R, t, 1.0)

    @property
    def center(self) -> np.ndarray:
        """For a cam_from_world pose: the camera centre in the world."""
        return -self.R.T @ self.t


def pose_under(cam_from_world: SE3, S: Sim3) -> SE3:
    """The camera pose after the world is mapped by S: same view, centre moved by S
    (the scale goes into the position, never into the rotation)."""
    C = S.apply(cam_from_world.center[None])[0]
    R = cam_from_world.R @ S.R.T
    return SE3(R, -R @ C)


def _umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """dst ≈ s R src + t in any dimension (Umeyama 1991): (R, t, s)."""
    if src.shape != dst.shape or len(src) < src.shape[1]:
        raise ValueError("umeyama needs two (n >= d, d) arrays of equal shape")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(src.shape[1])
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / ((xs ** 2).sum() / len(src))) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares transform with dst ≈ s R src + t."""
    R, t, s = _umeyama(_as_points(src, 3), _as_points(dst, 3), with_scale)
    return Sim3(R, t, s) if with_scale else SE3(R, t)


def rot2(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Sim2:
    """The registration hypothesis T = (s, R(theta), t): y = s R(theta) x + t in the plane."""

    s: float
    theta: float
    t: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "s", float(self.s))
        object.__setattr__(self, "theta", float(self.theta))
        object.__setattr__(self, "t", np.asarray(self.t, np.float64).reshape(2))

    @property
    def R(self) -> np.ndarray:
        return rot2(self.theta)

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.s * _as_points(x, 2) @ self.R.T + self.t

    __call__ = apply

    def inverse(self) -> "Sim2":
        Ri = self.R.T
        return Sim2(1 / self.s, -self.theta, -(Ri @ self.t) / self.s)

    def compose(self, other: "Sim2") -> "Sim2":
        return Sim2(self.s * other.s, self.theta + other.theta, self.s * self.R @ other.t + self.t)

    __matmul__ = compose

    def angle_to(self, other: "Sim2") -> float:
        """|theta_i - theta_j| wrapped to [0, pi] (the norm in seed Eq. 3)."""
        d = (self.theta - other.theta + np.pi) % (2 * np.pi) - np.pi
        return float(abs(d))

    def to_sim3(self, dz: float = 0.0) -> Sim3:
        """Lift to 3D as a rotation about the vertical axis (heights scale by s too)."""
        R = np.eye(3)
        R[:2, :2] = self.R
        return Sim3(R, np.array([self.t[0], self.t[1], dz]), self.s)

    def to_dict(self) -> dict:
        return {"s": self.s, "theta_rad": self.theta, "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Sim2":
        return cls(d["s"], d["theta_rad"], d["t"])


def umeyama_2d(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim2:
    R, t, s = _umeyama(_as_points(src, 2), _as_points(dst, 2), with_scale)
    return Sim2(s, float(np.arctan2(R[1, 0], R[0, 0])), t)

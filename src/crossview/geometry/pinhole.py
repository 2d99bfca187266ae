"""Pinhole camera with OpenCV's radial-tangential distortion (k1, k2, p1, p2).

Pixels follow the crossview convention of `crossview.geometry`: (col, row) with
the centre of the top-left pixel at (0, 0), as OpenCV. COLMAP puts that centre
at (0.5, 0.5); `to_pycolmap` / `from_pycolmap` are the one place the half-pixel
shift happens, so nothing else in the package ever adds or subtracts 0.5.

Distortion acts on normalized coordinates x = X/Z, y = Y/Z (r^2 = x^2 + y^2):

    x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y

which is both OpenCV's 4-coefficient model and COLMAP's OPENCV model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.transforms import SE3

CONVENTION = "opencv-pixel-centre"
_COLMAP_SHIFT = 0.5  # COLMAP pixel coords = crossview pixel coords + 0.5


def _points(x: np.ndarray, dim: int) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.shape[-1] != dim:
        raise ValueError(f"points must have shape (n, {dim}), got {x.shape}")
    return x.reshape(-1, dim)


def to_colmap_pixels(px: np.ndarray) -> np.ndarray:
    """crossview pixels (n, 2) -> COLMAP pixels (keypoints, principal point)."""
    return _points(px, 2) + _COLMAP_SHIFT


def from_colmap_pixels(px: np.ndarray) -> np.ndarray:
    return _points(px, 2) - _COLMAP_SHIFT


def in_bounds(px: np.ndarray, width: int, height: int, margin: float = 0.0) -> np.ndarray:
    """True where a pixel coordinate falls on a pixel of a width x height image.

    With pixel centres at integers, pixel i covers [i - 0.5, i + 0.5), so the
    image is [-0.5, width - 0.5) x [-0.5, height - 0.5); `margin` (pixels)
    shrinks it on every side. NaN / inf are outside.
    """
    px = _points(px, 2)
    x, y = px[:, 0], px[:, 1]
    with np.errstate(invalid="ignore"):
        return ((x >= -0.5 + margin) & (x < width - 0.5 - margin)
                & (y >= -0.5 + margin) & (y < height - 0.5 - margin))


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v}")
            object.__setattr__(self, name, int(v))
        for name in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    # -- matrices ---------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """OpenCV's distCoeffs (k1, k2, p1, p2)."""
        return np.array([self.k1, self.k2, self.p1, self.p2])

    @property
    def has_distortion(self) -> bool:
        return any((self.k1, self.k2, self.p1, self.p2))

    # -- normalized <-> distorted normalized --------------------------------------
    def distort(self, xn: np.ndarray) -> np.ndarray:
        xn = _points(xn, 2)
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + self.k2 * r2)
        xy2 = 2.0 * x * y
        xd = x * radial + self.p1 * xy2 + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + self.p2 * xy2
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, xd: np.ndarray, *, tol: float = 1e-12, max_iter: int = 30) -> np.ndarray:
        """Inverse of `distort`: Newton on the analytic 2x2 Jacobian, all points at once.

        Newton rather than OpenCV's plain fixed-point iteration: the fixed point
        converges linearly and stalls near the image corners of wide-angle lenses,
        Newton reaches 1e-12 in a handful of steps wherever the model is invertible.
        """
        xd = _points(xd, 2)
        if not self.has_distortion:
            return xd.copy()
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        x, y = xd[:, 0].copy(), xd[:, 1].copy()
        for _ in range(max_iter):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + k2 * r2)
            ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd[:, 0]
            ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - xd[:, 1]
            if max(np.max(np.abs(ex), initial=0.0), np.max(np.abs(ey), initial=0.0)) < tol:
                break
            drad = 2.0 * (k1 + 2.0 * k2 * r2)  # d radial / d(x or y) is drad * x (or * y)
            j11 = radial + drad * x * x + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = drad * x * y + 2.0 * p1 * x + 2.0 * p2 * y
            j21 = drad * x * y + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + drad * y * y + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j21
            x = x - (j22 * ex - j12 * ey) / det
            y = y - (-j21 * ex + j11 * ey) / det
        return np.stack([x, y], axis=1)

    # -- pixels ---------------------------------------------------------------------
    def _to_pixels(self, xn: np.ndarray) -> np.ndarray:
        return np.stack([self.fx * xn[:, 0] + self.cx, self.fy * xn[:, 1] + self.cy], axis=1)

    def _from_pixels(self, px: np.ndarray) -> np.ndarray:
        px = _points(px, 2)
        return np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], axis=1)

    def project_cam(self, Xc: np.ndarray) -> np.ndarray:
        """Camera-frame points (n, 3) -> pixels (n, 2).

        Points at or behind the camera still get a (meaningless or non-finite)
        pixel; callers filter on depth, which `PinholeCamera.project` returns.
        """
        Xc = _points(Xc, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xc[:, :2] / Xc[:, 2:3]
        return self._to_pixels(self.distort(xn))

    def unproject(self, px: np.ndarray, depth: np.ndarray | float | None = None) -> np.ndarray:
        """Pixels -> camera-frame rays (x, y, 1), or points at z = depth when given."""
        xn = self.undistort_normalized(self._from_pixels(px))
        rays = np.column_stack([xn, np.ones(len(xn))])
        if depth is None:
            return rays
        return rays * np.asarray(depth, np.float64).reshape(-1, 1)

    def undistort_points(self, px: np.ndarray) -> np.ndarray:
        """Distorted pixels -> the pixels an ideal pinhole with the same K would see."""
        return self._to_pixels(self.undistort_normalized(self._from_pixels(px)))

    def in_image(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        return in_bounds(px, self.width, self.height, margin)

    # -- resizing ----------------------------------------------------------------------
    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by `factor` (as cv2.resize to the rounded size).

        Resizing scales about the image *corner*, which sits at -0.5 in our
        convention: c' = (c + 0.5) * s - 0.5. The rounded size makes the true
        per-axis scale W'/W, H'/H, which is what cv2.resize uses, so we use it too.
        Distortion acts on normalized coordinates and is unchanged.
        """
        if not factor > 0:
            raise ValueError(f"scale factor must be positive, got {factor}")
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(w, h, self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          self.k1, self.k2, self.p1, self.p2)

    # -- pycolmap -----------------------------------------------------------------------
    def to_pycolmap(self, camera_id: int | None = None):
        import pycolmap

        kwargs = {} if camera_id is None else {"camera_id": int(camera_id)}
        return pycolmap.Camera(model="OPENCV", width=self.width, height=self.height,
                               params=[self.fx, self.fy, self.cx + _COLMAP_SHIFT, self.cy + _COLMAP_SHIFT,
                                       self.k1, self.k2, self.p1, self.p2], **kwargs)

    @classmethod
    def from_pycolmap(cls, cam) -> "Intrinsics":
        """From a pycolmap.Camera of a model this class can represent exactly."""
        name = cam.model_name
        p = [float(v) for v in cam.params]
        if name == "SIMPLE_PINHOLE":
            fx, fy, cx, cy, k = p[0], p[0], p[1], p[2], (0.0, 0.0, 0.0, 0.0)
        elif name == "PINHOLE":
            fx, fy, cx, cy, k = p[0], p[1], p[2], p[3], (0.0, 0.0, 0.0, 0.0)
        elif name == "SIMPLE_RADIAL":
            fx, fy, cx, cy, k = p[0], p[0], p[1], p[2], (p[3], 0.0, 0.0, 0.0)
        elif name == "RADIAL":
            fx, fy, cx, cy, k = p[0], p[0], p[1], p[2], (p[3], p[4], 0.0, 0.0)
        elif name == "OPENCV":
            fx, fy, cx, cy, k = p[0], p[1], p[2], p[3], tuple(p[4:8])
        else:
            raise ValueError(f"camera model {name} is not representable as OpenCV k1, k2, p1, p2")
        return cls(int(cam.width), int(cam.height), fx, fy, cx - _COLMAP_SHIFT, cy - _COLMAP_SHIFT, *k)

    # -- JSON ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "k1": self.k1, "k2": self.k2, "p1": self.p1, "p2": self.p2,
                "convention": CONVENTION}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        # A dict without the tag is trusted; one with another tag would be off by half a pixel.
        conv = d.get("convention", CONVENTION)
        if conv != CONVENTION:
            raise ValueError(f"intrinsics use pixel convention {conv!r}, expected {CONVENTION!r}")
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise ValueError(f"intrinsics lack {', '.join(missing)}")
        return cls(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"],
                   d.get("k1", 0.0), d.get("k2", 0.0), d.get("p1", 0.0), d.get("p2", 0.0))


# eq=False: the generated __eq__ would compare arrays and raise.
@dataclass(frozen=True, eq=False)
class PinholeCamera:
    intrinsics: Intrinsics
    pose: SE3  # cam_from_world

    def project(self, Xw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, 3) -> (pixels (n, 2), z-depth in the camera (n,))."""
        Xc = self.pose.apply(_points(Xw, 3))
        return self.intrinsics.project_cam(Xc), Xc[:, 2]

    @property
    def center(self) -> np.ndarray:
        return self.pose.center

    def ray_directions(self, px: np.ndarray) -> np.ndarray:
        """World-frame unit rays through the pixels (from `center`)."""
        rays = self.intrinsics.unproject(px)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays @ self.pose.R  # R^T applied to each row

    def in_image(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        return self.intrinsics.in_image(px, margin)

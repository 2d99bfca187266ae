"""Texturing views: undistorted ground frames (ideal pinhole) and the orthophoto as a
parallel-projection view, each with the rays of its pixels.

A view's `camera` is distortion-free, so straight 3D edges stay straight in its
image and a face's texture is the affine image of its projected triangle (the
base method's patches are crops of the views). The orthophoto is upsampled to
`ortho_upsample` times its grid (seed 3.4.2) and mapped to the ground frames'
colour space by a per-channel gain and offset fitted on faces both see.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.ortho import OrthoCamera
from crossview.geometry.pinhole import Intrinsics, PinholeCamera
from crossview.geometry.transforms import SE3

ORTHO = "ortho"
GROUND = "ground"


@dataclass(frozen=True, eq=False)
class View:
    name: str
    kind: str                                  # ORTHO or GROUND
    camera: PinholeCamera | OrthoCamera        # distortion-free
    width: int
    height: int

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.camera.project(X)

    def rays(self, z_start: float | None = None, step: int = 1, rows: tuple[int, int] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(origins, unit directions) through the centres of the step x step pixel blocks,
        row-major ((H // step) * (W // step), 3); `rows` = (first, end) block rows."""
        if self.kind == ORTHO:
            o = self.camera.unproject(block_centres(self.width, self.height, step, rows), z_start)
            d = np.broadcast_to(np.array([0.0, 0.0, -1.0]), o.shape)
            return o, d
        d = pixel_directions(self.camera.intrinsics, step, rows) @ self.camera.pose.R
        return np.broadcast_to(self.camera.center, d.shape), d


def block_centres(width: int, height: int, step: int = 1, rows: tuple[int, int] | None = None) -> np.ndarray:
    """Pixel coordinates (n, 2) of the centres of the step x step blocks, row-major."""
    half = (step - 1) / 2.0
    r0, r1 = rows if rows is not None else (0, height // step)
    u, v = np.meshgrid(np.arange(width // step) * step + half, np.arange(r0, r1) * step + half)
    return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)


def pixel_directions(K: Intrinsics, step: int = 1, rows: tuple[int, int] | None = None) -> np.ndarray:
    """Camera-frame unit rays through the block centres of a distortion-free camera."""
    px = block_centres(K.width, K.height, step, rows)
    d = np.stack([(px[:, 0] - K.cx) / K.fx, (px[:, 1] - K.cy) / K.fy, np.ones(len(px))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


MAX_CANVAS_GROWTH = 0.5    # the undistorted canvas extends at most this fraction of the frame per side


def ideal(K: Intrinsics) -> Intrinsics:
    """The same camera without lens distortion, on a canvas that holds the whole frame.

    With barrel distortion an undistorted image of the frame's own size keeps only its
    centre (medium city, k1 = -0.26: two thirds of the frame's pixels); the periphery
    is where the car sees the upper floors it drives past and the road beside it, which
    then no frame would texture. So the canvas grows to the undistorted frame border."""
    if not K.has_distortion:
        return Intrinsics(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
    t = np.linspace(-0.5, 1.0, 97)[:, None]
    w, h = K.width, K.height
    edge = np.vstack([np.hstack([t * w - 0.5 * (1 - t), np.full_like(t, -0.5)]),
                      np.hstack([t * w - 0.5 * (1 - t), np.full_like(t, h - 0.5)]),
                      np.hstack([np.full_like(t, -0.5), t * h - 0.5 * (1 - t)]),
                      np.hstack([np.full_like(t, w - 0.5), t * h - 0.5 * (1 - t)])])
    edge = np.clip(edge, -0.5, [w - 0.5, h - 0.5])
    ray = K.unproject(edge)
    u = K.fx * ray[:, 0] + K.cx
    v = K.fy * ray[:, 1] + K.cy
    g = MAX_CANVAS_GROWTH
    u0 = int(np.floor(max(min(0.0, np.nanmin(u)), -g * w)))
    v0 = int(np.floor(max(min(0.0, np.nanmin(v)), -g * h)))
    u1 = int(np.ceil(min(max(w - 1.0, np.nanmax(u)), (1 + g) * w)))
    v1 = int(np.ceil(min(max(h - 1.0, np.nanmax(v)), (1 + g) * h)))
    return Intrinsics(u1 - u0 + 1, v1 - v0 + 1, K.fx, K.fy, K.cx - u0, K.cy - v0)


@dataclass(frozen=True, eq=False)
class Undistorter:
    """cv2.remap maps from the ideal pinhole's pixels to the distorted frame."""

    intrinsics: Intrinsics                     # the recorded frame's camera (with distortion)
    map_x: np.ndarray
    map_y: np.ndarray
    valid: np.ndarray                          # ideal pixels whose source lies on the frame

    @classmethod
    def for_camera(cls, K: Intrinsics) -> "Undistorter":
        Ki = ideal(K)
        u, v = np.meshgrid(np.arange(Ki.width, dtype=np.float64), np.arange(Ki.height, dtype=np.float64))
        xn = np.stack([(u.ravel() - Ki.cx) / Ki.fx, (v.ravel() - Ki.cy) / Ki.fy, np.ones(u.size)], axis=1)
        px = K.project_cam(xn)
        valid = K.in_image(px, margin=0.5).reshape(Ki.height, Ki.width)
        return cls(K, px[:, 0].reshape(Ki.height, Ki.width).astype(np.float32),
                   px[:, 1].reshape(Ki.height, Ki.width).astype(np.float32), valid)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        import cv2

        if not self.intrinsics.has_distortion:
            return image
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def ground_view(name: str, K: Intrinsics, pose: SE3) -> View:
    Ki = ideal(K)
    return View(name, GROUND, PinholeCamera(Ki, pose), Ki.width, Ki.height)


def ortho_view(camera: OrthoCamera) -> View:
    return View(ORTHO, ORTHO, camera, camera.width, camera.height)


def gradient_magnitude(rgb: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude of the grey image (float32, grey levels per pixel)."""
    import cv2

    grey = cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.sqrt(gx * gx + gy * gy)


def ortho_rgb(bands: np.ndarray, nodata) -> tuple[np.ndarray, np.ndarray]:
    """(RGB float32 (H, W, 3), valid mask) of an orthophoto's first three bands."""
    rgb = np.moveaxis(np.asarray(bands[:3], np.float32), 0, -1)
    valid = np.isfinite(rgb).all(axis=2)
    if nodata is not None and np.isfinite(nodata):
        valid &= ~(rgb == nodata).all(axis=2)
    return np.where(valid[..., None], rgb, 0.0).astype(np.float32), valid


def fit_colour_map(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel gain and offset with dst ~ gain * src + offset (robust: two reweighted passes).

    src, dst: (n, 3) mean colours of the same faces in the orthophoto and the ground views.
    """
    gain, off = np.ones(3), np.zeros(3)
    w0 = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    for c in range(3):
        x, y, w = src[:, c].astype(np.float64), dst[:, c].astype(np.float64), w0.copy()
        for _ in range(3):
            A = np.stack([x, np.ones_like(x)], axis=1) * np.sqrt(w)[:, None]
            sol, *_ = np.linalg.lstsq(A, y * np.sqrt(w), rcond=None)
            r = y - (sol[0] * x + sol[1])
            s = 1.4826 * np.median(np.abs(r)) + 1e-6
            w = w0 / (1.0 + (r / (2.0 * s)) ** 2)
        gain[c], off[c] = sol
    return gain, off

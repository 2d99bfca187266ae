"""A tiny rendered corridor for the ground-stage tests: textured walls, floor and a
far wall, ray cast in numpy through a distorted camera driving forward and
turning a little."""
from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3, rotation_from_axis_angle

K_SCENE = Intrinsics(320, 200, 190.0, 190.0, 160.5, 98.5, -0.12, 0.02, 0.0, 0.0)
_PLANES = [(0, -4.0), (0, 4.0), (1, 1.6), (1, -4.0), (2, 80.0)]   # (axis, value): walls, floor, ceiling, far wall


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for scale, amp in ((4, 1.0), (16, 0.6), (64, 0.35), (256, 0.2)):
        small = rng.random((scale, scale)).astype(np.float32)
        tex += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    tex -= tex.min()
    return (tex / tex.max() * 220 + 20).astype(np.float32)


def poses(n: int, step: float = 0.25, turn_deg: float = 0.4) -> list[SE3]:
    out = []
    yaw = 0.0
    C = np.zeros(3)
    for i in range(n):
        yaw += np.radians(turn_deg) * np.sin(i / 8.0)
        R = rotation_from_axis_angle(np.array([0.0, yaw, 0.0]))   # world_from_cam rotation about y (down)
        C = C + R @ np.array([0.0, 0.0, step])
        Rcw = R.T
        out.append(SE3(Rcw, -Rcw @ C))
    return out


def render(pose: SE3, K: Intrinsics = K_SCENE, tex: np.ndarray | None = None) -> np.ndarray:
    tex = _texture(0) if tex is None else tex
    v, u = np.mgrid[0:K.height, 0:K.width]
    rays = K.unproject(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    d = rays @ pose.R                     # world directions
    C = pose.center
    best_t = np.full(len(d), np.inf)
    val = np.zeros(len(d), np.float32)
    for k, (axis, c) in enumerate(_PLANES):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c - C[axis]) / d[:, axis]
        hit = (t > 0) & (t < best_t)
        P = C + d[hit] * t[hit, None]
        a, b = [i for i in range(3) if i != axis]
        uv = np.stack([P[:, a], P[:, b]], 1) * 40.0 + 512 + 97 * k
        s = map_coordinates(tex, [uv[:, 1] % 1023, uv[:, 0] % 1023], order=1, mode="wrap")
        val[hit] = s
        best_t[hit] = t[hit]
    img = val.reshape(K.height, K.width)
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def frames(n: int, **kw) -> tuple[list[np.ndarray], list[SE3]]:
    tex = _texture(0)
    ps = poses(n, **kw)
    return [render(p, tex=tex) for p in ps], ps

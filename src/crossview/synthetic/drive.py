"""The ground video's camera path: a vehicle driving a street polyline.

Right-hand traffic on the lane beside the centre line, corners rounded, speed
lower in turns, a camera about 2 m above the road looking forward with a little
vibration. Poses are sampled at the video frame rate.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from crossview.geometry.transforms import SE3


@dataclass(frozen=True)
class Drive:
    timestamps: np.ndarray           # (n,) s
    poses: list[SE3]                 # cam_from_world per frame
    centers: np.ndarray              # (n, 3)
    length_m: float


def _chaikin(poly: np.ndarray, iterations: int = 4) -> np.ndarray:
    for _ in range(iterations):
        q = 0.75 * poly[:-1] + 0.25 * poly[1:]
        r = 0.25 * poly[:-1] + 0.75 * poly[1:]
        mid = np.empty((2 * len(q), 2))
        mid[0::2], mid[1::2] = q, r
        poly = np.vstack([poly[:1], mid, poly[-1:]])
    return poly


def _resample(poly: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    grid = np.arange(0, s[-1], step)
    return np.stack([np.interp(grid, s, poly[:, 0]), np.interp(grid, s, poly[:, 1])], axis=1), grid


def lane_path(centerline: np.ndarray, lane_offset_m: float,
              is_road: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """The polyline shifted to the right of the travel direction, corners rounded.

    With `is_road`, the offset is at most half the distance to the right kerb, so a
    narrow street keeps the vehicle on its carriageway.
    """
    c = np.asarray(centerline, np.float64)
    pts, _ = _resample(c, 1.0)
    tang = np.gradient(pts, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    right = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
    offset = np.full(len(pts), lane_offset_m)
    if is_road is not None:
        probes = np.arange(0.25, 2 * lane_offset_m + 0.25, 0.25)
        px = pts[:, None, :] + right[:, None, :] * probes[None, :, None]
        road = is_road(px[..., 0].ravel(), px[..., 1].ravel()).reshape(len(pts), len(probes))
        first_off = np.where(road.all(axis=1), len(probes), np.argmin(road, axis=1))
        kerb = probes[np.clip(first_off, 0, len(probes) - 1)]
        kerb[road.all(axis=1)] = 2 * lane_offset_m
        from scipy.ndimage import minimum_filter1d, uniform_filter1d

        offset = uniform_filter1d(np.minimum(lane_offset_m, 0.5 * minimum_filter1d(kerb, 9)), 9)
    return _chaikin(pts[::4] + right[::4] * offset[::4, None], 3)


def camera_rotation(forward: np.ndarray, pitch_down_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """cam_from_world rotation: camera z along `forward` tilted down by the pitch, x right, y down."""
    f = forward / np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    p, r = np.radians(pitch_down_deg), np.radians(roll_deg)
    Rp = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rr = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return Rr @ Rp @ R


def drive_along(centerline: np.ndarray, height_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
                rng: np.random.Generator, *, fps: float = 30.0, speed_mps: float = 9.0,
                camera_height_m: float = 2.0, lane_offset_m: float = 2.5, pitch_down_deg: float = 3.0,
                vibration_deg: float = 0.25,
                is_road: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> Drive:
    path = lane_path(centerline, lane_offset_m, is_road)
    dense, _ = _resample(path, 0.05)
    # Offsetting a polyline to the lane leaves cusps and small loops at tight inner
    # corners, where the heading would spin by 90 deg or more within a frame (no car
    # does that, and no tracker could follow it): smoothing over ~3 m of path removes them.
    from scipy.ndimage import gaussian_filter1d

    dense = gaussian_filter1d(dense, 60.0, axis=0, mode="nearest")
    dense, s = _resample(dense, 0.05)
    tang = np.gradient(dense, axis=0)
    heading = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    curvature = np.abs(np.gradient(heading) / 0.05)
    from scipy.ndimage import maximum_filter1d, uniform_filter1d

    # the tightest bend within 10 m sets the speed there (an average would let the
    # vehicle swing through a kink at full speed)
    curvature = uniform_filter1d(maximum_filter1d(curvature, 200), 200)
    # slow down to keep lateral acceleration under ~2 m/s^2 in corners
    v = np.minimum(speed_mps, np.sqrt(2.0 / np.maximum(curvature, 1e-6)))
    v = uniform_filter1d(v, 400)
    t_of_s = np.r_[0, np.cumsum(0.05 / v[:-1])]
    times = np.arange(0, t_of_s[-1], 1 / fps)
    sx = np.interp(times, t_of_s, s)
    x = np.interp(sx, s, dense[:, 0])
    y = np.interp(sx, s, dense[:, 1])
    hd = np.interp(sx, s, heading)
    z = height_fn(x, y) + camera_height_m
    # vibration: smooth noise in pitch and roll
    n = len(times)
    vib = uniform_filter1d(rng.normal(0, vibration_deg * 3, (n, 2)), 9, axis=0)
    poses, centers = [], np.stack([x, y, z], axis=1)
    for i in range(n):
        fwd = np.array([np.cos(hd[i]), np.sin(hd[i]), 0.0])
        R = camera_rotation(fwd, pitch_down_deg + vib[i, 0], vib[i, 1])
        poses.append(SE3(R, -R @ centers[i]))
    return Drive(times, poses, centers, float(s[-1]))

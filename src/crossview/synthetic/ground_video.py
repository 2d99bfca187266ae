"""The ground-level video: a forward-looking wide-angle camera with real lens
distortion, rendered by ray casting, with auto-exposure drift, vignetting and sensor
noise, then H.264-encoded (the encoder adds the compression artefacts)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.colour import srgb_encode
from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.synthetic.render import AlbedoFn, Lighting, RayCaster, shade


@dataclass(frozen=True)
class VideoSpec:
    width: int = 640
    height: int = 400
    hfov_deg: float = 95.0
    k1: float = -0.26
    k2: float = 0.075
    p1: float = 0.0006
    p2: float = -0.0004
    fps: float = 30.0

    def intrinsics(self) -> Intrinsics:
        f = (self.width / 2) / np.tan(np.radians(self.hfov_deg) / 2) * 1.12  # distortion widens the view
        return Intrinsics(self.width, self.height, f, f * 1.0008, (self.width - 1) / 2 + 3.2,
                          (self.height - 1) / 2 - 2.1, self.k1, self.k2, self.p1, self.p2)


def pixel_rays(K: Intrinsics) -> np.ndarray:
    """Camera-frame unit rays of every pixel centre, through the lens distortion."""
    cols, rows = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    rays = K.unproject(np.stack([cols.ravel(), rows.ravel()], axis=1))
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def sky_colour(dirs: np.ndarray) -> np.ndarray:
    up = np.clip(dirs[:, 2], 0, 1)[:, None]
    horizon = np.array([0.78, 0.82, 0.86])
    zenith = np.array([0.35, 0.52, 0.82])
    return (horizon * (1 - up) + zenith * up).astype(np.float32)


def render_frame(caster: RayCaster, albedo: AlbedoFn, light: Lighting, rays_cam: np.ndarray, pose: SE3,
                 K: Intrinsics) -> np.ndarray:
    """Linear radiance (H, W, 3) float32 of one frame."""
    dirs = rays_cam @ pose.R                 # each row: R^T d, the ray in the world
    origin = np.broadcast_to(pose.center, dirs.shape)
    hits = caster.cast(np.ascontiguousarray(origin), dirs)
    rad = shade(caster, hits, albedo, light, 4)[:, :3]
    miss = ~hits.hit
    rad[miss] = sky_colour(dirs[miss]) * (light.sun_irradiance * 0.9)
    return rad.reshape(K.height, K.width, 3)


class Exposure:
    """Auto exposure that lags the scene brightness, with a slow random drift."""

    def __init__(self, rng: np.random.Generator, target: float = 0.42):
        self.rng, self.target, self.gain, self.drift = rng, target, None, 0.0

    def __call__(self, median_radiance: float) -> float:
        lum = float(median_radiance) + 1e-4
        want = self.target / lum
        self.gain = want if self.gain is None else self.gain * 0.9 + want * 0.1
        self.drift = 0.97 * self.drift + self.rng.normal(0, 0.01)
        return self.gain * float(np.exp(self.drift))


def to_bgr8(rad: np.ndarray, gain: float, rng: np.random.Generator, vignette: np.ndarray) -> np.ndarray:
    x = rad * gain * vignette[..., None]
    x = x + rng.normal(0, 1, x.shape).astype(np.float32) * (0.004 + 0.012 * np.sqrt(np.clip(x, 0, None)))
    return np.clip(srgb_encode(x) * 255 + 0.5, 0, 255).astype(np.uint8)[..., ::-1].copy()


def vignetting(K: Intrinsics, strength: float = 0.25) -> np.ndarray:
    cols, rows = np.meshgrid(np.arange(K.width), np.arange(K.height))
    r2 = ((cols - K.cx) / K.width) ** 2 + ((rows - K.cy) / K.height) ** 2
    return (1 - strength * r2 / r2.max()).astype(np.float32)

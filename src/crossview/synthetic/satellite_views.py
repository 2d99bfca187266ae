"""Satellite views of the synthetic city: geometry, dates and sun, rendering, RPCs.

Each view is a far perspective camera (600 km orbit, narrow field): its projection
of local coordinates is the truth; an RPC00B fitted to it over the scene volume is
what the image carries, plus a bias of a few pixels (RPC(X) = true(X) + bias), as
real products have. Panchromatic and a 4-band R, G, B, NIR multispectral image at
4x the GSD come from the same rendering.
"""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

from crossview.geometry.geodesy import LocalFrame
from crossview.geometry.pinhole import Intrinsics, PinholeCamera
from crossview.geometry.rpc import RPCModel
from crossview.geometry.transforms import SE3
from crossview.synthetic.render import AlbedoFn, Lighting, RayCaster, shade, sun_direction

ORBIT_M = 600_000.0
MS_FACTOR = 4
PAN_WEIGHTS = np.array([0.22, 0.30, 0.20, 0.28], np.float32)   # R, G, B, NIR share of the pan band
DN_PER_UNIT = 1500.0                                           # 11-bit products: DN up to 2047


@dataclass(frozen=True)
class SatelliteView:
    name: str
    camera: PinholeCamera
    acquired: datetime
    sun_elevation_deg: float
    sun_azimuth_deg: float
    off_nadir_deg: float
    sat_azimuth_deg: float       # true azimuths, as product metadata gives them
    gsd_m: float
    bias_px: np.ndarray          # (2,) col, row added to the RPC
    gain: float                  # radiometric gain of the acquisition
    haze: float                  # additive path radiance
    grid_convergence_deg: float = 0.0   # true -> local grid azimuth offset

    @property
    def sun_grid(self) -> np.ndarray:
        return sun_direction(self.sun_elevation_deg, self.sun_azimuth_deg + self.grid_convergence_deg)

    @property
    def width(self) -> int:
        return self.camera.intrinsics.width

    @property
    def height(self) -> int:
        return self.camera.intrinsics.height

    def to_dict(self) -> dict:
        K = self.camera.intrinsics
        return {
            "name": self.name, "acquired": self.acquired.isoformat(),
            "sun_elevation_deg": self.sun_elevation_deg, "sun_azimuth_deg": self.sun_azimuth_deg,
            "off_nadir_deg": self.off_nadir_deg, "sat_azimuth_deg": self.sat_azimuth_deg, "gsd_m": self.gsd_m,
            "bias_px": self.bias_px.tolist(), "intrinsics": K.to_dict(),
            "cam_from_world": {"R": self.camera.pose.R.tolist(), "t": self.camera.pose.t.tolist()},
            "ms_factor": MS_FACTOR,
        }


def solar_position(when: datetime, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(elevation, azimuth) in degrees, NOAA's approximate formulas (good to ~0.5 degree)."""
    doy = when.timetuple().tm_yday
    hour = when.hour + when.minute / 60 + when.second / 3600
    g = 2 * np.pi / 365 * (doy - 1 + (hour - 12) / 24)
    decl = (0.006918 - 0.399912 * np.cos(g) + 0.070257 * np.sin(g) - 0.006758 * np.cos(2 * g)
            + 0.000907 * np.sin(2 * g) - 0.002697 * np.cos(3 * g) + 0.00148 * np.sin(3 * g))
    eqtime = 229.18 * (0.000075 + 0.001868 * np.cos(g) - 0.032077 * np.sin(g) - 0.014615 * np.cos(2 * g)
                       - 0.040849 * np.sin(2 * g))
    tst = hour * 60 + eqtime + 4 * lon_deg
    ha = np.radians(tst / 4 - 180)
    lat = np.radians(lat_deg)
    cos_zen = np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(ha)
    zen = np.arccos(np.clip(cos_zen, -1, 1))
    az = np.degrees(np.arctan2(np.sin(ha), np.cos(ha) * np.sin(lat) - np.tan(decl) * np.cos(lat))) + 180
    return float(90 - np.degrees(zen)), float(az % 360)


def look_at_camera(target: np.ndarray, off_nadir_deg: float, sat_azimuth_deg: float, heading_deg: float,
                   gsd_m: float, corners: np.ndarray, margin_px: int = 12) -> PinholeCamera:
    """A far camera looking at `target` from the given direction, image sized to see `corners`."""
    zen, az = np.radians(off_nadir_deg), np.radians(sat_azimuth_deg)
    u = np.array([np.sin(zen) * np.sin(az), np.sin(zen) * np.cos(az), np.cos(zen)])
    dist = ORBIT_M / max(np.cos(zen), 0.2)
    C = target + dist * u
    z = -u
    east = np.array([1.0, 0.0, 0.0])
    x = east - (east @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    h = np.radians(heading_deg)       # the scan direction is not exactly north-south
    x, y = np.cos(h) * x + np.sin(h) * y, -np.sin(h) * x + np.cos(h) * y
    R = np.stack([x, y, z])
    pose = SE3(R, -R @ C)
    f = dist / gsd_m
    Xc = corners @ R.T + pose.t
    uv = f * Xc[:, :2] / Xc[:, 2:3]
    lo = uv.min(0) - margin_px
    hi = uv.max(0) + margin_px
    # sizes in whole multispectral pixels, so the MS image covers the pan image exactly
    w, hgt = (np.ceil((hi - lo) / MS_FACTOR) * MS_FACTOR).astype(int)
    K = Intrinsics(int(w), int(hgt), f, f, -lo[0], -lo[1])
    return PinholeCamera(K, pose)


def plan_views(n_views: int, rng: np.random.Generator, bounds: tuple[float, float, float, float, float, float],
               lon_lat: tuple[float, float], gsd_range=(0.3, 0.5), convergence_deg: float = 0.0
               ) -> list[SatelliteView]:
    """Acquisitions over several years; about a third come as same-pass (in-track) pairs."""
    xmin, ymin, xmax, ymax, zmin, zmax = bounds
    target = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2, (zmin + zmax) / 2])
    corners = np.array([[x, y, z] for x in (xmin, xmax) for y in (ymin, ymax) for z in (zmin, zmax)])
    gsd = float(rng.uniform(*gsd_range))
    views: list[SatelliteView] = []
    base = datetime(2014, 3, 1, tzinfo=timezone.utc)
    i = 0
    while len(views) < n_views:
        day = base + timedelta(days=int(rng.integers(0, 9 * 365)))
        # 10:30 local mean solar time, the sun-synchronous overpass
        when = day.replace(hour=0, minute=0) + timedelta(hours=10.5 - lon_lat[0] / 15, minutes=float(rng.normal(0, 8)))
        in_track = len(views) + 1 < n_views and rng.random() < 0.4
        track_az = float(rng.uniform(0, 360))
        shots = [(track_az, 0.0), ((track_az + 180 + rng.normal(0, 15)) % 360, 60.0)] if in_track else [(track_az, 0.0)]
        for az, dt_s in shots:
            t = when + timedelta(seconds=dt_s)
            el, sun_az = solar_position(t, lon_lat[1], lon_lat[0])
            off = float(rng.uniform(2, 30)) if not in_track else float(rng.uniform(8, 28))
            cam = look_at_camera(target, off, az + convergence_deg, float(rng.normal(0, 6)),
                                 gsd * (1 + 0.05 * rng.normal()), corners)
            bias = rng.uniform(2, 5, 2) * rng.choice([-1, 1], 2)
            view_gsd = float(np.linalg.norm(cam.center - target) / cam.intrinsics.fx)
            views.append(SatelliteView(f"view_{i:02d}", cam, t, el, sun_az, off, az, view_gsd, bias,
                                       float(rng.uniform(0.85, 1.15)), float(rng.uniform(0.02, 0.06)),
                                       convergence_deg))
            i += 1
    return views[:n_views]


def render_view_rows(view: SatelliteView, caster: RayCaster, albedo: AlbedoFn, rng: np.random.Generator,
                     r0: int, r1: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows [r0, r1) of the view: (pan uint16 (r1-r0, W), ms uint16 (4, (r1-r0)/4, W/4)).

    r0 and r1 are multiples of MS_FACTOR; a margin of rows is rendered around the
    block so the MTF blur is the same as in one piece.
    """
    K = view.camera.intrinsics
    W = K.width
    Wm = W // MS_FACTOR
    m = 3
    a, b = max(0, r0 - m), min(K.height, r1 + m)
    cols, rows = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(a, b, dtype=np.float64))
    px = np.stack([cols.ravel(), rows.ravel()], axis=1)
    dirs = view.camera.ray_directions(px)
    C = view.camera.center
    # start the rays just above the scene: Embree works in float32
    t0 = (C[2] - (caster.zmax + 5.0)) / -dirs[:, 2]
    hits = caster.cast(C + dirs * t0[:, None], dirs)
    light = Lighting(view.sun_grid, 1.0, 0.22)
    rad = shade(caster, hits, albedo, light, 4).reshape(b - a, W, 4)
    rad = rad * view.gain + view.haze
    from scipy.ndimage import gaussian_filter

    rad = gaussian_filter(rad, sigma=(0.45, 0.45, 0), mode="nearest")[r0 - a:r0 - a + (r1 - r0)]
    pan = rad @ PAN_WEIGHTS / PAN_WEIGHTS.sum() * 1.6 * DN_PER_UNIT
    pan = pan + rng.normal(0, 1, pan.shape) * np.sqrt(4.0 + 0.3 * np.maximum(pan, 0))
    hm = (r1 - r0) // MS_FACTOR
    ms = rad[:, :Wm * MS_FACTOR].reshape(hm, MS_FACTOR, Wm, MS_FACTOR, 4).mean(axis=(1, 3)) * DN_PER_UNIT
    ms = ms + rng.normal(0, 1, ms.shape) * np.sqrt(2.0 + 0.2 * np.maximum(ms, 0))
    pan16 = np.clip(np.round(pan), 0, 2047).astype(np.uint16)
    ms16 = np.clip(np.round(ms), 0, 2047).astype(np.uint16).transpose(2, 0, 1)
    return pan16, ms16


def view_projection(view: SatelliteView, frame: LocalFrame, scale: float = 1.0, with_bias: bool = True):
    """(lon, lat, h) -> (col, row) of the view (optionally of its MS image when scale = 1/4)."""
    def project(lon, lat, h):
        X = frame.lonlath_to_local(lon, lat, h).reshape(-1, 3)
        px, _ = view.camera.project(X)
        if with_bias:
            px = px + view.bias_px
        px = (px + 0.5) * scale - 0.5
        return px[:, 0].reshape(np.shape(lon)), px[:, 1].reshape(np.shape(lon))
    return project


def fit_view_rpc(view: SatelliteView, frame: LocalFrame, bounds, scale: float = 1.0, with_bias: bool = True
                 ) -> tuple[RPCModel, float]:
    """The RPC the product carries (max fit error in px returned as the second value)."""
    from crossview.synthetic.rpc_fit import fit_rpc

    xmin, ymin, xmax, ymax, zmin, zmax = bounds
    pad = 0.1 * max(xmax - xmin, ymax - ymin)
    xs = np.array([xmin - pad, xmax + pad, xmin - pad, xmax + pad])
    ys = np.array([ymin - pad, ymin - pad, ymax + pad, ymax + pad])
    lon, lat, _ = frame.local_to_lonlath(np.stack([xs, ys, np.zeros(4)], axis=1))
    h0, h1 = zmin - 30 + frame.origin[2], zmax + 30 + frame.origin[2]
    fit = fit_rpc(view_projection(view, frame, scale, with_bias), (lon.min(), lon.max()), (lat.min(), lat.max()),
                  (h0, h1))
    return fit.model, fit.max_px

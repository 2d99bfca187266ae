"""WGS84 <-> UTM through pyproj, the automatic UTM zone, and the local metric frame.

Large UTM coordinates (1e5..1e7 m) lose precision in float32 meshes and in
squared-distance arithmetic, so every 3D stage works in a local frame: UTM minus a
float64 origin, recorded next to the output (mesh/offset.json).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from pyproj import CRS, Transformer

WGS84_A = 6378137.0
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)


def meters_per_degree(lat_deg: float) -> tuple[float, float]:
    """Metres per degree of longitude and of latitude on the WGS84 ellipsoid at a latitude."""
    phi = np.radians(lat_deg)
    s = np.sin(phi)
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * s * s)
    m = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s * s) ** 1.5
    return float(np.pi / 180 * n * np.cos(phi)), float(np.pi / 180 * m)


def utm_epsg(lon: float, lat: float) -> int:
    """EPSG code of the WGS84 / UTM zone containing a point (with the Norway/Svalbard exceptions)."""
    if not (-80.0 <= lat <= 84.0):
        raise ValueError(f"latitude {lat} is outside the UTM range")
    lon = ((lon + 180.0) % 360.0) - 180.0
    zone = int((lon + 180.0) // 6.0) + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat < 84.0:
        for lo, hi, z in ((0, 9, 31), (9, 21, 33), (21, 33, 35), (33, 42, 37)):
            if lo <= lon < hi:
                zone = z
    zone = min(zone, 60)
    return (32600 if lat >= 0 else 32700) + zone


@lru_cache(maxsize=32)
def _transformer(src: int, dst: int) -> Transformer:
    return Transformer.from_crs(CRS.from_epsg(src), CRS.from_epsg(dst), always_xy=True)


def lonlat_to_utm(lon, lat, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    e, n = _transformer(4326, epsg).transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
    return np.asarray(e), np.asarray(n)


def utm_to_lonlat(e, n, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    lon, lat = _transformer(epsg, 4326).transform(np.asarray(e, np.float64), np.asarray(n, np.float64))
    return np.asarray(lon), np.asarray(lat)


@dataclass(frozen=True)
class LocalFrame:
    """x = E - origin[0], y = N - origin[1], z = h - origin[2] in a UTM zone (heights: ellipsoidal)."""

    epsg: int
    origin: tuple[float, float, float]

    @classmethod
    def around(cls, lon: float, lat: float, h: float = 0.0, *, round_to: float = 100.0) -> "LocalFrame":
        epsg = utm_epsg(lon, lat)
        e, n = lonlat_to_utm(lon, lat, epsg)
        o = (float(np.round(e / round_to) * round_to), float(np.round(n / round_to) * round_to), float(np.round(h)))
        return cls(epsg, o)

    def utm_to_local(self, xyz: np.ndarray) -> np.ndarray:
        return np.asarray(xyz, np.float64) - np.asarray(self.origin)

    def local_to_utm(self, xyz: np.ndarray) -> np.ndarray:
        return np.asarray(xyz, np.float64) + np.asarray(self.origin)

    def lonlath_to_local(self, lon, lat, h) -> np.ndarray:
        e, n = lonlat_to_utm(lon, lat, self.epsg)
        return np.stack([e - self.origin[0], n - self.origin[1], np.asarray(h, np.float64) - self.origin[2]], axis=-1)

    def local_to_lonlath(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xyz = np.asarray(xyz, np.float64)
        lon, lat = utm_to_lonlat(xyz[..., 0] + self.origin[0], xyz[..., 1] + self.origin[1], self.epsg)
        return lon, lat, xyz[..., 2] + self.origin[2]

    def grid_convergence_deg(self) -> float:
        """Angle of true north clockwise from grid north at the origin: a true azimuth
        (metadata: sun, satellite) is this much larger in the grid (local x/y) frame."""
        lon, lat, _ = self.local_to_lonlath(np.zeros((1, 3)))
        e, n = lonlat_to_utm(np.array([lon[0], lon[0]]), np.array([lat[0], lat[0] + 1e-3]), self.epsg)
        return float(np.degrees(np.arctan2(e[1] - e[0], n[1] - n[0])))

    @property
    def crs_wkt(self) -> str:
        return CRS.from_epsg(self.epsg).to_wkt()

    def to_dict(self) -> dict:
        return {"epsg": self.epsg, "origin": list(self.origin)}

    @classmethod
    def from_dict(cls, d: dict) -> "LocalFrame":
        return cls(int(d["epsg"]), tuple(float(v) for v in d["origin"]))  # type: ignore[arg-type]

    def save(self, path: str | Path) -> Path:
        from crossview.io.atomic import write_json

        return write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "LocalFrame":
        return cls.from_dict(json.loads(Path(path).read_text()))

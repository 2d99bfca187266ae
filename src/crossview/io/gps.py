"""`gps.csv`: a header line, then one fix per line (time in s, WGS84 lat/lon, height in m).

Column names are matched loosely (time|t|timestamp, lat|latitude, lon|lng|longitude,
alt|altitude|height|h); the height column is optional.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossview.errors import InputError

_ALIASES = {
    "time": ("time", "t", "timestamp", "time_s"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "lng", "long", "longitude"),
    "alt": ("alt", "altitude", "height", "h", "ele", "elevation"),
}


@dataclass(frozen=True)
class GpsTrack:
    time_s: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray | None

    def __len__(self) -> int:
        return len(self.time_s)


def read_gps_csv(path: str | Path) -> GpsTrack:
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path)
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        rows = list(csv.reader(f))
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 2:
        raise InputError("needs a header line and at least one fix", path)
    header = [h.strip().lower() for h in rows[0]]
    col = {}
    for key, names in _ALIASES.items():
        for i, h in enumerate(header):
            if h in names:
                col[key] = i
                break
    for key in ("time", "lat", "lon"):
        if key not in col:
            raise InputError(f"no '{key}' column in header {rows[0]}", path)
    data = {k: [] for k in col}
    for lineno, r in enumerate(rows[1:], 2):
        try:
            for k, i in col.items():
                data[k].append(float(r[i]))
        except (ValueError, IndexError):
            raise InputError(f"line {lineno}: expected numbers in columns {sorted(col)}", path) from None
    lat, lon = np.array(data["lat"]), np.array(data["lon"])
    if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 180):
        raise InputError("latitude/longitude out of range (expected degrees)", path)
    t = np.array(data["time"])
    order = np.argsort(t, kind="stable")
    alt = np.array(data["alt"])[order] if "alt" in data else None
    return GpsTrack(t[order], lat[order], lon[order], alt)


def write_gps_csv(path: str | Path, track: GpsTrack) -> Path:
    from crossview.io.atomic import write_text

    lines = ["time_s,lat,lon" + (",alt" if track.alt is not None else "")]
    for i in range(len(track)):
        row = f"{track.time_s[i]:.3f},{track.lat[i]:.9f},{track.lon[i]:.9f}"
        if track.alt is not None:
            row += f",{track.alt[i]:.3f}"
        lines.append(row)
    return write_text(path, "\n".join(lines) + "\n")

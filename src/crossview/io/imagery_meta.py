"""Acquisition metadata of a satellite image: date, sun and view angles, sensor.

Read from GeoTIFF tags where a product keeps them: GDAL's IMAGERY domain
(ACQUISITIONDATETIME, SATELLITEID), DigitalGlobe IMD keys (IMAGE_1.meanSunEl, ...)
and plain tags (ACQUISITION_DATETIME, SUN_ELEVATION, SUN_AZIMUTH, OFF_NADIR,
SAT_AZIMUTH) as crossview's synthetic city writes them. Missing values stay None.
"""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from crossview.errors import InputError

_CANDIDATES = {
    "acquired": ("ACQUISITION_DATETIME", "ACQUISITIONDATETIME", "IMAGE_1.firstLineTime", "TIFFTAG_DATETIME"),
    "sun_elevation_deg": ("SUN_ELEVATION", "IMAGE_1.meanSunEl", "SUNELEVATION"),
    "sun_azimuth_deg": ("SUN_AZIMUTH", "IMAGE_1.meanSunAz", "SUNAZIMUTH"),
    "off_nadir_deg": ("OFF_NADIR", "IMAGE_1.meanOffNadirViewAngle"),
    "sat_azimuth_deg": ("SAT_AZIMUTH", "IMAGE_1.meanSatAz"),
    "sensor": ("SATELLITEID", "SENSOR", "IMAGE_1.satId"),
}


@dataclass(frozen=True)
class Acquisition:
    acquired: datetime | None = None
    sun_elevation_deg: float | None = None
    sun_azimuth_deg: float | None = None
    off_nadir_deg: float | None = None
    sat_azimuth_deg: float | None = None
    sensor: str | None = None

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["acquired"] = self.acquired.isoformat() if self.acquired else None
        return d


def _parse_time(s: str) -> datetime | None:
    s = s.strip().strip('"').rstrip(";")
    for fmt in ("%Y-%m-%dT%H:%M:%S.%fZ", "%Y-%m-%dT%H:%M:%SZ", "%Y-%m-%dT%H:%M:%S.%f", "%Y-%m-%dT%H:%M:%S",
                "%Y:%m:%d %H:%M:%S", "%Y-%m-%d %H:%M:%S", "%Y-%m-%d"):
        try:
            t = datetime.strptime(s, fmt)
            return t.replace(tzinfo=timezone.utc) if t.tzinfo is None else t
        except ValueError:
            continue
    try:
        t = datetime.fromisoformat(s.replace("Z", "+00:00"))
        return t if t.tzinfo else t.replace(tzinfo=timezone.utc)
    except ValueError:
        return None


def acquisition_from_tags(tags: dict[str, str]) -> Acquisition:
    def first(key):
        for k in _CANDIDATES[key]:
            if k in tags and str(tags[k]).strip():
                return str(tags[k]).strip().strip('"').rstrip(";")
        return None

    def num(key):
        v = first(key)
        try:
            return float(v) if v is not None else None
        except ValueError:
            return None

    t = first("acquired")
    return Acquisition(_parse_time(t) if t else None, num("sun_elevation_deg"), num("sun_azimuth_deg"),
                       num("off_nadir_deg"), num("sat_azimuth_deg"), first("sensor"))


def read_acquisition(path: str | Path) -> Acquisition:
    import rasterio
    from rasterio.errors import RasterioIOError

    path = Path(path)
    try:
        with rasterio.open(path) as src:
            tags: dict[str, str] = {}
            for ns in ("IMD", "IMAGERY", None):
                try:
                    tags.update(src.tags(ns=ns) if ns else src.tags())
                except Exception:  # a domain the driver does not know is simply absent
                    continue
    except RasterioIOError:
        raise InputError("not a readable raster", path) from None
    return acquisition_from_tags(tags)

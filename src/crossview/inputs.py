"""What a workspace's inputs are, checked before any stage writes a byte.

`inspect_workspace` opens every satellite image (size, bands, RPC, acquisition
metadata, footprint, GSD, view angles) as independent tasks on the executor, and
probes the ground video or frames and the GPS file. Any problem is an `InputError`
naming the file, so `crossview run` fails fast with exit code 2 and writes nothing.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossview.errors import InputError
from crossview.executor import Executor
from crossview.geometry.rpc import RPCModel
from crossview.io.gps import GpsTrack, read_gps_csv
from crossview.io.imagery_meta import Acquisition, read_acquisition
from crossview.io.rpc_files import read_rpc
from crossview.io.tiff_layout import tiff_truncation
from crossview.io.video import VideoInfo, probe_video, read_frame
from crossview.workspace import Workspace

log = logging.getLogger("crossview.inputs")


@dataclass(frozen=True)
class SatelliteImageInfo:
    path: Path
    width: int
    height: int
    bands: int
    dtype: str
    rpc: RPCModel
    acquisition: Acquisition
    gsd_m: float
    off_nadir_deg: float
    view_azimuth_deg: float
    footprint_lonlat: np.ndarray  # (4, 2) corners at the RPC height offset

    def summary(self) -> dict:
        return {
            "path": str(self.path), "size": [self.width, self.height], "bands": self.bands,
            "dtype": self.dtype, "gsd_m": round(self.gsd_m, 4),
            "off_nadir_deg": round(self.off_nadir_deg, 3), "view_azimuth_deg": round(self.view_azimuth_deg, 3),
            "acquisition": self.acquisition.to_dict(),
            "footprint_lonlat": np.round(self.footprint_lonlat, 7).tolist(),
        }


@dataclass(frozen=True)
class GroundInput:
    videos: tuple[VideoInfo, ...] = ()
    frames: tuple[Path, ...] = ()
    frame_size: tuple[int, int] | None = None
    gps: GpsTrack | None = None

    @property
    def n_frames(self) -> int:
        return sum(v.n_frames for v in self.videos) + len(self.frames)

    def summary(self) -> dict:
        return {
            "videos": [{"path": str(v.path), "size": [v.width, v.height], "fps": round(v.fps, 3),
                        "frames": v.n_frames, "codec": v.codec} for v in self.videos],
            "frames_folder": len(self.frames),
            "frame_size": list(self.frame_size) if self.frame_size else None,
            "gps_fixes": len(self.gps) if self.gps is not None else 0,
        }


@dataclass(frozen=True)
class InputSummary:
    satellite: tuple[SatelliteImageInfo, ...] = ()
    ground: GroundInput | None = None

    def summary(self) -> dict:
        return {"satellite": [s.summary() for s in self.satellite],
                "ground": self.ground.summary() if self.ground else None}


def inspect_satellite_image(path: Path) -> SatelliteImageInfo:
    """One image's geometry and metadata (runs as an executor task)."""
    import rasterio
    from rasterio.errors import RasterioIOError

    path = Path(path)
    if path.stat().st_size == 0:
        raise InputError("empty file (0 bytes)", path)
    cut = tiff_truncation(path)
    if cut is not None:
        raise InputError(f"truncated or corrupt TIFF: {cut}", path)
    try:
        with rasterio.open(path) as src:
            width, height, bands, dtype = src.width, src.height, src.count, src.dtypes[0]
            # Reading the last row catches truncated files that still have a valid header.
            src.read(1, window=((height - 1, height), (0, width)))
    except RasterioIOError as err:
        msg = str(err).splitlines()[0] if str(err) else "unreadable"
        raise InputError(f"not a readable raster ({msg[:120]})", path) from None
    rpc = read_rpc(path)
    acq = read_acquisition(path)
    cols = np.array([0, width - 1, width - 1, 0], float)
    rows = np.array([0, 0, height - 1, height - 1], float)
    lon, lat = rpc.localize(cols, rows, rpc.height_off)
    if not (np.all(np.isfinite(lon)) and np.all(np.isfinite(lat))):
        raise InputError("RPC localisation diverges over the image (RPC does not match the image?)", path)
    zen, az = rpc.view_direction((width - 1) / 2, (height - 1) / 2)
    gsd = rpc.gsd_m((width - 1) / 2, (height - 1) / 2)
    return SatelliteImageInfo(path, width, height, bands, dtype, rpc, acq, gsd,
                              acq.off_nadir_deg if acq.off_nadir_deg is not None else zen,
                              acq.sat_azimuth_deg if acq.sat_azimuth_deg is not None else az,
                              np.stack([lon, lat], axis=1))


def inspect_ground(ws: Workspace) -> GroundInput | None:
    videos = ws.ground_videos()
    frames = ws.ground_frames()
    if not videos and not frames:
        if ws.ground_inputs.is_dir() and (ws.ground_inputs / "frames").is_dir():
            raise InputError("frames folder has no .jpg/.png images", ws.ground_inputs / "frames")
        return None
    infos = tuple(probe_video(v) for v in videos)
    size = (infos[0].width, infos[0].height) if infos else None
    if frames:
        first = read_frame(frames[0])
        last = read_frame(frames[-1])
        if first.shape != last.shape:
            raise InputError(f"frame size {last.shape[1]}x{last.shape[0]} differs from the first frame's", frames[-1])
        size = size or (first.shape[1], first.shape[0])
    for v in infos[1:]:
        if (v.width, v.height) != (infos[0].width, infos[0].height):
            raise InputError(f"video size {v.width}x{v.height} differs from {infos[0].path.name}", v.path)
    gps = read_gps_csv(ws.gps_path) if ws.gps_path.exists() else None
    return GroundInput(infos, tuple(frames), size, gps)


def inspect_satellite_image_or_reason(path: Path) -> SatelliteImageInfo | str:
    """`inspect_satellite_image`, or why the image cannot be used (an executor task)."""
    try:
        return inspect_satellite_image(path)
    except InputError as err:
        return err.message


def inspect_satellite_images(paths: list[Path], executor: Executor
                             ) -> tuple[list[SatelliteImageInfo], dict[str, str]]:
    """The usable images, and file name -> problem for the others."""
    infos, dropped = [], {}
    for p, r in zip(paths, executor.map(inspect_satellite_image_or_reason, paths, desc="satellite images", unit="img")):
        if isinstance(r, str):
            dropped[p.name] = r
        else:
            infos.append(r)
    return infos, dropped


def inspect_workspace(ws: Workspace, executor: Executor, *, need: tuple[str, ...] = (),
                      tolerate_bad_images: bool = False) -> InputSummary:
    """All inputs; `need` names sources that must exist ('satellite', 'ground').
    With `tolerate_bad_images`, unusable satellite images are logged and skipped (the
    satellite stage drops them) as long as two usable ones remain."""
    if not ws.root.is_dir():
        raise InputError("workspace folder not found", ws.root)
    sat_paths = ws.satellite_images()
    if ws.satellite_inputs.is_dir() and not sat_paths and "satellite" in need:
        raise InputError("no satellite images (*.tif, *.ntf, *.jp2)", ws.satellite_inputs)
    infos, dropped = inspect_satellite_images(sat_paths, executor)
    if dropped and not tolerate_bad_images:
        name, why = next(iter(dropped.items()))
        raise InputError(why, ws.satellite_inputs / name)
    if dropped and len(infos) < 2 and "satellite" in need:
        raise InputError(f"fewer than two usable images ({len(infos)}; "
                         + "; ".join(f"{k}: {v}" for k, v in dropped.items()) + ")", ws.satellite_inputs)
    for name, why in dropped.items():
        log.warning("inputs: %s is not usable: %s", name, why)
    satellite = tuple(infos)
    ground = inspect_ground(ws)
    if not satellite and ground is None:
        raise InputError("no inputs: expected inputs/satellite/*.tif and/or inputs/ground/ (video or frames/)",
                         ws.root / "inputs")
    if "satellite" in need and not satellite:
        raise InputError("no satellite images", ws.satellite_inputs)
    if "satellite" in need and len(satellite) < 2:
        raise InputError("satellite stereo needs at least two images", ws.satellite_inputs)
    if "ground" in need and ground is None:
        raise InputError("no ground video or frames", ws.ground_inputs)
    return InputSummary(satellite, ground)

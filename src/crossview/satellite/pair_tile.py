"""One stereo pair on one ground tile: rectify, match, triangulate, rasterise.

This is the unit of dense work sent to the executor (module-level and fed only
plain, picklable objects, so Dask can ship it to any worker).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crossview.config import SgmConfig
from crossview.geometry.geodesy import lonlat_to_utm, utm_to_lonlat
from crossview.geometry.rpc import RPCModel
from crossview.satellite.grid import Grid, Tile
from crossview.satellite.rasterize import fill_small_holes, median_grid
from crossview.satellite.rectify import TileRectification, rectify_tile, source_window, warp


@dataclass(frozen=True)
class PairTileTask:
    pair: int
    left_path: Path
    right_path: Path
    left_rpc: RPCModel
    right_rpc: RPCModel
    grid: Grid
    tile: Tile
    height_range: tuple[float, float]
    sgm: SgmConfig
    matcher: str = "sgm"              # "sgm" (ours) or "sgbm" (OpenCV's, the baseline)
    max_residual_px: float = 1.0
    max_slope_deg: float = 70.0


@dataclass
class PairTileResult:
    pair: int
    tile: int
    dsm: np.ndarray                   # float32 over the tile's core cells, NaN where no point
    xyz: np.ndarray                   # (n, 3) UTM points inside the core
    intensity: np.ndarray             # (n,) left image value of each point
    counts: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RectifiedTile:
    rect: TileRectification
    left: np.ndarray
    right: np.ndarray
    left_mask: np.ndarray
    right_mask: np.ndarray


def tile_lonlat_box(grid: Grid, tile: Tile) -> tuple[tuple[float, float], tuple[float, float]]:
    x0, y0, x1, y1 = tile.bounds(grid, outer=True)
    lon, lat = utm_to_lonlat(np.array([x0, x1, x1, x0]), np.array([y0, y0, y1, y1]), grid.epsg)
    return (float(lon.min()), float(lon.max())), (float(lat.min()), float(lat.max()))


def _read_rectified(path: Path, H: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    from crossview.io.raster import read_raster
    import rasterio

    with rasterio.open(path) as src:
        shape = (src.height, src.width)
    win = source_window(H, width, height, shape)
    if win is None:
        return np.zeros((height, width), np.float32), np.zeros((height, width), bool)
    r = read_raster(path, bands=1, window=win)
    data = r.data.astype(np.float32)
    valid = np.isfinite(data) & ((data != r.nodata) if r.nodata is not None else True)
    return warp(np.where(valid, data, 0.0), H, width, height, (win[0], win[1]), valid)


def rectified_tile(task: PairTileTask) -> RectifiedTile:
    lon, lat = tile_lonlat_box(task.grid, task.tile)
    rect = rectify_tile(task.left_rpc, task.right_rpc, lon, lat, task.height_range,
                        margin_px=task.sgm.disparity_margin_px)
    left, lm = _read_rectified(task.left_path, rect.HL, rect.width, rect.height)
    right, rm = _read_rectified(task.right_path, rect.HR, rect.width, rect.height)
    return RectifiedTile(rect, left, right, lm, rm)


def steep_points(x: np.ndarray, y: np.ndarray, e: np.ndarray, n: np.ndarray, h: np.ndarray,
                 shape: tuple[int, int], max_slope_deg: float) -> np.ndarray:
    """Points on a surface steeper than max_slope_deg with an image neighbour: façades.

    An off-nadir view sees walls; their points are right in 3D but in a DSM (the top
    surface seen from above) they fall on either side of the footprint edge and lift
    the ground cells outside it. Slope is measured between each point and its right
    and lower neighbours in the rectified image, in metres.
    """
    H, W = shape
    maps = [np.full(shape, np.nan) for _ in range(3)]
    for m, v in zip(maps, (e, n, h)):
        m[y, x] = v
    E, N, Z = maps
    out = np.zeros(shape, bool)
    tan = np.tan(np.radians(max_slope_deg))
    for dy, dx in ((0, 1), (1, 0)):
        a = np.s_[0:H - dy, 0:W - dx]
        b = np.s_[dy:H, dx:W]
        dxy = np.hypot(E[b] - E[a], N[b] - N[a])
        dz = np.abs(Z[b] - Z[a])
        with np.errstate(invalid="ignore"):
            s = dz > tan * np.maximum(dxy, 0.05)
        s &= np.isfinite(dz)
        out[a] |= s
        out[b] |= s
    return out[y, x]


def matcher(name: str):
    if name == "sgbm":
        from crossview.satellite.sgbm_baseline import match_sgbm
        return match_sgbm
    from crossview.satellite.sgm import match
    return match


def run_pair_tile(task: PairTileTask) -> PairTileResult:
    from crossview.satellite.disparity_to_points import disparity_points

    t = {}
    t0 = time.perf_counter()
    rt = rectified_tile(task)
    t["rectify"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = matcher(task.matcher)(rt.left, rt.right, rt.rect.d_min, rt.rect.d_max, task.sgm, rt.left_mask, rt.right_mask)
    t["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pts = disparity_points(rt.rect, m.disparity, task.left_rpc, task.right_rpc)
    e_all, n_all = lonlat_to_utm(pts.lon, pts.lat, task.grid.epsg)
    steep = steep_points(pts.x.astype(int), pts.y.astype(int), e_all, n_all, pts.h, m.disparity.shape,
                         task.max_slope_deg)
    good = np.isfinite(pts.residual_px) & (pts.residual_px < task.max_residual_px) & ~steep
    e, n, z = e_all[good], n_all[good], pts.h[good]
    rows, cols = task.grid.cell_of(e, n)
    r0, r1, c0, c1 = task.tile.core
    inside = (rows >= r0) & (rows < r1) & (cols >= c0) & (cols < c1)
    dsm, _ = median_grid(rows[inside] - r0, cols[inside] - c0, z[inside], (r1 - r0, c1 - c0))
    dsm = fill_small_holes(dsm)
    xi = pts.x[good][inside].astype(int)
    yi = pts.y[good][inside].astype(int)
    t["triangulate"] = time.perf_counter() - t0
    counts = {"pixels": int(rt.left_mask.sum()), "matched": int(np.isfinite(m.disparity).sum()),
              "points": int(inside.sum()), "rejected_steep": int(steep.sum()),
              "rejected_residual": int((~good).sum() - steep.sum()),
              "evaluations": int(m.evaluations), "match_seconds": float(m.seconds),
              "d_min": rt.rect.d_min, "d_max": rt.rect.d_max,
              "vertical_residual_px": rt.rect.vertical_residual_px,
              "size": [rt.rect.width, rt.rect.height]}
    return PairTileResult(task.pair, task.tile.index, dsm, np.c_[e[inside], n[inside], z[inside]],
                          rt.left[yi, xi].astype(np.float32), counts, t)

"""Fusion of the satellite and the registered ground clouds (seed 3.3.4, Figure 9).

Where both sources have points in one cell, the ground-view points stay and the
satellite ones go: the ground points are centimetre-sampled, the satellite ones
carry the DSM's half-metre grid and its blur. Cells are 3D voxels, not plan
cells: a façade under a roof edge must not delete the roof the satellite saw.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE, PointCloud, Visibility
from crossview.io.raster import cell_index, highest_per_cell


def _voxel_keys(xyz: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    ijk = np.floor((xyz - origin) / cell).astype(np.int64)
    # 21 bits per axis: 2 million cells of any size along each axis is beyond any city tile.
    ijk &= (1 << 21) - 1
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def overlap_mask(sat_xyz: np.ndarray, ground_xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """True for the satellite points whose voxel also holds a ground point."""
    if len(sat_xyz) == 0 or len(ground_xyz) == 0:
        return np.zeros(len(sat_xyz), bool)
    origin = np.minimum(sat_xyz.min(axis=0), ground_xyz.min(axis=0))
    return np.isin(_voxel_keys(sat_xyz, origin, cell_m), np.unique(_voxel_keys(ground_xyz, origin, cell_m)))


def dsm_normals(xyz: np.ndarray, dsm: np.ndarray, transform) -> np.ndarray:
    """Unit normals of the DSM surface at the points' cells (central differences)."""
    z = np.asarray(dsm, np.float64)
    filled = np.where(np.isfinite(z), z, np.nanmedian(z) if np.isfinite(z).any() else 0.0)
    gy_rows, gx = np.gradient(filled)
    gx = gx / transform.a
    gy = gy_rows / transform.e
    inv = ~transform
    col = np.floor(inv.a * xyz[:, 0] + inv.b * xyz[:, 1] + inv.c).astype(np.int64)
    row = np.floor(inv.d * xyz[:, 0] + inv.e * xyz[:, 1] + inv.f).astype(np.int64)
    col = np.clip(col, 0, z.shape[1] - 1)
    row = np.clip(row, 0, z.shape[0] - 1)
    n = np.stack([-gx[row, col], -gy[row, col], np.ones(len(xyz))], axis=1)
    return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)


def above_satellite_surface(xyz: np.ndarray, dsm: np.ndarray, transform, *, tolerance_m: float,
                            radius_m: float) -> np.ndarray:
    """True for the points higher than `tolerance_m` over every satellite height within
    `radius_m` (plan) of them.

    A satellite looks down through the space above its DSM and sees it empty, and its
    heights err upwards (edges fattened over the street), seldom downwards; a ground
    point up there is a misregistered façade point or a matching blunder, and in a
    first-return model it would raise the surface. The radius is the registration's
    plan uncertainty: a wall point a little off its wall still has the roof next to it.
    Points over DSM holes or off the grid have no satellite evidence and are kept."""
    z = np.asarray(dsm, np.float64)
    cell = abs(transform.a)
    r = int(np.ceil(radius_m / cell))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disk = (xx * xx + yy * yy) * cell * cell <= radius_m * radius_m + 1e-9
    ceiling = ndimage.maximum_filter(np.where(np.isfinite(z), z, -np.inf), footprint=disk, mode="constant",
                                     cval=-np.inf).ravel()
    c = cell_index(xyz, transform, z.shape)
    lim = np.where(c >= 0, ceiling[np.maximum(c, 0)], -np.inf)
    return np.isfinite(lim) & (xyz[:, 2] > lim + tolerance_m)


def fuse(satellite: PointCloud, ground: PointCloud, cell_m: float, carving=None) -> tuple[PointCloud, int, dict]:
    """Satellite points outside the ground's voxels, then every ground point; sources
    labelled, satellite points with no cameras. With a `carve.Carving`, a satellite
    point above its cell's free-space ceiling is dropped when ground points lie in that
    cell below the ceiling (they are the surface there), else lowered to the ceiling.
    Returns the cloud, how many satellite points the voxels replaced, and the carving
    counts."""
    drop = overlap_mask(satellite.xyz, ground.xyz, cell_m)
    sat = satellite.subset(~drop)
    stats = {"satellite_points_lowered": 0, "satellite_points_carved_out": 0}
    if carving is not None and len(sat):
        sat, stats = _apply_carving(sat, ground, carving)
    n = len(sat)
    rgb = sat.rgb if sat.rgb is not None else np.full((n, 3), 128, np.uint8)
    g_rgb = ground.rgb if ground.rgb is not None else np.full((len(ground), 3), 128, np.uint8)
    sat_n = sat.normals if sat.normals is not None else np.tile(np.float32([0, 0, 1]), (n, 1))
    g_n = ground.normals if ground.normals is not None else np.zeros((len(ground), 3), np.float32)
    g_vis = ground.visibility or Visibility.from_lists([[]] * len(ground))
    sat_vis = Visibility(np.zeros(n + 1, np.int64), np.zeros(0, np.int32))
    fused = PointCloud(np.vstack([sat.xyz, ground.xyz]), np.vstack([rgb, g_rgb]), np.vstack([sat_n, g_n]),
                       np.r_[np.full(n, SOURCE_SATELLITE, np.uint8), np.full(len(ground), SOURCE_GROUND, np.uint8)],
                       Visibility.concat([sat_vis, g_vis]))
    return fused, int(drop.sum()), stats


def _apply_carving(sat: PointCloud, ground: PointCloud, carving) -> tuple[PointCloud, dict]:
    shape = carving.ceiling.shape
    ceil = carving.ceiling.ravel()
    sc = cell_index(sat.xyz, carving.transform, shape)
    cz = np.where(sc >= 0, ceil[np.maximum(sc, 0)], np.nan)
    above = np.isfinite(cz) & (sat.xyz[:, 2] > cz)
    gc = cell_index(ground.xyz, carving.transform, shape)
    gz_ok = (gc >= 0) & (ground.xyz[:, 2] <= ceil[np.maximum(gc, 0)])
    ground_cells = np.zeros(len(ceil), bool)
    ground_cells[gc[gz_ok]] = True
    out = above & ground_cells[np.maximum(sc, 0)]
    lower = above & ~out
    xyz = sat.xyz.copy()
    xyz[lower, 2] = cz[lower]
    keep = ~out
    moved = PointCloud(xyz, sat.rgb, sat.normals, sat.source, sat.visibility).subset(keep)
    return moved, {"satellite_points_lowered": int(lower.sum()), "satellite_points_carved_out": int(out.sum())}


def combined_dsm(dsm: np.ndarray, transform, fused: PointCloud) -> np.ndarray:
    """The seed's combined DSM on the satellite DSM's grid: in the cells holding a ground
    point, the fused cloud's highest point (ground points, and the satellite point when
    no ground point shares its voxel); elsewhere the satellite DSM unchanged (a voxel
    replacement next door must not open a hole there)."""
    ground = fused.source == SOURCE_GROUND
    seen = np.isfinite(highest_per_cell(fused.xyz[ground], transform, dsm.shape))
    return np.where(seen, highest_per_cell(fused.xyz, transform, dsm.shape), dsm)

"""Points to a height grid: the median height of the points in each cell.

The median (not the mean) because a cell on a building edge receives points from
the roof and the ground; not the max, because isolated matching blunders above the
surface would win every cell they fall in.
"""
from __future__ import annotations

import numpy as np


def median_grid(rows: np.ndarray, cols: np.ndarray, z: np.ndarray, shape: tuple[int, int],
                min_points: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(heights float32 with NaN where empty, point counts) on a (rows, cols) grid;
    points with a negative row or col are ignored."""
    H, W = shape
    ok = (rows >= 0) & (cols >= 0) & (rows < H) & (cols < W) & np.isfinite(z)
    idx = rows[ok].astype(np.int64) * W + cols[ok]
    zz = z[ok]
    out = np.full(H * W, np.nan, np.float32)
    count = np.zeros(H * W, np.int32)
    if idx.size == 0:
        return out.reshape(shape), count.reshape(shape)
    order = np.lexsort((zz, idx))
    idx, zz = idx[order], zz[order]
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    n = np.diff(np.r_[starts, idx.size])
    lo = zz[starts + (n - 1) // 2]
    hi = zz[starts + n // 2]
    cells = idx[starts]
    keep = n >= min_points
    out[cells[keep]] = (0.5 * (lo + hi))[keep]
    count[cells] = n
    return out.reshape(shape), count.reshape(shape)


def fill_small_holes(grid: np.ndarray, min_neighbours: int = 4, tol_m: float = 1.0) -> np.ndarray:
    """Empty cells where at least `min_neighbours` of their 8 neighbours lie on one
    surface (within `tol_m` of the neighbours' median) take the median of those.
    Points sampled at the image's pixel pitch leave about a third of same-sized cells
    empty by aliasing alone; this closes those, not real gaps. The agreement matters at
    a roof edge: there an empty cell is most often ground the roof hid from one view,
    and the plain median of three roof and two ground neighbours grew the roof over it
    (medium bench: RMSE 2.92 -> 2.83 m, cells within 1 m 57.7 -> 57.2 %)."""
    H, W = grid.shape
    pad = np.pad(grid.astype(np.float32), 1, constant_values=np.nan)
    nb = np.stack([pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                   for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    n = np.isfinite(nb).sum(axis=0)
    hole = ~np.isfinite(grid) & (n >= min_neighbours)
    out = grid.copy()
    if hole.any():
        v = nb[:, hole]
        med = np.nanmedian(v, axis=0)
        with np.errstate(invalid="ignore"):
            agree = np.abs(v - med) <= tol_m
        v = np.where(agree, v, np.nan)
        ok = agree.sum(axis=0) >= min_neighbours
        rows, cols = np.nonzero(hole)
        out[rows[ok], cols[ok]] = np.nanmedian(v[:, ok], axis=0)
    return out


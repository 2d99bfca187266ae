"""Filling the fused DSM's holes from the lowest surface around them.

After fusion about 40 % of a dense city's cells have no height (medium bench): the
ground beside a wall that one view of every pair does not see, shadows, streets
between tall blocks. Two thirds of those cells are ground. For every hole a ray is
walked in 16 directions to the first cell with a height; the lowest of those
heights, with every other one within `tol_m` of it, is the hole's surface (their
median). The lowest, not the nearest or the most frequent: the nearest height
beside an occlusion is the roof that caused it (and is often already a cell too
far, fattened over the street), and the image evidence is no help there either.
Measured on medium, with the fused DSM's 60 % coverage:

| fill | RMSE | within 1 m |
|---|---|---|
| none | 2.83 m | 57.2 % |
| lowest surface of 16 rays (this) | 3.69 m | 85.3 % |
| the 2nd / 3rd lowest ray | 4.24 / 4.88 m | 84.0 / 82.9 % |
| lowest of the rays within 2-4x the nearest one's length | 5.6-7.1 m | 80.5-82.4 % |
| most photo-consistent ray height (patch NCC / pixel colour across the views) | 5.1-7.1 m | 75-81 % |

The RMSE rises because a third of the filled cells are roofs (a roof hole that
reaches the street takes the street's height).

On sloping terrain the lowest ray is the downhill one (a 40-cell hole on a 20 % slope
came out 4.1 m low), so where all the rays' heights lie on one plane within `tol_m`
(no step around the hole) the hole takes that plane instead (within 0.5 m on noisy,
curved slopes; the city's numbers move by 0.03 points). A hole is filled only when at least
`min_directions` rays find a height within `max_distance_m`, so the DSM is never
extrapolated past the edge of the data; the caller keeps the mask of filled cells.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

# 16 directions: the 8 neighbours and the 8 knight's moves between them
DIRECTIONS = np.array([(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1),
                       (1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)], np.int64)


@njit(cache=True)
def _plane_at_centre(z, dx, dy, n, tol):
    """The least-squares plane through the n ray ends at the hole (offsets dx, dy), NaN
    unless every end lies within tol of it."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for k in range(n):
        v = (1.0, dx[k], dy[k])
        for r in range(3):
            b[r] += v[r] * z[k]
            for c in range(3):
                A[r, c] += v[r] * v[c]
    if abs(np.linalg.det(A)) < 1e-9:
        return np.nan
    p = np.linalg.solve(A, b)
    for k in range(n):
        if abs(z[k] - (p[0] + p[1] * dx[k] + p[2] * dy[k])) > tol:
            return np.nan
    return p[0]


@njit(cache=True, parallel=True)
def _fill(dsm, dirs, max_steps, tol, min_dirs):
    H, W = dsm.shape
    K = dirs.shape[0]
    out = dsm.copy()
    for i in prange(H):
        hv = np.empty(K)
        dx = np.empty(K)
        dy = np.empty(K)
        for j in range(W):
            if np.isfinite(dsm[i, j]):
                continue
            n = 0
            for k in range(K):
                a = dirs[k, 0]
                b = dirs[k, 1]
                sub = max(abs(a), abs(b))
                # one cell at a time (a knight's move visits the cell it passes), so a
                # one-cell-thick line of heights stops the ray instead of being jumped
                for t in range(1, max_steps[k] * sub + 1):
                    y = np.int64(i) + np.int64(np.trunc(a * t / sub))
                    x = np.int64(j) + np.int64(np.trunc(b * t / sub))
                    if y < 0 or x < 0 or y >= H or x >= W:
                        break
                    if np.isfinite(dsm[y, x]):
                        hv[n] = dsm[y, x]
                        dx[n] = x - j
                        dy[n] = y - i
                        n += 1
                        break
            if n < min_dirs:
                continue
            h = _plane_at_centre(hv, dx, dy, n, tol)
            if np.isfinite(h):
                out[i, j] = h
                continue
            srt = np.sort(hv[:n])
            m = 1
            while m < n and srt[m] <= srt[0] + tol:
                m += 1
            out[i, j] = np.median(srt[:m])
    return out


def fill_from_lowest(dsm: np.ndarray, cell_m: float, *, tol_m: float = 1.0, max_distance_m: float = 100.0,
                     min_directions: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(DSM with its enclosed holes filled, bool mask of the filled cells)."""
    if not 1 <= min_directions <= len(DIRECTIONS):
        raise ValueError(f"min_directions must be 1..{len(DIRECTIONS)}")
    z = np.ascontiguousarray(dsm, np.float32)
    steps = np.maximum(1, np.floor(max_distance_m / (cell_m * np.hypot(*DIRECTIONS.T)))).astype(np.int64)
    out = _fill(z, DIRECTIONS, steps, np.float32(tol_m), min_directions)
    return out, np.isfinite(out) & ~np.isfinite(z)

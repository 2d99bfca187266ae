"""The satellite points as a height field: gridding, noise estimate, median denoising, depth lookup.

The satellite cloud samples the top surface seen from above (a DSM), one point
per grid cell after `prepare.highest_per_cell`. Two uses here:

- its vertical noise (`noise_sigma`), estimated from the data rather than
  configured, sets the soft-visibility scale of the vertical rays and the margin
  of the height-field prior;
- a robust mean over the 3x3 (or larger) neighbourhood (`median_denoise`)
  replaces each top point's height: i.i.d. DSM noise drops by ~3x while a
  straight step edge (a wall seen from above) is kept;
- `HeightField.depth_below` / `height_above` give, for any point, how far it is
  under the lowest / over the highest DSM height near it, for the full- and
  free-space prior of the tetrahedra (`visibility.height_field_prior`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class HeightField:
    origin: np.ndarray   # xy of the lower-left corner of cell (0, 0)
    cell: float
    lo: np.ndarray       # (ny, nx) min of the heights within `radius` cells (NaN: no data)
    hi: np.ndarray       # (ny, nx) max of the heights within `radius` cells

    def _lookup(self, grid: np.ndarray, xy: np.ndarray) -> np.ndarray:
        ij = np.floor(xy / self.cell).astype(np.int64) - np.round(self.origin / self.cell).astype(np.int64)
        ny, nx = grid.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        out = np.full(len(xy), np.nan)
        out[ok] = grid[ij[ok, 1], ij[ok, 0]]
        return out

    def depth_below(self, xyz: np.ndarray) -> np.ndarray:
        """How far under the lowest DSM height around each point (NaN off the grid)."""
        return self._lookup(self.lo, xyz[:, :2]) - xyz[:, 2]

    def height_above(self, xyz: np.ndarray) -> np.ndarray:
        """How far over the highest DSM height around each point (NaN off the grid)."""
        return xyz[:, 2] - self._lookup(self.hi, xyz[:, :2])


def _grid(xy: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, tuple]:
    # Cells aligned on multiples of `cell` (as in prepare.highest_per_cell), so a tile's
    # subset of the top points grids exactly as the whole set did.
    origin = np.floor(xy.min(axis=0) / cell) * cell
    ij = np.floor(xy / cell).astype(np.int64) - np.floor(xy.min(axis=0) / cell).astype(np.int64)
    shape = (int(ij[:, 1].max()) + 1, int(ij[:, 0].max()) + 1)
    return origin, ij, shape


def _raster(xy: np.ndarray, z: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origin, (ny, nx) heights with NaN where empty, (n, 2) cell of each point); last point per cell wins."""
    origin, ij, shape = _grid(xy, cell)
    h = np.full(shape, np.nan)
    h[ij[:, 1], ij[:, 0]] = z
    return origin, h, ij


def _windows(h: np.ndarray, radius: int) -> np.ndarray:
    """(k, ny, nx) the grid shifted by every offset of the (2r+1)^2 window, NaN-padded."""
    p = np.pad(h, radius, constant_values=np.nan)
    ny, nx = h.shape
    w = 2 * radius + 1
    return np.stack([p[dy:dy + ny, dx:dx + nx] for dy in range(w) for dx in range(w)])


def _nanreduce(h: np.ndarray, radius: int, fn) -> np.ndarray:
    """fn (np.fmin / np.fmax) over the window, separably by rows then columns; NaN ignored."""
    if radius <= 0:
        return h.copy()
    out = h.copy()
    for axis in (0, 1):
        src = out
        acc = src.copy()
        for s in range(1, radius + 1):
            for sign in (1, -1):
                sh = np.full_like(src, np.nan)
                if axis == 0:
                    if sign > 0:
                        sh[s:] = src[:-s]
                    else:
                        sh[:-s] = src[s:]
                else:
                    if sign > 0:
                        sh[:, s:] = src[:, :-s]
                    else:
                        sh[:, :-s] = src[:, s:]
                acc = fn(acc, sh)
        out = acc
    return out


def _robust_mean(win: np.ndarray, radius: int, sigma: float) -> np.ndarray:
    """Inlier-weighted mean of each (k, ...) window stack, NaN ignored.

    Inliers are the values within 2.5 sigma of the window's median; they are
    averaged with Gaussian weights of their grid offset (1 cell). A straight step
    edge (a wall seen from above) is kept: on each side of it most of a 3x3 window
    is on that side, so the median is, and the other side's values are outliers.
    Unlike the median itself, no two neighbours get the exact same height: exact
    ties on the regular grid make co-spherical points by the thousand, and with
    them flat tetrahedra.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN windows: NaN, never used
        med = np.nanmedian(win, axis=0)
    w = 2 * radius + 1
    off = np.array([(dy - radius) ** 2 + (dx - radius) ** 2 for dy in range(w) for dx in range(w)], float)
    spatial = np.exp(-0.5 * off).reshape(-1, *([1] * (win.ndim - 1)))
    inlier = np.abs(win - med) <= 2.5 * max(sigma, 1e-6)   # False for NaN
    wt = np.where(inlier, spatial, 0.0)
    tot = (wt * np.nan_to_num(win)).sum(axis=0)
    return np.where(wt.sum(axis=0) > 0, tot / np.maximum(wt.sum(axis=0), 1e-300), med)


def median_denoise(xy: np.ndarray, z: np.ndarray, cell: float, radius: int = 1,
                   sigma: float | None = None) -> np.ndarray:
    """Each point's height replaced by the robust mean (`_robust_mean`) of the grid heights
    within `radius` cells; `sigma` is their noise (estimated when None).

    Expects at most one point per cell (the highest); `radius` 0 returns z unchanged.
    """
    if radius <= 0 or len(z) == 0:
        return np.asarray(z, np.float64).copy()
    if sigma is None:
        sigma = noise_sigma(xy, z, cell)
    _, h, ij = _raster(xy, z, cell)
    # Row blocks keep the (2r+1)^2 stack small on big grids.
    ny = h.shape[0]
    step = max(1, 2_000_000 // max(1, h.shape[1] * (2 * radius + 1) ** 2))
    med = np.empty_like(h)
    for r0 in range(0, ny, step):
        a, b = max(0, r0 - radius), min(ny, r0 + step + radius)
        m = _robust_mean(_windows(h[a:b], radius), radius, sigma)
        med[r0:min(ny, r0 + step)] = m[r0 - a:r0 - a + min(step, ny - r0)]
    return med[ij[:, 1], ij[:, 0]]


def noise_sigma(xy: np.ndarray, z: np.ndarray, cell: float) -> float:
    """Robust estimate of the vertical noise of gridded heights.

    The residual of each height to the median of its 3x3 neighbours is, for i.i.d.
    noise on a locally flat surface, about 1.09 sigma wide (the median of 8 noisy
    neighbours adds its own spread, ~pi/2 sigma^2 / 8); the NMAD of the residuals ignores the few
    cells on step edges. Returns 0 when there are too few points.
    """
    if len(z) < 50:
        return 0.0
    _, h, ij = _raster(xy, z, cell)
    win = _windows(h, 1)
    nb = np.delete(win, 4, axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(nb, axis=0)
    res = (h - med)[np.isfinite(h) & np.isfinite(med)]
    if res.size < 50:
        return 0.0
    nmad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    return nmad / 1.09


def height_field(xy: np.ndarray, z: np.ndarray, cell: float, radius: int) -> HeightField:
    """The min / max over `radius` cells of the gridded heights (one point per cell)."""
    origin, h, _ = _raster(xy, z, cell)
    return HeightField(origin, float(cell), _nanreduce(h, radius, np.fmin), _nanreduce(h, radius, np.fmax))


def wall_points(xy: np.ndarray, z: np.ndarray, cell: float, min_step: float, spacing: float) -> np.ndarray:
    """Points on the walls the height field implies: between two edge-adjacent grid cells whose
    heights differ by more than `min_step`, a vertical column at the midpoint of their xy,
    from the lower height up to the higher, every `spacing` (ends excluded).

    Without them the Delaunay tetrahedra have no face along a wall no ground camera
    sampled: a sphere through a roof-edge point and the point at the wall's foot half
    a cell away is as wide as the wall is tall and holds other points, so the cut can
    only run along long diagonals through the building or the street.
    """
    if len(z) < 2 or min_step <= 0 or spacing <= 0:
        return np.zeros((0, 3))
    _, h, ij = _raster(xy, z, cell)
    idx = np.full(h.shape, -1, np.int64)
    idx[ij[:, 1], ij[:, 0]] = np.arange(len(z))
    pairs = []
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])):
        ok = (a >= 0) & (b >= 0)
        a, b = a[ok], b[ok]
        step = np.abs(z[a] - z[b]) > min_step
        pairs.append(np.stack([a[step], b[step]], axis=1))
    p = np.concatenate(pairs)
    if not len(p):
        return np.zeros((0, 3))
    lo = np.minimum(z[p[:, 0]], z[p[:, 1]])
    hi = np.maximum(z[p[:, 0]], z[p[:, 1]])
    n = np.maximum(np.ceil((hi - lo) / spacing).astype(np.int64) - 1, 0)
    owner = np.repeat(np.arange(len(p)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 1
    zz = lo[owner] + (hi - lo)[owner] * k / (n[owner] + 1)
    mid = 0.5 * (xy[p[:, 0]] + xy[p[:, 1]])
    return np.column_stack([mid[owner], zz])

"""Free space seen by the ground cameras, applied to the satellite DSM's points.

A ground camera that saw a point saw through everything between itself and the
point. Where that ray passes under the satellite surface, the satellite's height
there is wrong: mostly building edges that every pair fattens over the street and
occlusion artefacts (on the medium city 98 % of the satellite DSM's squared error
is cells more than 3 m too high). Voxel replacement (`fusion.fuse`) cannot see
those: they sit metres above any ground point.

Every ray is sampled on the DSM grid up to `margin_m` before its point (a
registration error of a metre must not let a ray to a façade point cut into the
roof behind it); a cell is carved when at least `min_rays` rays pass more than
`tol_m` below its satellite height, and its satellite point is lowered to the
lowest such ray, an upper bound of the surface the camera looked over. Pure numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.io.raster import cell_index

CHUNK_SAMPLES = 2_000_000


@dataclass(frozen=True)
class Carving:
    ceiling: np.ndarray          # (H, W) lowest passing ray height per carved cell, NaN elsewhere
    transform: object            # the DSM grid's affine
    rays: int

    @property
    def cells(self) -> int:
        return int(np.isfinite(self.ceiling).sum())


def carve(dsm: np.ndarray, transform, points: np.ndarray, centres: np.ndarray, *, margin_m: float = 1.5,
          tol_m: float = 1.0, min_rays: int = 2, step_m: float | None = None) -> Carving:
    """dsm (H, W) on `transform` (north-up affine), rays from centres[i] to points[i] (n, 3)."""
    H, W = dsm.shape
    step = step_m or abs(transform.a) / 2
    d = points - centres
    length = np.linalg.norm(d, axis=1)
    usable = length - margin_m
    ok = np.isfinite(usable) & (usable > step)
    c0, d, usable = centres[ok], d[ok] / length[ok, None], usable[ok]
    n_s = np.floor(usable / step).astype(np.int64)
    n_rays = len(n_s)
    votes = np.zeros(H * W, np.int64)
    lowest = np.full(H * W, np.inf)
    flat = dsm.ravel()
    starts = np.r_[0, np.cumsum(n_s)]
    i = 0
    while i < n_rays:
        # rays [i, j) whose samples fit one chunk
        j = max(int(np.searchsorted(starts, starts[i] + CHUNK_SAMPLES, side="right")) - 1, i + 1)
        cnt = n_s[i:j]
        ray = np.repeat(np.arange(i, j), cnt)
        t = (np.arange(cnt.sum()) - np.repeat(starts[i:j] - starts[i], cnt) + 1) * step
        p = c0[ray] + d[ray] * t[:, None]
        cell = cell_index(p, transform, (H, W))
        inside = cell >= 0
        cell, z, ray = cell[inside], p[inside, 2], ray[inside]
        under = np.isfinite(flat[cell]) & (z < flat[cell] - tol_m)
        # one vote per ray and cell
        key = np.unique(cell[under] * n_rays + ray[under])
        votes += np.bincount(key // n_rays, minlength=H * W)
        np.minimum.at(lowest, cell[under], z[under])
        i = j
    ceiling = np.where(votes >= min_rays, lowest, np.nan).reshape(H, W)
    return Carving(ceiling, transform, n_rays)

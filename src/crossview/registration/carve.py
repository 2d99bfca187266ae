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

CHUNK_SAMPLES = 2_000_000


@dataclass(frozen=True)
class Carving:
    ceiling: np.ndarray          # (H, W) lowest passing ray height per carved cell, NaN elsewhere
    votes: np.ndarray            # (H, W) rays that passed under the surface
    rays: int

    @property
    def cells(self) -> int:
        return int(np.isfinite(self.ceiling).sum())


def carve(dsm: np.ndarray, transform, points: np.ndarray, centres: np.ndarray, *, margin_m: float = 1.5,
          tol_m: float = 1.0, min_rays: int = 2, step_m: float | None = None) -> Carving:
    """dsm (H, W) on `transform` (north-up affine), rays from centres[i] to points[i] (n, 3)."""
    H, W = dsm.shape
    gsd = abs(transform.a)
    step = step_m or gsd / 2
    inv = ~transform
    d = points - centres
    length = np.linalg.norm(d, axis=1)
    usable = length - margin_m
    ok = np.isfinite(usable) & (usable > step)
    c0, d, usable = centres[ok], d[ok] / length[ok, None], usable[ok]
    n_s = np.floor(usable / step).astype(np.int64)
    votes = np.zeros(H * W, np.int64)
    lowest = np.full(H * W, np.inf)
    flat = dsm.ravel()
    starts = np.r_[0, np.cumsum(n_s)]
    i = 0
    while i < len(n_s):
        # rays [i, j) whose samples fit one chunk
        j = int(np.searchsorted(starts, starts[i] + CHUNK_SAMPLES, side="right")) - 1
        j = max(j, i + 1)
        cnt = n_s[i:j]
        ray = np.repeat(np.arange(i, j), cnt)
        k = np.arange(cnt.sum()) - np.repeat(starts[i:j] - starts[i], cnt)
        t = (k + 1) * step
        p = c0[ray] + d[ray] * t[:, None]
        col = np.floor(inv.a * p[:, 0] + inv.b * p[:, 1] + inv.c).astype(np.int64)
        row = np.floor(inv.d * p[:, 0] + inv.e * p[:, 1] + inv.f).astype(np.int64)
        inside = (col >= 0) & (row >= 0) & (col < W) & (row < H)
        cell = row[inside] * W + col[inside]
        z = p[inside, 2]
        ray = ray[inside]
        under = np.isfinite(flat[cell]) & (z < flat[cell] - tol_m)
        # one vote per ray and cell
        key = np.unique(cell[under] * len(n_s) + ray[under])
        np.add.at(votes, key // len(n_s), 1)
        np.minimum.at(lowest, cell[under], z[under])
        i = j
    ceiling = np.where(votes >= min_rays, lowest, np.nan).reshape(H, W)
    return Carving(ceiling, votes.reshape(H, W), int(len(n_s)))


def first_camera_centres(visibility, image_centres: dict[int, np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per point the centre of the first camera in its visibility that has one:
    (centres (m, 3), point indices (m,))."""
    if visibility is None:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    counts = visibility.counts
    has = np.flatnonzero(counts > 0)
    first = visibility.ids[visibility.offsets[has]]
    known = np.array([int(i) in image_centres for i in first.tolist()], bool)
    has, first = has[known], first[known]
    c = np.array([image_centres[int(i)] for i in first.tolist()]).reshape(-1, 3)
    return c, has

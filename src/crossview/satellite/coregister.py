"""Shift-based co-registration of pair DSMs to the first (best-ranked) pair's DSM.

Each pair's RPCs share one bias correction, but what is left of it (and of any
pair-specific error) moves a pair's DSM as a whole. The shift (dx, dy) is searched
exhaustively on the cell lattice within +- the configured radius, refined to a
fraction of a cell by a parabola through the cost minimum, and dz is the median
height difference at that shift. The cost is the mean absolute deviation of the
height differences, each clipped at 2 m: robust to the cells where one pair is
simply wrong.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import shift as nd_shift


CLIP_M = 2.0


@dataclass(frozen=True)
class Shift:
    dx_cells: float
    dy_cells: float
    dz_m: float
    cost_m: float
    overlap: int


def _cost(ref: np.ndarray, mov: np.ndarray, dy: int, dx: int, min_overlap: int) -> tuple[float, float, int]:
    H, W = ref.shape
    r = ref[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)]
    m = mov[max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)]
    diff = (r - m)[np.isfinite(r) & np.isfinite(m)]
    if diff.size < min_overlap:
        return np.inf, 0.0, int(diff.size)
    med = float(np.median(diff))
    # mean of the clipped deviations: as robust as a median to wrong cells, but smooth
    # in the shift, so the parabola through its minimum finds the sub-cell optimum
    return float(np.mean(np.minimum(np.abs(diff - med), CLIP_M))), med, int(diff.size)


def estimate_shift(ref: np.ndarray, mov: np.ndarray, radius_cells: int, *, subsample: int = 4,
                   min_overlap: int = 500) -> Shift:
    """The shift that moves `mov` onto `ref`: ref(r, c) ~ mov(r - dy, c - dx) + dz."""
    rs, ms = ref[::subsample, ::subsample], mov[::subsample, ::subsample]
    rad = max(0, int(np.ceil(radius_cells / subsample)))
    costs = np.full((2 * rad + 1, 2 * rad + 1), np.inf)
    for i, dy in enumerate(range(-rad, rad + 1)):
        for j, dx in enumerate(range(-rad, rad + 1)):
            costs[i, j] = _cost(rs, ms, dy, dx, min_overlap // subsample ** 2)[0]
    if not np.isfinite(costs).any():
        return Shift(0.0, 0.0, 0.0, float("nan"), 0)
    i, j = np.unravel_index(np.argmin(costs), costs.shape)
    # full resolution around the coarse optimum
    best = (np.inf, 0, 0)
    cy, cx = (i - rad) * subsample, (j - rad) * subsample
    fine = {}
    for dy in range(cy - subsample, cy + subsample + 1):
        for dx in range(cx - subsample, cx + subsample + 1):
            if abs(dy) > radius_cells or abs(dx) > radius_cells:
                continue
            fine[dy, dx] = _cost(ref, mov, dy, dx, min_overlap)
            if fine[dy, dx][0] < best[0]:
                best = (fine[dy, dx][0], dy, dx)
    c, dy, dx = best
    if not np.isfinite(c):
        return Shift(0.0, 0.0, 0.0, float("nan"), 0)

    def vertex(cm, c0, cp):
        den = cm - 2 * c0 + cp
        return 0.0 if not np.isfinite(den) or den <= 1e-12 else float(np.clip(0.5 * (cm - cp) / den, -0.5, 0.5))

    sy = vertex(fine.get((dy - 1, dx), (np.inf,))[0], c, fine.get((dy + 1, dx), (np.inf,))[0])
    sx = vertex(fine.get((dy, dx - 1), (np.inf,))[0], c, fine.get((dy, dx + 1), (np.inf,))[0])
    moved = apply_shift(mov, dx + sx, dy + sy, 0.0)
    _, dz, n = _cost(ref, moved, 0, 0, 1)
    return Shift(dx + sx, dy + sy, dz, c, n)


def apply_shift(dsm: np.ndarray, dx: float, dy: float, dz: float) -> np.ndarray:
    """out(r, c) = dsm(r - dy, c - dx) + dz, bilinear, NaN kept as a hole (not smeared)."""
    valid = np.isfinite(dsm)
    filled = np.where(valid, dsm, 0.0).astype(np.float64)
    num = nd_shift(filled, (dy, dx), order=1, mode="constant", cval=0.0)
    w = nd_shift(valid.astype(np.float64), (dy, dx), order=1, mode="constant", cval=0.0)
    out = np.where(w > 0.999, num / np.maximum(w, 1e-9), np.nan) + dz
    return out.astype(np.float32)

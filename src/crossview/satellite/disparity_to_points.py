"""Rectified disparities back to 3D: RPC triangulation of every valid left pixel.

Exact Gauss-Newton on two RPCs costs ~10 µs a point, and a tile has a million.
But over one tile the map (x, y, d) -> (lon, lat, h) is smooth — the two affine
cameras of the rectification already explain it to a twentieth of a pixel — so
it is triangulated exactly (the tie points' solver, bias-corrected RPCs) on a
lattice of (x, y, d) nodes and interpolated trilinearly between them; a test holds
the interpolation within a centimetre of the exact solution. The reprojection
residual of the rays' intersection is interpolated the same way and kept per
point: where it exceeds a pixel the rays miss each other and the match is dropped.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from crossview.geometry.rpc import RPCModel
from crossview.satellite.rectify import TileRectification, apply_affine
from crossview.satellite.rpc_adjust import triangulate


@dataclass(frozen=True)
class DensePoints:
    lon: np.ndarray
    lat: np.ndarray
    h: np.ndarray
    residual_px: np.ndarray
    x: np.ndarray       # left rectified pixel of each point
    y: np.ndarray


def triangulate_exact(rect: TileRectification, x: np.ndarray, y: np.ndarray, d: np.ndarray, left: RPCModel,
                      right: RPCModel, iterations: int = 4):
    ul, vl = apply_affine(rect.left_source(), x, y)
    ur, vr = apply_affine(rect.right_source(), x + d, y)
    guess = np.c_[x, y, d, np.ones_like(x)] @ rect.world_from_rect.T
    obs = np.stack([np.c_[ul, vl], np.c_[ur, vr]])
    return triangulate([left, right], obs, iterations=iterations, initial=guess)


def _axis(lo: float, hi: float, step: float) -> np.ndarray:
    n = max(2, int(np.ceil((hi - lo) / step)) + 1)
    return np.linspace(lo, hi, n)


def disparity_points(rect: TileRectification, disparity: np.ndarray, left: RPCModel, right: RPCModel, *,
                     xy_step_px: float = 128.0, d_step_px: float = 16.0) -> DensePoints:
    yy, xx = np.nonzero(np.isfinite(disparity))
    d = disparity[yy, xx].astype(np.float64)
    x = xx.astype(np.float64)
    y = yy.astype(np.float64)
    if x.size == 0:
        e = np.zeros(0)
        return DensePoints(e, e, e, e, e, e)
    ax = (_axis(0, rect.height - 1, xy_step_px), _axis(0, rect.width - 1, xy_step_px),
          _axis(min(rect.d_min, d.min()), max(rect.d_max, d.max()), d_step_px))
    Y, X, D = np.meshgrid(*ax, indexing="ij")
    t = triangulate_exact(rect, X.ravel(), Y.ravel(), D.ravel(), left, right)
    q = np.c_[y, x, d]
    out = [RegularGridInterpolator(ax, v.reshape(X.shape))(q) for v in (t.lon, t.lat, t.h, t.residual_px)]
    return DensePoints(out[0], out[1], out[2], out[3], x, y)

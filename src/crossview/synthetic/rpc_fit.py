"""Terrain-independent RPC fitting (Tao & Hu 2001) to any ground-to-image function.

The synthetic scenes render satellite views through a physical camera (a far
perspective frame or a push-broom), but the pipeline only ever sees RPCs, as
with real imagery. `fit_rpc` turns the physical model into an `RPCModel`:

1. sample a 3D grid over the (lon, lat, h) volume and project it;
2. normalise ground and image coordinates to [-1, 1] on that grid;
3. linearise ``r = Num(P, L, H) / Den(P, L, H)`` into ``Num - r * Den = 0``
   with the constant of ``Den`` fixed to 1: 39 unknowns per image coordinate;
4. solve it by least squares, Tikhonov-regularised on the denominator, and
   reweight each equation by ``1 / Den`` (``1 / Den²`` in the normal equations)
   from the previous solution, so the residual minimised becomes the true
   image-space error rather than the error scaled by the denominator;
5. measure the error on a denser check grid staggered against the fitting
   nodes, so it is an interpolation error, not a fitting residual.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

# The monomials must come in exactly the order RPCModel evaluates them.
from crossview.geometry.rpc import RPCModel, _terms

Projector = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class RpcFit:
    """A fitted model and its error against the source camera on the check grid.

    `rms_px` and `max_px` are over the Euclidean (col, row) error in pixels.
    """

    model: RPCModel
    rms_px: float
    max_px: float


def _grid(lon_range, lat_range, h_range, n_xy: int, n_h: int, staggered: bool):
    """Lattice over the volume; `staggered` puts nodes halfway between those of a
    twice-as-fine lattice, so no node coincides with the fitting grid's."""

    def axis(lo, hi, n):
        if staggered:
            m = 2 * (n - 1)
            return lo + (hi - lo) * (np.arange(m) + 0.5) / m
        return np.linspace(lo, hi, n)

    lon, lat, h = np.meshgrid(axis(*lon_range, n_xy), axis(*lat_range, n_xy), axis(*h_range, n_h),
                              indexing="ij")
    return lon.ravel(), lat.ravel(), h.ravel()


def _project(project: Projector, lon, lat, h):
    col, row = project(lon, lat, h)
    col = np.asarray(col, np.float64).reshape(lon.shape)
    row = np.asarray(row, np.float64).reshape(lon.shape)
    if not (np.isfinite(col).all() and np.isfinite(row).all()):
        raise ValueError("the camera returned non-finite pixels inside the fitting volume")
    return col, row


def _solve_ratio(T: np.ndarray, r: np.ndarray, reg: float, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """num, den (20 each, den[0] = 1) with r ≈ (num @ T) / (den @ T)."""
    n = T.shape[1]
    # Design for [num (20), den[1:] (19)]: num·T - r·den'·T' = r.
    A = np.concatenate([T.T, -r[:, None] * T[1:].T], axis=1)
    # Only the denominator is damped: the rank defect is the common factor that
    # numerator and denominator can share, and pulling Den towards 1 resolves it
    # without shrinking the well-determined numerator (which would bias the fit).
    # The rows below are the normal equations' (AᵀWA + reg·I) of Tao & Hu, solved
    # as an augmented system because forming AᵀWA squares the condition number.
    ridge = np.sqrt(reg) * np.eye(A.shape[1])[20:]
    w = np.ones(n)
    x = np.zeros(A.shape[1])
    for _ in range(max_iter):
        Aw = A * w[:, None]
        bw = r * w
        x_new = np.linalg.lstsq(np.vstack([Aw, ridge]), np.concatenate([bw, np.zeros(len(ridge))]),
                                rcond=None)[0]
        den = 1.0 + x_new[20:] @ T[1:]
        if np.any(den <= 0):
            raise ValueError("the fitted RPC denominator changes sign inside the volume")
        done = np.max(np.abs(x_new - x)) < 1e-13 * max(1.0, np.max(np.abs(x_new)))
        x = x_new
        w = 1.0 / den
        if done:
            break
    return x[:20].copy(), np.concatenate([[1.0], x[20:]])


def fit_rpc(project: Projector, lon_range: tuple[float, float], lat_range: tuple[float, float],
            h_range: tuple[float, float], *, n_xy: int = 21, n_h: int = 9, reg: float = 1e-10,
            max_iter: int = 10) -> RpcFit:
    """Fit an RPC00B model to `project(lon, lat, h) -> (col, row)` over a volume.

    `project` takes and returns flat float arrays (degrees, metres above the
    ellipsoid, crossview pixels). `n_xy` x `n_xy` x `n_h` nodes are fitted (at
    least 4 heights, or the cubic height terms are unconstrained). `reg` is the
    Tikhonov weight on the 19 free denominator coefficients that keeps the
    39-unknown systems solvable when the camera is nearly affine and numerator
    and denominator could share factors. From orbit the default costs < 1e-8 px;
    it holds back the strong denominators of a close camera (about 1e-3 px at
    2 km range, 0.005 px at 1 km), where reg=0 fits to ~1e-6 px.
    """
    (lon0, lon1), (lat0, lat1), (h0, h1) = (tuple(map(float, r)) for r in (lon_range, lat_range, h_range))
    if not (lon1 > lon0 and lat1 > lat0 and h1 > h0):
        raise ValueError("each range must be (low, high) with high > low")
    if n_xy < 4 or n_h < 4:
        raise ValueError("a cubic RPC needs at least 4 nodes along each axis")
    if reg < 0:
        raise ValueError("reg must be >= 0")

    lon, lat, h = _grid(lon_range, lat_range, h_range, n_xy, n_h, staggered=False)
    col, row = _project(project, lon, lat, h)

    lon_off, lat_off, h_off = (lon0 + lon1) / 2, (lat0 + lat1) / 2, (h0 + h1) / 2
    lon_s, lat_s, h_s = (lon1 - lon0) / 2, (lat1 - lat0) / 2, (h1 - h0) / 2
    samp_off, line_off = (col.max() + col.min()) / 2, (row.max() + row.min()) / 2
    samp_s, line_s = (col.max() - col.min()) / 2, (row.max() - row.min()) / 2
    if samp_s == 0 or line_s == 0:
        raise ValueError("the camera maps the volume onto a line or a point")

    T = _terms((lon - lon_off) / lon_s, (lat - lat_off) / lat_s, (h - h_off) / h_s)
    line_num, line_den = _solve_ratio(T, (row - line_off) / line_s, reg, max_iter)
    samp_num, samp_den = _solve_ratio(T, (col - samp_off) / samp_s, reg, max_iter)
    model = RPCModel(line_off, samp_off, lat_off, lon_off, h_off, line_s, samp_s, lat_s, lon_s, h_s,
                     line_num, line_den, samp_num, samp_den)

    clon, clat, ch = _grid(lon_range, lat_range, h_range, n_xy, n_h, staggered=True)
    ccol, crow = _project(project, clon, clat, ch)
    fcol, frow = model.project(clon, clat, ch)
    err = np.hypot(fcol - ccol, frow - crow)
    return RpcFit(model, float(np.sqrt(np.mean(err ** 2))), float(err.max()))

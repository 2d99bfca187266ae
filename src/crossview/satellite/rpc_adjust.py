"""RPC triangulation and relative orientation by image-space bias correction.

Triangulation: for each tie point, the (lon, lat, h) whose projections through all
observing RPCs are closest to the observations (Gauss-Newton in the normalised
coordinates of the first RPC, vectorised over points, numeric Jacobian).

Relative orientation (seed 3.1, as in RPC stereo processors): the RPCs of one
acquisition are consistent up to a small image-space error, so each image but a
reference gets a correction obs = A @ RPC(X) + b (shift: A = I), estimated jointly
with the tie points by alternating triangulation and a robust fit of the corrections.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from crossview.geometry.rpc import RPCModel


@dataclass(frozen=True)
class Triangulation:
    lon: np.ndarray
    lat: np.ndarray
    h: np.ndarray
    residual_px: np.ndarray      # RMS over the point's observations
    n_views: np.ndarray


def _project_all(rpcs: list[RPCModel], lon, lat, h) -> np.ndarray:
    return np.stack([np.stack(r.project(lon, lat, h), axis=-1) for r in rpcs])   # (K, n, 2)


def _initial_height(rpcs: list[RPCModel], obs: np.ndarray, valid: np.ndarray, steps: int = 41) -> np.ndarray:
    """Per point, the height on a grid whose localisation in the first observing image
    reprojects best into the others: a robust start for Gauss-Newton."""
    K, n, _ = obs.shape
    first = np.argmax(valid, axis=0)
    r0 = rpcs[0]
    hs = np.linspace(r0.height_off - r0.height_scale, r0.height_off + r0.height_scale, steps)
    best = np.full(n, np.inf)
    best_h = np.full(n, r0.height_off)
    for h in hs:
        lon = np.empty(n)
        lat = np.empty(n)
        for k in range(K):
            sel = first == k
            if sel.any():
                lon[sel], lat[sel] = rpcs[k].localize(obs[k, sel, 0], obs[k, sel, 1], np.full(sel.sum(), h))
        pred = _project_all(rpcs, lon, lat, np.full(n, h))
        err = np.where(valid, np.sum((pred - obs) ** 2, axis=-1), 0.0).sum(0)
        better = err < best
        best[better] = err[better]
        best_h[better] = h
    return best_h


def triangulate(rpcs: list[RPCModel], obs: np.ndarray, *, iterations: int = 10,
                initial: np.ndarray | None = None) -> Triangulation:
    """obs (K, n, 2) pixel observations, NaN where an image does not see the point.
    `initial` (n, 3) lon/lat/h skips the height search (dense matching has a good guess)."""
    obs = np.asarray(obs, np.float64)
    K, n, _ = obs.shape
    valid = np.all(np.isfinite(obs), axis=-1)
    nv = valid.sum(0)
    r0 = rpcs[0]
    scale = np.array([r0.lon_scale, r0.lat_scale, r0.height_scale])
    if initial is not None:
        x = np.asarray(initial, np.float64).copy()
    else:
        h = _initial_height(rpcs, np.where(valid[..., None], obs, 0.0), valid)
        first = np.argmax(valid, axis=0)
        lon = np.empty(n)
        lat = np.empty(n)
        for k in range(K):
            sel = first == k
            if sel.any():
                lon[sel], lat[sel] = rpcs[k].localize(obs[k, sel, 0], obs[k, sel, 1], h[sel])
        x = np.stack([lon, lat, h], axis=1)
    o = np.where(valid[..., None], obs, 0.0)
    for _ in range(iterations):
        both = [r.project_with_jacobian(*x.T) for r in rpcs]
        pred = np.stack([b[0] for b in both])
        res = np.where(valid[..., None], o - pred, 0.0)                # (K, n, 2)
        J = np.where(valid[..., None, None], np.stack([b[1] for b in both]), 0.0)
        JtJ = np.einsum("knai,knaj->nij", J, J) + np.eye(3) * 1e-12
        Jtr = np.einsum("knai,kna->ni", J, res)
        step = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        x = x + step
        if np.max(np.abs(step / scale)) < 1e-10:
            break
    pred = _project_all(rpcs, *x.T)
    sq = np.where(valid, np.sum((obs - pred) ** 2, axis=-1), 0.0).sum(0)
    rms = np.sqrt(sq / np.maximum(nv, 1))
    rms[nv < 2] = np.nan
    return Triangulation(x[:, 0], x[:, 1], x[:, 2], rms, nv)


@dataclass(frozen=True)
class BiasCorrection:
    A: list[np.ndarray]             # per image 2x2
    b: list[np.ndarray]             # per image 2
    residual_before_px: float       # RMS tie-point reprojection residual, inliers
    residual_after_px: float
    n_points: int
    n_inliers: int

    def apply(self, rpcs: list[RPCModel]) -> list[RPCModel]:
        return [r.with_bias(A, b) for r, A, b in zip(rpcs, self.A, self.b)]


def _rms(t: Triangulation, keep: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(t.residual_px[keep] ** 2))) if keep.any() else float("nan")


def ground_jacobians(rpcs: list[RPCModel], lon: float, lat: float, h: float) -> np.ndarray:
    """(K, 2, 3) pixel motion per unit (lon, lat, h) of a ground point, per image."""
    x = np.array([lon, lat, h], np.float64)
    r0 = rpcs[0]
    steps = np.array([r0.lon_scale, r0.lat_scale, r0.height_scale]) * 1e-6
    base = _project_all(rpcs, *x[:, None])[:, 0]
    J = np.empty((len(rpcs), 2, 3))
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = steps[j]
        J[:, :, j] = (_project_all(rpcs, *(x + dx)[:, None])[:, 0] - base) / steps[j]
    return J


def gauge_residual(shifts: list[np.ndarray], J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove from per-image shifts what a common ground displacement explains:
    min over d of sum_k |s_k + J_k d|^2. Returns (the remaining shifts, d)."""
    S = np.concatenate([np.asarray(s, np.float64) for s in shifts])
    M = J.reshape(-1, 3)
    d, *_ = np.linalg.lstsq(M, -S, rcond=None)
    return (S + M @ d).reshape(-1, 2), d


def _bundle_shifts(rpcs: list[RPCModel], obs: np.ndarray, valid: np.ndarray, x: np.ndarray, reference: int,
                   iterations: int, huber_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint Gauss-Newton on tie points (lon, lat, h) and per-image shifts, the points
    eliminated by the Schur complement (each has its own 3x3 block), Huber-weighted.
    Returns (points (n, 3), shifts (K, 2), per-observation weights (K, n))."""
    K, n, _ = obs.shape
    r0 = rpcs[0]
    scale = np.array([r0.lon_scale, r0.lat_scale, r0.height_scale])
    b = np.zeros((K, 2))
    o = np.where(valid[..., None], obs, 0.0)
    free = [k for k in range(K) if k != reference]
    w = valid.astype(np.float64)
    for _ in range(iterations):
        pred = _project_all(rpcs, *x.T) + b[:, None, :]
        r = np.where(valid[..., None], o - pred, 0.0)
        e = np.linalg.norm(r, axis=-1)
        w = np.where(valid, np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12)), 0.0)
        J = np.empty((K, n, 2, 3))
        for j in range(3):
            dx = np.zeros(3)
            dx[j] = 1e-6 * scale[j]
            J[..., j] = (_project_all(rpcs, *(x + dx).T) + b[:, None, :] - pred) / dx[j]
        Jw = J * w[..., None, None]
        V = np.einsum("knai,knaj->nij", Jw, J) + np.eye(3) * 1e-9 * np.diag(1 / scale ** 2)[None]
        gX = np.einsum("knai,kna->ni", Jw, r)
        Vinv = np.linalg.inv(V)
        # bias block: d pred / d b_k = I for every observation of image k
        U = np.zeros((K, 2, K, 2))
        for k in range(K):
            U[k, :, k, :] = np.eye(2) * w[k].sum()
        WV = np.einsum("knai,nij->knaj", Jw, Vinv)                         # W_kj V_j^-1
        S = U - np.einsum("knaj,lnbj->kalb", WV, Jw)
        gb = np.einsum("kn,kna->ka", w, r) - np.einsum("knaj,nj->ka", WV, gX)
        Sf = S[free][:, :, free].reshape(2 * len(free), 2 * len(free))
        db = np.zeros((K, 2))
        db[free] = np.linalg.solve(Sf + np.eye(len(Sf)) * 1e-9, gb[free].reshape(-1)).reshape(-1, 2)
        dX = np.einsum("nij,nj->ni", Vinv, gX - np.einsum("knai,ka->ni", Jw, db))
        x = x + dX
        b = b + db
        if np.abs(db).max() < 1e-4 and np.max(np.abs(dX / scale)) < 1e-9:
            break
    return x, b, w


def estimate_bias(rpcs: list[RPCModel], obs: np.ndarray, *, reference: int = 0,
                  model: Literal["shift", "affine"] = "shift", iterations: int = 15,
                  outlier_px: float = 3.0, gauge: Literal["min_norm", "reference"] = "min_norm"
                  ) -> BiasCorrection:
    """Jointly estimate per-image corrections and tie points (a small bundle adjustment).

    Tie points fix the corrections only up to a common ground displacement (moving
    every point along the reference's rays changes nothing the images see). The
    solve holds the reference fixed; gauge="min_norm" then spreads the corrections so
    their total size is least — with independent biases per image that is also the
    best guess of the absolute position — while "reference" leaves it uncorrected.
    """
    K = len(rpcs)
    obs = np.asarray(obs, np.float64)
    valid = np.all(np.isfinite(obs), axis=-1)
    first = triangulate(rpcs, obs)
    use = (first.n_views >= 2) & np.isfinite(first.residual_px)
    x0 = np.stack([first.lon, first.lat, first.h], axis=1)[use]
    v = valid[:, use]
    # two rounds: the second without the observations the first found to be blunders
    x, b, w = _bundle_shifts(rpcs, obs[:, use], v, x0, reference, iterations, huber_px=1.0)
    pred = _project_all(rpcs, *x.T) + b[:, None, :]
    err = np.linalg.norm(np.where(v[..., None], obs[:, use] - pred, 0.0), axis=-1)
    v = v & (err < outlier_px)
    enough = v.sum(0) >= 2
    x, b, w = _bundle_shifts(rpcs, obs[:, use][:, enough], v[:, enough], x[enough], reference, iterations,
                             huber_px=1.0)
    A = [np.eye(2) for _ in range(K)]
    bl = [b[k].copy() for k in range(K)]
    if model == "affine":
        pts = x
        for k in range(K):
            sel = v[k, enough]
            if k == reference or sel.sum() < 6:
                continue
            raw = np.stack(rpcs[k].project(*pts[sel].T), axis=-1)
            M = np.c_[raw, np.ones(len(raw))]
            sol, *_ = np.linalg.lstsq(M, obs[k, use][enough][sel], rcond=None)
            A[k], bl[k] = sol[:2].T, sol[2]
    if gauge == "min_norm":
        J = ground_jacobians(rpcs, *np.median(x, axis=0))
        spread, _ = gauge_residual(bl, J)
        bl = [spread[k] for k in range(K)]
    corrected = [r.with_bias(A[k], bl[k]) for k, r in enumerate(rpcs)]
    t = triangulate(corrected, obs)
    # final inliers: a robust 3-sigma rule on the residuals (mismatched SIFT pairs that
    # passed RANSAC are off by pixels, good ones by a fraction of one)
    med = np.nanmedian(t.residual_px[t.n_views >= 2])
    keep = (t.n_views >= 2) & (t.residual_px < max(0.5, 3 * 1.4826 * med))
    # before and after on the same (final) inliers, so the numbers compare
    return BiasCorrection(A, bl, _rms(first, keep), _rms(t, keep), int((t.n_views >= 2).sum()), int(keep.sum()))

"""Point-to-plane ICP, the baseline beside the boundary registration (seed Figure 13).

One rigid correction of the whole ground cloud from the coarse start: nearest
target points (cKDTree), a Gauss-Newton step on the linearised point-to-plane
error (small-angle rotation), pairs beyond a distance gate ignored, the gate
shrinking as the fit settles. No drift model: that is what the baseline lacks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from crossview.geometry.transforms import SE3, rotation_from_axis_angle


@dataclass(frozen=True)
class IcpResult:
    transform: SE3          # target_from_source correction (applied after the coarse start)
    rmse_m: float           # point-to-plane RMS of the final inlier pairs
    inliers: int
    iterations: int


def point_to_plane(src: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray, *, max_distance_m: float = 5.0,
                   min_distance_m: float = 0.5, iterations: int = 30, tol: float = 1e-5) -> IcpResult:
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    nrm = np.asarray(dst_normals, np.float64)
    # Work about the source centroid: rotations about a point 10^5 m away are ill-conditioned.
    mu = src.mean(axis=0)
    tree = cKDTree(dst - mu)
    p0 = src - mu
    R, t = np.eye(3), np.zeros(3)
    gate = max_distance_m
    rmse, n_in, it = np.inf, 0, 0
    for it in range(1, iterations + 1):
        p = p0 @ R.T + t
        d, j = tree.query(p, distance_upper_bound=gate, workers=-1)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        q, n, pp = dst[j[ok]] - mu, nrm[j[ok]], p[ok]
        r = np.einsum("ij,ij->i", pp - q, n)
        # Tukey-like trimming in the normal direction keeps wrong-surface pairs out.
        s = max(1.4826 * np.median(np.abs(r)), 0.05)
        w = (np.abs(r) < 3 * s).astype(np.float64)
        A = np.hstack([np.cross(pp, n), n])
        H = (A * w[:, None]).T @ A + 1e-9 * np.eye(6)
        x = np.linalg.solve(H, -(A * w[:, None]).T @ r)
        dR = rotation_from_axis_angle(x[:3])
        R, t = dR @ R, dR @ t + x[3:]
        rmse = float(np.sqrt(np.sum(w * r * r) / max(w.sum(), 1)))
        n_in = int(w.sum())
        gate = max(min_distance_m, min(gate, 3 * max(rmse, 0.1)))
        if np.linalg.norm(x) < tol:
            break
    # x' = R (x - mu) + t + mu
    return IcpResult(SE3(R, t + mu - R @ mu), rmse, n_in, it)

"""Smooth similarities along a trajectory's arc length: the registration's per-camera
transforms from the per-segment ones (seed 3.3.4's "transformed poses"), and the
ground stage's drift warp onto a GPS track (`ground.gps_prior`).

The ground reconstruction drifts along the path, so one similarity cannot fit it
all: each registered segment's Sim2 holds where the segment is.

PathWarp, the first estimate: a segment is anchored at an arc length and every
camera gets a Gaussian blend (in arc length) of the anchors' transforms, done on
what the transforms do at the camera (its mapped position, rotation angle, log
scale), not on raw translation vectors, which for map coordinates hundreds of
kilometres from the origin would swing with any rotation. It serves the
neighbour-consistency check and the start of the per-segment re-fits.

SmoothWarp, the final one: a Sim2 piecewise linear in arc length, fitted by least
squares to the accepted segments' points (each at its own camera's arc length)
with a smoothness prior, robust by segment, then polished on the distance map.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from crossview.geometry.transforms import Sim2, rot2


def arc_length(centres: np.ndarray) -> np.ndarray:
    """Cumulative path length at each trajectory position."""
    c = np.asarray(centres, np.float64)
    if len(c) == 0:
        return np.zeros(0)
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]


def nearest_arc(points_xy: np.ndarray, path_xy: np.ndarray, path_s: np.ndarray) -> np.ndarray:
    """Arc length of the trajectory position nearest each point (plan distance)."""
    _, j = cKDTree(np.asarray(path_xy, np.float64)).query(np.asarray(points_xy, np.float64).reshape(-1, 2))
    return path_s[np.asarray(j)]


def gaussian_weights(s_query: np.ndarray, s_anchor: np.ndarray, sigma: float, mass: np.ndarray) -> np.ndarray:
    """(q, k) normalised kernel weights; far from every anchor the nearest one takes over
    (the kernel underflows there, and a constant extrapolation is what is left)."""
    d = (np.asarray(s_query, np.float64)[:, None] - np.asarray(s_anchor, np.float64)[None, :]) / sigma
    logw = -0.5 * d * d + np.log(np.maximum(mass, 1e-12))[None, :]
    logw -= logw.max(axis=1, keepdims=True)
    w = np.exp(logw)
    return w / w.sum(axis=1, keepdims=True)


def smooth_along(s_query: np.ndarray, s_samples: np.ndarray, values: np.ndarray, mass: np.ndarray,
                 sigma: float) -> np.ndarray:
    """Kernel-weighted mean of scalar samples at arc lengths s_samples, evaluated at s_query."""
    if len(s_samples) == 0:
        return np.zeros(len(s_query))
    return gaussian_weights(s_query, s_samples, sigma, mass) @ np.asarray(values, np.float64)


@dataclass(frozen=True)
class PathWarp:
    """Anchored Sim2s (levelled ground xy -> map xy) blended along the trajectory."""

    s: np.ndarray              # (k,) arc length of each anchor
    transforms: list[Sim2]
    mass: np.ndarray           # (k,) anchor weight (boundary cells of its segment)
    sigma_m: float

    def __post_init__(self):
        if len(self.transforms) == 0:
            raise ValueError("a path warp needs at least one anchored transform")

    def weights(self, s_query: np.ndarray) -> np.ndarray:
        """(q, k) convex weights: the anchors are first smoothed among themselves with
        the Gaussian (nearby anchors average out their noise), then interpolated
        linearly in arc length between consecutive anchors (constant beyond the ends),
        so sparse anchors give a gradual change rather than a kernel's step."""
        A = gaussian_weights(self.s, self.s, self.sigma_m, self.mass)
        order = np.argsort(self.s, kind="stable")
        ss = self.s[order]
        q = np.clip(np.asarray(s_query, np.float64), ss[0], ss[-1])
        L = np.zeros((len(q), len(ss)))
        if len(ss) == 1:
            L[:, 0] = 1.0
        else:
            j = np.clip(np.searchsorted(ss, q, side="right") - 1, 0, len(ss) - 2)
            span = np.maximum(ss[j + 1] - ss[j], 1e-9)
            f = np.clip((q - ss[j]) / span, 0.0, 1.0)
            rows = np.arange(len(q))
            L[rows, j] = 1.0 - f
            L[rows, j + 1] += f
        return L @ A[order]

    def at(self, s_query: np.ndarray, xy: np.ndarray) -> list[Sim2]:
        """One Sim2 per query: cameras at arc lengths s_query, levelled positions xy."""
        s_query = np.atleast_1d(np.asarray(s_query, np.float64))
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        W = self.weights(s_query)
        theta = np.array([T.theta for T in self.transforms])
        ref = theta[int(np.argmax(self.mass))]
        # Angles are averaged as offsets from one anchor: they all lie within a few
        # degrees of each other, far from the wrap-around.
        dth = (theta - ref + np.pi) % (2 * np.pi) - np.pi
        th_q = ref + W @ dth
        logs = W @ np.log([T.s for T in self.transforms])
        mapped = np.stack([T(xy) for T in self.transforms], axis=1)            # (q, k, 2)
        y = np.einsum("qk,qkd->qd", W, mapped)
        out = []
        for i in range(len(s_query)):
            s = float(np.exp(logs[i]))
            out.append(Sim2(s, float(th_q[i]), y[i] - s * rot2(th_q[i]) @ xy[i]))
        return out


def consistent_anchors(s: np.ndarray, transforms: list[Sim2], centroids: np.ndarray, mass: np.ndarray,
                       sigma_m: float, max_shift_m: float, max_angle_rad: float) -> np.ndarray:
    """Mask of anchors that agree with the blend of the others at their own centroid:
    a segment registered to the wrong building would otherwise bend the path around it.
    Leave-one-out, repeated while something is dropped; a lone anchor is kept."""
    keep = np.ones(len(transforms), bool)
    while keep.sum() > 2:
        worst, worst_score = -1, 1.0
        idx = np.flatnonzero(keep)
        for k in idx:
            others = idx[idx != k]
            warp = PathWarp(s[others], [transforms[j] for j in others], mass[others], sigma_m)
            pred = warp.at(s[k:k + 1], centroids[k:k + 1])[0]
            shift = float(np.linalg.norm(pred(centroids[k]) - transforms[k](centroids[k])))
            score = max(shift / max_shift_m, pred.angle_to(transforms[k]) / max_angle_rad)
            if score > worst_score:
                worst, worst_score = k, score
        if worst < 0:
            break
        keep[worst] = False
    return keep


def _hat(s_query: np.ndarray, nodes: np.ndarray):
    """Linear-interpolation weights of queries on sorted nodes: (index of the left node, fraction)."""
    q = np.clip(np.asarray(s_query, np.float64), nodes[0], nodes[-1])
    j = np.clip(np.searchsorted(nodes, q, side="right") - 1, 0, max(len(nodes) - 2, 0))
    if len(nodes) == 1:
        return j, np.zeros(len(q))
    return j, np.clip((q - nodes[j]) / (nodes[j + 1] - nodes[j]), 0.0, 1.0)


@dataclass(frozen=True)
class SmoothWarp:
    """A per-camera Sim2 that varies piecewise linearly in arc length:
    map_xy = A(s) (xy - origin) + u(s), with A = [[a, -b], [b, a]] (scale and rotation).
    The drift of a reconstruction makes A and u smooth in s (u'' is about twice the
    rotation drift rate: millimetres per node), whereas the mapped camera position
    follows every bend of the path; so the smoothness prior is put on A and u about
    a fixed origin near the path (which also keeps the numbers small: map
    coordinates are hundreds of kilometres from zero)."""

    nodes: np.ndarray          # (K,) arc lengths
    ab: np.ndarray             # (K, 2)
    u: np.ndarray              # (K, 2)
    origin: np.ndarray         # (2,) levelled xy

    def params(self, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j, f = _hat(s_query, self.nodes)
        k = np.minimum(j + 1, len(self.nodes) - 1)
        ab = (1 - f)[:, None] * self.ab[j] + f[:, None] * self.ab[k]
        u = (1 - f)[:, None] * self.u[j] + f[:, None] * self.u[k]
        return ab, u

    def at(self, s_query: np.ndarray) -> list[Sim2]:
        """One Sim2 per query arc length."""
        s_query = np.atleast_1d(np.asarray(s_query, np.float64))
        ab, u = self.params(s_query)
        out = []
        for i in range(len(s_query)):
            s = float(np.hypot(*ab[i]))
            th = float(np.arctan2(ab[i, 1], ab[i, 0]))
            out.append(Sim2(s, th, u[i] - s * rot2(th) @ self.origin))
        return out

    def apply(self, s: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Map points xy seen from cameras at arc lengths s."""
        ab, u = self.params(s)
        d = np.asarray(xy, np.float64) - self.origin
        return np.stack([ab[:, 0] * d[:, 0] - ab[:, 1] * d[:, 1] + u[:, 0],
                         ab[:, 1] * d[:, 0] + ab[:, 0] * d[:, 1] + u[:, 1]], axis=1)


def fit_smooth_warp(s: np.ndarray, origin: np.ndarray, xy: np.ndarray, target: np.ndarray, group: np.ndarray,
                    length: float, *, spacing_m: float, smoothness: float, inlier_m: float, reject_m: float,
                    group_weight: np.ndarray | None = None, translation_prior: float = 0.3,
                    rounds: int = 4) -> tuple[SmoothWarp, np.ndarray]:
    """Least-squares SmoothWarp (about origin) taking points xy, seen from cameras at
    arc lengths s, onto target, with a second-difference prior on the node
    parameters: the drift of a reconstruction is smooth along its path, so a wrong
    or noisy segment cannot kink the path on its own, and between or beyond the
    segments the warp continues linearly rather than jumping. The prior is in metres
    (A's differences times spacing_m) and scaled with the data per node, so
    `smoothness` does not depend on how many points there are. Robust by groups
    (segments): a group whose mean residual exceeds inlier_m is down-weighted,
    beyond reject_m dropped; group_weight (G,), in the order of the sorted group
    ids, scales each group on top. Returns the warp and the (G,) mask of kept groups."""
    from scipy.sparse import block_diag, coo_matrix, vstack

    s = np.asarray(s, np.float64)
    origin = np.asarray(origin, np.float64).reshape(2)
    d = np.asarray(xy, np.float64) - origin
    target = np.asarray(target, np.float64)
    k = max(2, int(np.ceil(length / spacing_m)) + 1)
    nodes = np.linspace(0.0, max(length, 1e-6), k)
    j, f = _hat(s, nodes)
    n = len(s)
    # Unknown vector: [a_0..a_K, b_0..b_K, ux_0..ux_K, uy_0..uy_K].
    rows, cols, vals = [], [], []
    r = np.arange(n)
    for node, wgt in ((j, 1 - f), (np.minimum(j + 1, k - 1), f)):
        # x row: a dx - b dy + ux ; y row: b dx + a dy + uy
        rows += [2 * r, 2 * r, 2 * r, 2 * r + 1, 2 * r + 1, 2 * r + 1]
        cols += [node, k + node, 2 * k + node, k + node, node, 3 * k + node]
        vals += [wgt * d[:, 0], -wgt * d[:, 1], wgt, wgt * d[:, 0], wgt * d[:, 1], wgt]
    Adata = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(2 * n, 4 * k)).tocsr()
    # Second differences (and a faint first-difference term so a stretch seen
    # from a single place still has a defined slope).
    i2 = np.arange(k - 2)
    D2 = coo_matrix((np.tile([1.0, -2.0, 1.0], k - 2), (np.repeat(i2, 3), (i2[:, None] + [0, 1, 2]).ravel())),
                    shape=(k - 2, k))
    i1 = np.arange(k - 1)
    D1 = coo_matrix((np.tile([1.0, -1.0], k - 1), (np.repeat(i1, 2), (i1[:, None] + [0, 1]).ravel())),
                    shape=(k - 1, k))
    # u'' is not zero under a drift (about the rotation drift rate times the path
    # direction) while A'' is, so u's prior is the weaker one: at equal weights it
    # bends the rotation to keep u straight.
    scale = np.array([spacing_m, spacing_m, translation_prior, translation_prior])
    prior = vstack([block_diag([D2 * sc for sc in scale]), 0.01 * block_diag([D1 * sc for sc in scale])]).tocsr()
    # Targets are UTM, hundreds of kilometres out: solved about their mean.
    mu = target.mean(axis=0) if n else np.zeros(2)
    bdata = (target - mu).reshape(-1)
    groups, ginv = np.unique(group, return_inverse=True)
    base = np.ones(len(groups)) if group_weight is None else np.asarray(group_weight, np.float64)
    gw = np.ones(len(groups))
    P = (prior.T @ prior).toarray()
    x = np.zeros(4 * k)
    x[:k] = 1.0
    for _ in range(rounds):
        w = np.repeat((gw * base)[ginv], 2)
        lam = smoothness * smoothness * max(w.sum() / 2, 1.0) / k
        Aw = Adata.multiply(w[:, None]).tocsr()
        N = (Adata.T @ Aw).toarray() + lam * P
        x = np.linalg.solve(N + 1e-9 * np.eye(4 * k), Aw.T @ bdata)
        res = np.linalg.norm((Adata @ x - bdata).reshape(-1, 2), axis=1)
        gres = np.bincount(ginv, res, len(groups)) / np.maximum(np.bincount(ginv, minlength=len(groups)), 1)
        new = np.where(gres <= inlier_m, 1.0, inlier_m / np.maximum(gres, 1e-9))
        new[gres > reject_m] = 0.0
        if not new.any() or np.allclose(new, gw):
            break
        gw = new
    x0 = x
    x0[2 * k:3 * k] += mu[0]
    x0[3 * k:] += mu[1]
    warp = SmoothWarp(nodes, np.stack([x0[:k], x0[k:2 * k]], 1), np.stack([x0[2 * k:3 * k], x0[3 * k:]], 1), origin)
    return warp, gw > 0

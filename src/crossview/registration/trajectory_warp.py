"""Per-camera transforms from the per-segment ones (seed 3.3.4's "transformed poses").

The ground reconstruction drifts along the path, so one similarity cannot fit it
all: each registered segment's Sim2 holds where the segment is. A segment is
anchored at the arc length of the trajectory position nearest its centroid, and
every camera gets a Gaussian blend (in arc length) of the anchors' transforms.
A blend is done on what the transforms do at the camera (its mapped position,
rotation angle, log scale), not on raw translation vectors, which for map
coordinates hundreds of kilometres from the origin would swing with any rotation.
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

"""Global registration (seed 3.3.3): an MRF over the ground building segments whose
labels are the local hypotheses, Eq. 1

    E(T) = sum_B D(B, T_B) + sum_{B_i B_j} V(T_Bi, T_Bj),

with the data term of Eq. 2 (points of B and its k adjacent segments farther than
d_th from the over-view boundaries after the transform) and the smoothness of
Eqs. 3-4 (p1 = 2h for similar transforms, p2 = (|dtheta|/theta_th + |dt|/t_th) h
otherwise, h = 1/100 of the ground boundary points), minimised by alpha-expansion
with s-t min cuts (PyMaxflow).

The label set is the pool of every segment's hypotheses: a segment whose own best
hypothesis is wrong can take a neighbour's, which is what the smoothness term is for.
"""
from __future__ import annotations

from dataclasses import dataclass

import maxflow
import numba
import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Labels:
    """Candidate transforms y = R(theta) x + b (levelled ground xy -> map xy)."""

    theta: np.ndarray      # (L,)
    b: np.ndarray          # (L, 2)

    def __len__(self) -> int:
        return len(self.theta)

    def apply(self, k: int, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.theta[k]), np.sin(self.theta[k])
        return xy @ np.array([[c, s], [-s, c]]) + self.b[k]


@dataclass(frozen=True)
class MrfParams:
    k_adjacent: int = 3
    d_th_m: float = 1.0
    theta_th_rad: float = np.radians(10.0)
    t_th_m: float = 100.0
    p1_factor: float = 2.0
    h_fraction: float = 0.01


def adjacency(centroids: np.ndarray, k: int) -> tuple[list[np.ndarray], np.ndarray]:
    """For each segment its k adjacent segments including itself (barycentre distance),
    and the undirected MRF edges: each segment to its k - 1 nearest others, plus the
    minimum spanning tree of the barycentres so that no cluster of segments is cut
    off from the smoothness of the rest (a detached cluster can agree on a wrong
    transform among itself)."""
    n = len(centroids)
    kk = int(min(max(k, 1), n))
    _, idx = cKDTree(centroids).query(centroids, k=kk)
    idx = np.asarray(idx).reshape(n, kk)
    groups = [np.unique(np.r_[i, row]) for i, row in enumerate(idx)]
    pairs = {(min(i, j), max(i, j)) for i, row in enumerate(idx) for j in row if j != i}
    if n > 1:
        from scipy.sparse.csgraph import minimum_spanning_tree
        from scipy.spatial.distance import cdist

        mst = minimum_spanning_tree(cdist(centroids, centroids) + 1e-9).tocoo()
        pairs |= {(int(min(a, b)), int(max(a, b))) for a, b in zip(mst.row, mst.col)}
    edges = np.array(sorted(pairs), np.int64).reshape(-1, 2)
    return groups, edges


@numba.njit(cache=True, parallel=True)
def _outlier_counts(P, starts, theta, b, dist, x0, y0, gsd, d_th):
    """counts[g, l] = points of group g farther than d_th from a boundary under label l."""
    ng = len(starts) - 1
    nl = len(theta)
    h, w = dist.shape
    out = np.zeros((ng, nl))
    for l in numba.prange(nl):
        ct, st = np.cos(theta[l]), np.sin(theta[l])
        for g in range(ng):
            cnt = 0
            for i in range(starts[g], starts[g + 1]):
                px = ct * P[i, 0] - st * P[i, 1] + b[l, 0]
                py = st * P[i, 0] + ct * P[i, 1] + b[l, 1]
                c = int((px - x0) / gsd)
                r = int((py - y0) / gsd)
                if c < 0 or r < 0 or c >= w or r >= h or dist[r, c] >= d_th:
                    cnt += 1
            out[g, l] = cnt
    return out


def data_term(segments: list[np.ndarray], groups: list[np.ndarray], labels: Labels, dm, d_th: float) -> np.ndarray:
    """Eq. 2 for every (segment, label): (N, L) counts of far points over the k-adjacent group."""
    pts = [np.concatenate([segments[j] for j in g]) for g in groups]
    starts = np.r_[0, np.cumsum([len(p) for p in pts])].astype(np.int64)
    P = np.ascontiguousarray(np.concatenate(pts) if pts else np.zeros((0, 2)))
    return _outlier_counts(P, starts, np.ascontiguousarray(labels.theta, np.float64),
                           np.ascontiguousarray(labels.b, np.float64), dm.dist, dm.x0, dm.y0, dm.gsd, float(d_th))


def smoothness(labels: Labels, la: np.ndarray, lb: np.ndarray, mid: np.ndarray, h: float, p: MrfParams) -> np.ndarray:
    """Eqs. 3-4 for label pairs (la[e], lb[e]) on edges whose segments meet around mid[e].

    The translation difference is taken where the two segments are (the map images of
    their midpoint), not between the raw t vectors: with map coordinates in the
    hundreds of kilometres a 1 deg rotation difference alone moves t by kilometres."""
    dth = np.abs((labels.theta[la] - labels.theta[lb] + np.pi) % (2 * np.pi) - np.pi)
    ca, sa = np.cos(labels.theta[la]), np.sin(labels.theta[la])
    cb, sb = np.cos(labels.theta[lb]), np.sin(labels.theta[lb])
    ya = np.stack([ca * mid[:, 0] - sa * mid[:, 1], sa * mid[:, 0] + ca * mid[:, 1]], 1) + labels.b[la]
    yb = np.stack([cb * mid[:, 0] - sb * mid[:, 1], sb * mid[:, 0] + cb * mid[:, 1]], 1) + labels.b[lb]
    dt = np.linalg.norm(ya - yb, axis=1)
    similar = (dth < p.theta_th_rad) & (dt < p.t_th_m)
    v = np.where(similar, p.p1_factor * h, (dth / p.theta_th_rad + dt / p.t_th_m) * h)
    return np.where(la == lb, 0.0, v)


def energy(assign: np.ndarray, D: np.ndarray, edges: np.ndarray, mid: np.ndarray, labels: Labels, h: float,
           p: MrfParams) -> float:
    e = float(D[np.arange(len(assign)), assign].sum())
    if len(edges):
        e += float(smoothness(labels, assign[edges[:, 0]], assign[edges[:, 1]], mid, h, p).sum())
    return e


def alpha_expansion(D: np.ndarray, edges: np.ndarray, mid: np.ndarray, labels: Labels, h: float, p: MrfParams,
                    init: np.ndarray | None = None, max_sweeps: int = 5) -> tuple[np.ndarray, float]:
    """Boykov-Veksler-Zabih expansion moves, each an s-t min cut. Eq. 4's p2 can fall
    below p1, so V is not a metric and some moves are not submodular: those pairwise
    terms are truncated (Rother et al. 2005) and a move is kept only if the true
    energy drops, so the energy never increases."""
    n, L = D.shape
    assign = np.argmin(D, axis=1) if init is None else np.asarray(init, np.int64).copy()
    best = energy(assign, D, edges, mid, labels, h, p)
    for _ in range(max_sweeps):
        improved = False
        for alpha in np.argsort(D.min(axis=0)):
            if np.all(assign == alpha):
                continue
            g = maxflow.Graph[float]()
            nodes = g.add_nodes(n)
            e0 = D[np.arange(n), assign].astype(np.float64)
            e1 = D[:, alpha].astype(np.float64).copy()
            if len(edges):
                i, j = edges[:, 0], edges[:, 1]
                al = np.full(len(edges), alpha)
                A = smoothness(labels, assign[i], assign[j], mid, h, p)
                B = smoothness(labels, assign[i], al, mid, h, p)
                C = smoothness(labels, al, assign[j], mid, h, p)
                A = np.minimum(A, B + C)
                w = B + C - A
                # E = A + (C - A) x_i + (0 - C) x_j + w (1 - x_i) x_j; x = 1 takes alpha.
                np.add.at(e1, i, C - A)
                np.add.at(e1, j, -C)
                for k in range(len(edges)):
                    if w[k] > 0:
                        g.add_edge(nodes[i[k]], nodes[j[k]], float(w[k]), 0.0)
            base = np.minimum(e0, e1)
            for k in range(n):
                g.add_tedge(nodes[k], float(e1[k] - base[k]), float(e0[k] - base[k]))
            g.maxflow()
            take = np.array([g.get_segment(nodes[k]) == 1 for k in range(n)])
            if not take.any():
                continue
            cand = np.where(take, alpha, assign)
            e = energy(cand, D, edges, mid, labels, h, p)
            if e < best - 1e-9:
                assign, best, improved = cand, e, True
        if not improved:
            break
    return assign, best


@dataclass(frozen=True)
class GlobalResult:
    assign: np.ndarray          # (N,) label index per segment
    energy: float
    data: np.ndarray            # (N,) data term of the chosen labels
    h: float


def solve(segments: list[np.ndarray], centroids: np.ndarray, labels: Labels, dm, p: MrfParams,
          total_boundary_points: int | None = None) -> GlobalResult:
    """Segments' boundary points in the levelled frame -> one label per segment."""
    groups, edges = adjacency(centroids, p.k_adjacent)
    D = data_term(segments, groups, labels, dm, p.d_th_m)
    n_pts = int(total_boundary_points if total_boundary_points is not None else sum(len(s) for s in segments))
    h = p.h_fraction * n_pts
    mid = 0.5 * (centroids[edges[:, 0]] + centroids[edges[:, 1]]) if len(edges) else np.zeros((0, 2))
    assign, e = alpha_expansion(D, edges, mid, labels, h, p)
    return GlobalResult(assign, e, D[np.arange(len(assign)), assign], h)

"""View selection (base method sec. 3.1-3.2): photo-consistency outlier rejection, the
weighted data term with the orthophoto as default for up-facing faces, and a Potts
MRF over face adjacency solved by alpha-expansion graph cuts (PyMaxflow).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.texture.visibility import Candidates

DATA_PERCENTILE = 99.5   # qualities are normalised by this percentile (as mvs-texturing)
DATA_SCALE = 100.0       # data costs lie in [0, DATA_SCALE]; the Potts weight is in the same unit
UNLABELLED = -1


def face_adjacency(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pairs (m, 2) of faces sharing an edge, the shared edge's vertices (m, 2)).
    On a non-manifold edge consecutive faces around it are paired."""
    e = np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=1).reshape(-1, 2)
    e = np.sort(e, axis=1)
    owner = np.repeat(np.arange(len(faces)), 3)
    order = np.lexsort((owner, e[:, 1], e[:, 0]))
    e, owner = e[order], owner[order]
    same = (e[1:] == e[:-1]).all(axis=1) & (owner[1:] != owner[:-1])
    i = np.flatnonzero(same)
    return np.stack([owner[i], owner[i + 1]], axis=1), e[i]


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = vertices[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def photo_consistent(c: Candidates, exempt: np.ndarray, sigma: float, iterations: int = 6) -> np.ndarray:
    """Mask of the observations to keep: per face, a mean-shift (Gaussian kernel `sigma`
    on the mean colours) from the median finds the dominant colour; views farther than
    2.5 sigma from it are outliers (moving objects, occluders missing from the mesh).
    Faces seen by fewer than three views, and `exempt` observations, are kept."""
    keep = np.ones(len(c), bool)
    use = ~exempt
    idx = np.flatnonzero(use)
    if not idx.size:
        return keep
    f = c.face[idx]
    cnt = np.bincount(f, minlength=int(c.face.max()) + 1)
    test = cnt[f] >= 3
    idx, f = idx[test], f[test]
    if not idx.size:
        return keep
    col = c.colour[idx]
    mu = np.zeros((int(f.max()) + 1, 3))
    for ch in range(3):                      # per-face median per channel as the start
        order = np.lexsort((col[:, ch], f))
        fs = f[order]
        n = np.bincount(fs, minlength=len(mu))
        first = np.searchsorted(fs, np.arange(len(mu)))
        mid = np.clip(first + n // 2, 0, len(fs) - 1)
        mu[:, ch] = np.where(n > 0, col[order][mid, ch], 0.0)
    for _ in range(iterations):
        d2 = ((col - mu[f]) ** 2).sum(axis=1)
        w = np.exp(-0.5 * d2 / sigma ** 2) + 1e-12
        sw = np.bincount(f, weights=w, minlength=len(mu))
        mu = np.stack([np.bincount(f, weights=w * col[:, ch], minlength=len(mu)) for ch in range(3)], axis=1)
        mu /= np.maximum(sw, 1e-30)[:, None]
    dist = np.sqrt(((col - mu[f]) ** 2).sum(axis=1))
    out = dist > 2.5 * sigma
    # never reject every view of a face
    survivors = np.bincount(f[~out], minlength=len(mu))
    out &= survivors[f] > 0
    keep[idx[out]] = False
    return keep


def data_costs(c: Candidates, is_ortho_view: np.ndarray, up_facing: np.ndarray, ortho_weight: float
               ) -> np.ndarray:
    """Cost in [0, DATA_SCALE] of texturing each candidate's face from its view.

    Quality = gradient-magnitude integral normalised by the 99.5th percentile. On
    up-facing faces the orthophoto's quality is multiplied by `ortho_weight` (its
    resolution gap) and it is the default source: a ground view takes such a face
    only where it sees it better than the weighted orthophoto (roads next to the
    camera), never where it sees it from below the horizon of a roof."""
    q = c.quality.astype(np.float64).copy()
    ortho = is_ortho_view[c.view]
    q[ortho & up_facing[c.face]] *= ortho_weight
    ref = np.percentile(q, DATA_PERCENTILE) if len(q) else 1.0
    cost = DATA_SCALE * (1.0 - np.minimum(1.0, q / max(ref, 1e-12)))
    return cost


def best_candidates(face: np.ndarray, cost: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k cheapest candidates of every face."""
    order = np.lexsort((cost, face))
    fs = face[order]
    first = np.searchsorted(fs, fs, side="left")
    rank = np.arange(len(fs)) - first
    return order[rank < k]


@dataclass(frozen=True, eq=False)
class Labelling:
    labels: np.ndarray          # (n_faces,) view index or UNLABELLED
    energy: float
    data_energy: float
    seam_edges: int
    sweeps: int


def _energy(labels, cost_of, pairs, w) -> tuple[float, float, int]:
    lab = labels >= 0
    data = float(cost_of[lab].sum())
    a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
    seams = int(((a != b) & (a >= 0) & (b >= 0)).sum())
    return data + w * seams, data, seams


def alpha_expansion(n_faces: int, face: np.ndarray, label: np.ndarray, cost: np.ndarray, pairs: np.ndarray,
                    potts: float, max_sweeps: int = 5, seed: int = 0) -> Labelling:
    """Minimise sum_f D(f, l_f) + potts * #{adjacent f, g: l_f != l_g} over each face's
    candidate labels (Boykov et al.'s alpha-expansion; each move is an s-t min cut over
    the faces that have alpha as a candidate). Faces without candidates stay UNLABELLED
    and add nothing to the smoothness term."""
    import maxflow

    labels = np.full(n_faces, UNLABELLED, np.int64)
    cur = np.full(n_faces, np.inf)
    if not len(face):
        return Labelling(labels, 0.0, 0.0, 0, 0)
    first = best_candidates(face, cost, 1)
    labels[face[first]] = label[first]
    cur[face[first]] = cost[first]
    # face -> incident adjacency pairs (CSR)
    inc_face = np.concatenate([pairs[:, 0], pairs[:, 1]])
    inc_pair = np.concatenate([np.arange(len(pairs)), np.arange(len(pairs))])
    o = np.argsort(inc_face, kind="stable")
    inc_face, inc_pair = inc_face[o], inc_pair[o]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(inc_face, minlength=n_faces))])
    by_label = np.argsort(label, kind="stable")
    lab_sorted = label[by_label]
    uniq = np.unique(label)
    bounds = np.searchsorted(lab_sorted, uniq), np.searchsorted(lab_sorted, uniq, side="right")
    rng = np.random.default_rng(seed)
    node = np.full(n_faces, -1, np.int64)
    sweeps = 0
    if potts > 0:
        for sweeps in range(1, max_sweeps + 1):
            changed = 0
            for k in rng.permutation(len(uniq)):
                alpha = uniq[k]
                ent = by_label[bounds[0][k]:bounds[1][k]]
                fa, da = face[ent], cost[ent]
                if np.all(labels[fa] == alpha):
                    continue
                node[fa] = np.arange(len(fa))
                u0 = cur[fa].copy()                 # keep the current label
                u1 = da.copy()                      # switch to alpha
                lens = indptr[fa + 1] - indptr[fa]
                rep = np.repeat(np.arange(len(fa)), lens)
                pos = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens) + np.repeat(indptr[fa], lens)
                pr = inc_pair[pos]
                p, q = pairs[pr, 0], pairs[pr, 1]
                me = fa[rep]
                other = np.where(p == me, q, p)
                lo = labels[other]
                lm = labels[me]
                inside = node[other] >= 0
                # one end fixed (outside the move): a unary term on the moving end
                out = ~inside & (lo >= 0)
                np.add.at(u0, rep[out], potts * (lm[out] != lo[out]))
                np.add.at(u1, rep[out], potts * (alpha != lo[out]))
                # both ends move: count each pair once (from its lower node)
                both = inside & (node[me] < node[other]) & (lo >= 0)
                i, j = node[me[both]], node[other[both]]
                li, lj = lm[both], lo[both]
                A = potts * (li != lj)
                B = potts * (li != alpha)           # i keeps, j switches
                C = potts * (alpha != lj)           # i switches, j keeps
                # E = A + (C - A) x_i + (0 - C) x_j + (B + C - A) (1 - x_i) x_j
                lin_i, lin_j = C - A, -C
                np.add.at(u1, i, np.maximum(lin_i, 0)); np.add.at(u0, i, np.maximum(-lin_i, 0))
                np.add.at(u1, j, np.maximum(lin_j, 0)); np.add.at(u0, j, np.maximum(-lin_j, 0))
                g = maxflow.Graph[float](len(fa), len(i))
                nodes = g.add_nodes(len(fa))
                g.add_grid_tedges(nodes, u1, u0)
                if len(i):
                    g.add_edges(i, j, B + C - A, np.zeros(len(i)))
                g.maxflow()
                switch = g.get_grid_segments(nodes) & (labels[fa] != alpha)
                node[fa] = -1
                if switch.any():
                    labels[fa[switch]] = alpha
                    cur[fa[switch]] = da[switch]
                    changed += int(switch.sum())
            if not changed:
                break
    e, d, s = _energy(labels, np.where(np.isfinite(cur), cur, 0.0), pairs, potts)
    return Labelling(labels, e, d, s, sweeps)

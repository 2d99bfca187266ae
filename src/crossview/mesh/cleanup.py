"""Mesh cleanup after the cut: over-long edges, non-manifold edges, tiny components, smoothing."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components


def edge_lengths(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(k, 3) edge lengths of each face, edges 0-1, 1-2, 2-0."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                     np.linalg.norm(a - c, axis=1)], axis=1)


def drop_long_edges(v: np.ndarray, f: np.ndarray, factor: float, wall_max_nz: float = 0.0) -> np.ndarray:
    """Faces whose longest edge is under `factor` x the median edge: spikes and the
    long slivers the cut leaves across unobserved gaps go.

    A long face whose normal is within `wall_max_nz` of horizontal (|n_z| below it)
    is kept all the same: it is a wall the satellite saw only as a height jump
    between neighbouring grid cells, where the Delaunay face from the roof edge down
    to the street is long by nature (the wall's height) but steep and only one grid
    cell thick. The slivers the filter is for are slanted (they bridge a gap in xy)
    or flat, so their |n_z| is larger. 0 disables the exception.
    """
    if not len(f):
        return f
    e = edge_lengths(v, f)
    keep = e.max(axis=1) <= factor * np.median(e)
    if wall_max_nz > 0 and not keep.all():
        a, b, c = v[f[~keep, 0]], v[f[~keep, 1]], v[f[~keep, 2]]
        n = np.cross(b - a, c - a)
        nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-300)
        keep[~keep] = nz < wall_max_nz
    return f[keep]


def _edges(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edge id of each face corner edge (k, 3) and the unique edge keys."""
    e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1)
    e = np.sort(e, axis=2).reshape(-1, 2)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    return inv.reshape(-1, 3), uniq


def drop_nonmanifold(f: np.ndarray) -> np.ndarray:
    """Faces on an edge shared by more than two faces are removed (where the cut
    touches itself along an edge); repeated because removal can expose new ones."""
    while len(f):
        eid, uniq = _edges(f)
        count = np.bincount(eid.ravel(), minlength=uniq.size)
        bad = (count[eid] > 2).any(axis=1)
        if not bad.any():
            break
        f = f[~bad]
    return f


def drop_small_components(f: np.ndarray, min_faces: int) -> np.ndarray:
    """Edge-connected components with fewer than `min_faces` faces are removed (floaters)."""
    if not len(f) or min_faces <= 1:
        return f
    eid, uniq = _edges(f)
    k = len(f)
    # Components of the graph of faces and edges (a face joined to its three edges):
    # the same face components as face-face adjacency, without the sparse product
    # that builds the latter (gigabytes for a city-sized mesh).
    face_of = np.repeat(np.arange(k), 3)
    n = k + uniq.size
    g = sp.csr_matrix((np.ones(3 * k, np.int8), (face_of, k + eid.ravel())), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    lab = lab[:k]
    size = np.bincount(lab)
    return f[size[lab] >= min_faces]


def compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Only the referenced vertices: (vertices, faces, original index of each kept vertex)."""
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(used.size)
    return v[used], remap[f], used


def taubin_smooth(v: np.ndarray, f: np.ndarray, iterations: int, lam: float = 0.5, mu: float = -0.53) -> np.ndarray:
    """Taubin lambda|mu smoothing (shrinks far less than plain Laplacian)."""
    if iterations <= 0 or not len(f):
        return v
    n = len(v)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(axis=1)).ravel()
    deg[deg == 0] = 1
    out = v.copy()
    for _ in range(iterations):
        for s in (lam, mu):
            out = out + s * (adj @ out / deg[:, None] - out)
    return out


def clean_mesh(v: np.ndarray, f: np.ndarray, max_edge_factor: float, min_component_faces: int,
               smoothing_iterations: int = 0, wall_max_nz: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """All cleanup steps in order; returns (vertices, faces, kept vertex ids, face counts after each)."""
    counts = {"cut": int(len(f))}
    f = drop_long_edges(v, f, max_edge_factor, wall_max_nz)
    counts["after_long_edges"] = int(len(f))
    f = drop_nonmanifold(f)
    counts["after_nonmanifold"] = int(len(f))
    f = drop_small_components(f, min_component_faces)
    counts["after_components"] = int(len(f))
    if not len(f):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64), counts
    v2, f2, used = compact(v, f)
    v2 = taubin_smooth(v2, f2, smoothing_iterations)
    return v2, f2, used, counts

"""Mesh cleanup after the cut: over-long edges, non-manifold edges, tiny components, smoothing."""
from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp


_CHUNK = 1 << 20             # faces per block: a city's 40 M faces never make full-size float temporaries


def edge_lengths(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(k, 3) edge lengths of each face, edges 0-1, 1-2, 2-0."""
    out = np.empty((len(f), 3))
    for s in range(0, len(f), _CHUNK):
        a, b, c = v[f[s:s + _CHUNK, 0]], v[f[s:s + _CHUNK, 1]], v[f[s:s + _CHUNK, 2]]
        out[s:s + _CHUNK, 0] = np.linalg.norm(b - a, axis=1)
        out[s:s + _CHUNK, 1] = np.linalg.norm(c - b, axis=1)
        out[s:s + _CHUNK, 2] = np.linalg.norm(a - c, axis=1)
    return out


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
    del e
    if wall_max_nz > 0 and not keep.all():
        a, b, c = v[f[~keep, 0]], v[f[~keep, 1]], v[f[~keep, 2]]
        n = np.cross(b - a, c - a)
        nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-300)
        keep[~keep] = nz < wall_max_nz
    return f[keep]


def corner_edge_keys(f: np.ndarray) -> np.ndarray:
    """One int64 per face corner edge (0-1, 1-2, 2-0), equal for the same undirected edge;
    row-major, so corner c of face i is entry 3 i + c."""
    n = int(f.max()) + 1 if len(f) else 1
    key = np.empty((len(f), 3), np.int64)
    for c, (p, q) in enumerate(((0, 1), (1, 2), (2, 0))):
        x, y = f[:, p].astype(np.int64), f[:, q].astype(np.int64)
        key[:, c] = np.minimum(x, y) * n + np.maximum(x, y)
    return key.ravel()


@numba.njit(cache=True)
def _faces_on_edges_shared_by_more_than(key, order, limit):
    bad = np.zeros(key.size // 3, np.bool_)
    i, n = 0, key.size
    while i < n:
        j = i + 1
        while j < n and key[order[j]] == key[order[i]]:
            j += 1
        if j - i > limit:
            for t in range(i, j):
                bad[order[t] // 3] = True
        i = j
    return bad


@numba.njit(cache=True)
def _root(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]           # path halving
        a = parent[a]
    return a


@numba.njit(cache=True)
def _edge_component_roots(key, order):
    """Union-find of faces over shared edges: the root face of each face's component."""
    k = key.size // 3
    parent = np.arange(k)
    for t in range(1, key.size):
        if key[order[t]] == key[order[t - 1]]:
            a, b = _root(parent, order[t] // 3), _root(parent, order[t - 1] // 3)
            if a != b:
                parent[max(a, b)] = min(a, b)
    for i in range(k):
        parent[i] = _root(parent, i)
    return parent


def drop_nonmanifold(f: np.ndarray) -> np.ndarray:
    """Faces on an edge shared by more than two faces are removed (where the cut
    touches itself along an edge); repeated because removal can expose new ones."""
    while len(f):
        key = corner_edge_keys(f)
        # Keys and one argsort: a city's 100 M corner edges cost 1.6 GB, where
        # unique(return_inverse) held four such arrays at once.
        bad = _faces_on_edges_shared_by_more_than(key, np.argsort(key), 2)
        del key
        if not bad.any():
            break
        f = f[~bad]
    return f


def drop_small_components(f: np.ndarray, min_faces: int) -> np.ndarray:
    """Edge-connected components with fewer than `min_faces` faces are removed (floaters)."""
    if not len(f) or min_faces <= 1:
        return f
    key = corner_edge_keys(f)
    # Union-find over the sorted edge keys, not scipy's connected_components: its
    # face-edge graph (float weights, a transposed copy) took gigabytes for a city.
    root = _edge_component_roots(key, np.argsort(key))
    del key
    size = np.bincount(root, minlength=len(f))
    return f[size[root] >= min_faces]


def compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Only the referenced vertices: (vertices, faces, original index of each kept vertex)."""
    used = np.flatnonzero(np.bincount(f.ravel(), minlength=len(v)))      # = unique(f), without its sort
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

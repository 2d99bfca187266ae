"""Walking rays through tetrahedra (compiled).

A ray is the segment from an origin `a` (camera centre, or the top of a vertical
ray) to a data vertex `b`. It starts in the tetrahedron containing `a` and moves
through the face where it leaves: with unnormalised barycentric coordinates
lambda_i (signed volumes of the tetrahedron with vertex i replaced by the point;
orientation tests), lambda_i(t) is linear along the ray, and the exit face is the
one whose coordinate decreases and reaches zero first. The walk ends in a
tetrahedron incident to `b`. Scaling the coordinates by the tetrahedron's volume
changes none of this, so flat (zero-volume) tetrahedra from Qhull's `Qt` do not
divide by zero; a walk that finds no exit (numerical dead end) or exceeds
`max_steps` stops there, which only loses the rest of that one ray's evidence.
"""
from __future__ import annotations

import numba
import numpy as np

_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], np.int64)


@numba.njit(cache=True, inline="always")
def _orient(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = cx - ax, cy - ay, cz - az
    wx, wy, wz = dx - ax, dy - ay, dz - az
    return ux * (vy * wz - vz * wy) - uy * (vx * wz - vz * wx) + uz * (vx * wy - vy * wx)


@numba.njit(cache=True)
def _bary(points, tet, x, out):
    """Unnormalised barycentric coordinates of x: out[i] = orient(tet with vertex i := x)."""
    p0, p1, p2, p3 = points[tet[0]], points[tet[1]], points[tet[2]], points[tet[3]]
    out[0] = _orient(x[0], x[1], x[2], p1[0], p1[1], p1[2], p2[0], p2[1], p2[2], p3[0], p3[1], p3[2])
    out[1] = _orient(p0[0], p0[1], p0[2], x[0], x[1], x[2], p2[0], p2[1], p2[2], p3[0], p3[1], p3[2])
    out[2] = _orient(p0[0], p0[1], p0[2], p1[0], p1[1], p1[2], x[0], x[1], x[2], p3[0], p3[1], p3[2])
    out[3] = _orient(p0[0], p0[1], p0[2], p1[0], p1[1], p1[2], p2[0], p2[1], p2[2], x[0], x[1], x[2])


@numba.njit(cache=True)
def walk_one(points, tets, neighbors, start, a, b, end_vertex, max_steps, cells_out, t_out):
    """Walk from cell `start` along a->b until a cell incident to `end_vertex`.

    Writes one code per visited cell, cells_out[k] = cell * 5 + exit face (0..3),
    or cell * 5 + 4 for the cell where the walk ended, and t_out[k], the ray
    parameter in [0, 1] where it left that cell. Returns the number of codes.
    """
    la = np.empty(4)
    lb = np.empty(4)
    c = start
    entry = -1
    t_cur = 0.0
    n = 0
    for _ in range(max_steps):
        tet = tets[c]
        if tet[0] == end_vertex or tet[1] == end_vertex or tet[2] == end_vertex or tet[3] == end_vertex:
            cells_out[n] = c * 5 + 4
            t_out[n] = 1.0
            return n + 1
        _bary(points, tet, a, la)
        _bary(points, tet, b, lb)
        best = -1
        t_best = np.inf
        for i in range(4):
            if i == entry:
                continue
            dl = lb[i] - la[i]
            if dl < 0.0:
                t = la[i] / (la[i] - lb[i])
                if t < t_best:
                    t_best = t
                    best = i
        if best < 0 or t_best >= 1.0:
            cells_out[n] = c * 5 + 4
            t_out[n] = 1.0
            return n + 1
        if t_best < t_cur:
            t_best = t_cur
        cells_out[n] = c * 5 + best
        t_out[n] = t_best
        n += 1
        nxt = neighbors[c, best]
        if nxt < 0 or n >= cells_out.shape[0]:
            return n
        entry = -1
        for j in range(4):
            if neighbors[nxt, j] == c:
                entry = j
        c = nxt
        t_cur = t_best
    return n


FIXED_POINT = float(2 ** 28)   # 10^7 rays of weight 300 into one cell still fit int64; resolution 4e-9


@numba.njit(cache=True, parallel=True)
def accumulate_rays(points, tets, neighbors, starts, origins, ends, weights, sigmas, max_steps,
                    n_threads):
    """Soft free-space evidence of every ray, summed per directed face.

    Ray r goes from origins[r] to vertex ends[r] starting in cell starts[r] (skipped
    when negative) with weight weights[r] (alpha_vis, scaled per source). The face
    crossed at distance d before the vertex gets weight * (1 - exp(-d^2 / (2 sigma_r^2)))
    on the edge from the cell the ray leaves to the one it enters (Labatut et al.
    2009, soft visibility; sigma_r = sigmas[r], the depth noise of the ray's point),
    the origin's cell gets `weight` towards the source.
    Returns (face weights (m, 4), source weights (m,), cells visited per ray,
    whether the walk ended inside the triangulation rather than leaving it).

    The sums are accumulated in fixed point (int64, FIXED_POINT units per 1.0):
    integer addition does not depend on its order, so the weights, and the min-cut
    surface after them, are the same bits whatever the thread count (a local run and
    a Dask worker differ there). The rounding is below 2e-9 per ray.
    """
    m = tets.shape[0]
    nr = starts.shape[0]
    face = np.zeros((n_threads, m, 4), np.int64)
    src = np.zeros((n_threads, m), np.int64)
    visited = np.zeros(nr, np.int64)
    reached = np.zeros(nr, np.bool_)
    chunk = (nr + n_threads - 1) // n_threads
    for th in numba.prange(n_threads):
        cells = np.empty(max_steps, np.int64)
        ts = np.empty(max_steps)
        for r in range(th * chunk, min(nr, (th + 1) * chunk)):
            inv2s2 = 1.0 / (2.0 * sigmas[r] * sigmas[r])
            s = starts[r]
            if s < 0:
                continue
            a = origins[r]
            b = points[ends[r]]
            length = np.sqrt(((b - a) ** 2).sum())
            w = weights[r]
            src[th, s] += np.int64(np.rint(w * FIXED_POINT))
            k = walk_one(points, tets, neighbors, s, a, b, ends[r], max_steps, cells, ts)
            visited[r] = k
            for q in range(k):
                code = cells[q]
                f = code % 5
                if f == 4:
                    reached[r] = True
                    continue
                d = (1.0 - ts[q]) * length
                face[th, code // 5, f] += np.int64(np.rint(w * (1.0 - np.exp(-d * d * inv2s2)) * FIXED_POINT))
    return face.sum(axis=0) / FIXED_POINT, src.sum(axis=0) / FIXED_POINT, visited, reached


@numba.njit(cache=True)
def walk_cells(points, tets, neighbors, start, a, b, end_vertex, max_steps):
    """The cells a single ray visits, in order (for tests and inspection)."""
    cells = np.empty(max_steps, np.int64)
    ts = np.empty(max_steps)
    k = walk_one(points, tets, neighbors, start, a, b, end_vertex, max_steps, cells, ts)
    return cells[:k] // 5, ts[:k]


@numba.njit(cache=True)
def _locate_one(points, tets, neighbors, q, start, max_steps):
    """Stochastic visibility walk: step across one of the faces whose barycentric
    coordinate of q is negative, chosen at random, until none is. The random
    choice (Devillers, Pion & Teillaud 2002) cannot cycle, which the greedy
    "most negative" rule can on the flat tetrahedra of degenerate inputs."""
    lam = np.empty(4)
    c = start
    state = np.uint64(start * 2654435761 + 1)
    for _ in range(max_steps):
        _bary(points, tets[c], q, lam)
        n_neg = 0
        for i in range(4):
            if lam[i] < 0.0:
                n_neg += 1
        if n_neg == 0:
            return c
        state = state * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
        pick = int((state >> np.uint64(33)) % np.uint64(n_neg))
        nxt = -1
        for i in range(4):
            if lam[i] < 0.0:
                if pick == 0:
                    nxt = neighbors[c, i]
                    break
                pick -= 1
        if nxt < 0:
            return -1
        c = nxt
    return -1


@numba.njit(cache=True, parallel=True)
def locate_points(points, tets, neighbors, queries, starts, max_steps):
    """Cell containing each query point, walking from starts[i] (a nearby cell); -1 outside."""
    n = queries.shape[0]
    out = np.empty(n, np.int64)
    for i in numba.prange(n):
        out[i] = _locate_one(points, tets, neighbors, queries[i], starts[i], max_steps)
    return out

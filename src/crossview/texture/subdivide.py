"""Splitting long faces before texturing: a face no view sees whole cannot take its
texture from one view (the base method's premise), and the reconstructed or
synthetic meshes have walls and roofs tens of metres long in one triangle."""
from __future__ import annotations

import numpy as np


def subdivide_long_faces(vertices: np.ndarray, faces: np.ndarray, max_edge: float, max_rounds: int = 8
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-to-4 midpoint splits of every face with an edge longer than `max_edge`, repeated.

    Returns (vertices, faces, parent face of each new face). Split faces share their
    edge midpoints; an unsplit neighbour keeps its edge (a T-junction: no crack,
    the midpoint lies on that edge)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    parent = np.arange(len(F))
    for _ in range(max_rounds):
        t = V[F]
        e = np.linalg.norm(t - np.roll(t, -1, axis=1), axis=2)      # edges (0,1), (1,2), (2,0)
        sel = e.max(axis=1) > max_edge
        if not sel.any():
            break
        f = F[sel]
        edges = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(V) + inv.reshape(-1, 3)
        V = np.vstack([V, 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
        new = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                              np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
        F = np.concatenate([F[~sel], new])
        parent = np.concatenate([parent[~sel], np.tile(parent[sel], 4)])
    return V, F, parent

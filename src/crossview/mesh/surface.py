"""The surface: faces between full (inside) and free (outside) tetrahedra."""
from __future__ import annotations

import numpy as np

from crossview.mesh.delaunay import FACE_VERTICES, OUTSIDE


def _cut(tets: np.ndarray, neighbors: np.ndarray, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(triangles, inside cell, outside cell) of every face from an inside cell to an outside one."""
    nb = neighbors
    nb_inside = np.where(nb == OUTSIDE, False, inside[np.maximum(nb, 0)])
    cell, face = np.nonzero(inside[:, None] & ~nb_inside)
    return tets[cell[:, None], FACE_VERTICES[face]], cell, nb[cell, face]


def nonmanifold_faces(tris: np.ndarray) -> np.ndarray:
    """Mask of the triangles on an edge shared by more than two triangles."""
    if not len(tris):
        return np.zeros(0, bool)
    e = np.sort(np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1), axis=2).reshape(-1, 2)
    _, inv, count = np.unique(e[:, 0] * (int(tris.max()) + 1) + e[:, 1], return_inverse=True, return_counts=True)
    return (count[inv.reshape(-1, 3)] > 2).any(axis=1)


def fill_nonmanifold(tets: np.ndarray, neighbors: np.ndarray, inside: np.ndarray, n_data: int,
                     max_iter: int = 20) -> np.ndarray:
    """Relabel free cells that pinch the surface into a non-manifold edge as full.

    Where two full regions touch along an edge, the free cells wedged between them
    around that edge are small pockets the cut could not see into; filling them
    joins the two sheets into one manifold surface (dropping the faces instead would
    leave holes). Cells touching a virtual box vertex are never filled: they are
    the big cells of the open sky, and filling one would bury what is under it.
    """
    inside = inside.copy()
    fillable = (tets < n_data).all(axis=1)
    for _ in range(max_iter):
        tris, _, out_cell = _cut(tets, neighbors, inside)
        bad = nonmanifold_faces(tris) & (out_cell != OUTSIDE)
        bad &= fillable[np.maximum(out_cell, 0)]
        if not bad.any():
            break
        inside[np.unique(out_cell[bad])] = True
    return inside


def cut_faces(tets: np.ndarray, neighbors: np.ndarray, inside: np.ndarray, n_data: int) -> np.ndarray:
    """Triangles (vertex ids) of every face from an inside cell to an outside one.

    Each is written in the inside cell's outward order, so normals point into free
    space and the whole surface is consistently oriented. Faces touching a virtual
    box vertex (id >= n_data) are not observed surface and are left out.
    """
    tris, _, _ = _cut(tets, neighbors, inside)
    return tris[(tris < n_data).all(axis=1)]

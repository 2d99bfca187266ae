"""The surface: faces between full (inside) and free (outside) tetrahedra."""
from __future__ import annotations

import numpy as np

from crossview.mesh.delaunay import FACE_VERTICES, OUTSIDE


def cut_faces(tets: np.ndarray, neighbors: np.ndarray, inside: np.ndarray, n_data: int) -> np.ndarray:
    """Triangles (vertex ids) of every face from an inside cell to an outside one.

    Each is written in the inside cell's outward order, so normals point into free
    space and the whole surface is consistently oriented. Faces touching a virtual
    box vertex (id >= n_data) are not observed surface and are left out.
    """
    nb = neighbors
    nb_inside = np.where(nb == OUTSIDE, False, inside[np.maximum(nb, 0)])
    sel = inside[:, None] & ~nb_inside
    cell, face = np.nonzero(sel)
    tris = tets[cell[:, None], FACE_VERTICES[face]]
    return tris[(tris < n_data).all(axis=1)]

"""s-t minimum cut of the tetrahedra graph.

The seed solves it with IBFS (Goldberg et al. 2011); PyMaxflow provides
Boykov-Kolmogorov, which computes the same minimum cut (any max-flow algorithm
does) with a different running time. Source = free space (outside), sink = full
space (inside). The priors that decide cells without evidence are in `visibility`.
"""
from __future__ import annotations

import numpy as np

from crossview.mesh.delaunay import OUTSIDE


def graph_edges(neighbors: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each interior face once: (cell i, cell j, capacity i->j, capacity j->i)."""
    m = neighbors.shape[0]
    cell = np.repeat(np.arange(m), 4)
    nb = neighbors.ravel()
    w = face.ravel()
    keep = (nb != OUTSIDE) & (cell < nb)
    i, j, wij = cell[keep], nb[keep], w[keep]
    # The reverse capacity is the weight stored on j's copy of the same face.
    back = neighbors[j] == i[:, None]
    wji = face[j][back] if back.any() else np.zeros(0)
    # Qhull neighbours are symmetric, so each row has exactly one match.
    return i, j, wij, wji.reshape(-1)


def min_cut(neighbors: np.ndarray, face: np.ndarray, source: np.ndarray, sink: np.ndarray) -> tuple[np.ndarray, float, int]:
    """(inside mask per cell, flow value, number of graph edges)."""
    import maxflow

    m = neighbors.shape[0]
    i, j, wij, wji = graph_edges(neighbors, face)
    g = maxflow.Graph[float](m, i.size)
    nodes = g.add_nodes(m)
    g.add_edges(nodes[i], nodes[j], wij, wji)
    g.add_grid_tedges(nodes, source, sink)
    flow = g.maxflow()
    inside = np.asarray(g.get_grid_segments(nodes), bool)
    return inside, float(flow), int(i.size)

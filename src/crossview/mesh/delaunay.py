"""Delaunay tetrahedralization with the outside handled by enclosing virtual vertices.

Qhull (scipy.spatial.Delaunay) gives the tetrahedra of the convex hull. The region
outside the hull is one more graph node, `OUTSIDE` (-1 in `neighbors`), always
labelled free. Because the data hull would otherwise be a legitimate place for
the cut to run (the bottom and sides of a city block are never seen), the eight
corners of an enlarged bounding box are added as virtual vertices: the hull is
then theirs, the data is strictly inside, and every face touching a virtual
vertex is dropped from the surface. Cameras and vertical-ray origins lie inside
that box, so every ray starts in a finite tetrahedron.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.errors import InputError

OUTSIDE = -1

# Face i of a positively oriented tetrahedron (v0..v3) is opposite vertex i; these
# vertex orders give each face its outward normal (right-hand rule).
FACE_VERTICES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], np.int64)


@dataclass(frozen=True, eq=False)
class Tetrahedralization:
    points: np.ndarray      # (n + 8, 3): the data, then the virtual box corners
    tets: np.ndarray        # (m, 4) int64, positively oriented
    neighbors: np.ndarray   # (m, 4) int64, neighbor across the face opposite vertex i, OUTSIDE at the hull
    n_data: int             # points[:n_data] are data points
    box_min: np.ndarray
    box_max: np.ndarray
    _delaunay: object       # scipy Delaunay (its `coplanar`: points left out as duplicates)

    def __len__(self) -> int:
        return self.tets.shape[0]

    def top_corner(self, xy: np.ndarray) -> np.ndarray:
        """Vertex id of the virtual box corner over the top nearest each xy (a start for
        locating the origins of vertical rays, which lie just under the box's top)."""
        mid = 0.5 * (self.box_min[:2] + self.box_max[:2])
        ix, iy = (xy[:, 0] > mid[0]).astype(np.int64), (xy[:, 1] > mid[1]).astype(np.int64)
        return self.n_data + 4 * ix + 2 * iy + 1   # box_corners' order: x, then y, then z

    def vertex_cell(self) -> np.ndarray:
        """One tetrahedron incident to each vertex (a start for walks near it)."""
        out = np.zeros(self.points.shape[0], np.int64)
        out[self.tets.ravel()] = np.repeat(np.arange(len(self)), 4)
        return out

    def locate(self, xyz: np.ndarray, near_vertex: np.ndarray | None = None) -> np.ndarray:
        """Tetrahedron containing each point, OUTSIDE when none.

        The walk starts at a cell of `near_vertex[i]` when given (cheap when the
        point is close to that vertex); Qhull's own locator is far slower per point.
        """
        from crossview.mesh.raywalk import locate_points

        xyz = np.ascontiguousarray(xyz, np.float64).reshape(-1, 3)
        if xyz.shape[0] == 0:
            return np.zeros(0, np.int64)
        if near_vertex is None:
            near_vertex = np.zeros(xyz.shape[0], np.int64)
        starts = self.vertex_cell()[near_vertex]
        # A walk this long has met a numerical dead end: that point is reported outside.
        return locate_points(self.points, self.tets, self.neighbors, xyz, starts, min(10 * len(self) + 100, 200_000))


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def orientation(p: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a = p[tets[:, 0]]
    return np.einsum("ij,ij->i", np.cross(p[tets[:, 1]] - a, p[tets[:, 2]] - a), p[tets[:, 3]] - a)


def tetrahedralize(xyz: np.ndarray, enclose: np.ndarray | None = None, margin: float = 5.0) -> Tetrahedralization:
    """Delaunay tetrahedra of `xyz` plus the virtual box that encloses it and the `enclose` points.

    Raises InputError for fewer than four points or points that span no volume
    (all coplanar or collinear), which Qhull cannot tetrahedralize.
    """
    from scipy.spatial import Delaunay, QhullError

    xyz = np.ascontiguousarray(xyz, np.float64).reshape(-1, 3)
    if xyz.shape[0] < 4:
        raise InputError(f"{xyz.shape[0]} points: at least 4 are needed to build tetrahedra")
    centred = xyz - xyz.mean(axis=0)
    sv = np.linalg.svd(centred[:: max(1, xyz.shape[0] // 200000)], compute_uv=False)
    if sv[2] <= 1e-9 * max(sv[0], 1e-300) * np.sqrt(xyz.shape[0]):
        raise InputError("the points are coplanar (or collinear): they span no volume to tetrahedralize")
    allpts = xyz if enclose is None or len(enclose) == 0 else np.vstack([xyz, enclose])
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    pad = margin + 0.05 * float(np.linalg.norm(hi - lo))
    lo, hi = lo - pad, hi + pad
    pts = np.vstack([xyz, box_corners(lo, hi)])
    try:
        dt = Delaunay(pts, qhull_options="Qbb Qc Qz Q12 Qt")
    except QhullError as e:
        raise InputError(f"Delaunay tetrahedralization failed: {str(e).splitlines()[0]}") from e
    tets = dt.simplices.astype(np.int64)
    nb = dt.neighbors.astype(np.int64)
    vol = orientation(pts, tets)
    neg = vol < 0
    # Swapping vertices 0 and 1 flips the orientation; their opposite neighbours swap with them.
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    nb[neg] = nb[neg][:, [1, 0, 2, 3]]
    return Tetrahedralization(pts, tets, nb, xyz.shape[0], lo, hi, dt)

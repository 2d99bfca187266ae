"""Screened Poisson surface reconstruction (Kazhdan & Hoppe 2013) through open3d: the
point-based baseline the seed compares with (its Figure 14). open3d is an optional
extra (`pip install crossview[baselines]`); `available()` says whether it is there.
"""
from __future__ import annotations

import numpy as np


def available() -> bool:
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def screened_poisson(xyz: np.ndarray, normals: np.ndarray | None, depth: int, density_quantile: float = 0.02,
                     n_threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the screened-Poisson surface of the points.

    Points without a usable normal get one estimated from 20 neighbours and turned
    to face up (+z), which is right for the satellite points (seen from above).
    Vertices whose Poisson density is in the lowest `density_quantile` (the
    surface Poisson invents far from any point) are removed, the usual trimming.
    One thread by default: open3d's multi-threaded Poisson is not reproducible (two
    runs on the same points differ), and a re-run must give the same metrics.
    """
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, np.float64)))
    given = normals is not None and np.isfinite(normals).all() and (np.linalg.norm(normals, axis=1) > 0.5).all()
    if given:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    else:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        pc.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, n_threads=n_threads)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)

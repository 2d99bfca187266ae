"""One tile, points to cleaned mesh: tetrahedra, rays, min cut, surface, cleanup."""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from crossview.errors import InputError
from crossview.mesh.cleanup import clean_mesh
from crossview.mesh.delaunay import tetrahedralize
from crossview.mesh.mincut import min_cut
from crossview.mesh.prepare import RayPoints
from crossview.mesh.surface import cut_faces, fill_nonmanifold
from crossview.mesh.visibility import RayWeights, graph_weights


@dataclass(frozen=True)
class MeshParams:
    sigma: float = 0.3
    alpha_vis: float = 32.0
    satellite_ray_weight: float = 1.0
    quality_lambda: float = 1.0
    max_edge_factor: float = 8.0
    min_component_faces: int = 100
    smoothing_iterations: int = 0
    wall_max_nz: float = 0.1
    satellite_sigma: float = 0.0     # vertical-ray depth noise (m); 0: sigma
    height_prior: float = 0.0        # x alpha_vis; 0: no height-field prior
    height_margin: float = 1.0       # (m)
    height_radius: int = 1           # cells

    @classmethod
    def from_config(cls, cfg, satellite_sigma: float = 0.0, height_margin: float | None = None) -> "MeshParams":
        """The config's parameters; the data-dependent ones (satellite noise, prior margin) as given."""
        return cls(cfg.sigma_m, cfg.alpha_vis, cfg.satellite_ray_weight, cfg.quality_lambda,
                   cfg.max_edge_factor, cfg.min_component_faces, cfg.smoothing_iterations,
                   cfg.wall_max_nz, satellite_sigma, cfg.height_prior,
                   cfg.height_margin_m if height_margin is None else height_margin, cfg.height_radius_cells)


def params_for_data(cfg, prep: dict, cell: float) -> MeshParams:
    """MeshParams with the data-dependent defaults filled in from `prepare_points`' stats.

    The satellite noise (configured, or estimated from the gridded heights) is
    reduced by the median for the vertical rays' soft visibility: the median of
    n = (2r+1)^2 i.i.d. heights has a spread of ~sqrt(pi / (2n)) sigma. The
    height-field prior's margin is 3 raw sigmas (the raw heights' band the
    median may still leave at an edge), at least one grid cell.
    """
    raw = cfg.satellite_sigma_m or float(prep.get("satellite_sigma_m") or 0.0) or cfg.sigma_m
    n = (2 * cfg.satellite_median_radius + 1) ** 2
    vertical_sigma = raw * (np.sqrt(np.pi / (2 * n)) if n > 1 else 1.0)
    margin = cfg.height_margin_m or max(3.0 * raw, float(cell))
    return MeshParams.from_config(cfg, satellite_sigma=max(vertical_sigma, 1e-3), height_margin=margin)


def wall_step(cfg) -> float | None:
    """`prepare_points`' wall_step for the config: 0 (no wall points), or the height
    margin; None leaves `prepare_points` the same data-derived default as
    `params_for_data` (3 x the estimated satellite noise, at least a cell)."""
    if not cfg.wall_points:
        return 0.0
    if cfg.height_margin_m:
        return cfg.height_margin_m
    return 3.0 * cfg.satellite_sigma_m if cfg.satellite_sigma_m else None


@dataclass
class TileMesh:
    """A mesh whose vertices are referenced by their index in the input points (`vertex_ids`)."""

    vertices: np.ndarray
    faces: np.ndarray
    vertex_ids: np.ndarray
    counts: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)


@contextmanager
def _timed(timings: dict, name: str):
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0


def check_points(points: RayPoints) -> None:
    if len(points) == 0:
        raise InputError("no point with visibility to mesh (empty cloud, or no camera and no satellite point)")
    if points.vis_ids.size == 0 and not points.vertical.any():
        raise InputError("no rays: no point is seen by a camera and there are no satellite points")


def mesh_points(points: RayPoints, centres: np.ndarray, params: MeshParams, spacing: float) -> TileMesh:
    """Mesh `points` (local frame) with rays to `centres` (camera centres, rows indexed by vis_ids).

    `spacing` is the typical point spacing (it scales the area term). Raises
    InputError when there is nothing to mesh or the points span no volume.
    """
    check_points(points)
    timings: dict = {}
    with _timed(timings, "delaunay"):
        used_cams = np.unique(points.vis_ids) if points.vis_ids.size else np.zeros(0, np.int64)
        tri = tetrahedralize(points.xyz, centres[used_cams] if used_cams.size else None)
    # Qhull's "Qc" leaves exact duplicates out of the tetrahedra; their rays go to the kept copy.
    tri_index = np.arange(len(points))
    if getattr(tri._delaunay, "coplanar", np.zeros((0, 3))).size:
        cop = tri._delaunay.coplanar
        tri_index[cop[:, 0]] = _nearest_vertex(tri, cop)
    with _timed(timings, "visibility"):
        rw = RayWeights(params.alpha_vis, params.sigma, params.satellite_ray_weight, params.quality_lambda,
                        params.satellite_sigma, params.height_prior, params.height_margin, params.height_radius)
        w = graph_weights(tri, points, tri_index, centres, rw, spacing)
    with _timed(timings, "mincut"):
        inside, flow, n_edges = min_cut(tri.neighbors, w.face, w.source, w.sink)
    with _timed(timings, "surface"):
        n_inside_cut = int(inside.sum())
        inside = fill_nonmanifold(tri.tets, tri.neighbors, inside, tri.n_data)
        faces = cut_faces(tri.tets, tri.neighbors, inside, tri.n_data)
    with _timed(timings, "cleanup"):
        v, f, used, clean_counts = clean_mesh(points.xyz, faces, params.max_edge_factor,
                                              params.min_component_faces, params.smoothing_iterations,
                                              params.wall_max_nz)
    counts = {"points": int(len(points)), "cells": int(len(tri)), "rays": w.n_rays,
              "rays_vertical": w.n_vertical, "rays_ended": w.rays_ended, "cells_visited": w.cells_visited,
              "graph_nodes": int(len(tri)), "graph_edges": n_edges, "inside_cells": n_inside_cut,
              "filled_cells": int(inside.sum()) - n_inside_cut,
              "height_full_cells": w.height_full, "height_free_cells": w.height_free,
              "flow": flow, "faces": clean_counts}
    return TileMesh(v, f, used, counts, timings)


def _nearest_vertex(tri, cop: np.ndarray) -> np.ndarray:
    """For each point Qhull left out, the vertex of its tetrahedron closest to it."""
    cand = tri.tets[cop[:, 1]]
    d = np.linalg.norm(tri.points[cand] - tri.points[cop[:, 0]][:, None, :], axis=2)
    return cand[np.arange(len(cand)), d.argmin(axis=1)]

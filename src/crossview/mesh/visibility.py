"""Soft-visibility graph weights from perspective and vertical rays.

The weights follow Labatut, Pons & Keriven (2009), "Robust and efficient surface
reconstruction from range data", with its soft visibility, in the form OpenMVS
uses (Jancosek & Pajdla 2011 refine the same model):

- every ray has weight alpha_vis (MeshConfig.alpha_vis; satellite rays times
  MeshConfig.satellite_ray_weight);
- the tetrahedron containing the ray origin gets alpha_vis towards the source
  (free space);
- a face crossed at distance d in front of the point gets
  alpha_vis * (1 - exp(-d^2 / (2 sigma^2))) on the edge from the cell the ray
  leaves to the cell it enters (a surface there would hide the point); sigma is
  MeshConfig.sigma_m, the expected depth noise, so faces within ~sigma of the
  point are barely penalised and noisy points do not punch holes in front of
  themselves;
- the tetrahedron containing point + sigma * ray direction (just behind the point)
  gets alpha_vis towards the sink (full space);
- for a vertical (satellite) ray, the 2.5D prior of a height field: the cells
  under the point at depths 2 sigma, 4 sigma, ... down to the bottom of the data
  also get COLUMN_WEIGHT x the ray's weight towards the sink (see `graph_weights`).

Two additions that the original leaves to the setup: a surface-area term on every
face, quality_lambda * area / spacing^2 in both directions (a minimal-surface
regulariser in place of Labatut's circumsphere-angle quality term, which needs
well-shaped tetrahedra that noisy satellite points do not give), and a weak
free-space prior (SKY_PRIOR * alpha_vis) on cells touching the top corners of
the virtual box, so that the unseen sky no ray crosses is not taken for matter;
any real evidence (one ray) outweighs it. Every other cell gets a weaker
full-space prior (UNSEEN_PRIOR * alpha_vis), so unseen cells end up full: below
the ground every second cell under the surface would otherwise be free (and the
surface holed), since the full-space evidence behind a point lands in only one of
the cells under it, and the max-flow leaves unconstrained cells on the source side.

Perspective rays go from a ground point to the centres of the cameras that see
it. Satellite points are gridded with the highest point per cell kept
(`prepare.highest_per_cell`) and get one vertical ray each from the top of the
box down to the point (seed 3.4.1, the parallel-projection stand-in for the RPC
camera).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from crossview.mesh.delaunay import FACE_VERTICES, Tetrahedralization
from crossview.mesh.prepare import RayPoints
from crossview.mesh.raywalk import accumulate_rays

SKY_PRIOR = 1e-3     # fraction of alpha_vis: free-space prior of the cells touching the box's top corners
UNSEEN_PRIOR = 1e-4  # fraction of alpha_vis: full-space prior of every cell
# fraction of a vertical ray's weight given to each cell of the column under its point:
# enough to fill the inside of a building no ray crosses, well below the free-space
# evidence of the street rays that cross the big tetrahedra straddling a wall.
COLUMN_WEIGHT = 0.1
MAX_STEPS = 20000


@dataclass(frozen=True, eq=False)
class GraphWeights:
    face: np.ndarray     # (m, 4) directed: cell -> neighbor across face i
    source: np.ndarray   # (m,) free-space t-links
    sink: np.ndarray     # (m,) full-space t-links
    n_rays: int
    n_vertical: int
    cells_visited: int
    rays_ended: int


@dataclass(frozen=True)
class RayWeights:
    alpha_vis: float
    sigma: float
    satellite_ray_weight: float
    quality_lambda: float


def build_rays(points: RayPoints, tri_index: np.ndarray, centres: np.ndarray, top_z: float,
               alpha: float, sat_weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origins, end vertex ids, weights) of every perspective and vertical ray.

    `tri_index[i]` is point i's vertex id in the tetrahedralization.
    """
    counts = points.n_views
    owner = np.repeat(np.arange(len(points)), counts)
    persp_origin = centres[points.vis_ids] if points.vis_ids.size else np.zeros((0, 3))
    vert = np.flatnonzero(points.vertical)
    vert_origin = np.column_stack([points.xyz[vert, :2], np.full(vert.size, top_z)])
    origins = np.vstack([persp_origin, vert_origin])
    ends = np.concatenate([tri_index[owner], tri_index[vert]]).astype(np.int64)
    weights = np.concatenate([np.full(owner.size, alpha), np.full(vert.size, alpha * sat_weight)])
    return origins, ends, weights


def face_areas(tri: Tetrahedralization) -> np.ndarray:
    p = tri.points
    f = tri.tets[:, FACE_VERTICES]          # (m, 4, 3)
    a, b, c = p[f[..., 0]], p[f[..., 1]], p[f[..., 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)


def graph_weights(tri: Tetrahedralization, points: RayPoints, tri_index: np.ndarray, centres: np.ndarray,
                  w: RayWeights, spacing: float) -> GraphWeights:
    top_z = tri.box_max[2] - 1e-3 * (tri.box_max[2] - tri.box_min[2])
    origins, ends, weights = build_rays(points, tri_index, centres, top_z, w.alpha_vis, w.satellite_ray_weight)
    n_persp = points.vis_ids.size
    if len(centres):
        # Walk to each camera from a point that camera sees: a nearby start.
        first_seen = np.full(len(centres), 0, np.int64)
        owner = np.repeat(np.arange(len(points)), points.n_views)
        first_seen[points.vis_ids[::-1]] = tri_index[owner[::-1]]
        cam_cells = tri.locate(centres, first_seen)
    else:
        cam_cells = np.zeros(0, np.int64)
    starts = np.concatenate([cam_cells[points.vis_ids] if n_persp else np.zeros(0, np.int64),
                             tri.locate(origins[n_persp:], ends[n_persp:])]).astype(np.int64)
    face, src, visited, ended = accumulate_rays(tri.points, tri.tets, tri.neighbors, starts,
                                                np.ascontiguousarray(origins), ends, weights,
                                                float(w.sigma), MAX_STEPS, numba.get_num_threads())
    # Full space just behind each point.
    end_xyz = tri.points[ends]
    d = end_xyz - origins
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    behind = tri.locate(end_xyz + w.sigma * d, ends)
    ok = behind >= 0
    sink = np.bincount(behind[ok], weights[ok], minlength=len(tri))
    # Satellite points sample a height field: everything under the highest point of a
    # grid cell is matter, not only the cell a sigma behind it. Without this the big
    # tetrahedra filling a building (no point inside it) are decided by the rays that
    # graze them on their way to the street next to the wall: they came out free, the
    # building hollow, the roof a thin shell and the walls missing. The column below
    # each vertical ray's point gets full-space evidence at depths sigma * 2^k
    # (k = 1..), down to the bottom of the data, with COLUMN_WEIGHT x the ray's weight.
    vert = np.arange(n_persp, len(ends))
    if vert.size:
        span = max(float(tri.points[:tri.n_data, 2].max() - tri.points[:tri.n_data, 2].min()), w.sigma)
        depth = 2.0 * w.sigma
        while depth <= span:
            q = end_xyz[vert] - np.array([0.0, 0.0, depth])
            cells = tri.locate(q, ends[vert])
            hit = cells >= 0
            sink += np.bincount(cells[hit], COLUMN_WEIGHT * weights[vert][hit], minlength=len(tri))
            depth *= 2.0
    if w.quality_lambda > 0:
        face = face + (w.quality_lambda / spacing ** 2) * face_areas(tri)
    top_corner = (tri.tets >= tri.n_data) & (tri.points[tri.tets, 2] >= tri.box_max[2])
    src = src + SKY_PRIOR * w.alpha_vis * top_corner.any(axis=1)
    sink = sink + UNSEEN_PRIOR * w.alpha_vis
    return GraphWeights(face, src, sink, int(len(ends)), int(len(ends) - n_persp), int(visited.sum()),
                        int(ended.sum()))

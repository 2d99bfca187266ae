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
- sigma is per ray, the depth noise of its point: MeshConfig.sigma_m for the
  ground points (perspective rays), the satellite heights' noise for the vertical
  rays (estimated from the data, reduced by the denoising; `params_for_data`);
- the height-field prior (`height_field_prior`): the satellite saw the top
  surface, so a cell whose centroid is well under the lowest satellite height
  around it is matter, one well over the highest is air (height_prior x alpha_vis,
  ramped in over a margin of 3 satellite sigmas). It replaces the original's
  reliance on rays alone inside buildings, whose big empty tetrahedra the rays to
  the street next to a wall graze: they came out free, the buildings hollow.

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
    height_full: int = 0   # cells the height-field prior made full / free
    height_free: int = 0


@dataclass(frozen=True)
class RayWeights:
    alpha_vis: float
    sigma: float                     # depth noise of the ground points (perspective rays)
    satellite_ray_weight: float
    quality_lambda: float
    satellite_sigma: float = 0.0     # depth noise of the satellite points (vertical rays); 0: sigma
    height_prior: float = 0.0        # weight of the height-field prior, x alpha_vis; 0: none
    height_margin: float = 1.0       # (m) no prior within this of the height field
    height_radius: int = 1           # cells: the min / max window of the height field


def build_rays(points: RayPoints, tri_index: np.ndarray, centres: np.ndarray, top_z: float,
               w: RayWeights) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(origins, end vertex ids, weights, sigmas) of every perspective and vertical ray.

    `tri_index[i]` is point i's vertex id in the tetrahedralization.
    """
    counts = points.n_views
    owner = np.repeat(np.arange(len(points)), counts)
    persp_origin = centres[points.vis_ids] if points.vis_ids.size else np.zeros((0, 3))
    vert = np.flatnonzero(points.vertical)
    vert_origin = np.column_stack([points.xyz[vert, :2], np.full(vert.size, top_z)])
    origins = np.vstack([persp_origin, vert_origin])
    ends = np.concatenate([tri_index[owner], tri_index[vert]]).astype(np.int64)
    weights = np.concatenate([np.full(owner.size, w.alpha_vis),
                              np.full(vert.size, w.alpha_vis * w.satellite_ray_weight)])
    sat_sigma = w.satellite_sigma if w.satellite_sigma > 0 else w.sigma
    sigmas = np.concatenate([np.full(owner.size, w.sigma), np.full(vert.size, sat_sigma)])
    return origins, ends, weights, sigmas


def face_areas(tri: Tetrahedralization) -> np.ndarray:
    p = tri.points
    f = tri.tets[:, FACE_VERTICES]          # (m, 4, 3)
    a, b, c = p[f[..., 0]], p[f[..., 1]], p[f[..., 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)


def height_field_prior(tri: Tetrahedralization, points: RayPoints, cell: float,
                       w: RayWeights) -> tuple[np.ndarray, np.ndarray]:
    """(sink, source) t-link weights of every cell from the satellite height field.

    The satellite saw the top surface: what is more than `height_margin` under the
    lowest height within `height_radius` cells is matter, what is more than that
    over the highest is air. A cell is judged by its centroid; the weight ramps
    from 0 at the margin to height_prior * alpha_vis at twice the margin, so the
    band around the height field (walls, roof edges, the street under a tree) is
    left to the rays. This is what fills the inside of a building: its big empty
    tetrahedra are otherwise decided by the rays that graze them on their way to
    the street next to a wall (they came out free, the building hollow).
    """
    from crossview.mesh.heightfield import height_field

    m = len(tri)
    vert = np.flatnonzero(points.vertical)
    if w.height_prior <= 0 or vert.size < 4:
        return np.zeros(m), np.zeros(m)
    hf = height_field(points.xyz[vert, :2], points.xyz[vert, 2], cell, w.height_radius)
    centroid = tri.points[tri.tets].mean(axis=1)
    margin = max(w.height_margin, 1e-6)
    ramp = lambda d: np.clip(np.nan_to_num(d, nan=0.0) / margin - 1.0, 0.0, 1.0)  # noqa: E731
    scale = w.height_prior * w.alpha_vis
    return scale * ramp(hf.depth_below(centroid)), scale * ramp(hf.height_above(centroid))


def graph_weights(tri: Tetrahedralization, points: RayPoints, tri_index: np.ndarray, centres: np.ndarray,
                  w: RayWeights, spacing: float) -> GraphWeights:
    top_z = tri.box_max[2] - 1e-3 * (tri.box_max[2] - tri.box_min[2])
    origins, ends, weights, sigmas = build_rays(points, tri_index, centres, top_z, w)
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
                             tri.locate(origins[n_persp:], tri.top_corner(origins[n_persp:, :2]))]).astype(np.int64)
    face, src, visited, ended = accumulate_rays(tri.points, tri.tets, tri.neighbors, starts,
                                                np.ascontiguousarray(origins), ends, weights,
                                                np.ascontiguousarray(sigmas), MAX_STEPS, numba.get_num_threads())
    # Full space just behind each point, a sigma of its own noise further along the ray.
    end_xyz = tri.points[ends]
    d = end_xyz - origins
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    behind = tri.locate(end_xyz + sigmas[:, None] * d, ends)
    ok = behind >= 0
    sink = np.bincount(behind[ok], weights[ok], minlength=len(tri))
    full, free = height_field_prior(tri, points, spacing, w)
    sink += full
    src = src + free
    if w.quality_lambda > 0:
        face = face + (w.quality_lambda / spacing ** 2) * face_areas(tri)
    top_corner = (tri.tets >= tri.n_data) & (tri.points[tri.tets, 2] >= tri.box_max[2])
    src = src + SKY_PRIOR * w.alpha_vis * top_corner.any(axis=1)
    sink = sink + UNSEEN_PRIOR * w.alpha_vis
    return GraphWeights(face, src, sink, int(len(ends)), int(len(ends) - n_persp), int(visited.sum()),
                        int(ended.sum()), int((full > 0).sum()), int((free > 0).sum()))

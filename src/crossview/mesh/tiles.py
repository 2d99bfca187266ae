"""Overlapping xy tiles, each meshed as an executor task, stitched by vertex identity.

A tile meshes every point within `overlap` of its core square, so the cut near
the core's border sees the same rays and neighbours it would in one big
triangulation; it keeps only the faces whose centroid lies in its core. Vertices
are input points, so faces from neighbouring tiles share vertex ids and the
stitched mesh needs no welding; only faces straddling a core border can differ
between the two tiles, which the overlap makes rare.

A task names its points by id in the prepared points the stage stored once
(`pointstore`); a city's tiles would otherwise ship every point again in the
task graph and keep a copy in the main process until the stitch.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from crossview.mesh.cleanup import clean_mesh
from crossview.mesh.pointstore import load_subset
from crossview.mesh.reconstruct import MeshParams, TileMesh, mesh_points


@dataclass(frozen=True)
class Tile:
    index: int
    core_lo: tuple[float, float]
    core_hi: tuple[float, float]


@dataclass(frozen=True, eq=False)
class TileTask:
    tile: Tile
    point_ids: np.ndarray      # rows of the stored point set, ascending
    store: Path                # pointstore folder of the prepared points
    centres: np.ndarray
    params: MeshParams
    spacing: float


def _edges(lo: np.ndarray, hi: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    nx = max(1, int(np.ceil((hi[0] - lo[0]) / size)))
    ny = max(1, int(np.ceil((hi[1] - lo[1]) / size)))
    return np.linspace(lo[0], hi[0], nx + 1), np.linspace(lo[1], hi[1], ny + 1)


def plan_tiles(lo: np.ndarray, hi: np.ndarray, size: float) -> list[Tile]:
    """Square-ish cores covering [lo, hi] in xy, at most `size` on a side."""
    xs, ys = _edges(lo, hi, size)
    nx, ny = len(xs) - 1, len(ys) - 1
    tiles = []
    for i in range(nx):
        for j in range(ny):
            # Outer cores reach to infinity so no point falls outside every tile.
            clo = (-np.inf if i == 0 else xs[i], -np.inf if j == 0 else ys[j])
            chi = (np.inf if i == nx - 1 else xs[i + 1], np.inf if j == ny - 1 else ys[j + 1])
            tiles.append(Tile(len(tiles), clo, chi))
    return tiles


def _in_box(xy: np.ndarray, lo, hi, pad: float) -> np.ndarray:
    return ((xy[:, 0] >= lo[0] - pad) & (xy[:, 0] < hi[0] + pad) &
            (xy[:, 1] >= lo[1] - pad) & (xy[:, 1] < hi[1] + pad))


def tile_point_ids(xy: np.ndarray, size: float, overlap: float) -> list[tuple[Tile, np.ndarray]]:
    """Each tile with the ids of the points of its core plus `overlap` (tiles with fewer than 4 left out).

    The points are sorted into the core grid once; a tile then tests only the cells
    its padded box can reach, so planning is linear in the points, not points x tiles.
    """
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    xs, ys = _edges(lo, hi, size)
    nx, ny = len(xs) - 1, len(ys) - 1
    cx = np.clip(np.searchsorted(xs, xy[:, 0], side="right") - 1, 0, nx - 1)
    cy = np.clip(np.searchsorted(ys, xy[:, 1], side="right") - 1, 0, ny - 1)
    cell = cx * ny + cy
    order = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[order], np.arange(nx * ny + 1))
    # How many cells the overlap can reach beyond a core (cores are at least `size` / 2 wide).
    reach = int(np.ceil(overlap / min(np.diff(xs).min(), np.diff(ys).min()))) if overlap > 0 else 0
    small = np.int32 if len(xy) < 2**31 else np.int64
    out = []
    for t in plan_tiles(lo, hi, size):
        i, j = divmod(t.index, ny)
        near = np.concatenate([order[bounds[a * ny + max(0, j - reach)]:bounds[a * ny + min(ny - 1, j + reach) + 1]]
                               for a in range(max(0, i - reach), min(nx - 1, i + reach) + 1)])
        ids = np.sort(near[_in_box(xy[near], t.core_lo, t.core_hi, overlap)])
        if ids.size >= 4:
            out.append((t, ids.astype(small)))
    return out


def tile_tasks(xy: np.ndarray, store: Path, centres: np.ndarray, params: MeshParams, spacing: float,
               size: float, overlap: float) -> list[TileTask]:
    """One task per tile of the points stored in `store` (whose xy are `xy`)."""
    return [TileTask(t, ids, Path(store), centres, params, spacing) for t, ids in tile_point_ids(xy, size, overlap)]


def run_tile(task: TileTask) -> TileMesh:
    """Mesh one tile and keep the faces it owns, in global point ids (vertex_ids)."""
    params = task.params
    # Components and long edges are judged on the stitched mesh: a tile's cut-off border
    # pieces would otherwise be dropped as "tiny" in both tiles.
    local = mesh_points(load_subset(task.store, task.point_ids), task.centres,
                        replace(params, max_edge_factor=np.inf, min_component_faces=0, smoothing_iterations=0),
                        task.spacing)
    f = local.faces
    centroid = local.vertices[f].mean(axis=1)
    own = _in_box(centroid[:, :2], task.tile.core_lo, task.tile.core_hi, 0.0)
    gids = task.point_ids[local.vertex_ids]         # int32 for any city under 2^31 points
    # Faces only: the stitch takes the vertices from the full point set (a large city's
    # tiles would otherwise ship and hold every vertex a second time).
    return TileMesh(np.zeros((0, 3)), gids[f[own]], np.zeros(0, np.int64), local.counts, local.timings_s)


def stitch(xyz: np.ndarray, parts: list[TileMesh], params: MeshParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Union of the tiles' faces (global ids), then the cleanup on the whole mesh."""
    faces = np.concatenate([p.faces for p in parts]) if parts else np.zeros((0, 3), np.int64)
    if len(faces):
        # The first of each set of faces with the same three vertices (a face both tiles
        # of a border kept), by a lexicographic sort: np.unique(axis=0) copies the rows
        # into a void array and sorts that, several times the memory of the faces.
        key = np.sort(faces, axis=1)
        order = np.lexsort(key.T[::-1])
        k = key[order]
        new = np.r_[True, (k[1:] != k[:-1]).any(axis=1)]
        del k, key
        faces = faces[np.sort(order[new])]
    return clean_mesh(xyz, faces, params.max_edge_factor, params.min_component_faces,
                      params.smoothing_iterations, params.wall_max_nz)

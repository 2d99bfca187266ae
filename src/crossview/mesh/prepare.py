"""Point preparation: merging near-duplicates and choosing the satellite points that cast rays."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE


@dataclass(frozen=True, eq=False)
class RayPoints:
    """Points ready for meshing, in the local frame.

    `vis_offsets` / `vis_ids` is a CSR list of camera indices (rows of the camera
    centre array) per point; `vertical` marks the points that get a vertical ray
    from above (the highest satellite point of its grid cell).
    """

    xyz: np.ndarray
    source: np.ndarray
    vis_offsets: np.ndarray
    vis_ids: np.ndarray
    vertical: np.ndarray

    def __len__(self) -> int:
        return self.xyz.shape[0]

    @property
    def n_views(self) -> np.ndarray:
        return np.diff(self.vis_offsets)

    def subset(self, index: np.ndarray) -> "RayPoints":
        index = np.asarray(index, np.int64)
        # Only the rows taken: the view counts of all points would make tiling O(points x tiles).
        counts = self.vis_offsets[index + 1] - self.vis_offsets[index]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        starts = np.repeat(self.vis_offsets[index] - offsets[:-1], counts)
        ids = self.vis_ids[starts + np.arange(offsets[-1])]
        return RayPoints(self.xyz[index], self.source[index], offsets, ids, self.vertical[index])


_MAX_KEY_BITS = 62          # a voxel key as one int64 when its ranges fit


def merge_close_points(xyz: np.ndarray, group: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Cluster points of the same `group` that fall in one cube of side `distance`.

    A voxel hash rather than an exact radius search: it is linear in the number of
    points and never merges points further apart than sqrt(3) * distance. Groups
    (the source) are never mixed, since a satellite point (noise ~0.4 m) averaged
    into a ground point (noise ~2 cm) would only make the latter worse.
    Returns (representative xyz = cluster mean, cluster index of every input point).
    """
    n = xyz.shape[0]
    if distance <= 0 or n == 0:
        return xyz.copy(), np.arange(n, dtype=np.int64)
    key = np.floor((xyz - xyz.min(axis=0)) / distance).astype(np.int64)
    key = np.concatenate([key, group.reshape(-1, 1).astype(np.int64)], axis=1)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    if np.sum(np.log2(span.astype(np.float64))) < _MAX_KEY_BITS:
        # One integer per voxel in the same lexicographic order as the rows: the same
        # cluster numbers as unique(axis=0), which sorts rows as void bytes (slow, and
        # several copies of the keys for a city's 20 M points).
        flat = key[:, 0]
        for k in range(1, key.shape[1]):
            flat = flat * span[k] + key[:, k]
        _, cluster = np.unique(flat, return_inverse=True)
    else:
        _, cluster = np.unique(key, axis=0, return_inverse=True)
    cluster = cluster.ravel().astype(np.int64)
    m = int(cluster.max()) + 1
    counts = np.bincount(cluster, minlength=m).astype(np.float64)
    mean = np.stack([np.bincount(cluster, xyz[:, k], minlength=m) for k in range(3)], axis=1) / counts[:, None]
    return mean, cluster


def union_visibility(cluster: np.ndarray, offsets: np.ndarray, ids: np.ndarray,
                     n_clusters: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the distinct camera ids seen by the members of each cluster."""
    owner = np.repeat(cluster, np.diff(offsets))
    pairs = np.unique(owner * (int(ids.max()) + 1 if ids.size else 1) + ids.astype(np.int64)) if ids.size else \
        np.zeros(0, np.int64)
    width = int(ids.max()) + 1 if ids.size else 1
    own, cam = pairs // width, pairs % width
    new_offsets = np.concatenate([[0], np.cumsum(np.bincount(own, minlength=n_clusters))]).astype(np.int64)
    return new_offsets, cam.astype(np.int32)


def highest_per_cell(xy: np.ndarray, z: np.ndarray, cell: float) -> np.ndarray:
    """Index of the highest point in every occupied cell of an xy grid (seed 3.4.1, step 1)."""
    if xy.shape[0] == 0:
        return np.zeros(0, np.int64)
    ij = np.floor(xy / cell).astype(np.int64)       # cells on multiples of `cell` (heightfield's grid)
    ij -= ij.min(axis=0)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    order = np.lexsort((-z, key))
    first = np.ones(order.size, bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return np.sort(order[first])


def grid_spacing(xy: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median nearest-neighbour distance in xy: the satellite grid cell when none is configured."""
    from scipy.spatial import cKDTree

    if xy.shape[0] < 2:
        return 1.0
    tree = cKDTree(xy)
    rng = np.random.default_rng(seed)
    pick = rng.choice(xy.shape[0], min(sample, xy.shape[0]), replace=False)
    d, _ = tree.query(xy[pick], k=2)
    d = d[:, 1]
    d = d[d > 0]
    return float(np.median(d)) if d.size else 1.0


def prepare_points(xyz: np.ndarray, source: np.ndarray, vis_offsets: np.ndarray, vis_ids: np.ndarray,
                   merge_distance: float, satellite_cell: float,
                   satellite_median_radius: int = 0, wall_step: float | None = 0.0,
                   wall_spacing: float | None = None) -> tuple[RayPoints, dict]:
    """Merge near-duplicates, grid the satellite points and drop the points no ray reaches.

    The highest satellite point of each cell keeps its xy; its height becomes the
    robust mean of the heights within `satellite_median_radius` cells when that is
    > 0 (`heightfield.median_denoise`). stats["satellite_sigma_m"] is the vertical
    noise estimated before that, stats["satellite_sigma_denoised_m"] after.
    With `wall_step` > 0 (None: 3 x the estimated noise, at least a grid cell),
    points are added on the walls the satellite heights imply (`heightfield.wall_points`:
    height jumps over `wall_step` between neighbouring cells, a point every
    `wall_spacing` of height, None: two grid cells), except within a grid cell of a
    ground point (a wall the cameras sampled); they have no rays (source
    satellite, `vertical` False) and are there for the tetrahedra to have wall faces.

    Points without visibility: a satellite point is kept only if it is the highest
    of its grid cell (it then gets a vertical ray); the others of its cell lie
    below the top surface the satellite saw and are dropped. A ground point with
    no camera is dropped: nothing says from where it was seen.
    `vis_ids` must already index camera rows (not COLMAP ids).
    """
    source = np.asarray(source, np.uint8)
    merged, cluster = merge_close_points(xyz, source, merge_distance)
    m = merged.shape[0]
    msource = np.zeros(m, np.uint8)
    msource[cluster] = source
    offsets, ids = union_visibility(cluster, vis_offsets, vis_ids, m)
    sat = np.flatnonzero(msource == SOURCE_SATELLITE)
    top = sat[highest_per_cell(merged[sat, :2], merged[sat, 2], satellite_cell)]
    from crossview.mesh.heightfield import median_denoise, noise_sigma

    sigma_raw = noise_sigma(merged[top, :2], merged[top, 2], satellite_cell)
    if satellite_median_radius > 0 and top.size:
        merged[top, 2] = median_denoise(merged[top, :2], merged[top, 2], satellite_cell,
                                        satellite_median_radius, sigma_raw)
    sigma_after = noise_sigma(merged[top, :2], merged[top, 2], satellite_cell)
    vertical = np.zeros(m, bool)
    vertical[top] = True
    has_rays = vertical | ((msource == SOURCE_GROUND) & (np.diff(offsets) > 0))
    pts = RayPoints(merged, msource, offsets, ids, vertical).subset(np.flatnonzero(has_rays))
    n_wall = 0
    if wall_step is None:
        wall_step = max(3.0 * sigma_raw, satellite_cell)
    if wall_step > 0 and top.size:
        from crossview.mesh.heightfield import wall_points

        wall = wall_points(merged[top, :2], merged[top, 2], satellite_cell, wall_step,
                           wall_spacing or 2.0 * satellite_cell)
        ground = merged[msource == SOURCE_GROUND]
        if len(wall) and len(ground):
            from scipy.spatial import cKDTree

            d, _ = cKDTree(ground).query(wall, k=1, distance_upper_bound=satellite_cell)
            wall = wall[~np.isfinite(d)]
        n_wall = len(wall)
        if n_wall:
            pts = RayPoints(np.vstack([pts.xyz, wall]),
                            np.concatenate([pts.source, np.full(n_wall, SOURCE_SATELLITE, np.uint8)]),
                            np.concatenate([pts.vis_offsets, np.full(n_wall, pts.vis_offsets[-1])]),
                            pts.vis_ids, np.concatenate([pts.vertical, np.zeros(n_wall, bool)]))
    stats = {"input": int(xyz.shape[0]), "merged": int(m), "satellite_vertical": int(vertical.sum()),
             "dropped_satellite_below_top": int(sat.size - top.size),
             "dropped_ground_without_views": int(((msource == SOURCE_GROUND) & (np.diff(offsets) == 0)).sum()),
             "wall_points": int(n_wall), "kept": int(len(pts)), "satellite_sigma_m": round(sigma_raw, 4),
             "satellite_sigma_denoised_m": round(sigma_after, 4)}
    return pts, stats

"""Vertical alignment (seed 3.3.4): the ground-view ground points against the DSM's terrain.

The horizontal registration leaves heights in the levelled frame's arbitrary datum.
Road points seen from the car lie on the terrain, which the DSM samples wherever
no building or tree stands (a low white top-hat), so the height offset is the
median of DSM minus point height over those points. It is taken per camera (the
points each camera saw first) and smoothed in arc length, so slow vertical drift
is followed while a few bad cells (a parked car, a blurred wall foot) are not.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.path_warp import smooth_along


@dataclass(frozen=True)
class TerrainSampler:
    """Bilinear DSM heights where the top-hat says terrain, NaN elsewhere."""

    dsm: np.ndarray           # (rows, cols)
    terrain: np.ndarray       # (rows, cols) bool: cells usable as terrain
    transform: object         # GDAL affine of the north-up grid

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        inv = ~self.transform
        col = inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c - 0.5
        row = inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f - 0.5
        h, w = self.dsm.shape
        c0, r0 = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
        ok = (c0 >= 0) & (r0 >= 0) & (c0 < w - 1) & (r0 < h - 1)
        out = np.full(len(xy), np.nan)
        c0, r0, fc, fr = c0[ok], r0[ok], col[ok] - c0[ok], row[ok] - r0[ok]
        z = self.dsm
        t = self.terrain
        val = ((1 - fc) * (1 - fr) * z[r0, c0] + fc * (1 - fr) * z[r0, c0 + 1]
               + (1 - fc) * fr * z[r0 + 1, c0] + fc * fr * z[r0 + 1, c0 + 1])
        usable = t[r0, c0] & t[r0, c0 + 1] & t[r0 + 1, c0] & t[r0 + 1, c0 + 1]
        out[np.flatnonzero(ok)] = np.where(usable, val, np.nan)
        return out


def terrain_sampler(dsm: np.ndarray, transform, tophat: np.ndarray, max_tophat_m: float = 1.5,
                    buildings: np.ndarray | None = None, margin_m: float = 2.0) -> TerrainSampler:
    """Terrain cells: low top-hat (the opening's disk spans the DSM noise, so the
    threshold sits above the noise floor, below a building) and away from the
    building segments, whose blurred wall feet would read as raised ground."""
    import cv2

    z = np.asarray(dsm, np.float64)
    ok = np.isfinite(z) & (np.asarray(tophat) < max_tophat_m)
    if buildings is not None:
        r = max(1, int(round(margin_m / abs(float(transform.a)))))
        grown = cv2.dilate((np.asarray(buildings) > 0).astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        ok &= grown == 0
    return TerrainSampler(z, ok, transform)


def interpolated_terrain(sampler: TerrainSampler, min_cells: int = 50) -> TerrainSampler | None:
    """A DTM over the whole grid from the terrain cells (linear inside their hull,
    nearest outside): the fallback when the streets the ground cloud sees are holes
    of the satellite DSM (occluded between buildings in every view) and the terrain
    cells lie elsewhere. None when there are too few terrain cells."""
    from scipy.interpolate import griddata

    r, c = np.nonzero(sampler.terrain)
    if len(r) < min_cells:
        return None
    step = max(1, len(r) // 20000)            # a thinned set is enough for a smooth DTM
    r, c = r[::step], c[::step]
    v = sampler.dsm[r, c]
    rr, cc = np.mgrid[0:sampler.dsm.shape[0], 0:sampler.dsm.shape[1]]
    dtm = griddata((r, c), v, (rr, cc), method="linear")
    out = ~np.isfinite(dtm)                   # outside the terrain cells' hull: nearest
    dtm[out] = griddata((r, c), v, (rr[out], cc[out]), method="nearest")
    return TerrainSampler(dtm, np.ones(dtm.shape, bool), sampler.transform)


@dataclass(frozen=True)
class VerticalFit:
    offset: np.ndarray        # (q,) metres to add to the heights at each query arc length
    samples_s: np.ndarray     # arc lengths of the per-camera medians used
    samples_dz: np.ndarray
    points_used: int


def vertical_offsets(ground_xyz: np.ndarray, point_camera: np.ndarray, camera_s: np.ndarray,
                     sampler: TerrainSampler, query_s: np.ndarray, sigma_m: float,
                     min_points: int = 20, bin_m: float = 2.0) -> VerticalFit:
    """ground_xyz: ground-plane points already placed in map xy (heights in any datum);
    point_camera: the camera row (index into camera_s) of each point. Medians of the
    height difference are taken over the points of the cameras in each `bin_m` of arc
    length (a camera every few decimetres rarely has `min_points` terrain points of
    its own in a sparse dense cloud). Raises ValueError when no bin has enough points
    on terrain (no overlap with the DSM)."""
    dz = sampler(ground_xyz[:, :2]) - ground_xyz[:, 2]
    ok = np.isfinite(dz)
    ps = np.asarray(camera_s, np.float64)[np.asarray(point_camera, np.int64)[ok]]
    dz = dz[ok]
    key = np.floor(ps / bin_m).astype(np.int64) if bin_m > 0 else np.asarray(point_camera, np.int64)[ok]
    order = np.argsort(key, kind="stable")
    key, dz, ps = key[order], dz[order], ps[order]
    _, start, count = np.unique(key, return_index=True, return_counts=True)
    med, s, mass = [], [], []
    for a, n in zip(start, count):
        if n >= min_points:
            med.append(float(np.median(dz[a:a + n])))
            s.append(float(np.mean(ps[a:a + n])))
            mass.append(float(n))
    if not med:
        raise ValueError(f"no ground points over the DSM terrain: no vertical overlap "
                         f"({int(ok.sum())} of {len(ok)} ground points on terrain cells, fewer than "
                         f"{min_points} in every {bin_m:g} m of the path)")
    med, s, mass = np.array(med), np.array(s), np.array(mass)
    # Whole-camera outliers (a camera seeing mostly a car park's roof) go before the
    # final smoothing: residuals against a first smooth pass, robust scale.
    resid = med - smooth_along(s, s, med, mass, sigma_m)
    mad = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
    keep = np.abs(resid) <= max(4.0 * mad, 0.5)
    return VerticalFit(smooth_along(query_s, s[keep], med[keep], mass[keep], sigma_m), s[keep], med[keep],
                       int(mass[keep].sum()))


def fit_path_heights(ground_map: np.ndarray, point_camera: np.ndarray, camera_s: np.ndarray, dsm: np.ndarray,
                     transform, tophat: np.ndarray, buildings: np.ndarray, max_tophat_m: float,
                     sigma_m: float, log=None) -> tuple[VerticalFit, str]:
    """Per-camera height offsets from the terrain points of a ground cloud placed in
    map xy: against the DSM's terrain cells, else against a DTM interpolated from
    them (streets that are holes of the DSM). Returns the fit and which reference
    it used; raises ValueError when the DSM has no terrain at all."""
    sampler = terrain_sampler(dsm, transform, tophat, max_tophat_m, buildings)
    try:
        return vertical_offsets(ground_map, point_camera, camera_s, sampler, camera_s, sigma_m), "terrain cells"
    except ValueError as e:
        dtm = interpolated_terrain(sampler)
        if dtm is None:
            raise
        if log is not None:
            log.warning("%s; heights from a DTM interpolated from the DSM's terrain cells instead", e)
        return vertical_offsets(ground_map, point_camera, camera_s, dtm, camera_s, sigma_m), "interpolated terrain"


def cell_index(transform, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the north-up grid cell holding each map point (may be outside the grid)."""
    col = np.floor((np.asarray(x) - transform.c) / transform.a).astype(np.int64)
    row = np.floor((np.asarray(y) - transform.f) / transform.e).astype(np.int64)
    return row, col


def nearest_height(dsm: np.ndarray, transform):
    """f(x, y) -> the DSM cell's height under each map point, NaN outside the grid."""
    def at(x, y):
        r, c = cell_index(transform, x, y)
        ok = (r >= 0) & (r < dsm.shape[0]) & (c >= 0) & (c < dsm.shape[1])
        out = np.full(len(r), np.nan)
        out[ok] = dsm[r[ok], c[ok]]
        return out
    return at


def road_height_offsets(centres: np.ndarray, camera_s: np.ndarray, dsm: np.ndarray, transform,
                        camera_height_m: float, sigma_m: float, radius_m: float = 1.5,
                        max_spread_m: float = 0.5, bin_m: float = 2.0) -> VerticalFit:
    """Per-camera height offsets that put each camera `camera_height_m` above the DSM's
    road right under it. Needs cameras placed in plan to about a metre (the road match):
    the street under a car is flat across that, and the DSM is right there to a
    decimetre even where the top-hat finds no terrain (a street between tall blocks).
    Per camera the median of the valid cells within `radius_m` (a lower quantile would
    follow the DSM's noise down: 0.2 m on the medium bench), skipped when their
    interquartile range exceeds `max_spread_m` (a kerb, a tree crown over the road);
    medians per `bin_m` of arc length, outlying bins removed against a first smooth
    pass, smoothed over `sigma_m`. Raises ValueError when no camera has a road cell
    under it."""
    R = max(1, int(np.ceil(radius_m / abs(transform.a))))
    row, col = cell_index(transform, centres[:, 0], centres[:, 1])
    dz = np.full(len(centres), np.nan)
    for k in range(len(centres)):
        r, c = row[k], col[k]
        blk = dsm[max(r - R, 0):max(r + R + 1, 0), max(c - R, 0):max(c + R + 1, 0)]
        v = blk[np.isfinite(blk)]
        if len(v) < 3:
            continue
        lo, med, hi = np.percentile(v, [25, 50, 75])
        if hi - lo <= max_spread_m:
            dz[k] = med + camera_height_m - centres[k, 2]
    ok = np.flatnonzero(np.isfinite(dz))
    if len(ok) == 0:
        raise ValueError("no DSM road cell under any camera")
    s = np.asarray(camera_s, np.float64)
    key = np.floor(s[ok] / bin_m).astype(np.int64)
    _, start, count = np.unique(key, return_index=True, return_counts=True)   # s increases along rows
    med = np.array([np.median(dz[ok[a:a + n]]) for a, n in zip(start, count)])
    bs = np.array([np.mean(s[ok[a:a + n]]) for a, n in zip(start, count)])
    mass = count.astype(np.float64)
    resid = med - smooth_along(bs, bs, med, mass, sigma_m)
    mad = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
    keep = np.abs(resid) <= max(3.0 * mad, 0.2)
    return VerticalFit(smooth_along(s, bs[keep], med[keep], mass[keep], sigma_m), bs[keep], med[keep],
                       int(mass[keep].sum()))

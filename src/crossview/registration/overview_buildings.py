"""Over-view building extraction (seed 3.3.1): DSM white top-hat, height threshold,
NDVI tree removal, cleaning, connected components, boundary points.

Everything here works on a north-up raster grid described by a GDAL affine
(x = a*col + c, y = e*row + f with e < 0); results are returned in map units.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class OverviewBuildings:
    labels: np.ndarray            # (rows, cols) int32, 0 = background, 1..M = building segments
    boundary: np.ndarray          # (rows, cols) bool, inner boundary pixels of the segments
    boundary_xy: np.ndarray       # (nb, 2) map coordinates of the boundary pixel centres
    boundary_label: np.ndarray    # (nb,) segment id of each boundary point
    centroids: np.ndarray         # (M, 2) map coordinates of each segment's area centroid
    areas_m2: np.ndarray          # (M,)
    bboxes: np.ndarray            # (M, 4) xmin, ymin, xmax, ymax in map units
    tophat: np.ndarray            # (rows, cols) float32 DSM minus its opening (m)

    @property
    def count(self) -> int:
        return len(self.centroids)


def _disk(diameter_px: int) -> np.ndarray:
    d = max(3, int(diameter_px) | 1)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def white_tophat(dsm: np.ndarray, gsd: float, size_m: float) -> np.ndarray:
    """DSM minus its grey opening by a disk as wide as the largest expected building:
    whatever the disk cannot fit under (buildings, trees) keeps its height above the terrain."""
    z = np.asarray(dsm, np.float32)
    ok = np.isfinite(z)
    if not ok.any():
        return np.zeros_like(z)
    # Holes would read as pits that the opening spreads. Each is filled with the
    # lowest valid height around it (within 3 m, else within the disk): that can
    # only lower the local terrain estimate, never raise a false building. The
    # city-wide 2nd percentile did the same on flat ground, but on a slope, with
    # occlusion holes along every street, it sank the opening metres below the
    # street and streets became "buildings" (medium city: 47 % of the camera
    # positions).
    disk = _disk(round(size_m / gsd))
    masked = np.where(ok, z, np.float32(np.inf))
    near = cv2.erode(masked, _disk(round(3.0 / gsd)))
    wide = cv2.erode(masked, disk)
    low = np.float32(np.nanpercentile(z[ok], 2))
    fill = np.where(np.isfinite(near), near, np.where(np.isfinite(wide), wide, low))
    filled = np.where(ok, z, fill).astype(np.float32)
    opened = cv2.morphologyEx(filled, cv2.MORPH_OPEN, disk)
    out = filled - opened
    out[~ok] = 0.0
    return out


def building_mask(tophat: np.ndarray, min_height_m: float, gsd: float, min_area_m2: float,
                  ndvi: np.ndarray | None = None, ndvi_threshold: float = 0.3) -> np.ndarray:
    """Tall enough, not vegetation, cleaned of speckle and thin leftovers, holes filled."""
    mask = tophat > min_height_m
    if ndvi is not None:
        veg = np.nan_to_num(np.asarray(ndvi, np.float32), nan=-1.0) > ndvi_threshold
        # A tree's NDVI footprint is ragged; grow it a little so its fringe goes too.
        veg = cv2.dilate(veg.astype(np.uint8), _disk(3)).astype(bool)
        mask &= ~veg
    m8 = mask.astype(np.uint8)
    # An opening about 1.5 m wide drops the thin slivers that blurred tree/roof edges leave.
    k = _disk(max(3, round(1.5 / gsd)))
    m8 = cv2.morphologyEx(m8, cv2.MORPH_OPEN, k)
    m8 = cv2.morphologyEx(m8, cv2.MORPH_CLOSE, k)
    m8 = _fill_holes(m8, max(4, round(25.0 / (gsd * gsd))))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] * gsd * gsd >= min_area_m2
    return keep[lab]


def _fill_holes(m8: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill enclosed background pieces up to `max_hole_px`: noise pits on roofs.
    Larger enclosed pieces are courtyards and keep their inner façades as boundary."""
    inv = (m8 == 0).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    hole = stats[:, cv2.CC_STAT_AREA] <= max_hole_px
    hole[0] = False
    hole[np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])] = False
    out = m8.copy()
    out[hole[lab]] = 1
    return out


def half_height_edges(mask: np.ndarray, tophat: np.ndarray, gsd: float, reach_m: float = 2.0) -> np.ndarray:
    """Move each segment's edge to where the top-hat crosses half the segment's height.

    The MVS DSM is a blurred step at a wall; a fixed height threshold puts the edge
    on the low side of the blur for tall buildings, half the step height puts it
    where the wall is (for a symmetric blur), which is what façades must meet."""
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    med = np.zeros(n)
    flat = lab.ravel()
    vals = tophat.ravel()
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(n + 1))
    for k in range(1, n):
        med[k] = np.median(vals[order[bounds[k]:bounds[k + 1]]])
    # Grow each label into its neighbourhood so the half-height test can also push
    # an edge outwards; ties between buildings go to the nearer one (the dilation order).
    r = max(1, int(round(reach_m / gsd)))
    grown = cv2.dilate(lab.astype(np.float32), _disk(2 * r + 1)).astype(np.int32)
    grown = np.where(lab > 0, lab, grown)
    out = (grown > 0) & (tophat > 0.5 * med[grown])
    out8 = cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return out8.astype(bool) & ((mask > 0) | cv2.dilate(mask.astype(np.uint8), _disk(2 * r + 1)).astype(bool))


def segments_from_mask(mask: np.ndarray, transform) -> OverviewBuildings:
    """Connected components and their inner boundaries, in map coordinates."""
    a, c, e, f = float(transform.a), float(transform.c), float(transform.e), float(transform.f)
    gsd = abs(a)
    m8 = mask.astype(np.uint8)
    n, lab, stats, cent = cv2.connectedComponentsWithStats(m8, connectivity=8)
    eroded = cv2.erode(m8, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    boundary = (m8 > 0) & (eroded == 0)
    rows, cols = np.nonzero(boundary)
    xy = np.stack([a * (cols + 0.5) + c, e * (rows + 0.5) + f], axis=1)
    centroids = np.stack([a * (cent[1:, 0] + 0.5) + c, e * (cent[1:, 1] + 0.5) + f], axis=1)
    x0 = a * stats[1:, cv2.CC_STAT_LEFT] + c
    x1 = x0 + a * stats[1:, cv2.CC_STAT_WIDTH]
    y1 = e * stats[1:, cv2.CC_STAT_TOP] + f
    y0 = y1 + e * stats[1:, cv2.CC_STAT_HEIGHT]
    return OverviewBuildings(lab.astype(np.int32), boundary, xy, lab[rows, cols].astype(np.int32),
                             centroids.reshape(-1, 2), stats[1:, cv2.CC_STAT_AREA] * gsd * gsd,
                             np.stack([x0, y0, x1, y1], axis=1).reshape(-1, 4), np.zeros(0, np.float32))


def extract_overview_buildings(dsm: np.ndarray, transform, *, tophat_size_m: float, min_height_m: float,
                               min_area_m2: float, ndvi: np.ndarray | None = None,
                               ndvi_threshold: float = 0.3) -> OverviewBuildings:
    gsd = abs(float(transform.a))
    th = white_tophat(dsm, gsd, tophat_size_m)
    mask = building_mask(th, min_height_m, gsd, min_area_m2, ndvi, ndvi_threshold)
    mask = half_height_edges(mask, th, gsd)
    seg = segments_from_mask(mask, transform)
    return OverviewBuildings(seg.labels, seg.boundary, seg.boundary_xy, seg.boundary_label, seg.centroids,
                             seg.areas_m2, seg.bboxes, th)


def ndvi_from_ortho(ortho: np.ndarray) -> np.ndarray | None:
    """NDVI from an (R, G, B, NIR) orthophoto; None when there is no NIR band."""
    if ortho.ndim != 3 or ortho.shape[0] < 4:
        return None
    r, nir = ortho[0].astype(np.float32), ortho[3].astype(np.float32)
    s = r + nir
    return np.where(s > 0, (nir - r) / np.maximum(s, 1e-6), np.nan).astype(np.float32)


def footprint_polygons(labels: np.ndarray, transform) -> list[tuple[int, list[list[float]]]]:
    """Outer contour of each segment in map coordinates (for GeoJSON)."""
    a, c, e, f = float(transform.a), float(transform.c), float(transform.e), float(transform.f)
    out = []
    for k in range(1, int(labels.max(initial=0)) + 1):
        m = (labels == k).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            continue
        cnt = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
        ring = np.stack([a * (cnt[:, 0] + 0.5) + c, e * (cnt[:, 1] + 0.5) + f], axis=1)
        ring = np.vstack([ring, ring[:1]])
        out.append((k, ring.tolist()))
    return out

"""Ground-view building extraction (seed 3.3.1): k-NN PCA normals, the vertical
direction by voting, metric scale from the camera height, projection onto the
horizontal plane and region growing of façade cells into segments.

A monocular cloud has an arbitrary frame and scale, so nothing here assumes z is
up or that units are metres until `level_frame` has found both.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree


def pca_normals(xyz: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (smallest-eigenvalue direction of each k-neighbourhood) and the
    surface variation lambda_min / sum(lambda), which is small on planes."""
    xyz = np.asarray(xyz, np.float64)
    k = int(min(k, len(xyz)))
    _, idx = cKDTree(xyz).query(xyz, k=k, workers=-1)
    nb = xyz[idx]
    nb -= nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb) / k
    w, v = np.linalg.eigh(cov)
    normals = v[:, :, 0]
    variation = w[:, 0] / np.maximum(w.sum(axis=1), 1e-30)
    return normals, variation


def fibonacci_hemisphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = i / n                                     # uniform in cos(polar angle) on the upper half
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def vertical_direction(normals: np.ndarray, tolerance_deg: float, *, prior: np.ndarray | None = None,
                       prior_cone_deg: float = 30.0, n_candidates: int = 3000, max_normals: int = 20000,
                       rng: np.random.Generator | None = None) -> np.ndarray:
    """The direction that the most normals are perpendicular to (façades) or parallel
    to (ground): a vote over candidate directions, then a least-squares polish on the
    façades alone (walls are vertical, sloping terrain is not level).

    Along a straight street the street direction wins the same vote (both façades and
    the road are perpendicular to it), so a `prior` up (the mean camera up axis of an
    upright vehicle camera) limits the candidates to a cone around it."""
    rng = rng or np.random.default_rng(0)
    n = np.asarray(normals, np.float64)
    n = n[np.isfinite(n).all(1)]
    if len(n) > max_normals:
        n = n[rng.choice(len(n), max_normals, replace=False)]
    sin_t, cos_t = np.sin(np.radians(tolerance_deg)), np.cos(np.radians(tolerance_deg))

    def votes(cands):
        d = np.abs(n @ cands.T)
        return ((d < sin_t) | (d > cos_t)).sum(axis=0)

    if prior is None:
        cands = fibonacci_hemisphere(n_candidates)
    else:
        prior = np.asarray(prior, np.float64) / np.linalg.norm(prior)
        cands = _cone(prior, np.radians(prior_cone_deg), n_candidates)
    best = cands[np.argmax(votes(cands))]
    # A finer vote in a cone around the winner: the coarse lattice spacing is a few degrees.
    local = _cone(best, np.radians(5.0), 800)
    best = local[np.argmax(votes(local))]
    for _ in range(3):
        fac = n[np.abs(n @ best) < sin_t]
        if len(fac) < 3:
            break
        # A small pull towards the vote keeps the polish from sliding along a direction
        # the façades leave free (a straight street has walls of one orientation only).
        pull = 0.01 * len(fac) * (np.eye(3) - np.outer(best, best))
        w, vecs = np.linalg.eigh(fac.T @ fac + pull)
        cand = vecs[:, 0]
        best = cand if cand @ best >= 0 else -cand
    if prior is not None and best @ prior < 0:
        best = -best
    return best / np.linalg.norm(best)


def _cone(axis: np.ndarray, half_angle: float, n: int) -> np.ndarray:
    e1, e2 = horizontal_basis(axis)
    i = np.arange(n) + 0.5
    cos_a = 1 - (1 - np.cos(half_angle)) * i / n
    sin_a = np.sqrt(1 - cos_a ** 2)
    phi = np.pi * (1 + 5 ** 0.5) * i
    return (cos_a[:, None] * axis + sin_a[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2))


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, up)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


@dataclass(frozen=True)
class LevelFrame:
    """Maps the monocular cloud into a metric, levelled frame: q = scale * B @ (p - origin),
    with B's rows (e1, e2, up), so q[:, 2] is height and q[:, :2] the horizontal plane."""

    origin: np.ndarray
    B: np.ndarray
    scale: float
    camera_height_units: float      # the camera height measured in cloud units

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(p, np.float64) - self.origin) @ self.B.T

    def sim3(self):
        """The same map as a Sim3 (y = s R x + t)."""
        from crossview.geometry.transforms import Sim3

        return Sim3(self.B, -self.scale * self.B @ self.origin, self.scale)


def level_frame(xyz: np.ndarray, normals: np.ndarray, camera_centres: np.ndarray, *, tolerance_deg: float,
                camera_height_m: float | None, scale: float | None = None,
                camera_up: np.ndarray | None = None, planar: np.ndarray | None = None) -> LevelFrame:
    """Vertical by voting, oriented so the cameras are above the ground; metric scale
    from the camera height above the ground points under the trajectory, unless a
    scale is given (GPS). `camera_up` is the prior for the vote; `planar` selects the
    normals trusted in it (low surface variation)."""
    up = vertical_direction(normals if planar is None else normals[planar], tolerance_deg, prior=camera_up)
    cos_t = np.cos(np.radians(tolerance_deg))
    ground = np.abs(normals @ up) > cos_t
    if ground.sum() < 10:
        raise ValueError("no ground-plane points (normals parallel to the vertical) in the ground cloud")
    gp = xyz[ground]
    if np.median(camera_centres @ up) < np.median(gp @ up):
        up = -up
    e1, e2 = horizontal_basis(up)
    B = np.stack([e1, e2, up])
    origin = camera_centres.mean(axis=0)
    h_units = camera_height_above_ground(gp @ B.T, camera_centres @ B.T)
    if scale is None:
        if camera_height_m is None or not np.isfinite(h_units) or h_units <= 0:
            raise ValueError("cannot fix the metric scale: no GPS and no camera height above a ground plane")
        scale = camera_height_m / h_units
    return LevelFrame(origin, B, float(scale), float(h_units))


def camera_height_above_ground(ground_q: np.ndarray, cams_q: np.ndarray) -> float:
    """Median height of the trajectory over the ground points lying (nearly) under it,
    in the cloud's units; the 'under' radius shrinks to the height found, so it needs
    no prior unit."""
    tree = cKDTree(cams_q[:, :2])
    d, j = tree.query(ground_q[:, :2], workers=-1)
    dh = cams_q[j, 2] - ground_q[:, 2]
    pos = dh > 0
    if not pos.any():
        return float("nan")
    h = float(np.median(dh[pos]))
    for _ in range(3):
        sel = pos & (d < h)
        if sel.sum() < 10:
            break
        h = float(np.median(dh[sel]))
    return h


def height_above_ground(q: np.ndarray, ground: np.ndarray, k: int = 8) -> np.ndarray:
    """Height of each levelled point over the median of its k nearest (in plan) ground points."""
    gq = q[ground]
    if len(gq) == 0:
        return np.full(len(q), np.nan)
    k = int(min(k, len(gq)))
    _, j = cKDTree(gq[:, :2]).query(q[:, :2], k=k, workers=-1)
    z = gq[:, 2][j.reshape(len(q), -1)]
    return q[:, 2] - np.median(z, axis=1)


@dataclass(frozen=True)
class GroundSegments:
    """Façade cells on the horizontal plane, grouped into building segments."""

    cell_xy: np.ndarray            # (nc, 2) mean horizontal position of the façade points in each cell (m)
    cell_segment: np.ndarray       # (nc,) segment id (0..N-1) of each cell
    cell_count: np.ndarray         # (nc,) points in each cell
    point_segment: np.ndarray      # (n,) segment id of every input point, -1 when in none
    centroids: np.ndarray          # (N, 2)
    point_counts: np.ndarray       # (N,) points per segment

    @property
    def count(self) -> int:
        return len(self.centroids)

    def boundary(self, k: int) -> np.ndarray:
        return self.cell_xy[self.cell_segment == k]


def facade_segments(q: np.ndarray, normals_q: np.ndarray, *, tolerance_deg: float, grid_m: float,
                    min_points: int, angle_deg: float = 50.0, reach_m: float = 1.0,
                    min_coherence: float = 0.5, min_cell_points: int = 2,
                    height_above_ground: np.ndarray | None = None, wall_foot_m: float = 1.0,
                    wall_top_m: float = 2.5, min_extent_m: float = 4.0) -> GroundSegments:
    """Points with horizontal normals, projected onto the plane, binned at `grid_m`;
    cells whose normals agree (façades, not foliage) are grown into segments; segments
    under `min_points` points are dropped.

    With `height_above_ground` (per point) a cell must also reach down to within
    `wall_foot_m` of the ground and up past `wall_top_m`: walls stand on the street,
    while the camera-facing side of a tree crown floats above it (it would otherwise
    make an arc of coherent façade-like cells) and cars are too low.

    q: levelled metric coordinates (z up); normals_q: normals in the same frame."""
    nz = np.abs(normals_q[:, 2])
    fac = nz < np.sin(np.radians(tolerance_deg))
    idx = np.flatnonzero(fac)
    point_segment = np.full(len(q), -1, np.int64)
    if len(idx) == 0:
        return _empty(point_segment)
    xy = q[idx, :2]
    nh = normals_q[idx, :2]
    nh = nh / np.maximum(np.linalg.norm(nh, axis=1, keepdims=True), 1e-12)
    # A wall seen from both sides or a normal's sign flip must not cancel: double the
    # angle so n and -n vote the same (axial statistics).
    ang = 2 * np.arctan2(nh[:, 1], nh[:, 0])
    lo = xy.min(axis=0)
    ij = np.floor((xy - lo) / grid_m).astype(np.int64)
    w, h = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    flat = ij[:, 1] * w + ij[:, 0]
    count = np.bincount(flat, minlength=w * h).astype(np.float64)
    cs = np.bincount(flat, np.cos(ang), w * h)
    sn = np.bincount(flat, np.sin(ang), w * h)
    with np.errstate(invalid="ignore", divide="ignore"):
        coherence = np.hypot(cs, sn) / count
        half = 0.5 * np.arctan2(sn, cs)
    good = (count >= min_cell_points) & (coherence >= min_coherence)
    if height_above_ground is not None:
        hag = np.asarray(height_above_ground, np.float64)[idx]
        lo_h = np.full(w * h, np.inf)
        hi_h = np.full(w * h, -np.inf)
        np.minimum.at(lo_h, flat, hag)
        np.maximum.at(hi_h, flat, hag)
        good &= (lo_h <= wall_foot_m) & (hi_h >= wall_top_m)
    occ = np.where(good, count, 0).reshape(h, w)
    nx, ny = np.cos(half).reshape(h, w), np.sin(half).reshape(h, w)
    lab = _region_grow(occ, nx, ny, np.cos(np.radians(angle_deg)), max(1, int(round(reach_m / grid_m))))
    cell_lab = lab.ravel()[flat]
    keep_pts = cell_lab >= 0
    n_lab = int(lab.max()) + 1
    sizes = np.bincount(cell_lab[keep_pts], minlength=n_lab)
    lo_x = np.full(n_lab, np.inf)
    hi_x = np.full(n_lab, -np.inf)
    lo_y, hi_y = lo_x.copy(), hi_x.copy()
    lp = cell_lab[keep_pts]
    np.minimum.at(lo_x, lp, xy[keep_pts, 0])
    np.maximum.at(hi_x, lp, xy[keep_pts, 0])
    np.minimum.at(lo_y, lp, xy[keep_pts, 1])
    np.maximum.at(hi_y, lp, xy[keep_pts, 1])
    extent = np.hypot(hi_x - lo_x, hi_y - lo_y)
    big = np.flatnonzero((sizes >= min_points) & (extent >= min_extent_m))
    remap = np.full(len(sizes), -1, np.int64)
    remap[big] = np.arange(len(big))
    seg_of_pt = np.where(keep_pts, remap[np.maximum(cell_lab, 0)], -1)
    point_segment[idx] = seg_of_pt
    sel = seg_of_pt >= 0
    if not sel.any():
        return _empty(point_segment)
    # Cells are keyed by (segment, flat cell) so one cell never mixes two segments.
    key = seg_of_pt[sel] * (w * h) + flat[sel]
    uk, inv = np.unique(key, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    cx = np.bincount(inv, xy[sel, 0]) / cnt
    cy = np.bincount(inv, xy[sel, 1]) / cnt
    cell_seg = (uk // (w * h)).astype(np.int64)
    cell_xy = np.stack([cx, cy], axis=1)
    n_seg = len(big)
    cen = np.stack([np.bincount(cell_seg, cx, n_seg), np.bincount(cell_seg, cy, n_seg)], axis=1)
    cen /= np.bincount(cell_seg, minlength=n_seg)[:, None]
    return GroundSegments(cell_xy, cell_seg, cnt.astype(np.int64), point_segment, cen, sizes[big].astype(np.int64))


@numba.njit(cache=True)
def _region_grow(occ, nx, ny, angle_cos, reach):
    """Seeded region growing on the cell grid (seeds in order of point count): a
    neighbour within `reach` cells joins when its axial normal direction agrees."""
    h, w = occ.shape
    lab = np.full((h, w), -1, np.int32)
    flat_occ = occ.ravel()
    order = np.argsort(-flat_occ)
    stack = np.empty(h * w, np.int64)
    current = 0
    for flat in order:
        if flat_occ[flat] <= 0:
            break
        r0, c0 = flat // w, flat % w
        if lab[r0, c0] >= 0:
            continue
        lab[r0, c0] = current
        top = 1
        stack[0] = flat
        while top > 0:
            top -= 1
            f = stack[top]
            r, c = f // w, f % w
            for dr in range(-reach, reach + 1):
                rr = r + dr
                if rr < 0 or rr >= h:
                    continue
                for dc in range(-reach, reach + 1):
                    cc = c + dc
                    if cc < 0 or cc >= w or lab[rr, cc] >= 0 or occ[rr, cc] <= 0:
                        continue
                    if abs(nx[r, c] * nx[rr, cc] + ny[r, c] * ny[rr, cc]) < angle_cos:
                        continue
                    lab[rr, cc] = current
                    stack[top] = rr * w + cc
                    top += 1
        current += 1
    return lab


def _empty(point_segment: np.ndarray) -> GroundSegments:
    z2 = np.zeros((0, 2))
    zi = np.zeros(0, np.int64)
    return GroundSegments(z2, zi, zi, point_segment, z2, zi)

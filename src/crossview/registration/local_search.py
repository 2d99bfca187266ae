"""Local registration by building-boundary matching (seed 3.3.2).

For every ground segment (source P_s, centred on its centroid) against every
over-view segment (destination P_d) and every rotation of a sweep over [0, 2 pi)
the search finds a translation and scores it on the distance map of the over-view
boundaries: M x N x (360 / step) hypotheses. Two stages per rotation:

1. a sampled exhaustive translation search: the rotated segment rasterised on a
   coarse grid is correlated with the (truncated) distance map, giving the chamfer
   cost of every translation at once (cv2.matchTemplate); the best translation in
   the window of each over-view segment is its start;
2. grouped closest points: the source points are split into groups of c
   consecutive points, each group votes with its member closest to the boundary
   (its nearest boundary point comes from the distance transform's labels), and
   the translation moves by the mean vote; a few rounds, all hypotheses at once.

Hypotheses are then re-scored with every ground boundary point within a radius
(a fraction of the trajectory length) and dropped above a mean error (2 m).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from crossview.geometry.transforms import Sim2
from crossview.io.raster import cell_index


@dataclass(frozen=True)
class DistanceMap:
    """Distance (m) to the nearest over-view boundary pixel, on a grid whose row index
    grows with y (flipped from the north-up raster so rotations keep their sign)."""

    dist: np.ndarray           # (H, W) float32
    near_x: np.ndarray         # (H, W) float64 (map coordinates need it) x of the nearest boundary pixel centre
    near_y: np.ndarray         # (H, W) float64
    x0: float                  # map x of the left edge
    y0: float                  # map y of the bottom edge
    gsd: float

    def lookup(self, xy: np.ndarray, far: float = np.inf) -> np.ndarray:
        return _bilinear(self.dist, self.x0, self.y0, self.gsd, np.ascontiguousarray(xy, np.float64), far)

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) nearest boundary pixel centre and (n,) distance per point (cell lookup);
        off the grid the distance is inf and the point returned is the query itself."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        h, w = self.dist.shape
        c = np.floor((xy[:, 0] - self.x0) / self.gsd).astype(np.int64)
        r = np.floor((xy[:, 1] - self.y0) / self.gsd).astype(np.int64)
        ok = (c >= 0) & (r >= 0) & (c < w) & (r < h)
        near = xy.copy()
        near[ok, 0] = self.near_x[r[ok], c[ok]]
        near[ok, 1] = self.near_y[r[ok], c[ok]]
        dist = np.full(len(xy), np.inf)
        dist[ok] = np.linalg.norm(near[ok] - xy[ok], axis=1)
        return near, dist


def distance_map(boundary: np.ndarray, transform) -> DistanceMap:
    """Euclidean distance transform of a north-up boundary mask (cv2.distanceTransform)."""
    up = np.ascontiguousarray(np.flipud(boundary))
    src = np.where(up, 0, 255).astype(np.uint8)
    dist, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    gsd = abs(float(transform.a))
    x0 = float(transform.c)
    y0 = float(transform.f) + float(transform.e) * boundary.shape[0]
    rows, cols = np.nonzero(up)
    lut_x = np.zeros(labels.max() + 1, np.float64)
    lut_y = np.zeros(labels.max() + 1, np.float64)
    lab = labels[rows, cols]
    lut_x[lab] = x0 + (cols + 0.5) * gsd
    lut_y[lab] = y0 + (rows + 0.5) * gsd
    return DistanceMap((dist * gsd).astype(np.float32), lut_x[labels], lut_y[labels], x0, y0, gsd)


@numba.njit(cache=True)
def _bilinear(img, x0, y0, gsd, xy, far):
    h, w = img.shape
    out = np.empty(len(xy))
    for i in range(len(xy)):
        u = (xy[i, 0] - x0) / gsd - 0.5
        v = (xy[i, 1] - y0) / gsd - 0.5
        if not (0.0 <= u < w - 1 and 0.0 <= v < h - 1):
            out[i] = far
            continue
        c, r = int(u), int(v)
        fu, fv = u - c, v - r
        out[i] = ((1 - fu) * (1 - fv) * img[r, c] + fu * (1 - fv) * img[r, c + 1]
                  + (1 - fu) * fv * img[r + 1, c] + fu * fv * img[r + 1, c + 1])
    return out


@dataclass(frozen=True)
class Hypotheses:
    """One row per surviving hypothesis; `transform(k)` maps levelled ground xy to map xy."""

    segment: np.ndarray        # (H,) ground segment
    target: np.ndarray         # (H,) over-view segment whose window gave it
    theta: np.ndarray          # (H,) rad
    t: np.ndarray              # (H, 2) map position of the ground segment's centroid
    centroid: np.ndarray       # (H, 2) that centroid in the levelled ground frame
    error_m: np.ndarray        # (H,) mean distance of the segment's own points
    radius_error_m: np.ndarray  # (H,) mean distance of all points within the radius

    def __len__(self) -> int:
        return len(self.segment)

    def transform(self, k: int) -> Sim2:
        R = np.array([[np.cos(self.theta[k]), -np.sin(self.theta[k])], [np.sin(self.theta[k]), np.cos(self.theta[k])]])
        return Sim2(1.0, float(self.theta[k]), self.t[k] - R @ self.centroid[k])

    def subset(self, idx) -> "Hypotheses":
        return Hypotheses(*(getattr(self, f)[idx] for f in ("segment", "target", "theta", "t", "centroid",
                                                            "error_m", "radius_error_m")))


@dataclass(frozen=True)
class SearchStats:
    evaluated: int             # M x N x rotations hypotheses scored
    seconds: float
    kept: int

    @property
    def per_second(self) -> float:
        return self.evaluated / max(self.seconds, 1e-9)


def order_along(points: np.ndarray) -> np.ndarray:
    """Points sorted along their principal axis, so groups of c consecutive points are
    spatially compact pieces of the façade."""
    c = points - points.mean(0)
    if len(points) < 2:
        return points
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return points[np.argsort(c @ vt[0])]


@numba.njit(cache=True, parallel=True)
def _refine(P, thetas, T0, dist, near_x, near_y, x0, y0, gsd, group, iters, gate, trunc):
    """Grouped closest-point translation refinement of many (theta, t) starts of one
    source segment; returns refined t and the mean truncated distance."""
    nh = len(thetas)
    n = len(P)
    h, w = dist.shape
    T = T0.copy()
    err = np.empty(nh)
    ng = (n + group - 1) // group
    for k in numba.prange(nh):
        ct, st = np.cos(thetas[k]), np.sin(thetas[k])
        tx, ty = T[k, 0], T[k, 1]
        for _ in range(iters):
            sx = 0.0
            sy = 0.0
            cnt = 0
            for g in range(ng):
                best = np.inf
                bx = 0.0
                by = 0.0
                for i in range(g * group, min(n, (g + 1) * group)):
                    px = ct * P[i, 0] - st * P[i, 1] + tx
                    py = st * P[i, 0] + ct * P[i, 1] + ty
                    c = int((px - x0) / gsd)
                    r = int((py - y0) / gsd)
                    if c < 0 or r < 0 or c >= w or r >= h:
                        continue
                    d = dist[r, c]
                    if d < best:
                        best = d
                        bx = near_x[r, c] - px
                        by = near_y[r, c] - py
                if best < gate:
                    sx += bx
                    sy += by
                    cnt += 1
            if cnt == 0:
                break
            tx += sx / cnt
            ty += sy / cnt
        total = 0.0
        for i in range(n):
            px = ct * P[i, 0] - st * P[i, 1] + tx
            py = st * P[i, 0] + ct * P[i, 1] + ty
            total += _dist_at(dist, px, py, x0, y0, gsd, trunc)
        T[k, 0] = tx
        T[k, 1] = ty
        err[k] = total / n
    return T, err


@numba.njit(cache=True, inline="always")
def _dist_at(dist, px, py, x0, y0, gsd, trunc):
    """Bilinear distance-map value at map point (px, py), truncated; `trunc` outside."""
    h, w = dist.shape
    u = (px - x0) / gsd - 0.5
    v = (py - y0) / gsd - 0.5
    if 0.0 <= u < w - 1 and 0.0 <= v < h - 1:
        c, r = int(u), int(v)
        fu, fv = u - c, v - r
        d = ((1 - fu) * (1 - fv) * dist[r, c] + fu * (1 - fv) * dist[r, c + 1]
             + (1 - fu) * fv * dist[r + 1, c] + fu * fv * dist[r + 1, c + 1])
        return min(d, trunc)
    return trunc


@numba.njit(cache=True, parallel=True)
def _score(P, thetas, T, centroid, dist, x0, y0, gsd, trunc):
    """Mean truncated distance of the points P (levelled frame) under each hypothesis."""
    nh = len(thetas)
    n = len(P)
    out = np.empty(nh)
    for k in numba.prange(nh):
        ct, st = np.cos(thetas[k]), np.sin(thetas[k])
        total = 0.0
        for i in range(n):
            qx = P[i, 0] - centroid[k, 0]
            qy = P[i, 1] - centroid[k, 1]
            px = ct * qx - st * qy + T[k, 0]
            py = st * qx + ct * qy + T[k, 1]
            total += _dist_at(dist, px, py, x0, y0, gsd, trunc)
        out[k] = total / max(n, 1)
    return out


def _coarse_costs(P: np.ndarray, thetas: np.ndarray, coarse: np.ndarray, cell: float, half: int) -> np.ndarray:
    """(rotations, Hr, Wr) chamfer cost of every coarse translation: template = the
    rotated points binned on a (2 half + 1)^2 grid centred on the centroid."""
    side = 2 * half + 1
    out = None
    for k, th in enumerate(thetas):
        c, s = np.cos(th), np.sin(th)
        q = P @ np.array([[c, s], [-s, c]])
        ij = np.floor(q / cell + half + 0.5).astype(np.int64)
        ok = (ij >= 0).all(1) & (ij < side).all(1)
        templ = np.bincount(ij[ok, 1] * side + ij[ok, 0], minlength=side * side).astype(np.float32)
        res = cv2.matchTemplate(coarse, templ.reshape(side, side), cv2.TM_CCORR)
        if out is None:
            out = np.empty((len(thetas),) + res.shape, np.float32)
        out[k] = res
    return out / max(len(P), 1)


@dataclass(frozen=True)
class SearchPrior:
    """Where a position fix (GPS) puts the segments: hypotheses farther than radius_m
    from `centroids` (S, 2, map) or turned more than max_rotation from `theta` are not
    searched. Without it every over-view building at every rotation is a candidate,
    which a handful of ground walls cannot disambiguate."""

    centroids: np.ndarray
    theta: float
    radius_m: float
    max_rotation: float


def search(segments: list[np.ndarray], centroids: np.ndarray, dm: DistanceMap, target_bboxes: np.ndarray, *,
           rotation_step_deg: float, group_size: int, radius_m: float, max_mean_error_m: float,
           coarse_cell_m: float = 1.0, truncate_m: float = 5.0, window_margin_m: float = 5.0,
           refine_iters: int = 5, max_per_segment: int = 24,
           prior: SearchPrior | None = None) -> tuple[Hypotheses, SearchStats]:
    """All ground segments against all over-view segments at every rotation (or, with
    a prior, those near where it puts each segment).

    segments: boundary points (levelled metric frame) per ground segment; centroids
    their centroids; target_bboxes (M, 4) the over-view segments' map bboxes."""
    import time

    t0 = time.perf_counter()
    thetas = np.radians(np.arange(0.0, 360.0, rotation_step_deg))
    if prior is not None:
        turn = np.abs((thetas - prior.theta + np.pi) % (2 * np.pi) - np.pi)
        thetas = thetas[turn <= prior.max_rotation + np.radians(rotation_step_deg) / 2]
    n_rot = len(thetas)
    trunc_dist = np.minimum(dm.dist, truncate_m)
    f = max(1, int(round(coarse_cell_m / dm.gsd)))
    cell = f * dm.gsd
    Hc, Wc = trunc_dist.shape[0] // f, trunc_dist.shape[1] // f
    coarse = cv2.resize(trunc_dist[:Hc * f, :Wc * f], (Wc, Hc), interpolation=cv2.INTER_AREA)
    all_pts = np.concatenate(segments) if segments else np.zeros((0, 2))
    rows: list[tuple] = []
    evaluated = 0
    for i, pts in enumerate(segments):
        P = order_along(np.asarray(pts, np.float64) - centroids[i])
        half = int(np.ceil(np.abs(P).max() / cell)) + 1 if len(P) else 1
        pad = half + 1
        img = cv2.copyMakeBorder(coarse, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=float(truncate_m))
        costs = _coarse_costs(P, thetas, img, cell, half)
        # res index (r, c) puts the template centre (the centroid) on coarse cell (r + half - pad, c + half - pad).
        off = half - pad
        starts, tgt, th_idx = [], [], []
        Hr, Wr = costs.shape[1:]
        for j, (bx0, by0, bx1, by1) in enumerate(target_bboxes):
            if prior is not None:
                px, py = prior.centroids[i]
                gap = np.hypot(max(bx0 - px, 0.0, px - bx1), max(by0 - py, 0.0, py - by1))
                if gap > prior.radius_m + window_margin_m:
                    continue
            c_lo = int(np.floor((bx0 - window_margin_m - dm.x0) / cell)) - off
            c_hi = int(np.ceil((bx1 + window_margin_m - dm.x0) / cell)) - off
            r_lo = int(np.floor((by0 - window_margin_m - dm.y0) / cell)) - off
            r_hi = int(np.ceil((by1 + window_margin_m - dm.y0) / cell)) - off
            if prior is not None:
                # the window's best start must be one the fix allows: a wall fits both
                # sides of a building, and the far side would win as often as not
                c_lo = max(c_lo, int(np.floor((px - prior.radius_m - dm.x0) / cell)) - off)
                c_hi = min(c_hi, int(np.ceil((px + prior.radius_m - dm.x0) / cell)) - off)
                r_lo = max(r_lo, int(np.floor((py - prior.radius_m - dm.y0) / cell)) - off)
                r_hi = min(r_hi, int(np.ceil((py + prior.radius_m - dm.y0) / cell)) - off)
            c_lo, r_lo = max(c_lo, 0), max(r_lo, 0)
            c_hi, r_hi = min(c_hi, Wr - 1), min(r_hi, Hr - 1)
            if c_lo > c_hi or r_lo > r_hi:
                continue
            win = costs[:, r_lo:r_hi + 1, c_lo:c_hi + 1].reshape(n_rot, -1)
            am = win.argmin(axis=1)
            rr, cc = np.divmod(am, c_hi - c_lo + 1)
            tx = dm.x0 + (cc + c_lo + off + 0.5) * cell
            ty = dm.y0 + (rr + r_lo + off + 0.5) * cell
            starts.append(np.stack([tx, ty], axis=1))
            tgt.append(np.full(n_rot, j))
            th_idx.append(np.arange(n_rot))
        if not starts:
            continue
        T0 = np.concatenate(starts)
        tgt_a = np.concatenate(tgt)
        th_a = thetas[np.concatenate(th_idx)]
        T, err = _refine(np.ascontiguousarray(P), th_a, T0, dm.dist, dm.near_x, dm.near_y, dm.x0, dm.y0, dm.gsd,
                         int(group_size), int(refine_iters), 2.0 * max_mean_error_m, float(truncate_m))
        evaluated += len(th_a)
        near = np.linalg.norm(all_pts - centroids[i], axis=1) <= radius_m
        cen = np.broadcast_to(centroids[i], T.shape).copy()
        rerr = _score(np.ascontiguousarray(all_pts[near]), th_a, T, cen, dm.dist, dm.x0, dm.y0, dm.gsd,
                      float(truncate_m))
        ok = (rerr <= max_mean_error_m) & (err <= max_mean_error_m)
        if prior is not None:
            ok &= np.linalg.norm(T - prior.centroids[i], axis=1) <= prior.radius_m
        keep = _distinct(th_a[ok], T[ok], rerr[ok], max_per_segment, np.radians(rotation_step_deg) * 1.5, 1.0)
        sel = np.flatnonzero(ok)[keep]
        for k in sel:
            rows.append((i, tgt_a[k], th_a[k], T[k], centroids[i], err[k], rerr[k]))
    hyp = _pack(rows)
    return hyp, SearchStats(evaluated, time.perf_counter() - t0, len(hyp))


def _distinct(theta: np.ndarray, t: np.ndarray, score: np.ndarray, k: int, dtheta: float, dt: float) -> np.ndarray:
    """Best-first non-maximum suppression: the same pose reached from several windows
    or neighbouring rotations counts once."""
    order = np.argsort(score)
    kept: list[int] = []
    for a in order:
        dup = False
        for b in kept:
            d = abs((theta[a] - theta[b] + np.pi) % (2 * np.pi) - np.pi)
            if d < dtheta and np.linalg.norm(t[a] - t[b]) < dt:
                dup = True
                break
        if not dup:
            kept.append(a)
            if len(kept) >= k:
                break
    return np.array(kept, np.int64)


def _pack(rows: list[tuple]) -> Hypotheses:
    if not rows:
        z = np.zeros(0)
        return Hypotheses(z.astype(np.int64), z.astype(np.int64), z, np.zeros((0, 2)), np.zeros((0, 2)), z, z)
    seg, tgt, th, t, cen, e, re = zip(*rows)
    return Hypotheses(np.array(seg, np.int64), np.array(tgt, np.int64), np.array(th), np.array(t), np.array(cen),
                      np.array(e), np.array(re))


def refine_sim2(points: np.ndarray, T: Sim2, dm: DistanceMap, *, gate_m: float = 1.5, iters: int = 10,
                with_scale: bool = False, scale_tolerance: float = 0.1) -> Sim2:
    """Polish one transform by 2D ICP against the over-view boundary: nearest boundary
    points from the distance transform's labels, a closed-form Sim2 (Umeyama) on the
    pairs within the gate; the scale stays within 1 +- scale_tolerance of T's."""
    from crossview.geometry.transforms import umeyama_2d

    pts = np.asarray(points, np.float64)
    h, w = dm.dist.shape
    s0 = T.s
    for _ in range(iters):
        y = T(pts)
        c = np.floor((y[:, 0] - dm.x0) / dm.gsd).astype(np.int64)
        r = np.floor((y[:, 1] - dm.y0) / dm.gsd).astype(np.int64)
        ok = (c >= 0) & (r >= 0) & (c < w) & (r < h)
        ok[ok] &= dm.dist[r[ok], c[ok]] < gate_m
        if ok.sum() < 3:
            break
        dst = np.stack([dm.near_x[r[ok], c[ok]], dm.near_y[r[ok], c[ok]]], axis=1)
        new = umeyama_2d(pts[ok], dst, with_scale=with_scale)
        if with_scale:
            s = float(np.clip(new.s, s0 * (1 - scale_tolerance), s0 * (1 + scale_tolerance)))
            new = Sim2(s, new.theta, dst.mean(0) - s * new.R @ pts[ok].mean(0))
        else:
            new = Sim2(s0, new.theta, dst.mean(0) - s0 * new.R @ pts[ok].mean(0))
        step = np.abs(new(pts) - y).max()
        T = new
        if step < 1e-3:
            break
    return T


def street_sides(boundaries: list[np.ndarray], viewpoints: list[np.ndarray]) -> np.ndarray:
    """(S, 2) unit normal of each façade line pointing to where it was seen from.

    A camera sees a wall from the street, so its building lies on the other side;
    the distance map alone cannot tell a wall from the parallel one across the
    street, 10 to 18 m away, which is inside a GPS search radius."""
    out = np.zeros((len(boundaries), 2))
    for i, (b, v) in enumerate(zip(boundaries, viewpoints)):
        if len(b) < 2 or not len(v):
            continue
        c = b.mean(0)
        _, _, vt = np.linalg.svd(b - c, full_matrices=False)
        n = np.array([-vt[0, 1], vt[0, 0]])
        side = float(np.mean((v - c) @ n))
        out[i] = n if side >= 0 else -n
    return out


def side_agreement(hyp: Hypotheses, boundaries: list[np.ndarray], sides: np.ndarray, building: np.ndarray,
                   transform, offset_m: float) -> np.ndarray:
    """(H,) share of a hypothesis' boundary samples with open ground `offset_m` in
    front (toward the cameras) and building `offset_m` behind, in the over-view mask."""
    flat = building.ravel()
    out = np.ones(len(hyp))
    for k in range(len(hyp)):
        i = int(hyp.segment[k])
        if not sides[i].any():
            continue
        T = hyp.transform(k)
        p = T(boundaries[i])
        n = T.R @ sides[i]
        front = cell_index(p + offset_m * n, transform, building.shape)
        back = cell_index(p - offset_m * n, transform, building.shape)
        ok = (front >= 0) & (back >= 0)
        if not ok.any():
            continue
        good = ~flat[front[ok]] & flat[back[ok]]
        out[k] = float(good.mean())
    return out

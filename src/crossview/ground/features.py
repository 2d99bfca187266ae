"""ORB features and the two ways they are matched: inside a window around a
predicted position (tracking) and by brute force with a ratio test (fallback,
triangulation)."""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)
MAX_HAMMING = 64            # of 256 bits: ORB-SLAM's TH_HIGH is 100, video frames are close


class OrbExtractor:
    """ORB spread over the image: a grid of cells each gets its share, so a
    textured facade does not take every feature."""

    def __init__(self, n_features: int, grid=(4, 6)):
        self.n = n_features
        self.grid = grid
        self.orb = cv2.ORB_create(nfeatures=n_features * 2, scaleFactor=1.2, nlevels=6, edgeThreshold=19,
                                  fastThreshold=12, patchSize=19)
        self._crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 10, 0.01)

    def __call__(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kps = self.orb.detect(gray, None)
        if not kps:
            return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
        pts = cv2.KeyPoint_convert(kps).astype(np.float64)
        resp = np.array([k.response for k in kps])
        gy, gx = self.grid
        h, w = gray.shape[:2]
        cell = (np.minimum(pts[:, 1] * gy // h, gy - 1) * gx + np.minimum(pts[:, 0] * gx // w, gx - 1)).astype(int)
        per_cell = max(1, self.n // (gx * gy))
        order = np.lexsort((-resp, cell))
        rank = np.empty(len(order), int)
        sorted_cells = cell[order]
        starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank[order] = np.arange(len(order)) - starts
        keep = np.flatnonzero(rank < per_cell)
        kps = [kps[i] for i in keep]
        kps, desc = self.orb.compute(gray, kps)
        if desc is None or not kps:
            return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
        pts = cv2.KeyPoint_convert(kps).reshape(-1, 1, 2)
        # ORB keypoints of the coarse pyramid levels sit on a 1.2^level pixel grid:
        # sub-pixel corners on the full image are what makes the BA metric
        pts = cv2.cornerSubPix(gray, pts, (3, 3), (-1, -1), self._crit)
        return pts.reshape(-1, 2).astype(np.float64), desc


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distance of two (n, 32) uint8 descriptor arrays."""
    return np.bitwise_count(np.bitwise_xor(a.view(np.uint64), b.view(np.uint64))).sum(axis=1, dtype=np.int32)


def window_match(proj: np.ndarray, desc_pts: np.ndarray, kp: np.ndarray, desc_kp: np.ndarray, radius: float,
                 tree: cKDTree | None = None, max_dist: int = MAX_HAMMING, ratio: float = 0.9, k: int = 8
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Match projected points to keypoints within `radius` px: -> (point rows, keypoint rows),
    one-to-one, best descriptor distance among the k nearest keypoints, with a ratio
    test against the second best."""
    if len(proj) == 0 or len(kp) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    tree = tree or cKDTree(kp)
    k = min(k, len(kp))
    _, idx = tree.query(proj, k=k, distance_upper_bound=radius)
    valid = idx < len(kp)
    idx_c = np.where(valid, idx, 0)
    d = np.bitwise_count(np.bitwise_xor(desc_pts.view(np.uint64)[:, None, :],
                                        desc_kp.view(np.uint64)[idx_c])).sum(axis=2, dtype=np.int32)
    d[~valid] = 10 ** 6
    order = np.argsort(d, axis=1)
    rows = np.arange(len(proj))
    best, second = order[:, 0], order[:, 1] if k > 1 else order[:, 0]
    d1, d2 = d[rows, best], d[rows, second] if k > 1 else np.full(len(proj), 10 ** 6)
    ok = (d1 <= max_dist) & (d1 < ratio * d2)
    q = rows[ok]
    return _one_to_one(q, idx[q, best[ok]], d1[ok])


def _one_to_one(q: np.ndarray, k: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((dist, k))
    q, k = q[order], k[order]
    first = np.r_[True, k[1:] != k[:-1]]
    return q[first], k[first]


def ratio_match(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8, max_dist: int = MAX_HAMMING
                ) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force matching a -> b with Lowe's ratio, one-to-one: (rows of a, rows of b)."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = bf.knnMatch(desc_a, desc_b, k=2)
    q, t, d = [], [], []
    for m in knn:
        if len(m) == 2 and m[0].distance <= max_dist and m[0].distance < ratio * m[1].distance:
            q.append(m[0].queryIdx); t.append(m[0].trainIdx); d.append(m[0].distance)
    if not q:
        return np.zeros(0, int), np.zeros(0, int)
    return _one_to_one(np.array(q), np.array(t), np.array(d))


def epipolar_match(desc_b: np.ndarray, desc_a: np.ndarray, xb: np.ndarray, xa: np.ndarray, b_from_a,
                   max_line_dist: float, max_dist: int = MAX_HAMMING, ratio: float = 0.9
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Match b -> a among the pairs within `max_line_dist` (normalized units) of the
    epipolar line, given the relative pose: -> (rows of b, rows of a), one-to-one."""
    t = b_from_a.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ b_from_a.R
    lines = np.column_stack([xa, np.ones(len(xa))]) @ E.T          # (na, 3): epipolar lines in b
    lines /= np.hypot(lines[:, 0], lines[:, 1])[:, None] + 1e-12
    dist_line = np.abs(np.column_stack([xb, np.ones(len(xb))]) @ lines.T)   # (nb, na)
    ib, ia = np.nonzero(dist_line < max_line_dist)
    if len(ib) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = hamming(desc_b[ib], desc_a[ia])
    order = np.lexsort((d, ib))
    ib, ia, d = ib[order], ia[order], d[order]
    first = np.flatnonzero(np.r_[True, ib[1:] != ib[:-1]])
    nxt = np.minimum(first + 1, len(ib) - 1)
    d2 = np.where((first + 1 < len(ib)) & (ib[nxt] == ib[first]), d[nxt], 10 ** 6)
    ok = (d[first] <= max_dist) & (d[first] < ratio * d2)
    f = first[ok]
    return _one_to_one(ib[f], ia[f], d[f])

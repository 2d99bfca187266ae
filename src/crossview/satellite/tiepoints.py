"""Tie points between satellite images: SIFT (OpenCV), ratio-test matching, RANSAC
on the fundamental matrix (an affine camera's epipolar geometry holds for RPC pairs
over a scene of limited height), and tracks across all images by union-find."""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np


def to_uint8(img: np.ndarray, nodata_mask: np.ndarray | None = None) -> np.ndarray:
    """2-98 % stretch of an 11/16-bit band to 8 bits (SIFT works on 8 bits)."""
    a = img.astype(np.float32)
    ok = np.isfinite(a) if nodata_mask is None else ~nodata_mask
    ok &= a > 0
    if not ok.any():
        return np.zeros(a.shape, np.uint8)
    lo, hi = np.percentile(a[ok], [2, 98])
    return np.clip((a - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Features:
    xy: np.ndarray          # (n, 2) crossview pixel convention
    desc: np.ndarray        # (n, 128) float32


def detect(img8: np.ndarray, max_features: int = 8000) -> Features:
    import cv2

    sift = cv2.SIFT_create(nfeatures=max_features)
    kp, desc = sift.detectAndCompute(img8, None)
    if desc is None:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    return Features(np.array([k.pt for k in kp], np.float64), desc)


def match_pair(a: Features, b: Features, ratio: float = 0.8, ransac_px: float = 1.5) -> np.ndarray:
    """(m, 2) index pairs that pass the ratio test, mutual consistency and RANSAC."""
    import cv2

    if len(a.xy) < 8 or len(b.xy) < 8:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(a.desc, b.desc, k=2)
    pairs = [(m.queryIdx, m.trainIdx) for m, *rest in knn if rest and m.distance < ratio * rest[0].distance]
    if len(pairs) < 8:
        return np.zeros((0, 2), np.int64)
    idx = np.array(pairs, np.int64)
    # one-to-one: keep the first claim of every keypoint of b
    _, first = np.unique(idx[:, 1], return_index=True)
    idx = idx[np.sort(first)]
    if len(idx) < 8:
        return np.zeros((0, 2), np.int64)
    F, inl = cv2.findFundamentalMat(a.xy[idx[:, 0]], b.xy[idx[:, 1]], cv2.FM_RANSAC, ransac_px, 0.999)
    if F is None or inl is None:
        return np.zeros((0, 2), np.int64)
    return idx[inl.ravel().astype(bool)]


def refine_subpixel(img_a: np.ndarray, img_b: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray, *,
                    half: int = 7, search: int = 2, min_ncc: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    """Move each xy_b to where the patch around xy_a correlates best (NCC, parabola fit
    to a tenth of a pixel or better); SIFT alone localises to ~0.3 px on noisy images.
    Returns (refined xy_b, ok mask: the correlation peak is clear and inside the search)."""
    import cv2

    a = img_a.astype(np.float32)
    b = img_b.astype(np.float32)
    out = xy_b.astype(np.float64).copy()
    ok = np.zeros(len(xy_a), bool)
    H, W = a.shape
    Hb, Wb = b.shape
    r = half + search
    for i, ((xa, ya), (xb, yb)) in enumerate(zip(xy_a, xy_b)):
        ia, ja = int(round(ya)), int(round(xa))
        ib, jb = int(round(yb)), int(round(xb))
        if not (half <= ia < H - half and half <= ja < W - half and r <= ib < Hb - r and r <= jb < Wb - r):
            continue
        # sample the template at the exact (sub-pixel) SIFT position of a
        tpl = cv2.getRectSubPix(a, (2 * half + 1, 2 * half + 1), (float(xa), float(ya)))
        win = b[ib - r:ib + r + 1, jb - r:jb + r + 1]
        ncc = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
        y, x = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
        if ncc[y, x] < min_ncc or not (0 < y < ncc.shape[0] - 1 and 0 < x < ncc.shape[1] - 1):
            continue

        def vertex(m, c, p):
            d = m - 2 * c + p
            return 0.0 if abs(d) < 1e-9 else 0.5 * (m - p) / d

        dx = vertex(ncc[y, x - 1], ncc[y, x], ncc[y, x + 1])
        dy = vertex(ncc[y - 1, x], ncc[y, x], ncc[y + 1, x])
        p = np.array([jb - search + x + dx, ib - search + y + dy])
        # the parabola is biased towards whole pixels; a few Lucas-Kanade steps on
        # gain/offset-normalised patches remove that
        t = (tpl - tpl.mean()) / (tpl.std() + 1e-6)
        for _ in range(4):
            patch = cv2.getRectSubPix(b, (2 * half + 3, 2 * half + 3), (float(p[0]), float(p[1])))
            gy, gx = np.gradient(patch)
            core = patch[1:-1, 1:-1]
            m, sd = core.mean(), core.std() + 1e-6
            G = np.stack([gx[1:-1, 1:-1].ravel(), gy[1:-1, 1:-1].ravel()], axis=1) / sd
            e = (t - (core - m) / sd).ravel()
            step = np.linalg.lstsq(G, e, rcond=None)[0]
            p = p + step
            if np.abs(step).max() < 1e-3:
                break
        if np.abs(p - (jb, ib)).max() > search + 1:
            continue
        out[i] = p
        ok[i] = True
    return out, ok


def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def build_tracks(features: list[Features], matches: dict[tuple[int, int], np.ndarray]) -> np.ndarray:
    """(K, n_tracks, 2) observations, NaN where an image does not see a track; tracks
    that claim two keypoints of one image (inconsistent) are dropped."""
    offsets = np.cumsum([0] + [len(f.xy) for f in features])
    parent = np.arange(offsets[-1])
    for (i, j), m in matches.items():
        for a, b in zip(m[:, 0] + offsets[i], m[:, 1] + offsets[j]):
            ra, rb = _find(parent, int(a)), _find(parent, int(b))
            if ra != rb:
                parent[rb] = ra
    roots = np.array([_find(parent, i) for i in range(offsets[-1])])
    image_of = np.repeat(np.arange(len(features)), np.diff(offsets))
    used = np.zeros(offsets[-1], bool)
    for m_ij, (i, j) in zip(matches.values(), matches.keys()):
        used[m_ij[:, 0] + offsets[i]] = True
        used[m_ij[:, 1] + offsets[j]] = True
    sel = np.flatnonzero(used)
    uniq, inv = np.unique(roots[sel], return_inverse=True)
    K = len(features)
    obs = np.full((K, len(uniq), 2), np.nan)
    count = np.zeros((K, len(uniq)), np.int64)
    np.add.at(count, (image_of[sel], inv), 1)
    xy_all = np.vstack([f.xy for f in features]) if offsets[-1] else np.zeros((0, 2))
    obs[image_of[sel], inv] = xy_all[sel]
    good = (count <= 1).all(axis=0) & ((count > 0).sum(axis=0) >= 2)
    return obs[:, good]


def refine_tracks(images: list[np.ndarray], obs: np.ndarray) -> np.ndarray:
    """Sub-pixel refinement of every track against its first observation; observations
    whose correlation is not clear are dropped (then tracks left with one view)."""
    obs = obs.copy()
    valid = np.all(np.isfinite(obs), axis=-1)
    first = np.argmax(valid, axis=0)
    for k in range(len(images)):
        for j in range(len(images)):
            sel = np.flatnonzero((first == k) & valid[j]) if j != k else np.zeros(0, int)
            if sel.size == 0:
                continue
            xy, ok = refine_subpixel(images[k], images[j], obs[k, sel], obs[j, sel])
            obs[j, sel[ok]] = xy[ok]
            obs[j, sel[~ok]] = np.nan
    keep = np.all(np.isfinite(obs), axis=-1).sum(0) >= 2
    return obs[:, keep]


def tie_points(images: list[np.ndarray], max_features: int = 8000, pairs: list[tuple[int, int]] | None = None,
               subpixel: bool = True, raw: list[np.ndarray] | None = None) -> np.ndarray:
    """Tracks across `images` (8-bit), matched over `pairs` (default: all pairs);
    the sub-pixel refinement correlates `raw` (full bit depth) when given."""
    feats = [detect(im, max_features) for im in images]
    pairs = pairs if pairs is not None else list(combinations(range(len(images)), 2))
    matches = {(i, j): match_pair(feats[i], feats[j]) for i, j in pairs}
    obs = build_tracks(feats, matches)
    return refine_tracks(raw if raw is not None else images, obs) if subpixel else obs

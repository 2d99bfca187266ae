"""Incremental structure from motion for a folder of wide-baseline photographs.

The video tracker assumes small motion between frames (a projection window, flow,
constant velocity). A handful of stills taken metres apart breaks every one of those
assumptions, so a frames folder of at most `ground.stills_max_images` images goes
through the classic pipeline instead (COLMAP's and OpenSfM's): SIFT on every image,
every pair matched (ratio test, mutual) and verified by a fundamental matrix; tracks
by union-find; the focal length initialised from those fundamental matrices; the
best two-view start; then images one at a time, each by PnP-RANSAC on the tracks
already triangulated, new tracks triangulated, and a full self-calibrating bundle
adjustment (the tracker's `bundle.adjust`: pycolmap / Ceres, Cauchy loss) after
every image; the last one frees the principal point too. The result is one tracking
segment in which every registered image is a keyframe, so the rest of the ground
stage (export, dense) runs unchanged.

Focal initialisation: with square pixels and the principal point at the centre,
E = K^T F K must have two equal singular values at the true focal; the focal whose
essential matrices come closest over all verified pairs (weighted by inliers) is
taken (Hartley & Zisserman 10.8; Sturm 2001). It replaces only the default guess
(90 deg field of view), never a focal from the config or EXIF.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.ground import bundle, twoview
from crossview.ground.slam_map import FrameTrack, Keyframe, SlamMap
from crossview.ground.tracker import Segment, _rgb_at

MIN_INLIERS = 30            # verified matches for a pair to count
INIT_MIN_ANGLE_DEG = 3.0    # median ray angle of the starting pair
POINT_MIN_ANGLE_DEG = 1.0   # a new point's ray angle
MIN_PNP_INLIERS = 20
PP_MAX_OFFSET = 0.05        # principal point: at most this share of the image from its centre


@dataclass
class Image:
    frame: int
    time: float
    kp: np.ndarray          # (m, 2) pixels
    desc: np.ndarray        # (m, 128) float32
    rgb: np.ndarray         # (m, 3) uint8


@dataclass
class StillsResult:
    segment: Segment
    K: Intrinsics
    status: dict[int, str]                  # frame -> why it is not registered / "keyframe"
    stats: dict = field(default_factory=dict)


def extract(frame: int, time: float, bgr: np.ndarray, gray: np.ndarray, n_features: int) -> Image:
    kps, desc = cv2.SIFT_create(nfeatures=n_features).detectAndCompute(gray, None)
    kp = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    desc = np.zeros((0, 128), np.float32) if desc is None else desc
    return Image(frame, time, kp, desc, _rgb_at(bgr, kp))


def mutual_ratio_match(da: np.ndarray, db: np.ndarray, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    if len(da) < 2 or len(db) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    # kd-trees (OpenSfM's default): 3x faster than brute force on 8000 SIFT per image.
    # Their trees are randomised from OpenCV's global RNG: seeded per pair, a pair's
    # matches do not depend on what ran before in the process
    cv2.setRNGSeed(0)
    m = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})

    def one_way(q, t):
        best = np.full(len(q), -1)
        for pair in m.knnMatch(q, t, k=2):
            if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
                best[pair[0].queryIdx] = pair[0].trainIdx
        return best

    ab, ba = one_way(da, db), one_way(db, da)
    ia = np.flatnonzero(ab >= 0)
    ia = ia[ba[ab[ia]] == ia]
    return ia, ab[ia]


def verified_matches(a: Image, b: Image, px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Matches of a and b consistent with one fundamental matrix, and that matrix."""
    ia, ib = mutual_ratio_match(a.desc, b.desc)
    if len(ia) < MIN_INLIERS:
        return ia[:0], ib[:0], None
    F, mask = cv2.findFundamentalMat(a.kp[ia], b.kp[ib], cv2.USAC_MAGSAC, px, 0.9999, 10000)
    if F is None or F.shape != (3, 3):
        return ia[:0], ib[:0], None
    ok = mask.ravel() > 0
    return ia[ok], ib[ok], F


def focal_from_fundamentals(Fs: list[np.ndarray], weights: list[float], width: int, height: int) -> float | None:
    """The focal (pixels) at which the pairs' essential matrices are most nearly
    valid (two equal singular values), principal point at the centre."""
    if not Fs:
        return None
    cx, cy = (width - 1) / 2, (height - 1) / 2
    w = np.asarray(weights, np.float64)

    def cost(f: float) -> float:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        c = []
        for F in Fs:
            s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
            c.append((s[0] - s[1]) / max(s[0] + s[1], 1e-12))
        return float(np.sum(w * np.minimum(c, 0.5)))

    side = max(width, height)
    grid = np.geomspace(0.3 * side, 4.0 * side, 300)
    costs = np.array([cost(f) for f in grid])
    i = int(np.argmin(costs))
    if i == 0 or i == len(grid) - 1:
        return None                           # no interior minimum: the pairs do not constrain it
    fine = np.linspace(grid[i - 1], grid[i + 1], 41)
    return float(fine[int(np.argmin([cost(f) for f in fine]))])


class _Tracks:
    """Union-find over (image, keypoint) nodes: a track is one scene point."""

    def __init__(self, sizes: list[int]):
        self.offset = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.parent = np.arange(self.offset[-1])

    def _find(self, x: int) -> int:
        p = self.parent
        root = x
        while p[root] != root:
            root = p[root]
        while p[x] != root:
            p[x], x = root, p[x]
        return root

    def union(self, i: int, rows_i: np.ndarray, j: int, rows_j: np.ndarray) -> None:
        for a, b in zip((self.offset[i] + rows_i).tolist(), (self.offset[j] + rows_j).tolist()):
            ra, rb = self._find(a), self._find(b)
            if ra != rb:
                self.parent[max(ra, rb)] = min(ra, rb)

    def labels(self) -> list[np.ndarray]:
        """Per image, the track of each keypoint (-1: a keypoint in no match, or in a
        track that holds two keypoints of one image, which cannot be one point)."""
        roots = np.array([self._find(x) for x in range(len(self.parent))])
        n_img = len(self.offset) - 1
        img = np.repeat(np.arange(n_img), np.diff(self.offset))
        sizes = np.bincount(roots, minlength=len(roots))
        per_img = np.unique(np.c_[roots, img], axis=0)
        imgs_per_track = np.bincount(per_img[:, 0], minlength=len(roots))
        good = (sizes >= 2) & (sizes == imgs_per_track)
        lab = np.where(good[roots], roots, -1)
        return [lab[self.offset[i]:self.offset[i + 1]] for i in range(n_img)]


def _keyframe(im: Image, pose: SE3) -> Keyframe:
    return Keyframe(im.frame, pose, im.kp, np.zeros((len(im.kp), 32), np.uint8),
                    np.full(len(im.kp), -1, np.int64), im.rgb)


def reconstruct(images: list[Image], K0: Intrinsics, *, estimate_focal: bool, ransac_px: float,
                log=None) -> StillsResult:
    n = len(images)
    cv2.setRNGSeed(0)                        # RANSAC draws: one run = one answer
    status = {im.frame: "not registered: no verified matches" for im in images}
    tracks = _Tracks([len(im.kp) for im in images])
    pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    Fs, wts = [], []
    for i in range(n):
        for j in range(i + 1, n):
            ia, ib, F = verified_matches(images[i], images[j], ransac_px)
            if len(ia) >= MIN_INLIERS:
                pairs[i, j] = (ia, ib)
                tracks.union(i, ia, j, ib)
                Fs.append(F)
                wts.append(len(ia))
    stats = {"image_pairs": n * (n - 1) // 2, "verified_pairs": len(pairs)}
    for i in {i for p in pairs for i in p}:
        status[images[i].frame] = "not registered: too few matches with the registered images"
    K = K0
    if estimate_focal:
        f = focal_from_fundamentals(Fs, wts, K0.width, K0.height)
        if f is not None:
            K = Intrinsics(K0.width, K0.height, f, f, K0.cx, K0.cy)
            if log:
                log.info("ground: stills: focal %.1f px from %d fundamental matrices (guess %.1f)", f, len(Fs), K0.fx)
        stats["focal_from_fundamentals_px"] = None if f is None else round(f, 2)
    labels = tracks.labels()
    smap = SlamMap()
    kf_of: dict[int, int] = {}               # image -> keyframe
    point_of: dict[int, int] = {}            # track -> map point
    seg = Segment(smap)

    start = _start_pair(images, pairs, K, ransac_px)
    if start is None:
        return StillsResult(seg, K, status, {**stats, "registered": 0})
    (i, j), pose_j, X, ok, (ia, ib) = start
    for im_i, pose in ((i, SE3(np.eye(3), np.zeros(3))), (j, pose_j)):
        kf_of[im_i] = smap.add_keyframe(_keyframe(images[im_i], pose))
    rows_a, rows_b = ia[ok], ib[ok]
    keep = labels[i][rows_a] >= 0
    rows_a, rows_b = rows_a[keep], rows_b[keep]
    ids = smap.add_points(X[ok][keep], np.zeros((len(rows_a), 32), np.uint8), images[i].rgb[rows_a],
                          kf_of[i], rows_a, kf_of[j], rows_b)
    point_of.update(zip(labels[i][rows_a].tolist(), ids.tolist()))
    bundle.adjust(smap, K, list(kf_of.values()), refine_focal=False, refine_pp=False, refine_dist=False,
                  outlier_px=2 * ransac_px, max_iterations=50)
    failed: set[int] = set()
    while True:
        nxt = _next_image(labels, point_of, smap, kf_of, failed)
        if nxt is None:
            break
        reg = _register(images[nxt], labels[nxt], point_of, smap, K, ransac_px)
        if reg is None:
            failed.add(nxt)
            status[images[nxt].frame] = "not registered: PnP found too few inliers"
            continue
        pose, rows, pids = reg
        kf_of[nxt] = smap.add_keyframe(_keyframe(images[nxt], pose))
        smap.add_observations(kf_of[nxt], pids, rows)
        _triangulate(nxt, images, labels, kf_of, point_of, smap, K, ransac_px)
        calibrate = len(kf_of) >= 3
        res = bundle.adjust(smap, K, list(kf_of.values()), refine_focal=calibrate, refine_pp=False,
                            refine_dist=calibrate, outlier_px=2 * ransac_px, max_iterations=50)
        K = res.K
        failed.clear()                      # the map grew: earlier failures may register now
        if log:
            log.info("ground: stills: %d/%d images registered, %d points, focal %.1f", len(kf_of), n,
                     smap.n_alive(), K.fx)
    K = _final_adjustment(smap, K, list(kf_of.values()), ransac_px)
    for im_i, k in sorted(kf_of.items(), key=lambda t: images[t[0]].frame):
        kf = smap.keyframes[k]
        seg.tracks.append(FrameTrack(kf.frame, images[im_i].time, kf.pose, k, SE3(np.eye(3), np.zeros(3)),
                                     np.zeros(0, np.int64), np.zeros((0, 2)), is_keyframe=True))
        status[kf.frame] = "keyframe"
    stats.update(registered=len(kf_of), map_points=smap.n_alive())
    return StillsResult(seg, K, status, stats)


def _final_adjustment(smap: SlamMap, K: Intrinsics, kfs: list[int], ransac_px: float) -> Intrinsics:
    """The last BA also frees the principal point (COLMAP keeps it at the centre by
    default; Strecha's lies 7 and 8 px off it, and freeing it took fountain-P11 from 6.3
    to 2.4 mm); kept only if it stays within PP_MAX_OFFSET of the image centre, else
    redone with the centre fixed (weak geometry lets it wander)."""
    saved = smap.geometry()
    res = bundle.adjust(smap, K, kfs, refine_focal=True, refine_pp=True, refine_dist=True,
                        outlier_px=ransac_px, max_iterations=100)
    off_x = abs(res.K.cx - (K.width - 1) / 2) / K.width
    off_y = abs(res.K.cy - (K.height - 1) / 2) / K.height
    if max(off_x, off_y) <= PP_MAX_OFFSET:
        return res.K
    smap.restore_geometry(saved)
    return bundle.adjust(smap, K, kfs, refine_focal=True, refine_pp=False, refine_dist=True,
                         outlier_px=ransac_px, max_iterations=100).K


def _start_pair(images, pairs, K, ransac_px):
    """The pair with the most verified matches whose two-view geometry has enough parallax."""
    for (i, j), (ia, ib) in sorted(pairs.items(), key=lambda t: -len(t[1][0])):
        r = twoview.initialize(K, images[i].kp[ia], images[j].kp[ib], ransac_px=ransac_px,
                               min_parallax_deg=INIT_MIN_ANGLE_DEG, point_min_parallax_deg=POINT_MIN_ANGLE_DEG)
        if r is not None:
            pose, X, ok = r
            return (i, j), pose, X, ok, (ia, ib)
    return None


def _next_image(labels, point_of, smap, kf_of, failed) -> int | None:
    """The unregistered image seeing the most triangulated tracks."""
    best, count = None, 0
    for i, lab in enumerate(labels):
        if i in kf_of or i in failed:
            continue
        c = sum(1 for t in lab[lab >= 0].tolist() if t in point_of and smap.alive[point_of[t]])
        if c > count:
            best, count = i, c
    return best if count >= MIN_PNP_INLIERS else None


def _register(im: Image, lab: np.ndarray, point_of, smap, K, ransac_px):
    rows = np.flatnonzero(lab >= 0)
    pids = np.array([point_of.get(t, -1) for t in lab[rows].tolist()], np.int64)
    ok = pids >= 0
    ok[ok] = smap.alive[pids[ok]]
    rows, pids = rows[ok], pids[ok]
    r = twoview.pnp_ransac(K, smap.xyz[pids], im.kp[rows], 2 * ransac_px)
    if r is None or r[1].sum() < MIN_PNP_INLIERS:
        return None
    pose, inl = twoview.refine_pose(K, smap.xyz[pids[r[1]]], im.kp[rows[r[1]]], r[0], 2 * ransac_px)
    keep = twoview.reproj(K, pose, smap.xyz[pids], im.kp[rows]) < 2 * ransac_px
    if keep.sum() < MIN_PNP_INLIERS:
        return None
    return pose, rows[keep], pids[keep]


def _triangulate(new: int, images, labels, kf_of, point_of, smap, K, ransac_px) -> None:
    """Tracks the new image shares with registered ones and no point yet: triangulated
    against the registered image sharing most of them first; every other registered
    image of the track that agrees joins as an observation."""
    lab = labels[new]
    free = {t: r for r, t in enumerate(lab.tolist()) if t >= 0 and t not in point_of}
    others = sorted((o for o in kf_of if o != new), key=lambda o: -np.isin(labels[o], list(free)).sum())
    for o in others:
        lo = labels[o]
        rows_o = np.flatnonzero(np.isin(lo, [t for t in free if t not in point_of]))
        if len(rows_o) == 0:
            continue
        rows_n = np.array([free[t] for t in lo[rows_o].tolist()])
        kn, ko = smap.keyframes[kf_of[new]], smap.keyframes[kf_of[o]]
        X, ok = twoview.triangulate(K, kn.pose, ko.pose, images[new].kp[rows_n], images[o].kp[rows_o],
                                    max_px=2 * ransac_px, min_parallax_deg=POINT_MIN_ANGLE_DEG)
        if not ok.any():
            continue
        ids = smap.add_points(X[ok], np.zeros((int(ok.sum()), 32), np.uint8), images[new].rgb[rows_n[ok]],
                              kf_of[new], rows_n[ok], kf_of[o], rows_o[ok])
        tr = lo[rows_o[ok]]
        point_of.update(zip(tr.tolist(), ids.tolist()))
        # the track's other registered images
        for third in kf_of:
            if third in (new, o):
                continue
            l3 = labels[third]
            rows3 = np.flatnonzero(np.isin(l3, tr))
            if len(rows3) == 0:
                continue
            p3 = np.array([point_of[t] for t in l3[rows3].tolist()], np.int64)
            kf3 = smap.keyframes[kf_of[third]]
            good = twoview.reproj(K, kf3.pose, smap.xyz[p3], images[third].kp[rows3]) < 2 * ransac_px
            smap.add_observations(kf_of[third], p3[good], rows3[good])

"""Dense depth maps of the keyframes and their fusion (seed 3.2.1 "dense image matching").

Forward motion puts the epipole inside the image, so rectified stereo pairs
degenerate; a plane sweep does not: each keyframe's undistorted image is compared
with its neighbouring keyframes warped through fronto-parallel planes (inverse
depth sampled between the sparse points' depth percentiles), with a ZNCC cost on
a small window, winner-take-all with a parabolic sub-plane refinement. Pixels
with too little texture, a weak best score or a narrow triangulation angle are
dropped. A pixel's score is the mean of its `top_k` best neighbours: moving
forward, the near side of the street leaves the view of the keyframes ahead, and a
plain mean over all neighbours dropped it (small city, true poses: twice the points,
within 10 cm 38 -> 44 %). Geometric consistency: a depth survives when at least
`consistency_views` neighbouring depth maps agree within `consistency_rel_depth`;
its visibility is the keyframe and the agreeing neighbours (COLMAP image ids).
Each keyframe is an executor task; consistency and fusion run in this process.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.io.pointcloud import SOURCE_GROUND, PointCloud, Visibility

N_PLANES = 96
WIN = 7
MIN_ZNCC = 0.7
MIN_STD = 3.0
MIN_ANGLE_DEG = 2.0


def depth_downscale(K: Intrinsics, max_size: int, min_long_side: int) -> int:
    """The largest integer reduction keeping the depth maps' long side >= min_long_side:
    a 7 px ZNCC window on a 240 px image averages over whole façade details (measured on
    the small city's 480 px video: 26 % of dense points within 10 cm at 1/2, 44 % at 1/1)."""
    long_side = min(max_size, max(K.width, K.height))
    return max(1, int(long_side // min_long_side))


def undistorter(K: Intrinsics, max_size: int, downscale: int = 1):
    """Maps to an ideal pinhole of the same focal (scaled so the long side <= max_size)."""
    s = min(1.0, max_size / max(K.width, K.height)) / downscale
    Kp = K.scaled(s)
    Kn = Intrinsics(Kp.width, Kp.height, Kp.fx, Kp.fy, Kp.cx, Kp.cy)
    m1, m2 = cv2.initUndistortRectifyMap(K.K, K.dist, None, Kn.K, (Kn.width, Kn.height), cv2.CV_32FC1)
    return Kn, m1, m2


def _zncc_stats(img: np.ndarray):
    mu = cv2.boxFilter(img, -1, (WIN, WIN))
    var = cv2.boxFilter(img * img, -1, (WIN, WIN)) - mu * mu
    return mu, np.sqrt(np.maximum(var, 1e-6))


def _sweep(ref, mu_r, sd_r, nbs, K: Intrinsics, pose: SE3, normal, qs, k, nr, zlim):
    """One plane family n^T X = 1/q (reference camera frame) swept over `qs` against the
    neighbours -> (score, depth) per pixel, winner-take-all with a parabolic sub-plane
    refinement; -1 / NaN where no plane of the family is valid."""
    h, w = ref.shape
    Kinv = np.linalg.inv(K.K)
    n_planes = len(qs)
    top = np.full((k, n_planes, h, w), -1.0, np.float32)
    # the depth of each pixel's ray on each plane must lie in front of the camera and in range
    with np.errstate(divide="ignore", invalid="ignore"):
        zz = 1.0 / (qs[:, None, None] * nr[None])
    valid = (nr[None] > 1e-6) & (zz >= zlim[0] * (1 - 1e-6)) & (zz <= zlim[1] * (1 + 1e-6))
    # each plane is matched only over the box of the pixels it is valid for (a side wall's
    # planes cover one side of the image, the ground's the lower part), padded by the
    # window so that the box's edge does not change the kept pixels' scores
    rows_any, cols_any = valid.any(axis=2), valid.any(axis=1)
    pad = WIN // 2 + 1
    for nb_img, nb_pose in nbs:
        rel = nb_pose.compose(pose.inverse())                  # nb_from_ref
        for d, q in enumerate(qs):
            rr, cc = np.flatnonzero(rows_any[d]), np.flatnonzero(cols_any[d])
            if not len(rr):
                continue
            r0, r1 = max(0, rr[0] - pad), min(h, rr[-1] + pad + 1)
            c0, c1 = max(0, cc[0] - pad), min(w, cc[-1] + pad + 1)
            box = (slice(r0, r1), slice(c0, c1))
            # plane n^T X = 1/q in the reference camera: x_nb ~ K (R + t q n^T) K^-1 x_ref
            H = K.K @ (rel.R + np.outer(rel.t, q * normal)) @ Kinv
            if r0 or c0:
                H = H @ np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
            # NaN must not reach boxFilter (running sums): mark outside pixels with -1
            warped = cv2.warpPerspective(nb_img, H, (c1 - c0, r1 - r0),
                                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            inside = cv2.erode((warped >= 0).astype(np.uint8), np.ones((WIN, WIN), np.uint8)) > 0
            mu_n, sd_n = _zncc_stats(warped)
            cross = cv2.boxFilter(ref[box] * warped, -1, (WIN, WIN)) - mu_r[box] * mu_n
            z = cross / (sd_r[box] * sd_n)
            z[~(inside & valid[d][box])] = -1.0
            for slot in top[:, d][(slice(None), *box)]:
                hi = np.maximum(slot, z)
                z = np.minimum(slot, z)
                slot[:] = hi
    costs = top.mean(0)
    best = np.argmax(costs, axis=0)
    score = np.take_along_axis(costs, best[None], 0)[0]
    b0 = np.clip(best - 1, 0, n_planes - 1)
    b2 = np.clip(best + 1, 0, n_planes - 1)
    c0 = np.take_along_axis(costs, b0[None], 0)[0]
    c2 = np.take_along_axis(costs, b2[None], 0)[0]
    den = c0 - 2 * score + c2
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where((np.abs(den) > 1e-6) & (best > 0) & (best < n_planes - 1), 0.5 * (c0 - c2) / den, 0.0)
        step = qs[1] - qs[0] if n_planes > 1 else 0.0
        q = qs[best] + np.clip(off, -0.5, 0.5) * step
        depth = (1.0 / (q * nr)).astype(np.float32)
    # a winner on the first or last plane is a bound, not a minimum
    score = np.where((best > 0) & (best < n_planes - 1) & (score > -1), score, -1.0)
    return score, depth


def depth_map(task: dict) -> dict:
    """Plane sweep of one keyframe against its neighbours -> depth (H, W) (NaN: none).

    `task["families"]`: (normal, inverse offsets) of each plane family in the reference
    camera frame; fronto-parallel planes (normal +z, inverse depths over the depth
    range) when absent. With several families (Gallup et al. 2007: the ground and the
    walls along the street as well) each pixel takes the best-scoring family."""
    t0 = time.perf_counter()
    K: Intrinsics = task["K"]
    ref = task["image"].astype(np.float32)
    pose: SE3 = task["pose"]
    zmin, zmax = task["depth_range"]
    mu_r, sd_r = _zncc_stats(ref)
    n_planes = task.get("planes", N_PLANES)
    families = task.get("families") or [((0.0, 0.0, 1.0), np.linspace(1 / zmin, 1 / zmax, n_planes))]
    h, w = ref.shape
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones((h, w))], axis=-1)
    nbs = [(img.astype(np.float32), p) for img, p in zip(task["nb_images"], task["nb_poses"])]
    k = min(task.get("top_k", len(nbs)), len(nbs))
    score = np.full((h, w), -1.0, np.float32)
    depth = np.full((h, w), np.nan, np.float32)
    for normal, qs in families:
        normal = np.asarray(normal, np.float64)
        sc, dp = _sweep(ref, mu_r, sd_r, nbs, K, pose, normal, np.asarray(qs, np.float64), k, rays @ normal,
                        (zmin, zmax))
        better = sc > score
        score[better] = sc[better]
        depth[better] = dp[better]
    ok = (score > MIN_ZNCC) & (sd_r > MIN_STD)
    depth[~ok] = np.nan
    return {"depth": depth, "score": score, "time_s": time.perf_counter() - t0}


def plane_families(pose: SE3, Xw: np.ndarray, down_w: np.ndarray, zrange, planes: int, slanted_planes: int,
                   kinds) -> list:
    """The plane families of one keyframe: "fronto" (inverse depth over `zrange`),
    "ground" (normal: the world's down in this camera, offsets: the sparse points
    below the camera) and "sides" (two families of vertical planes along the viewing
    direction, left and right, offsets: the points' lateral distances)."""
    fam = []
    if "fronto" in kinds:
        fam.append(((0.0, 0.0, 1.0), np.linspace(1 / zrange[0], 1 / zrange[1], planes)))
    if not set(kinds) - {"fronto"}:
        return fam
    Xc = pose.apply(Xw)
    down = pose.R @ (down_w / np.linalg.norm(down_w))
    if "ground" in kinds:
        hd = Xc @ down
        hd = hd[hd > 0]
        if len(hd) >= 20:
            lo, hi = np.percentile(hd, 25) * 0.7, np.percentile(hd, 98) * 1.3
            fam.append((tuple(down), np.linspace(1 / hi, 1 / lo, slanted_planes)))
    if "sides" in kinds:
        side = np.array([1.0, 0.0, 0.0]) - down[0] * down
        side /= np.linalg.norm(side)
        lat = Xc @ side
        for sign in (1.0, -1.0):
            d = lat[lat * sign > 0] * sign
            if len(d) >= 20:
                # walls stand beyond the road, cars and kerbs: the far half of the lateral offsets
                lo, hi = max(np.percentile(d, 25) * 0.7, 1e-3), np.percentile(d, 99) * 1.3
                fam.append((tuple(sign * side), np.linspace(1 / hi, 1 / lo, slanted_planes)))
    return fam


def _backproject(K: Intrinsics, depth: np.ndarray, pose: SE3, stride: int = 1):
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[::stride, ::stride]
    ok = np.isfinite(z)
    x = (u[ok] - K.cx) / K.fx * z[ok]
    y = (v[ok] - K.cy) / K.fy * z[ok]
    Xc = np.stack([x, y, z[ok]], axis=1)
    return pose.inverse().apply(Xc), u[ok], v[ok]


def _lookup(K: Intrinsics, depth: np.ndarray, pose: SE3, Xw: np.ndarray):
    Xc = pose.apply(Xw)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(K.fx * Xc[:, 0] / Xc[:, 2] + K.cx).astype(np.int64)
        v = np.round(K.fy * Xc[:, 1] / Xc[:, 2] + K.cy).astype(np.int64)
    h, w = depth.shape
    ok = (Xc[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = np.full(len(Xw), np.nan)
    d[ok] = depth[v[ok], u[ok]]
    return d, Xc[:, 2]


def reconstruct(smap, K: Intrinsics, images: dict[int, np.ndarray], cfg, executor, log,
                stride: int = 2, max_depth: float | None = None) -> tuple[PointCloud, dict]:
    """Depth maps of every keyframe with an image, consistency-filtered and fused;
    points deeper than `max_depth` (map units) in their keyframe are dropped."""
    kfs = [i for i, kf in enumerate(smap.keyframes) if kf.frame in images][::cfg.keyframe_step]
    if len(kfs) < 3:
        return PointCloud(np.zeros((0, 3))), {"dense_keyframes": 0}
    ds = cfg.downscale or depth_downscale(K, cfg.max_image_size, cfg.min_depth_image_px)
    Kn, m1, m2 = undistorter(K, cfg.max_image_size, ds)
    und = {i: cv2.remap(images[smap.keyframes[i].frame], m1, m2, cv2.INTER_LINEAR) for i in kfs}
    gray = {i: cv2.cvtColor(und[i], cv2.COLOR_BGR2GRAY) for i in kfs}
    half = max(1, cfg.neighbours // 2)
    # a vehicle camera's y axis points down, whatever the slope
    down_w = np.mean([smap.keyframes[i].pose.R[1] for i in kfs], axis=0)
    tasks, nbs = [], {}
    for n, i in enumerate(kfs):
        cand = [kfs[j] for j in range(max(0, n - half), min(len(kfs), n + half + 1)) if j != n]
        pose = smap.keyframes[i].pose
        pids = smap.keyframes[i].pids
        pids = pids[pids >= 0]
        pids = pids[smap.alive[pids]]
        if len(pids) < 20 or not cand:
            continue
        z = pose.apply(smap.xyz[pids])[:, 2]
        z = z[z > 0]
        if len(z) < 20:
            continue
        zr = (max(np.percentile(z, 2) * 0.7, 1e-3), np.percentile(z, 95) * 1.5)
        nbs[i] = cand
        fam = plane_families(pose, smap.xyz[pids], down_w, zr, cfg.planes, cfg.slanted_planes, cfg.sweep)
        tasks.append({"K": Kn, "image": gray[i], "pose": pose, "depth_range": zr, "families": fam,
                      "top_k": cfg.top_k, "nb_images": [gray[j] for j in cand],
                      "nb_poses": [smap.keyframes[j].pose for j in cand]})
    results = executor.map(depth_map, tasks, desc="dense depth", unit="keyframe")
    depth = {i: r["depth"] for i, r in zip(nbs, results)}
    times = [r["time_s"] for r in results]
    xyz, rgb, vis = [], [], []
    for i, dmap in depth.items():
        pose = smap.keyframes[i].pose
        Xw, u, v = _backproject(Kn, dmap, pose, stride)
        if not len(Xw):
            continue
        agree = []
        C = pose.center
        for j in nbs[i]:
            if j not in depth:
                continue
            d, z = _lookup(Kn, depth[j], smap.keyframes[j].pose, Xw)
            a = np.abs(d - z) < cfg.consistency_rel_depth * z
            # a narrow triangulation angle makes the depth meaningless
            r1 = Xw - C
            r2 = Xw - smap.keyframes[j].pose.center
            cos = (r1 * r2).sum(1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1) + 1e-12)
            agree.append(a & (cos < np.cos(np.radians(MIN_ANGLE_DEG))))
        if not agree:
            continue
        A = np.stack(agree, axis=1)
        keep = A.sum(1) >= cfg.consistency_views
        if max_depth is not None:
            keep &= pose.apply(Xw)[:, 2] <= max_depth
        if not keep.any():
            continue
        ids = np.array([smap.keyframes[j].frame + 1 for j in nbs[i] if j in depth])
        own = smap.keyframes[i].frame + 1
        vis.extend([own, *ids[row].tolist()] for row in A[keep])
        xyz.append(Xw[keep])
        rgb.append(und[i][v[keep], u[keep], ::-1])
    stats = {"dense_keyframes": len(depth),
             "dense_time_per_keyframe_s": round(float(np.mean(times)), 3) if times else 0.0}
    if not xyz:
        return PointCloud(np.zeros((0, 3))), stats
    xyz = np.concatenate(xyz)
    cloud = PointCloud(xyz, np.concatenate(rgb), None, np.full(len(xyz), SOURCE_GROUND, np.uint8),
                       Visibility.from_lists(vis))
    log.info("ground dense: %d keyframes, %.2f s per keyframe, %d points", len(depth),
             stats["dense_time_per_keyframe_s"], len(cloud))
    return cloud, stats

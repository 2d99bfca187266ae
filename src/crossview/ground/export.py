"""A segment's map as COLMAP model and clouds: image id = frame index + 1, name
frame_NNNNNN.png (the registration stage's contract); keyframes carry their
keypoints and the point tracks, the other registered frames their pose only."""
from __future__ import annotations

import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.ground.finalize import FramePose
from crossview.ground.slam_map import SlamMap
from crossview.io.colmap import ColmapImage, PointTracks
from crossview.io.pointcloud import SOURCE_GROUND, PointCloud, Visibility


def image_name(frame: int) -> str:
    return f"frame_{int(frame):06d}.png"


def colmap_parts(smaps: list[SlamMap], K: Intrinsics, poses: list[FramePose]
                 ) -> tuple[dict, list[ColmapImage], PointTracks]:
    """One model of all the (already aligned) segment maps."""
    kf_of_frame = {kf.frame: (m, i) for m, smap in enumerate(smaps) for i, kf in enumerate(smap.keyframes)}
    centres = np.array([p.pose.center for p in poses])
    xyz, rgb, tracks = [], [], []
    for smap in smaps:
        alive = np.flatnonzero(smap.alive[:smap.n])
        alive = alive[near_path(smap.xyz[alive], centres)]
        for p in alive.tolist():
            t = np.array([(smap.keyframes[k].frame + 1, r) for k, r in smap.obs[p].items()], np.int64).reshape(-1, 2)
            if len(t) >= 2:
                tracks.append(t)
                xyz.append(smap.xyz[p])
                rgb.append(smap.rgb[p])
    pts = PointTracks(np.array(xyz).reshape(-1, 3), np.array(rgb, np.uint8).reshape(-1, 3),
                      np.full(len(xyz), -1.0), tuple(tracks))
    images = []
    for fp in poses:
        hit = kf_of_frame.get(fp.frame)
        kp = smaps[hit[0]].keyframes[hit[1]].kp if hit is not None else None
        images.append(ColmapImage(fp.frame + 1, 1, image_name(fp.frame), fp.pose, kp))
    return {1: K}, images, pts


def near_path(xyz: np.ndarray, centres: np.ndarray, factor: float = 3.0) -> np.ndarray:
    """Points within `factor` x the camera path's extent of it: a point triangulated
    with almost no parallax can sit absurdly far (and overflow LAS coordinates)."""
    lo, hi = centres.min(0), centres.max(0)
    ext = max(float(np.linalg.norm(hi - lo)), 1e-6)
    return np.all((xyz > lo - factor * ext) & (xyz < hi + factor * ext), axis=1) & np.isfinite(xyz).all(1)


def sparse_cloud(smaps: list[SlamMap]) -> PointCloud:
    """Map points (near the path) with the COLMAP image ids of the keyframes that observe them."""
    centres = np.array([kf.pose.center for smap in smaps for kf in smap.keyframes])
    parts = []
    for smap in smaps:
        alive = np.flatnonzero(smap.alive[:smap.n])
        alive = alive[near_path(smap.xyz[alive], centres)]
        vis = [sorted(smap.keyframes[k].frame + 1 for k in smap.obs[p]) for p in alive.tolist()]
        parts.append(PointCloud(smap.xyz[alive], smap.rgb[alive], None, np.full(len(alive), SOURCE_GROUND, np.uint8),
                                Visibility.from_lists(vis)))
    return parts[0].concat(parts[1:])

"""`crossview ground WS` (seed 3.2): WS/inputs/ground/ (video(s) or frames/) ->
WS/ground/{sparse/, trajectory.tum, intrinsics.json, dense.las, frames.csv}.

frames ─► checks (black / frozen / undecodable) ─► ORB tracking + keyframes + local
and full self-calibrating BA (tracker.py) ─► final full BA per segment ─►
non-keyframes refined on the final map (finalize.py) ─► the largest segment is the
reconstruction; other segments go to trajectory_segNN.tum ─► dense depth maps of the
keyframes (executor tasks) fused into dense.las with visibility.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from crossview.errors import InputError
from crossview.geometry.pinhole import Intrinsics
from crossview.ground import dense, export, gps_prior
from crossview.ground.finalize import chain, segment_poses, transform_segment
from crossview.ground.frames import frame_problem, iter_frames
from crossview.ground.tracker import Tracker
from crossview.io.atomic import write_json, write_text
from crossview.io.colmap import write_colmap_model
from crossview.io.pointcloud import PointCloud, write_las
from crossview.io.trajectory import write_tum


def focal_guess(cfg, width: int, first_frame_path=None) -> tuple[float, str]:
    if cfg.focal_guess_px:
        return float(cfg.focal_guess_px), "config"
    if first_frame_path is not None:
        try:
            from PIL import Image

            exif = Image.open(first_frame_path).getexif()
            f35 = exif.get_ifd(0x8769).get(41989) or exif.get(41989)
            if f35:
                return float(f35) / 36.0 * width, "EXIF 35 mm equivalent"
        except Exception:  # no EXIF is the normal case
            pass
    # ground video is shot wide (dash / action cameras): 90 deg horizontal field of view
    return 0.5 * width, "default: 90 deg horizontal field of view"


def run(ctx) -> None:
    ws, cfg, rep, log = ctx.ws, ctx.cfg.ground, ctx.report, ctx.log
    videos, frame_files = ws.ground_videos(), ws.ground_frames()
    if not videos and not frame_files:
        raise InputError("no video (mp4/mov/mkv) and no frames/ folder", ws.ground_inputs)
    gps = _gps_track(ws, cfg, log)
    # one physical height for the ground map's scale and the registration's
    camera_height = cfg.height_scale.camera_height_m or ctx.cfg.registration.camera_height_m
    if _stills_mode(cfg, videos, frame_files):
        if gps is not None:
            log.warning("ground: %s not used: the frames are taken as photographs (stills mode)", ws.gps_path)
        segments, K, status, kf_images, stats, track_time = _reconstruct_stills(ws, cfg, frame_files, rep, log)
    else:
        segments, K, status, kf_images, stats, track_time = _track_video(
            ws, cfg, videos, frame_files, gps, camera_height, rep, log)
    per_seg = [segment_poses(seg, K, max_px=2 * cfg.ransac_px) for seg in segments]
    links = chain(segments)
    groups: dict[int, list[int]] = {}
    for i, (g, _) in enumerate(links):
        groups.setdefault(g, []).append(i)
    groups = {g: m for g, m in groups.items() if sum(len(per_seg[i]) for i in m) >= 2}
    if not groups:
        raise InputError(f"no frame could be registered ({len(status)} frames read: "
                         f"{_summary(status)})", ws.ground_inputs)
    ranked = sorted(groups.values(), key=lambda m: -sum(len(per_seg[i]) for i in m))
    main_ids = ranked[0]
    poses, seen = [], set()
    for i in main_ids:
        for p in transform_segment(segments[i], links[i][1], per_seg[i]):
            if p.frame not in seen:
                poses.append(p)
                seen.add(p.frame)
    poses.sort(key=lambda p: p.frame)
    smaps = [segments[i].smap for i in main_ids]
    registered = {p.frame for p in poses}
    for fi, (t, s) in status.items():
        if fi not in registered:
            status[fi] = (t, s if not (s.startswith("keyframe") or s == "tracked") else "in another segment")

    with rep.phase("write_sparse"):
        cams, images, pts = export.colmap_parts(smaps, K, poses)
        write_colmap_model(ws.ground("sparse"), cams, images, pts)
        write_tum(ws.ground("trajectory.tum"), [p.time for p in poses], [p.pose.inverse() for p in poses])
        write_json(ws.ground("intrinsics.json"), K.to_dict())
        for n, m in enumerate(ranked[1:], start=1):
            ps = [p for i in m for p in transform_segment(segments[i], links[i][1], per_seg[i])]
            write_tum(ws.ground(f"trajectory_group{n:02d}.tum"), [p.time for p in ps], [p.pose.inverse() for p in ps])
        lines = ["frame,time_s,registered,status\n"] + [
            f"{fi},{t:.6f},{int(fi in registered)},{s.replace(',', ';')}\n" for fi, (t, s) in sorted(status.items())]
        write_text(ws.ground("frames.csv"), "".join(lines))
        write_las(ws.ground("sparse.las"), export.sparse_cloud(smaps))

    with rep.phase("dense"):
        clouds, dense_stats = [], {}
        first = segments[main_ids[0]]
        metric = (first.gps is not None and first.gps.ok) or (first.height is not None and first.height.ok)
        max_depth = cfg.dense.max_depth_m if metric else None
        rep.parameters["dense_max_depth_m"] = max_depth
        for smap in smaps:
            c, st = dense.reconstruct(smap, K, kf_images, cfg.dense, ctx.executor, log, max_depth=max_depth)
            for k, v in st.items():
                dense_stats[k] = dense_stats.get(k, 0) + v if "time" not in k else v
            if len(c):
                clouds.append(c)
        cloud = clouds[0].concat(clouds[1:]) if clouds else PointCloud(np.zeros((0, 3)))
        if len(cloud):
            cloud = cloud.subset(export.near_path(cloud.xyz, np.array([p.pose.center for p in poses])))
        if len(cloud) == 0:
            log.warning("ground: the dense matching kept no point: dense.las holds the sparse map points")
            cloud = export.sparse_cloud(smaps)
        write_las(ws.ground("dense.las"), cloud)

    kinds = {k: sum(p.kind == k for p in poses) for k in ("keyframe", "refined", "carried", "bridged")}
    rep.counts.update({
        "frames": len(status), "registered": len(registered), "keyframes": sum(len(m.keyframes) for m in smaps),
        "map_points": sum(m.n_alive() for m in smaps), "segments": len(segments),
        "segments_linked": len(main_ids), "dense_points": len(cloud),
        "poses_refined": kinds["refined"], "poses_carried": kinds["carried"], "poses_bridged": kinds["bridged"],
        "tracking_fps": round(len(status) / max(track_time, 1e-9), 2), **stats, **dense_stats})
    rep.parameters.update({"intrinsics": K.to_dict()})
    if gps is not None:
        al = [segments[i].gps for i in main_ids]
        on = [a for a in al if a is not None and a.ok]
        rep.extra["gps"] = {"epsg": gps.epsg, "origin": gps.origin.tolist(), "sigma_m": gps.sigma_m,
                            "frame": "UTM minus origin" if on else "the first keyframe's (not put on the track)",
                            "segments_on_track": len(on),
                            "keyframes_with_prior": sum(len(a.priors) for a in on),
                            "rms_rigid_m": [round(a.rms_rigid_m, 3) for a in on],
                            "rms_warped_m": [round(a.rms_warped_m, 3) for a in on],
                            "not_on_track": [a.reason for a in al if a is not None and not a.ok]}
    rep.extra["height_scale"] = [segments[i].height.summary() for i in main_ids if segments[i].height is not None]
    unreg = len(status) - len(registered)
    if unreg:
        log.warning("ground: %d of %d frames not registered (%s); see ground/frames.csv", unreg, len(status),
                    _summary({k: v for k, v in status.items() if k not in registered}))
    log.info("ground: tracker %s, %.1f frames/s", stats, len(status) / max(track_time, 1e-9))
    log.info("ground: %d/%d frames registered, %d keyframes, %d segment(s), fx %.1f k1 %.3f", len(registered),
             len(status), rep.counts["keyframes"], len(segments), K.fx, K.k1)


def _stills_mode(cfg, videos, frame_files) -> bool:
    if cfg.mode != "auto":
        return cfg.mode == "stills" and bool(frame_files) and not videos
    return not videos and 2 <= len(frame_files) <= cfg.stills_max_images


def _reconstruct_stills(ws, cfg, frame_files, rep, log):
    """A frames folder of photographs: incremental SfM (stills.py), one segment."""
    from crossview.ground import stills

    status: dict[int, tuple[float, str]] = {}
    images, kf_images, size = [], {}, None
    t0 = time.perf_counter()
    with rep.phase("tracking"):
        for fr, gray, problem in _checked_frames(iter_frames([], frame_files, cfg.frame_stride, cfg.max_frames, log),
                                              status):
            size = size or fr.bgr.shape[:2]
            if problem:
                status[fr.index] = (fr.time, problem)
                continue
            images.append(stills.extract(fr.index, fr.time, fr.bgr, gray, cfg.stills_features))
            kf_images[fr.index] = fr.bgr
            status[fr.index] = (fr.time, "not registered")
        if size is None:
            raise InputError("no usable image in the ground frames folder", ws.ground_inputs)
        f, why = focal_guess(cfg, size[1], frame_files[0])
        K0 = Intrinsics(size[1], size[0], f, f, (size[1] - 1) / 2, (size[0] - 1) / 2)
        log.info("ground: %d stills of %dx%d: incremental SfM, focal guess %.1f px (%s)", len(images), size[1],
                 size[0], f, why)
        res = stills.reconstruct(images, K0, estimate_focal=why.startswith("default"), ransac_px=cfg.ransac_px,
                                 log=log)
    for fi, s in res.status.items():
        status[fi] = (status[fi][0], s)
    segments = [res.segment] if res.segment.smap.keyframes else []
    return segments, res.K, status, kf_images, res.stats, time.perf_counter() - t0


def _track_video(ws, cfg, videos, frame_files, gps, camera_height, rep, log):
    """Video (or a long frames folder): the tracker, then each segment's final BA."""
    status: dict[int, tuple[float, str]] = {}
    tracker = None
    kf_images: dict[int, np.ndarray] = {}
    ring: dict[int, np.ndarray] = {}
    t0 = time.perf_counter()
    with rep.phase("tracking"):
        for fr, gray, problem in _checked_frames(
                iter_frames(videos, frame_files, cfg.frame_stride, cfg.max_frames, log), status):
            if tracker is None:
                size = fr.bgr.shape[:2]
                f, why = focal_guess(cfg, size[1], frame_files[0] if frame_files and not videos else None)
                K0 = Intrinsics(size[1], size[0], f, f, (size[1] - 1) / 2, (size[0] - 1) / 2)
                log.info("ground: %dx%d frames, focal guess %.1f px (%s)", size[1], size[0], f, why)
                tracker = Tracker(K0, cfg, gps=gps, camera_height_m=camera_height)
            if problem:
                status[fr.index] = (fr.time, problem)
                continue
            s = tracker.feed(fr.index, fr.time, gray, fr.bgr)
            status[fr.index] = (fr.time, s)
            ring[fr.index] = fr.bgr
            if s.startswith("keyframe"):
                for k in _new_keyframes(tracker, kf_images):
                    if k in ring:
                        kf_images[k] = ring[k]
            for k in [k for k in ring if k < fr.index - 60]:
                del ring[k]
            if fr.index % 200 == 0:
                log.info("ground: frame %d, %s, %.1f frames/s", fr.index, s,
                         (fr.index + 1) / max(1e-9, time.perf_counter() - t0))
    if tracker is None:
        raise InputError("no usable frame in the ground input", ws.ground_inputs)
    with rep.phase("final_bundle"):
        segments = tracker.finish()
    return segments, tracker.K, status, kf_images, tracker.stats, time.perf_counter() - t0


def _checked_frames(frames, status: dict):
    """(frame, gray, why it cannot be used or None) for every readable frame of the
    first one's size; unreadable and odd-sized frames only go into `status`."""
    size, prev = None, None
    for fr in frames:
        if fr.bgr is None:
            status[fr.index] = (fr.time, "unreadable image")
            continue
        size = size or fr.bgr.shape[:2]
        if fr.bgr.shape[:2] != size:
            status[fr.index] = (fr.time, f"size {fr.bgr.shape[1]}x{fr.bgr.shape[0]} differs from the first frame")
            continue
        gray = cv2.cvtColor(fr.bgr, cv2.COLOR_BGR2GRAY)
        yield fr, gray, frame_problem(gray, prev)
        prev = gray


def _gps_track(ws, cfg, log) -> gps_prior.GpsTrack | None:
    if not ws.gps_path.exists():
        return None
    if not cfg.gps_prior:
        log.info("ground: %s not used (ground.gps_prior: false)", ws.gps_path)
        return None
    from crossview.io.gps import read_gps_csv

    tr = read_gps_csv(ws.gps_path)
    if len(tr) < 10:
        log.warning("ground: %s has %d fixes: not used as a prior (need 10)", ws.gps_path, len(tr))
        return None
    return gps_prior.from_lonlat(tr.time_s, tr.lon, tr.lat, tr.alt, cfg.bundle.gps_sigma_m)


def _new_keyframes(tracker, have: dict) -> list[int]:
    seg = tracker.seg
    if seg is None:
        return []
    return [kf.frame for kf in seg.smap.keyframes[-3:] if kf.frame not in have]


def _summary(status: dict) -> str:
    reasons: dict[str, int] = {}
    for _, s in status.values():
        key = s.split(" (")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return ", ".join(f"{n} {r}" for r, n in sorted(reasons.items(), key=lambda x: -x[1])[:4])

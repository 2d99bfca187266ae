"""`crossview register WS` (seed 3.3): the ground cloud onto the satellite DSM.

over-view buildings (DSM top-hat, NDVI) ─┐
ground façade segments (levelled, metric) ┴─► building-boundary registration
(`boundary`: search, MRF, warp, vertical) ─► road match against the orthophoto (plan) ─►
cameras, dense points (via the camera that saw each first) ─► pose-prior BA ─► fusion;
ICP from the same coarse start beside it.

With gps.csv the local search is confined to `gps_search_radius_m` and
`gps_max_rotation_deg` around where the GPS track puts each segment: the seed's
search needs no position, but it also needs many segments to be unambiguous, and a
short drive past a few walls gives it two (the small city: 82 m off without the
fix, the walls slid onto other buildings). When the boundaries give too little
evidence (fewer than `min_matched_segments`, none at all, or a result far from the
GPS track) the GPS track refined by point-to-plane ICP is used, and said; without
GPS no evidence is an input error.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.errors import InputError
from crossview.geometry.transforms import SE3, Sim3, umeyama, umeyama_2d
from crossview.io.atomic import atomic_path, write_json
from crossview.io.pointcloud import SOURCE_GROUND, PointCloud, read_las, write_las
from crossview.registration import boundary, carve, export, fusion, icp, pose_refine
from crossview.registration import ground_buildings as gb
from crossview.registration import vertical
from crossview.registration import local_search as ls
from crossview.registration import overview_buildings as ob
from crossview.registration.boundary import Facades
from crossview.geometry.path_warp import arc_length

MIN_GROUND_POINTS = 1000


@dataclass
class Inputs:
    dsm: np.ndarray
    transform: object
    crs_wkt: str
    epsg: int
    ndvi: np.ndarray | None
    satellite: PointCloud
    ground: PointCloud
    stamps: np.ndarray
    poses_wc: list[SE3]            # world_from_cam, ground frame
    model: object                  # ColmapModel of ground/sparse
    gps_utm: tuple[np.ndarray, np.ndarray] | None   # (times, (n, 3) UTM)


def _read(ws, log) -> Inputs:
    import pyproj

    from crossview.io.colmap import read_colmap_model
    from crossview.io.raster import read_heights, read_raster
    from crossview.io.trajectory import read_tum

    dsm_path = ws.satellite("dsm.tif")
    # the measured heights only: the ground is matched to what the satellites saw, not
    # to the satellite stage's hole filling (and the combined DSM adds the ground to those)
    z, r = read_heights(dsm_path, without=ws.satellite("dsm_fill_mask.tif"))
    if not np.isfinite(z).any():
        raise InputError("the DSM has no valid cell", dsm_path)
    if r.crs is None:
        raise InputError("the DSM has no CRS: cannot place the registration in UTM", dsm_path)
    crs = pyproj.CRS.from_user_input(r.crs)
    epsg = crs.to_epsg()
    if epsg is None:
        raise InputError("the DSM's CRS has no EPSG code", dsm_path)
    ndvi = None
    ndvi_path = ws.satellite("ndvi.tif")
    if ndvi_path.exists():
        n = read_raster(ndvi_path, bands=1)
        ndvi = np.asarray(n.data, np.float32).squeeze()
    elif ws.satellite("ortho.tif").exists():
        ndvi = ob.ndvi_from_ortho(np.asarray(read_raster(ws.satellite("ortho.tif")).data))
    if ndvi is not None and ndvi.shape != z.shape:
        log.warning("NDVI grid %s differs from the DSM's %s: trees are not removed", ndvi.shape, z.shape)
        ndvi = None
    ground = read_las(ws.ground("dense.las"))
    _check_ground(ground, ws.ground("dense.las"))
    stamps, poses = read_tum(ws.ground("trajectory.tum"))
    if len(poses) < 2:
        raise InputError("the trajectory needs at least two poses", ws.ground("trajectory.tum"))
    model = read_colmap_model(ws.ground("sparse"))
    gps = None
    if ws.gps_path.exists():
        from crossview.geometry.geodesy import lonlat_to_utm
        from crossview.io.gps import read_gps_csv

        track = read_gps_csv(ws.gps_path)
        e, nn = lonlat_to_utm(track.lon, track.lat, epsg)
        alt = track.alt if track.alt is not None else np.zeros(len(track))
        gps = (np.asarray(track.time_s, np.float64), np.stack([e, nn, alt], axis=1))
    return Inputs(z, r.transform, crs.to_wkt(), int(epsg), ndvi, read_las(ws.satellite("cloud.las")), ground,
                  stamps, poses, model, gps)


def _check_ground(cloud: PointCloud, path) -> None:
    if len(cloud) < MIN_GROUND_POINTS:
        raise InputError(f"degenerate ground cloud: {len(cloud)} points (need {MIN_GROUND_POINTS})", path)
    xyz = cloud.xyz[np.isfinite(cloud.xyz).all(axis=1)]
    sv = np.linalg.svd(xyz[:: max(1, len(xyz) // 20000)] - xyz.mean(axis=0), compute_uv=False)
    if len(xyz) < MIN_GROUND_POINTS or sv[0] <= 0 or sv[1] / sv[0] < 1e-3 or sv[2] / sv[0] < 1e-4:
        raise InputError("degenerate ground cloud: its points lie on a line or a plane", path)


def _gps_fixes(inp: Inputs, track: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(track interpolated at the GPS times, GPS UTM) over the fixes within the video,
    None without GPS or with fewer than three; track is (n_frames, k) at inp.stamps."""
    if inp.gps_utm is None:
        return None
    t, utm = inp.gps_utm
    ok = (t >= inp.stamps[0]) & (t <= inp.stamps[-1])
    if ok.sum() < 3:
        return None
    at = np.stack([np.interp(t[ok], inp.stamps, track[:, k]) for k in range(track.shape[1])], axis=1)
    return at, utm[ok]


def _gps_similarity(inp: Inputs) -> Sim3 | None:
    """Trajectory (ground frame) -> GPS (UTM) similarity from time-matched fixes."""
    pair = _gps_fixes(inp, np.array([p.t for p in inp.poses_wc]))
    if pair is None:
        return None
    src, utm = pair
    if np.linalg.norm(src - src.mean(0), axis=1).max() < 1e-9:
        return None
    return umeyama(src, utm, with_scale=True)


def _gps_disagreement(inp: Inputs, centres: np.ndarray, frame_sim3: list[Sim3]) -> float | None:
    """Horizontal RMS (m) between the registered camera centres and the GPS fixes at the
    same times; None without GPS. A few walls can be matched onto a neighbouring
    building consistently with each other, but not with the GPS track."""
    reg = np.array([S.apply(c[None])[0, :2] for S, c in zip(frame_sim3, centres)])
    pair = _gps_fixes(inp, reg)
    if pair is None:
        return None
    at, utm = pair
    return float(np.sqrt(np.mean(np.sum((at - utm[:, :2]) ** 2, axis=1))))


def _first_views(cloud: PointCloud) -> np.ndarray:
    """Smallest camera id per point (the first camera that saw it), -1 when none."""
    vis = cloud.visibility
    out = np.full(len(cloud), -1, np.int64)
    if vis is None or vis.ids.size == 0:
        return out
    has = vis.counts > 0
    out[has] = np.minimum.reduceat(vis.ids.astype(np.int64), vis.offsets[:-1][has])
    return out


def _id_to_frame(ids: np.ndarray, model, centres: np.ndarray, log, report) -> np.ndarray:
    """Trajectory rows of visibility camera ids. The contract is COLMAP image ids of
    ground/sparse; a producer numbering by frame index (image id - 1) is recognised and
    reported rather than silently mismatched."""
    from scipy.spatial import cKDTree

    image_ids = np.array([im.image_id for im in model.images], np.int64)
    img_centres = np.array([im.pose.center for im in model.images]).reshape(-1, 3)
    _, img_frame = cKDTree(centres).query(img_centres)
    lut = {int(i): int(f) for i, f in zip(image_ids, np.atleast_1d(img_frame))}
    uniq = np.unique(ids[ids >= 0])
    offset = 0
    if len(uniq) and not np.isin(uniq, image_ids).all():
        if np.isin(uniq + 1, image_ids).all():
            offset = 1
            log.warning("visibility ids are frame indices (COLMAP image id - 1), not image ids: mapped with +1")
            report.counts["visibility_ids_shifted"] = 1
        else:
            log.warning("%d visibility ids name no sparse image: those points go with the nearest camera",
                        int((~np.isin(uniq, image_ids)).sum()))
    out = np.full(len(ids), -1, np.int64)
    for i in uniq:
        f = lut.get(int(i) + offset)
        if f is not None:
            out[ids == i] = f
    return out


def _wc_under(p: SE3, S: Sim3) -> SE3:
    """world_from_cam after the world is mapped by S."""
    return SE3(S.R @ p.R, S.apply(p.t[None])[0])


def _cw_under(p: SE3, S: Sim3) -> SE3:
    C = S.apply(p.center[None])[0]
    R = p.R @ S.R.T
    return SE3(R, -R @ C)


def _icp_with_heights(S_icp: Sim3, fac: Facades, xyz: np.ndarray, inp: Inputs, over, cfg, rep, log
                      ) -> tuple[list[Sim3], np.ndarray]:
    """Per trajectory row: the ICP transform, then the height offset of that stretch
    of the path from its terrain points (returned too). One rigid transform cannot
    follow the height drift a GPS-held trajectory keeps (the medium city: camera
    height error RMS 0.94 -> 0.85 m)."""
    n = len(fac.cq)
    g_idx = np.flatnonzero(fac.is_ground & (np.abs(fac.hag) < 0.3))
    try:
        vfit, reference = vertical.fit_path_heights(
            S_icp.apply(xyz[g_idx]), fac.point_frame[g_idx], fac.path_s, inp.dsm, inp.transform, over.tophat,
            over.labels, cfg.terrain_max_tophat_m, cfg.blend_sigma_m, log)
    except ValueError as e:
        log.warning("registration: %s: heights from the ICP alone", e)
        return [S_icp] * n, np.zeros(n)
    rep.counts["vertical_reference"] = reference
    rep.counts["terrain_points"] = vfit.points_used
    return [Sim3(np.eye(3), np.array([0.0, 0.0, float(dz)])).compose(S_icp) for dz in vfit.offset], vfit.offset


def _facades(inp: Inputs, gps_sim: Sim3 | None, cfg, rep, log, path) -> Facades:
    """The ground cloud levelled and metric, its façade segments, and each point's first camera."""
    xyz = inp.ground.xyz
    centres = np.array([p.t for p in inp.poses_wc])
    cam_up = -np.mean([p.R[:, 1] for p in inp.poses_wc], axis=0)
    normals, variation = gb.pca_normals(xyz, cfg.normal_k)
    try:
        lf = gb.level_frame(xyz, normals, centres, tolerance_deg=cfg.vertical_tolerance_deg,
                            camera_height_m=cfg.camera_height_m, scale=None if gps_sim is None else gps_sim.s,
                            camera_up=cam_up, planar=variation < 0.02)
    except ValueError as e:
        raise InputError(f"degenerate ground cloud: {e}", path) from None
    log.info("level frame: scale %.4f from %s (camera height %.3f units)", lf.scale,
             "GPS" if gps_sim is not None else "the camera height", lf.camera_height_units)
    q = lf.apply(xyz)
    nq = normals @ lf.B.T
    is_ground = np.abs(nq[:, 2]) > np.cos(np.radians(cfg.vertical_tolerance_deg))
    hag = gb.height_above_ground(q, is_ground)
    seg = gb.facade_segments(q, nq, tolerance_deg=cfg.vertical_tolerance_deg, grid_m=cfg.grid_m,
                             min_points=cfg.min_segment_points, height_above_ground=hag)
    cq = lf.apply(centres)
    # Each point is mapped with the camera that first saw it: the warp is fitted
    # on the same footing, every point at its own camera's arc length.
    point_frame = _id_to_frame(_first_views(inp.ground), inp.model, centres, log, rep)
    lost = point_frame < 0
    if lost.any():
        from scipy.spatial import cKDTree

        point_frame[lost] = cKDTree(cq[:, :2]).query(q[lost, :2])[1]
    return Facades(lf, q, is_ground, hag, seg, [seg.boundary(k) for k in range(seg.count)], cq,
                   arc_length(cq[:, :2]), point_frame)


def _ortho_grey(ws):
    """The orthophoto as one grey band (the panchromatic one when there is one), NaN nodata."""
    from crossview.io.raster import read_raster

    for name in ("pan_ortho.tif", "ortho.tif"):
        path = ws.satellite(name)
        if path.exists():
            r = read_raster(path)
            bands = np.asarray(r.data, np.float64).reshape(r.count, *r.data.shape[-2:])
            g = bands[0] if r.count == 1 else bands[:min(3, r.count)].mean(axis=0)
            bad = ~np.isfinite(g)
            if r.nodata is not None and np.isfinite(r.nodata):
                bad |= (bands[:min(3, r.count)] == r.nodata).all(axis=0)
            g[bad] = np.nan
            return g, r.transform, path
    return None


def _row_frames(ws, stamps: np.ndarray, every: int):
    """(trajectory row, grey float32) of every `every`-th row, read from the ground inputs;
    rows are matched to frames by timestamp (the ground stage's trajectory keeps them)."""
    import cv2

    from crossview.ground.frames import NOMINAL_FPS, iter_frames

    wanted = set(range(0, len(stamps), every))
    tol = 0.25 / NOMINAL_FPS
    last = max(wanted)
    for fr in iter_frames(ws.ground_videos(), ws.ground_frames()):
        if fr.bgr is None:
            continue
        row = int(np.searchsorted(stamps, fr.time - tol))
        if row < len(stamps) and abs(stamps[row] - fr.time) <= tol and row in wanted:
            yield row, cv2.cvtColor(fr.bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
        if row > last:
            return


def _road_refine(ws, inp: Inputs, frame_sim3: list[Sim3], cfg, rep, log) -> list[Sim3]:
    """The registered cameras moved in plan by the road-against-orthophoto match
    (`road_match`); the registration unchanged where it finds nothing."""
    from crossview.registration import road_match as rm

    why = None
    ortho = _ortho_grey(ws)
    cams = {im.camera_id for im in inp.model.images}
    if ortho is None:
        why = "no orthophoto"
    elif not (ws.ground_videos() or ws.ground_frames()):
        why = "no ground frames"
    elif len(cams) != 1:
        why = f"{len(cams)} ground cameras (one is supported)"
    if why:
        log.info("registration: road match skipped: %s", why)
        rep.extra["road_match"] = {"skipped": why}
        return frame_sim3
    grey, transform, path = ortho
    K = inp.model.cameras[cams.pop()]
    cams_cw = [_wc_under(p, S).inverse() for p, S in zip(inp.poses_wc, frame_sim3)]
    # A boundary answer that passed its checks is good to decimetres, a GPS + ICP one to
    # metres: the windows' shifts weigh against each by the ratio of the variances
    # (medium bench, boundary answer 0.22 m in plan: 0.29-0.38 m with the GPS + ICP weight)
    trusted = rep.counts.get("method") == "building boundaries"
    pw = rm.prior_weight(cfg.road_prior_boundary_m if trusted else cfg.road_prior_other_m)
    passes = []
    for k in range(cfg.road_passes):
        w = cfg.road_window_m * (2 / 3) ** k
        passes.append(rm.RoadParams(camera_height_m=cfg.camera_height_m, window_m=w, step_m=w / 2,
                                    blend_sigma_m=w * 2 / 3, search_m=cfg.road_search_m * (5 / 8) ** k,
                                    min_ncc=cfg.road_min_ncc, prior_weight=pw))
    stamps = np.asarray(inp.stamps, np.float64)
    res = rm.match_road(lambda: _row_frames(ws, stamps, cfg.road_frame_stride), cams_cw, K, grey, transform,
                        vertical.nearest_height(inp.dsm, inp.transform), passes)
    corr = res.correction_en
    rms = float(np.sqrt(np.mean(np.sum(corr ** 2, axis=1)))) if len(corr) else 0.0
    log.info("registration: road match on %s: %d stretches in the last of %d passes (%d tried), plan "
             "correction %.2f m RMS", path.name, len(res.windows), len(passes), res.tried, rms)
    rep.counts.update(road_windows=res.tried, road_windows_used=len(res.windows),
                      road_correction_rms_m=round(rms, 3))
    rep.extra["road_match"] = {"orthophoto": path.name, "prior_weight": round(pw, 4), "windows": [
        {"s_m": round(w.s_m, 1), "shift_m": [round(float(v), 3) for v in w.shift_en], "ncc": round(w.ncc, 3),
         "cells": w.cells} for w in res.windows]}
    return [Sim3(np.eye(3), np.array([c[0], c[1], 0.0])).compose(S) for c, S in zip(corr, frame_sim3)]


def _road_heights(poses_utm: list[SE3], cfg, inp: Inputs, rep, log) -> np.ndarray | None:
    """Per trajectory row, the height that puts the camera `camera_height_m` above the
    DSM's road under it (after the road match has placed it in plan), or None. Applied
    after the pose-prior BA: on the medium city the BA, held by 1.2 M image observations
    against one position prior per camera, put back most of the height drift of the
    ground model's own shape (camera heights 0.16 m from the truth before it, 0.80 m
    after it at a 0.5 m prior, 0.52 m at 0.1 m)."""
    centres = np.array([p.t for p in poses_utm])
    try:
        vfit = vertical.road_height_offsets(centres, arc_length(centres[:, :2]), inp.dsm, inp.transform,
                                            cfg.camera_height_m, cfg.road_height_sigma_m)
    except ValueError as e:
        log.warning("registration: road heights skipped: %s", e)
        return None
    rep.counts.update(road_height_cameras=vfit.points_used,
                      road_height_offset_rms_m=round(float(np.sqrt(np.mean(vfit.offset ** 2))), 3))
    return vfit.offset


def run(ctx) -> None:
    ws, cfg, rep, log = ctx.ws, ctx.cfg.registration, ctx.report, ctx.log
    with rep.phase("read"):
        inp = _read(ws, log)
    paths = {"dsm": ws.satellite("dsm.tif"), "ground": ws.ground("dense.las")}

    with rep.phase("overview_buildings"):
        over = ob.extract_overview_buildings(inp.dsm, inp.transform, tophat_size_m=cfg.tophat_size_m,
                                             min_height_m=cfg.min_building_height_m,
                                             min_area_m2=cfg.min_building_area_m2, ndvi=inp.ndvi,
                                             ndvi_threshold=cfg.ndvi_tree_threshold)
        dm = ls.distance_map(over.boundary, inp.transform) if over.count else None
    rep.counts["overview_segments"] = int(over.count)
    gps_sim = _gps_similarity(inp)
    no_buildings = "no buildings found in the DSM (top-hat, height and area thresholds)"
    if over.count == 0 and gps_sim is None:
        raise InputError(no_buildings, paths["dsm"])

    xyz = inp.ground.xyz
    centres = np.array([p.t for p in inp.poses_wc])
    with rep.phase("ground_buildings"):
        fac = _facades(inp, gps_sim, cfg, rep, log, paths["ground"])
    lf, seg, boundaries = fac.lf, fac.seg, fac.boundaries
    rep.counts["segments_total"] = int(seg.count)

    b: boundary.BoundaryResult | None = None
    try:
        if over.count == 0:
            raise boundary.NoEvidence(no_buildings, "dsm")
        if seg.count == 0:
            raise boundary.NoEvidence("no building façades found in the ground cloud", "ground")
        prior = None
        if gps_sim is not None:
            S = umeyama_2d(fac.cq[:, :2], gps_sim.apply(centres)[:, :2], with_scale=True)
            prior = ls.SearchPrior(S(seg.centroids), S.theta, cfg.gps_search_radius_m,
                                   np.radians(cfg.gps_max_rotation_deg))
            rep.counts["search_prior"] = "gps"
        b = boundary.register(over, dm, inp.dsm, inp.transform, fac, prior, cfg, rep)
        rep.counts["vertical_reference"] = b.vertical_reference
    except boundary.NoEvidence as e:
        if gps_sim is None:
            raise InputError(str(e), paths[e.source]) from None
        # A drive past no wall, or walls that fit nothing, still has its GPS track:
        # the same fallback as for too few segments, rather than no result at all.
        log.warning("registration: %s: using the GPS track refined by point-to-plane ICP", e)
        for k in ("anchors", "terrain_points", "vertical_reference"):
            rep.counts.pop(k, None)     # a partial boundary result is not what is applied
        rep.counts["segments_matched"] = 0
        rep.extra["boundary_failure"] = str(e)
    frame_sim3 = b.frame_sim3 if b is not None else None
    matched = b.matched if b is not None else []

    icp_poses, S_icp, icp_dz = None, None, None
    weak = b is None or len(matched) < cfg.min_matched_segments
    gps_gap = None if b is None else _gps_disagreement(inp, centres, frame_sim3)
    if gps_gap is not None:
        rep.counts["gps_disagreement_m"] = round(gps_gap, 2)
        if gps_gap > cfg.gps_agreement_m:
            log.warning("registration: the building-boundary result lies %.1f m (RMS) from the GPS track "
                        "(allowed %.1f m)", gps_gap, cfg.gps_agreement_m)
            weak = True
    if cfg.icp_baseline or (weak and gps_sim is not None):
        with rep.phase("icp_baseline"):
            coarse = gps_sim
            if coarse is None:
                # Without GPS the coarse start is the registration's best-supported single transform.
                k = int(np.argmax(b.mass))
                coarse = b.chosen[int(b.anchor_segments[k])].to_sim3(float(np.median(b.vfit.offset))).compose(
                    lf.sim3())
            rng = np.random.default_rng(0)
            sub = rng.choice(len(xyz), min(len(xyz), 30000), replace=False)
            sat_n = fusion.dsm_normals(inp.satellite.xyz, inp.dsm, inp.transform)
            r_icp = icp.point_to_plane(coarse.apply(xyz[sub]), inp.satellite.xyz, sat_n,
                                       max_distance_m=cfg.icp_max_distance_m, iterations=cfg.icp_iterations)
            S_icp = r_icp.transform.compose(coarse)
            if cfg.icp_baseline:
                icp_poses = [_wc_under(p, S_icp) for p in inp.poses_wc]
            rep.counts["icp_inliers"] = r_icp.inliers
            rep.extra["icp"] = {"rmse_m": r_icp.rmse_m, "iterations": r_icp.iterations,
                                "coarse_start": "gps" if gps_sim is not None else "best segment"}

    rep.counts["method"] = "building boundaries"
    if b is None:
        frame_sim3, icp_dz = _icp_with_heights(S_icp, fac, xyz, inp, over, cfg, rep, log)
        rep.counts["method"] = "gps + icp (no building-boundary match)"
    elif weak:
        if gps_sim is not None:
            # Two walls leave the boundary match free to slide onto a neighbouring
            # building (the small city: 13 m off); the GPS start refined by ICP on the
            # whole cloud is then the better-supported answer.
            log.warning("registration: %d façade segment(s) matched (need %d, and agreement with the GPS "
                        "track): using the GPS track refined by point-to-plane ICP instead of the building "
                        "boundaries", len(matched), cfg.min_matched_segments)
            frame_sim3, icp_dz = _icp_with_heights(S_icp, fac, xyz, inp, over, cfg, rep, log)
            rep.counts["method"] = "gps + icp (too little façade evidence)"
        else:
            log.warning("registration: only %d façade segment(s) matched (need %d) and no GPS: the result "
                        "rests on too little evidence, check it", len(matched), cfg.min_matched_segments)
            rep.counts["method"] = "building boundaries (weak: too few façade segments)"
    point_frame = fac.point_frame
    if cfg.road_match:
        with rep.phase("road_match"):
            frame_sim3 = _road_refine(ws, inp, frame_sim3, cfg, rep, log)

    final_sim3 = list(frame_sim3)     # what each trajectory row moved by, after every step below
    with rep.phase("apply"):
        reg_xyz, reg_n = boundary.apply_per_frame(xyz, inp.ground.normals, point_frame, frame_sim3)
        poses_utm = [_wc_under(p, S) for p, S in zip(inp.poses_wc, frame_sim3)]
        image_frame = _id_to_frame(np.array([im.image_id for im in inp.model.images], np.int64), inp.model,
                                   centres, log, rep) if inp.model.images else np.zeros(0, np.int64)
        image_sims = {im.image_id: frame_sim3[f] for im, f in zip(inp.model.images, image_frame)}

    with rep.phase("pose_refinement"):
        refined = pose_refine.refine(ws.ground("sparse"), image_sims, cfg.pose_prior_sigma_m)
        if refined.poses is None:
            log.info("pose refinement skipped: %s", refined.reason)
            rep.counts["pose_refinement_skipped"] = 1
        else:
            corrections = {}
            for im, f in zip(inp.model.images, image_frame):
                if im.image_id in refined.poses:
                    target = _cw_under(im.pose, image_sims[im.image_id])
                    corrections[int(f)] = refined.poses[im.image_id].inverse().compose(target)
            # frames the adjustment did not hold (no keypoints) move with the nearest one it did
            done = np.array(sorted(corrections), np.int64)
            rest = np.setdiff1d(np.unique(image_frame), done)
            if len(done) and len(rest):
                near = done[np.abs(rest[:, None] - done[None, :]).argmin(axis=1)]
                corrections.update({int(f): corrections[int(g)] for f, g in zip(rest, near)})
            for f, C in corrections.items():
                sel = point_frame == f
                reg_xyz[sel] = C.apply(reg_xyz[sel])
                if reg_n is not None:
                    reg_n[sel] = C.rotate(reg_n[sel])
                poses_utm[f] = _wc_under(poses_utm[f], C)
                final_sim3[f] = Sim3(C.R, C.t).compose(final_sim3[f])
            for im, f in zip(inp.model.images, image_frame):
                if im.image_id not in refined.poses and int(f) in corrections:
                    refined.poses[im.image_id] = _cw_under(_cw_under(im.pose, image_sims[im.image_id]),
                                                           corrections[int(f)])
            rep.counts["pose_refinement_observations"] = refined.observations
        rep.extra["pose_refinement"] = refined.reason

    if cfg.road_match and cfg.road_heights and rep.counts.get("road_windows_used", 0):
        with rep.phase("road_heights"):
            dz = _road_heights(poses_utm, cfg, inp, rep, log)
        if dz is not None:
            reg_xyz[:, 2] += dz[point_frame]
            poses_utm = [SE3(p.R, p.t + np.array([0.0, 0.0, d])) for p, d in zip(poses_utm, dz)]
            final_sim3 = [Sim3(np.eye(3), np.array([0.0, 0.0, d])).compose(S) for S, d in zip(final_sim3, dz)]
            for im, f in zip(inp.model.images, image_frame):
                lift = Sim3(np.eye(3), np.array([0.0, 0.0, float(dz[f])]))
                image_sims[im.image_id] = lift.compose(image_sims[im.image_id])
                if refined.poses is not None and im.image_id in refined.poses:
                    refined.poses[im.image_id] = _cw_under(refined.poses[im.image_id], lift)

    registered = PointCloud(reg_xyz, inp.ground.rgb, None if reg_n is None else reg_n.astype(np.float32),
                            np.full(len(reg_xyz), SOURCE_GROUND, np.uint8), inp.ground.visibility)

    with rep.phase("fusion"):
        sat = inp.satellite
        sat = PointCloud(sat.xyz, sat.rgb, fusion.dsm_normals(sat.xyz, inp.dsm, inp.transform), sat.source)
        carving = None
        if cfg.carve_free_space:
            # each ray from the camera the point moves with (its first)
            cams = np.array([p.t for p in poses_utm])[point_frame]
            carving = carve.carve(inp.dsm, inp.transform, reg_xyz, cams, margin_m=cfg.carve_margin_m,
                                  tol_m=cfg.carve_tolerance_m, min_rays=cfg.carve_min_rays)
            rep.counts.update(carve_rays=carving.rays, carved_cells=carving.cells)
        to_fuse = registered
        above = 0
        if cfg.ground_max_above_satellite_m is not None:
            drop = fusion.above_satellite_surface(reg_xyz, inp.dsm, inp.transform,
                                                  tolerance_m=cfg.ground_max_above_satellite_m,
                                                  radius_m=cfg.ground_above_radius_m)
            above = int(drop.sum())
            to_fuse = registered.subset(~drop)
        fused, replaced, carved = fusion.fuse(sat, to_fuse, cfg.fusion_cell_m, carving)
    rep.counts.update(satellite_points_replaced=replaced, fused_points=len(fused), ground_points=len(registered),
                      ground_points_above_satellite=above, **carved)

    with rep.phase("write"):
        from crossview.io.raster import Raster, write_raster
        from crossview.io.trajectory import write_tum

        export.write_cameras(ws.registration("cameras"), inp.model, image_sims,
                             refined.poses if refined.poses is not None else None)
        write_las(ws.registration("ground_registered.las"), registered, crs_wkt=inp.crs_wkt)
        write_las(ws.registration("fused.las"), fused, crs_wkt=inp.crs_wkt)
        # the seed's combined DSM: the fused cloud's first return on the satellite DSM's grid
        write_raster(ws.registration("dsm_combined.tif"),
                     Raster(fusion.combined_dsm(inp.dsm, inp.transform, fused).astype(np.float32),
                            inp.transform, f"EPSG:{inp.epsg}", float("nan"), ("height",)))
        write_tum(ws.registration("trajectory_utm.tum"), inp.stamps, poses_utm)
        if icp_poses is not None:
            write_tum(ws.registration("trajectory_utm_icp.tum"), inp.stamps, icp_poses)
        export.write_overview_geojson(ws.registration("buildings_over.geojson"), over, inp.transform, inp.epsg)
        export.write_ground_geojson(ws.registration("buildings_ground.geojson"), boundaries,
                                    b.chosen if b is not None else {}, matched, inp.epsg)
        with atomic_path(ws.registration("segments.npz")) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, point_segment=seg.point_segment.astype(np.int32))
        write_json(ws.registration("transforms.json"), export.transforms_document(
            lf, seg, boundaries, b, "gps" if gps_sim is not None else "camera_height", cfg.blend_sigma_m,
            rep.counts["method"], S_icp if rep.counts["method"].startswith("gps + icp") else None, icp_dz,
            final_sim3))

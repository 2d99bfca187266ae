"""`crossview register WS` (seed 3.3): the ground cloud onto the satellite DSM.

over-view buildings (DSM top-hat, NDVI) ─┐
ground façade segments (levelled, metric) ┴─► local exhaustive search ─► global MRF ─►
per-segment Sim2 ─► consistent anchors ─► every segment re-fitted from their blend, outliers
dropped again ─► smooth per-camera warp (least squares in arc length, polished on the
distance map) ─► vertical offset on terrain ─► cameras, dense points (via the camera that
saw each first) ─► pose-prior BA ─► fusion; ICP from the same coarse start beside it.

With gps.csv the local search is confined to `gps_search_radius_m` and
`gps_max_rotation_deg` around where the GPS track puts each segment: the seed's
search needs no position, but it also needs many segments to be unambiguous, and a
short drive past a few walls gives it two (the small city: 82 m off without the
fix, the walls slid onto other buildings).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.errors import InputError
from crossview.geometry.transforms import SE3, Sim2, Sim3, umeyama, umeyama_2d
from crossview.io.atomic import atomic_path, write_json
from crossview.io.pointcloud import SOURCE_GROUND, PointCloud, read_las, write_las
from crossview.registration import export, fusion, global_mrf, icp, pose_refine
from crossview.registration import ground_buildings as gb
from crossview.registration import local_search as ls
from crossview.registration import overview_buildings as ob
from crossview.registration.trajectory_warp import (PathWarp, arc_length, consistent_anchors, fit_smooth_warp,
                                                    nearest_arc)
from crossview.registration.vertical import interpolated_terrain, terrain_sampler, vertical_offsets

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
    from crossview.io.raster import read_raster
    from crossview.io.trajectory import read_tum

    dsm_path = ws.satellite("dsm.tif")
    r = read_raster(dsm_path, bands=1)
    z = np.asarray(r.data, np.float64).squeeze()
    if r.nodata is not None and np.isfinite(r.nodata):
        z[z == r.nodata] = np.nan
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


def _apply_per_frame(xyz: np.ndarray, normals: np.ndarray | None, frame: np.ndarray, sims: list[Sim3]):
    out = np.empty_like(xyz)
    nout = None if normals is None else np.empty_like(normals)
    order = np.argsort(frame, kind="stable")
    f_sorted = frame[order]
    uniq, start, count = np.unique(f_sorted, return_index=True, return_counts=True)
    for f, a, n in zip(uniq, start, count):
        idx = order[a:a + n]
        out[idx] = sims[f].apply(xyz[idx])
        if normals is not None:
            nout[idx] = sims[f].rotate(normals[idx])
    return out, nout


def _wc_under(p: SE3, S: Sim3) -> SE3:
    """world_from_cam after the world is mapped by S."""
    return SE3(S.R @ p.R, S.apply(p.t[None])[0])


def _cw_under(p: SE3, S: Sim3) -> SE3:
    C = S.apply(p.center[None])[0]
    R = p.R @ S.R.T
    return SE3(R, -R @ C)


def _refit(warp: PathWarp, candidates, boundaries, centroids, seg_arc, dm, cfg):
    """Each candidate segment restarted from the blended transform at its centroid and
    polished on its own boundary together with its neighbours' (within the blend
    scale, where the drift is negligible): one wall alone leaves the slide along
    itself and the rotation weakly fixed. The outliers of the MRF step thus come
    back consistent with their neighbours, and segments the local search found no
    hypothesis for get the one their neighbours imply (the smoothness prior of the
    MRF, applied after the fact) -- kept only when their own boundary then lies on
    the over-view boundaries, so nothing is forced."""
    chosen, errors = {}, {}
    candidates = np.asarray(candidates, np.int64)
    cen = centroids[candidates]
    s_of = seg_arc[candidates]
    for node, i in enumerate(candidates):
        pred = warp.at(s_of[node:node + 1], cen[node:node + 1])[0]
        # Neighbours in space and along the path: where the path comes back, a
        # wall seen on the other pass carries a different drift.
        near = candidates[(np.linalg.norm(cen - cen[node], axis=1) <= cfg.blend_sigma_m)
                          & (np.abs(s_of - s_of[node]) <= 4 * cfg.blend_sigma_m)]
        pts = np.concatenate([boundaries[j] for j in near])
        T = ls.refine_sim2(pts, pred, dm, with_scale=True, scale_tolerance=cfg.scale_tolerance)
        chosen[int(i)] = T
        errors[int(i)] = float(np.mean(np.minimum(dm.lookup(T(boundaries[i])), 5.0)))
    ok = [int(i) for i in candidates if errors[int(i)] <= cfg.max_mean_error_m]
    return chosen, errors, ok


def _segment_arcs(point_segment, point_frame, path_s, count, centroids, cq):
    """Median first-view arc length of each segment's points (nearest path point if none)."""
    out = nearest_arc(centroids, cq[:, :2], path_s)
    sel = point_segment >= 0
    ps, arc = point_segment[sel], path_s[point_frame[sel]]
    order = np.lexsort((arc, ps))
    ps, arc = ps[order], arc[order]
    for i in range(count):
        a, b = np.searchsorted(ps, [i, i + 1])
        if b > a:
            out[i] = arc[(a + b) // 2]
    return out


def _segment_samples(ids, point_segment, per_segment: int):
    """Up to per_segment points of each segment (a fixed stride, deterministic)."""
    order = np.argsort(point_segment, kind="stable")
    ps = point_segment[order]
    idx, grp = [], []
    for i in ids:
        a, b = np.searchsorted(ps, [i, i + 1])
        sel = order[a:b][:: max(1, (b - a) // per_segment)]
        idx.append(sel)
        grp.append(np.full(len(sel), i))
    return np.concatenate(idx), np.concatenate(grp)


def _smooth_warp(ids, errors, chosen, point_segment, q, point_frame, cq, path_s, dm, cfg):
    """The per-camera warp: a SmoothWarp in arc length fitted to where the accepted
    segments' transforms put their points, every point at its first camera's arc
    length, a segment weighted by how well it lies on the over-view boundaries;
    then polished directly on the distance map (non-rigid ICP along the path), so
    the evidence of all the segments, not their individual fits, decides."""
    idx, grp = _segment_samples(ids, point_segment, cfg.warp_points_per_segment)
    f = point_frame[idx]
    s, xy = path_s[f], q[idx, :2]
    c = cq[:, :2].mean(axis=0)
    target = np.empty_like(xy)
    for i in ids:
        sel = grp == i
        target[sel] = chosen[i](xy[sel])
    wts = np.array([1.0 / (errors[i] + cfg.warp_error_floor_m) for i in ids])
    kw = dict(spacing_m=cfg.warp_node_spacing_m, smoothness=cfg.warp_smoothness, inlier_m=cfg.d_th_m,
              reject_m=cfg.anchor_max_shift_m)
    sw, kept = fit_smooth_warp(s, c, xy, target, grp, path_s[-1], group_weight=wts, **kw)
    for _ in range(cfg.warp_icp_rounds):
        y = sw.apply(s, xy)
        near, dist = dm.nearest(y)
        ok = np.isin(grp, np.asarray(ids)[kept]) & (dist < cfg.d_th_m * 1.5)
        if ok.sum() < 10:
            break
        # The set of segments stays the one chosen above; only the warp moves.
        sw, _ = fit_smooth_warp(s[ok], c, xy[ok], near[ok], grp[ok], path_s[-1], **kw)
    return sw, kept


def _robust_warp(ok, chosen, boundaries, centroids, seg_arc, cfg):
    """Anchors that agree with the blend of the others (leave-one-out) and the warp
    through them; a wrong building bends the path around it otherwise."""
    m = np.array(ok, np.int64)
    anchor_s = seg_arc[m]
    mass = np.array([len(boundaries[i]) for i in m], np.float64)
    keep = consistent_anchors(anchor_s, [chosen[i] for i in m], centroids[m], mass, cfg.blend_sigma_m,
                              cfg.anchor_max_shift_m, np.radians(cfg.theta_th_deg) / 2)
    warp = PathWarp(anchor_s[keep], [chosen[i] for i in m[keep]], mass[keep], cfg.blend_sigma_m)
    return m, anchor_s, mass, keep, warp


def run(ctx) -> None:
    ws, cfg, rep, log = ctx.ws, ctx.cfg.registration, ctx.report, ctx.log
    with rep.phase("read"):
        inp = _read(ws, log)

    with rep.phase("overview_buildings"):
        over = ob.extract_overview_buildings(inp.dsm, inp.transform, tophat_size_m=cfg.tophat_size_m,
                                             min_height_m=cfg.min_building_height_m,
                                             min_area_m2=cfg.min_building_area_m2, ndvi=inp.ndvi,
                                             ndvi_threshold=cfg.ndvi_tree_threshold)
        if over.count == 0:
            raise InputError("no buildings found in the DSM (top-hat, height and area thresholds)",
                             ws.satellite("dsm.tif"))
        dm = ls.distance_map(over.boundary, inp.transform)
    rep.counts["overview_segments"] = int(over.count)

    with rep.phase("ground_buildings"):
        xyz = inp.ground.xyz
        centres = np.array([p.t for p in inp.poses_wc])
        cam_up = -np.mean([p.R[:, 1] for p in inp.poses_wc], axis=0)
        normals, variation = gb.pca_normals(xyz, cfg.normal_k)
        gps_sim = _gps_similarity(inp)
        try:
            lf = gb.level_frame(xyz, normals, centres, tolerance_deg=cfg.vertical_tolerance_deg,
                                camera_height_m=cfg.camera_height_m, scale=None if gps_sim is None else gps_sim.s,
                                camera_up=cam_up, planar=variation < 0.02)
        except ValueError as e:
            raise InputError(f"degenerate ground cloud: {e}", ws.ground("dense.las")) from None
        log.info("level frame: scale %.4f from %s (camera height %.3f units)", lf.scale,
                 "GPS" if gps_sim is not None else "the camera height", lf.camera_height_units)
        q = lf.apply(xyz)
        nq = normals @ lf.B.T
        is_ground = np.abs(nq[:, 2]) > np.cos(np.radians(cfg.vertical_tolerance_deg))
        hag = gb.height_above_ground(q, is_ground)
        seg = gb.facade_segments(q, nq, tolerance_deg=cfg.vertical_tolerance_deg, grid_m=cfg.grid_m,
                                 min_points=cfg.min_segment_points, height_above_ground=hag)
        if seg.count == 0:
            raise InputError("no building façades found in the ground cloud", ws.ground("dense.las"))
        cq = lf.apply(centres)
        path_s = arc_length(cq[:, :2])
    rep.counts["segments_total"] = int(seg.count)
    boundaries = [seg.boundary(k) for k in range(seg.count)]

    with rep.phase("local_search"):
        prior = None
        if gps_sim is not None:
            S = umeyama_2d(cq[:, :2], gps_sim.apply(centres)[:, :2], with_scale=True)
            prior = ls.SearchPrior(S(seg.centroids), S.theta, cfg.gps_search_radius_m,
                                   np.radians(cfg.gps_max_rotation_deg))
            rep.counts["search_prior"] = "gps"
        hyp, stats = ls.search(boundaries, seg.centroids, dm, over.bboxes, rotation_step_deg=cfg.rotation_step_deg,
                               group_size=cfg.group_size, radius_m=cfg.radius_fraction * path_s[-1],
                               max_mean_error_m=cfg.max_mean_error_m, prior=prior)
    rep.counts.update(hypotheses_evaluated=int(stats.evaluated), hypotheses_kept=int(len(hyp)),
                      hypotheses_per_second=round(stats.per_second, 1))
    searched = np.unique(hyp.segment)
    if len(searched) == 0:
        raise InputError("no ground building segment matches an over-view building: the clouds do not overlap",
                         ws.ground("dense.las"))

    with rep.phase("global_mrf"):
        R = np.stack([np.stack([np.cos(hyp.theta), -np.sin(hyp.theta)], 1),
                      np.stack([np.sin(hyp.theta), np.cos(hyp.theta)], 1)], 1)
        labels = global_mrf.Labels(hyp.theta.copy(), hyp.t - np.einsum("kij,kj->ki", R, hyp.centroid))
        params = global_mrf.MrfParams(cfg.k_adjacent, cfg.d_th_m, np.radians(cfg.theta_th_deg), cfg.t_th_m,
                                      cfg.p1_factor, cfg.h_fraction)
        res = global_mrf.solve([boundaries[i] for i in searched], seg.centroids[searched], labels, dm, params,
                               total_boundary_points=int(sum(len(b) for b in boundaries)))
        chosen: dict[int, Sim2] = {}
        errors: dict[int, float] = {}
        for node, i in enumerate(searched):
            T = Sim2(1.0, float(labels.theta[res.assign[node]]), labels.b[res.assign[node]])
            T = ls.refine_sim2(boundaries[i], T, dm, with_scale=True, scale_tolerance=cfg.scale_tolerance)
            chosen[int(i)] = T
            errors[int(i)] = float(np.mean(np.minimum(dm.lookup(T(boundaries[i])), 5.0)))
        matched = [i for i in chosen if errors[i] <= cfg.max_mean_error_m]
    rep.counts["segments_matched"] = len(matched)
    if not matched:
        raise InputError("no ground building segment registers within the error limit: no overlap",
                         ws.ground("dense.las"))

    with rep.phase("trajectory_warp"):
        # Each point is mapped with the camera that first saw it: the warp is fitted
        # on the same footing, every point at its own camera's arc length.
        first = _first_views(inp.ground)
        point_frame = _id_to_frame(first, inp.model, centres, log, rep)
        lost = point_frame < 0
        if lost.any():
            from scipy.spatial import cKDTree

            point_frame[lost] = cKDTree(cq[:, :2]).query(q[lost, :2])[1]
        # A segment sits along the path where its points were first seen (the median
        # arc length of their cameras), not at the trajectory point nearest its
        # centroid: where the path comes back past a building the two differ by
        # the whole loop, and so does the drift.
        seg_arc = _segment_arcs(seg.point_segment, point_frame, path_s, seg.count, seg.centroids, cq)
        m, anchor_s, mass, keep, warp = _robust_warp(matched, chosen, boundaries, seg.centroids, seg_arc, cfg)
        # Every segment, searched or not, is re-fitted from the warp, the outliers
        # among the re-fitted ones are dropped again (a re-fit can slide along a
        # wall onto the wrong building), and the warp rebuilt; a second round
        # starts from the cleaner warp.
        for _ in range(cfg.refit_rounds):
            refit = _refit(warp, np.arange(seg.count), boundaries, seg.centroids, seg_arc, dm, cfg)
            if not refit[2]:
                break       # nothing re-fits: keep the MRF's transforms and their warp
            chosen, errors, ok = refit
            m, anchor_s, mass, keep, warp = _robust_warp(ok, chosen, boundaries, seg.centroids, seg_arc, cfg)
        good = [int(i) for i in m[keep] if errors[int(i)] <= cfg.anchor_max_error_m]
        if not good:
            good = [int(i) for i in m[keep]]
        sw, kept = _smooth_warp(good, errors, chosen, seg.point_segment, q, point_frame, cq, path_s, dm, cfg)
        matched = [i for i, k in zip(good, kept) if k]
        frame_sim2 = sw.at(path_s)
        # A matched segment's reported transform is what the warp does to its points
        # (each from its own camera): the warp pools all the segments' evidence, so
        # a short wall's weakly fixed rotation is not what is reported or applied.
        # The other segments (no hypothesis, or dropped as anchors) get the warp's
        # transform too, and count as matched when their boundary then lies on the
        # over-view boundaries within the seed's 2 m; the rest stay unmatched.
        idx, grp = _segment_samples(range(seg.count), seg.point_segment, cfg.warp_points_per_segment)
        y = sw.apply(path_s[point_frame[idx]], q[idx, :2])
        for i in range(seg.count):
            sel = grp == i
            if sel.sum() < 3:
                continue
            chosen[i] = umeyama_2d(q[idx[sel], :2], y[sel], with_scale=True)
            errors[i] = float(np.mean(np.minimum(dm.lookup(chosen[i](boundaries[i])), 5.0)))
        anchors = set(matched)
        matched = [i for i in range(seg.count) if i in anchors or errors.get(i, np.inf) <= cfg.max_mean_error_m]
        m = np.array(matched, np.int64)
        anchor_s = seg_arc[m]
        mass = np.array([len(boundaries[i]) for i in m], np.float64)
        keep = np.isin(m, list(anchors))
    rep.counts["anchors"] = int(keep.sum())
    rep.counts["segments_matched"] = len(matched)

    with rep.phase("vertical"):
        flat = [T.to_sim3(0.0) for T in frame_sim2]
        g_idx = np.flatnonzero(is_ground & (np.abs(hag) < 0.3))
        g_map, _ = _apply_per_frame(q[g_idx], None, point_frame[g_idx], flat)
        sampler = terrain_sampler(inp.dsm, inp.transform, over.tophat, cfg.terrain_max_tophat_m, over.labels)
        rep.counts["vertical_reference"] = "terrain cells"
        try:
            vfit = vertical_offsets(g_map, point_frame[g_idx], path_s, sampler, path_s, cfg.blend_sigma_m)
        except ValueError as e:
            dtm = interpolated_terrain(sampler)
            if dtm is None:
                raise InputError(f"{e}", ws.satellite("dsm.tif")) from None
            log.warning("%s; heights from a DTM interpolated from the DSM's terrain cells instead", e)
            vfit = vertical_offsets(g_map, point_frame[g_idx], path_s, dtm, path_s, cfg.blend_sigma_m)
            rep.counts["vertical_reference"] = "interpolated terrain"
        frame_sim3 = [T.to_sim3(float(dz)).compose(lf.sim3()) for T, dz in zip(frame_sim2, vfit.offset)]
    rep.counts["terrain_points"] = vfit.points_used

    icp_poses, S_icp = None, None
    weak = len(matched) < cfg.min_matched_segments
    gps_gap = _gps_disagreement(inp, centres, frame_sim3)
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
                k = int(np.argmax(mass))
                coarse = chosen[int(m[k])].to_sim3(float(np.median(vfit.offset))).compose(lf.sim3())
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
    if weak:
        if gps_sim is not None:
            # Two walls leave the boundary match free to slide onto a neighbouring
            # building (the small city: 13 m off); the GPS start refined by ICP on the
            # whole cloud is then the better-supported answer.
            log.warning("registration: %d façade segment(s) matched (need %d, and agreement with the GPS "
                        "track): using the GPS track refined by point-to-plane ICP instead of the building "
                        "boundaries", len(matched), cfg.min_matched_segments)
            frame_sim3 = [S_icp] * len(frame_sim3)
            rep.counts["method"] = "gps + icp (too little façade evidence)"
        else:
            log.warning("registration: only %d façade segment(s) matched (need %d) and no GPS: the result "
                        "rests on too little evidence, check it", len(matched), cfg.min_matched_segments)
            rep.counts["method"] = "building boundaries (weak: too few façade segments)"

    with rep.phase("apply"):
        reg_xyz, reg_n = _apply_per_frame(xyz, inp.ground.normals, point_frame, frame_sim3)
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
            for f, C in corrections.items():
                sel = point_frame == f
                reg_xyz[sel] = C.apply(reg_xyz[sel])
                if reg_n is not None:
                    reg_n[sel] = C.rotate(reg_n[sel])
                poses_utm[f] = _wc_under(poses_utm[f], C)
            rep.counts["pose_refinement_observations"] = refined.observations
        rep.extra["pose_refinement"] = refined.reason

    registered = PointCloud(reg_xyz, inp.ground.rgb, None if reg_n is None else reg_n.astype(np.float32),
                            np.full(len(reg_xyz), SOURCE_GROUND, np.uint8), inp.ground.visibility)

    with rep.phase("fusion"):
        sat = inp.satellite
        sat = PointCloud(sat.xyz, sat.rgb, fusion.dsm_normals(sat.xyz, inp.dsm, inp.transform), sat.source)
        fused, replaced = fusion.fuse(sat, registered, cfg.fusion_cell_m)
    rep.counts.update(satellite_points_replaced=replaced, fused_points=len(fused), ground_points=len(registered))

    with rep.phase("write"):
        from crossview.io.trajectory import write_tum

        export.write_cameras(ws.registration("cameras"), inp.model, image_sims,
                             refined.poses if refined.poses is not None else None)
        write_las(ws.registration("ground_registered.las"), registered, crs_wkt=inp.crs_wkt)
        write_las(ws.registration("fused.las"), fused, crs_wkt=inp.crs_wkt)
        write_tum(ws.registration("trajectory_utm.tum"), inp.stamps, poses_utm)
        if icp_poses is not None:
            write_tum(ws.registration("trajectory_utm_icp.tum"), inp.stamps, icp_poses)
        export.write_overview_geojson(ws.registration("buildings_over.geojson"), over, inp.transform, inp.epsg)
        export.write_ground_geojson(ws.registration("buildings_ground.geojson"), boundaries, chosen, matched,
                                    inp.epsg)
        with atomic_path(ws.registration("segments.npz")) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, point_segment=seg.point_segment.astype(np.int32))
        write_json(ws.registration("transforms.json"), export.transforms_document(
            lf, seg, boundaries, hyp, searched, res, chosen, errors, matched, anchor_s, m, keep, vfit,
            "gps" if gps_sim is not None else "camera_height", stats, cfg.blend_sigma_m))

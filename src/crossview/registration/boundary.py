"""The seed's building-boundary registration (3.3) from extracted buildings to one
Sim3 per camera, free of file I/O: local exhaustive search ─► global MRF ─►
per-segment Sim2 ─► consistent anchors ─► every segment re-fitted from their blend,
outliers dropped again ─► smooth per-camera warp (least squares in arc length,
polished on the distance map) ─► vertical offset on terrain.

It raises `NoEvidence` when there is nothing to register on (no hypothesis, no
segment within the error limit, no terrain): the stage then decides between the GPS
fallback and a refusal."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from crossview.geometry.transforms import Sim2, Sim3, umeyama_2d
from crossview.registration import global_mrf
from crossview.registration import local_search as ls
from crossview.geometry.path_warp import PathWarp, consistent_anchors, fit_smooth_warp, nearest_arc
from crossview.registration.vertical import fit_path_heights

log = logging.getLogger("crossview.register")


class NoEvidence(Exception):
    """Nothing to register on; `source` names the input that lacks it ("dsm" or "ground")."""

    def __init__(self, message: str, source: str):
        super().__init__(message)
        self.source = source


@dataclass
class Facades:
    """The ground side in the levelled, metric frame (`lf`): façade segments, which
    points are terrain, and every point's first camera on the path."""
    lf: object                     # ground_buildings.LevelFrame
    q: np.ndarray                  # (n, 3) levelled points
    is_ground: np.ndarray          # (n,) terrain normals
    hag: np.ndarray                # (n,) height above the local ground
    seg: object                    # ground_buildings.FacadeSegments
    boundaries: list[np.ndarray]
    cq: np.ndarray                 # (frames, 3) levelled camera centres
    path_s: np.ndarray             # (frames,) arc length along them
    point_frame: np.ndarray        # (n,) trajectory row of each point's first camera


@dataclass
class BoundaryResult:
    frame_sim3: list[Sim3]         # per trajectory row: ground frame -> map
    chosen: dict[int, Sim2]        # per segment: levelled xy -> map xy
    errors: dict[int, float]       # mean distance to the over-view boundaries (m)
    matched: list[int]
    anchor_segments: np.ndarray
    anchor_s: np.ndarray
    mass: np.ndarray
    keep: np.ndarray               # which of anchor_segments anchor the warp
    vfit: object                   # vertical.VerticalFit
    vertical_reference: str
    hyp: object                    # local_search.Hypotheses
    searched: np.ndarray
    mrf: object                    # global_mrf.MrfResult
    stats: object                  # local_search.SearchStats


def apply_per_frame(xyz: np.ndarray, normals: np.ndarray | None, frame: np.ndarray, sims: list[Sim3]):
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


def register(over, dm, dsm, transform, f: Facades, prior, cfg, rep) -> BoundaryResult:
    """Over-view buildings `over` (with distance map `dm` of their boundaries) and the
    ground façades `f` to per-camera transforms; `prior` confines the search (GPS)."""
    seg, boundaries, q, cq, path_s, point_frame = f.seg, f.boundaries, f.q, f.cq, f.path_s, f.point_frame
    with rep.phase("local_search"):
        hyp, stats = ls.search(boundaries, seg.centroids, dm, over.bboxes, rotation_step_deg=cfg.rotation_step_deg,
                               group_size=cfg.group_size, radius_m=cfg.radius_fraction * path_s[-1],
                               max_mean_error_m=cfg.max_mean_error_m, prior=prior)
        if cfg.side_min_agreement > 0 and len(hyp):
            views = [cq[point_frame[seg.point_segment == i], :2] for i in range(seg.count)]
            sides = ls.street_sides(boundaries, views)
            agree = ls.side_agreement(hyp, boundaries, sides, over.labels > 0, transform, cfg.side_offset_m)
            rep.counts["hypotheses_wrong_side"] = int((agree < cfg.side_min_agreement).sum())
            hyp = hyp.subset(np.flatnonzero(agree >= cfg.side_min_agreement))
    rep.counts.update(hypotheses_evaluated=int(stats.evaluated), hypotheses_kept=int(len(hyp)),
                      hypotheses_per_second=round(stats.per_second, 1))
    searched = np.unique(hyp.segment)
    if len(searched) == 0:
        raise NoEvidence("no ground building segment matches an over-view building: the clouds do not overlap",
                         "ground")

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
        raise NoEvidence("no ground building segment registers within the error limit: no overlap", "ground")

    with rep.phase("trajectory_warp"):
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
        g_idx = np.flatnonzero(f.is_ground & (np.abs(f.hag) < 0.3))
        g_map, _ = apply_per_frame(q[g_idx], None, point_frame[g_idx], flat)
        try:
            vfit, reference = fit_path_heights(g_map, point_frame[g_idx], path_s, dsm, transform, over.tophat,
                                               over.labels, cfg.terrain_max_tophat_m, cfg.blend_sigma_m, log)
        except ValueError as e:
            raise NoEvidence(str(e), "dsm") from None
        frame_sim3 = [T.to_sim3(float(dz)).compose(f.lf.sim3()) for T, dz in zip(frame_sim2, vfit.offset)]
    rep.counts["terrain_points"] = vfit.points_used
    return BoundaryResult(frame_sim3, chosen, errors, matched, m, anchor_s, mass, keep, vfit, reference, hyp,
                          searched, res, stats)

"""What the registration stage writes besides clouds and trajectories: the UTM
camera model, the building GeoJSONs (WGS84 lon/lat, RFC 7946) and transforms.json."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from crossview.geometry.transforms import SE3, Sim2, Sim3, quaternion_from_rotation
from crossview.io.atomic import write_json


def _cw_under(p: SE3, S: Sim3) -> SE3:
    C = S.apply(p.center[None])[0]
    R = p.R @ S.R.T
    return SE3(R, -R @ C)


def write_cameras(folder: Path, model, image_sims: dict[int, Sim3], refined: dict[int, SE3] | None) -> Path:
    """ground/sparse moved to UTM: each image by its own transform (or its refined pose),
    each 3D point with the first image observing it, observations kept."""
    from crossview.io.colmap import ColmapImage, PointTracks, write_colmap_model

    images = []
    for im in model.images:
        if im.image_id not in image_sims:
            continue
        pose = refined[im.image_id] if refined and im.image_id in refined else _cw_under(im.pose,
                                                                                        image_sims[im.image_id])
        images.append(ColmapImage(im.image_id, im.camera_id, im.name, pose, im.keypoints, im.point3D_ids))
    points = None
    if model.points is not None and len(model.points):
        xyz = model.points.xyz.copy()
        for k, track in enumerate(model.points.tracks):
            ids = [i for i in track[:, 0].tolist() if i in image_sims]
            if ids:
                xyz[k] = image_sims[min(ids)].apply(xyz[k][None])[0]
        points = PointTracks(xyz, model.points.rgb, model.points.error, model.points.tracks, model.points.ids)
    return write_colmap_model(folder, model.cameras, images, points)


def _lonlat(xy: np.ndarray, epsg: int) -> np.ndarray:
    from crossview.geometry.geodesy import utm_to_lonlat

    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    lon, lat = utm_to_lonlat(xy[:, 0], xy[:, 1], epsg)
    return np.round(np.stack([lon, lat], axis=1), 9)


def write_overview_geojson(path: Path, over, transform, epsg: int) -> Path:
    from crossview.registration.overview_buildings import footprint_polygons

    feats = []
    for k, ring in footprint_polygons(over.labels, transform):
        ll = _lonlat(np.array(ring), epsg)
        # RFC 7946 3.1.6: exterior rings counter-clockwise.
        area = 0.5 * np.sum(ll[:-1, 0] * ll[1:, 1] - ll[1:, 0] * ll[:-1, 1])
        if area < 0:
            ll = ll[::-1]
        feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ll.tolist()]},
                      "properties": {"segment": int(k), "area_m2": float(over.areas_m2[k - 1])}})
    return write_json(path, {"type": "FeatureCollection", "features": feats})


def write_ground_geojson(path: Path, boundaries: list[np.ndarray], chosen: dict[int, Sim2], matched: list[int],
                         epsg: int) -> Path:
    """Registered façade footprints (the boundary cells), one MultiPoint per segment."""
    feats = []
    for i in matched:
        ll = _lonlat(chosen[i](boundaries[i]), epsg)
        feats.append({"type": "Feature", "geometry": {"type": "MultiPoint", "coordinates": ll.tolist()},
                      "properties": {"segment": int(i), "cells": int(len(boundaries[i]))}})
    return write_json(path, {"type": "FeatureCollection", "features": feats})


def transforms_document(lf, seg, boundaries, b, scale_source: str, sigma_m: float, method: str,
                        used: Sim3 | None, used_dz: np.ndarray | None = None,
                        frames: list[Sim3] | None = None) -> dict:
    """Everything needed to redo the mapping: levelled frame, segments, hypotheses,
    the MRF's choice and the refined per-segment Sim2 with its vertical offset
    (`b`, a boundary.BoundaryResult, None when the boundaries gave nothing); `used`
    is the single transform of the GPS + ICP fallback, `used_dz` the per-camera height
    offsets added after it; `frames` what every trajectory row finally moved by (the
    above, then the road match, the pose refinement and the road heights)."""
    anchor_of = {} if b is None else {int(i): (float(s), bool(k))
                                      for i, s, k in zip(b.anchor_segments, b.anchor_s, b.keep)}
    node_of = {} if b is None else {int(i): n for n, i in enumerate(b.searched)}
    segs = []
    for i in range(seg.count):
        entry = {"id": i, "centroid_levelled": seg.centroids[i].tolist(), "points": int(seg.point_counts[i]),
                 "boundary_cells": int(len(boundaries[i])),
                 "hypotheses": 0 if b is None else int((b.hyp.segment == i).sum()),
                 "matched": b is not None and i in b.matched}
        if b is not None and i in b.chosen:
            T = b.chosen[i]
            s_arc, is_anchor = anchor_of.get(i, (None, False))
            dz = None
            if s_arc is not None and len(b.vfit.samples_s):
                from crossview.geometry.path_warp import smooth_along

                dz = float(smooth_along(np.array([s_arc]), b.vfit.samples_s, b.vfit.samples_dz,
                                        np.ones(len(b.vfit.samples_s)), sigma_m)[0])
            entry.update(label=int(b.mrf.assign[node_of[i]]) if i in node_of else None, sim2=T.to_dict(),
                         scale=T.s, vertical_offset_m=dz, mean_error_m=b.errors[i], arc_length_m=s_arc,
                         anchor=is_anchor)
        segs.append(entry)
    hyp = [] if b is None else [
        {"segment": int(b.hyp.segment[k]), "target": int(b.hyp.target[k]), "theta_rad": float(b.hyp.theta[k]),
         "t": b.hyp.t[k].tolist(), "error_m": float(b.hyp.error_m[k]),
         "radius_error_m": float(b.hyp.radius_error_m[k])} for k in range(len(b.hyp))]
    return {
        "method": method,
        "applied_sim3": None if used is None else used.to_dict(),
        "applied_vertical_offsets_m": None if used_dz is None else [round(float(v), 4) for v in used_dz],
        "level_frame": {"origin": lf.origin.tolist(), "B": lf.B.tolist(), "scale": lf.scale,
                        "scale_source": scale_source, "sim3": lf.sim3().to_dict()},
        "convention": "map_xy = s R(theta) levelled_xy + t; map_z = s levelled_z + vertical_offset; "
                      "levelled = level_frame.sim3(ground); with applied_sim3, map = applied_sim3(ground) "
                      "+ (0, 0, applied_vertical_offsets_m[trajectory row]); frame_sim3 holds the final "
                      "mapping per row, after the road match and the refinements",
        "frame_sim3": None if frames is None else {
            "convention": "per trajectory row (registration/trajectory_utm.tum): [s, qw, qx, qy, qz, tx, ty, tz], "
                          "map = s R ground + t, the whole mapping of that row's camera and points",
            "rows": [_sim3_row(S) for S in frames]},
        "search": None if b is None else {"evaluated": b.stats.evaluated, "seconds": b.stats.seconds,
                                          "per_second": b.stats.per_second},
        "mrf": None if b is None else {"energy": b.mrf.energy, "h": b.mrf.h},
        "segments": segs,
        "hypotheses": hyp,
    }


def _sim3_row(S: Sim3) -> list[float]:
    q = quaternion_from_rotation(S.R)
    return [round(S.s, 10)] + [round(float(v), 10) for v in q] + [round(float(v), 5) for v in S.t]

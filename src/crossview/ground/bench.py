"""Bench-only ground metrics: dense accuracy against the truth surface, time per
phase, and with `--baseline` pycolmap's incremental mapping on the same frames (and,
where $CROSSVIEW_DATA holds Strecha's sets, both on those: `ground.strecha.*`).

dense_within_10cm: the dense cloud is mapped into the truth's local frame by the
Sim3 that aligns the estimated camera centres to the truth trajectory (the same
alignment as the ATE), then the distance of a random subsample of points to the
truth mesh (truth/mesh.ply, local frame of truth/frame.json) is measured.
dense_within_10cm_local: the same points, each mapped by the Sim3 of the cameras
within LOCAL_WINDOW_M of path around its own keyframe instead: the depth maps'
accuracy without the trajectory's heading drift (not an issue metric: a diagnostic,
since on a 1 km drive without loop closure the whole-drive Sim3 leaves metres).
"""
from __future__ import annotations

import json
import time

import numpy as np

DENSE_SAMPLE = 20000
LOCAL_WINDOW_M = 50.0


def _centres(ws):
    """Associated (times, estimated centres, truth centres) of the ground trajectory."""
    from crossview.evaluation.stage import _associate
    from crossview.io.trajectory import read_tum

    t_ref, P_ref = read_tum(ws.truth("trajectory.tum"))
    t_est, P_est = read_tum(ws.ground("trajectory.tum"))
    i, j = _associate(t_est, t_ref)
    return (np.asarray(t_est)[i], np.array([P_est[k].t for k in i]).reshape(-1, 3),
            np.array([P_ref[k].t for k in j]).reshape(-1, 3))


def trajectory_alignment(ws):
    from crossview.geometry.transforms import umeyama

    _, est, ref = _centres(ws)
    if len(est) < 3:
        return None
    return umeyama(est, ref)


def _local_alignment(ws, cloud, pick: np.ndarray) -> np.ndarray | None:
    """The picked points mapped into the truth frame, each by the Sim3 of the cameras
    within LOCAL_WINDOW_M of path around its own keyframe (first visibility id)."""
    from crossview.geometry.transforms import umeyama

    t, est, ref = _centres(ws)
    if len(est) < 3 or cloud.visibility is None:
        return None
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))]
    rows = np.loadtxt(ws.ground("frames.csv"), delimiter=",", skiprows=1, usecols=(0, 1), ndmin=2)
    vis = cloud.visibility
    own = vis.ids[vis.offsets[pick]].astype(np.int64) - 1              # video frame index
    t_own = np.interp(own, rows[:, 0], rows[:, 1])
    at = np.searchsorted(t, t_own - 1e-6).clip(0, len(t) - 1)
    s_pt = arc[at]
    out = np.full((len(pick), 3), np.nan)
    for c in np.arange(0.0, arc[-1] + LOCAL_WINDOW_M, LOCAL_WINDOW_M / 2):
        cams = np.abs(arc - c) <= LOCAL_WINDOW_M / 2
        sel = np.abs(s_pt - c) <= LOCAL_WINDOW_M / 4
        if cams.sum() >= 3 and sel.any():
            out[sel] = umeyama(est[cams], ref[cams]).apply(cloud.xyz[pick[sel]])
    return out


def dense_accuracy(ws, tol_m: float = 0.1, seed: int = 0) -> dict:
    import trimesh

    from crossview.io.mesh import read_mesh
    from crossview.io.pointcloud import read_las

    S = trajectory_alignment(ws)
    if S is None or not ws.ground("dense.las").exists() or not ws.truth("mesh.ply").exists():
        return {}
    cloud = read_las(ws.ground("dense.las"))
    if len(cloud) == 0:
        return {"ground.dense_within_10cm": 0.0}
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cloud), min(DENSE_SAMPLE, len(cloud)), replace=False)
    pts = S.apply(cloud.xyz[pick])
    m = read_mesh(ws.truth("mesh.ply"))
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    # only the part of the city near the points: the proximity query scales with faces
    lo, hi = pts.min(0) - 5, pts.max(0) + 5
    v = tm.vertices[tm.faces]
    near = ((v.max(1) >= lo) & (v.min(1) <= hi)).all(1)
    d = _distance_to_faces(tm.vertices, tm.faces[near], pts)
    out = {"ground.dense_within_10cm": float(np.mean(d <= tol_m)), "ground.dense_median_err_m": float(np.median(d))}
    loc = _local_alignment(ws, cloud, pick)
    if loc is not None and np.isfinite(loc).all(1).any():
        loc = loc[np.isfinite(loc).all(1)]
        dl = _distance_to_faces(tm.vertices, tm.faces[near], loc)
        out.update({"ground.dense_within_10cm_local": float(np.mean(dl <= tol_m)),
                    "ground.dense_median_err_local_m": float(np.median(dl))})
    return out


def _distance_to_faces(V: np.ndarray, F: np.ndarray, pts: np.ndarray, k: int = 12) -> np.ndarray:
    """Exact point-triangle distance over candidate faces (those owning one of the k
    nearest surface samples); no rtree needed."""
    import trimesh
    from scipy.spatial import cKDTree

    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # samples: centroids plus points proportional to area, at least every ~1 m
    n_per = np.clip(np.ceil(area / 1.0), 1, 200).astype(int)
    fid = np.repeat(np.arange(len(F)), n_per)
    rng = np.random.default_rng(0)
    u, v = rng.random(len(fid)), rng.random(len(fid))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[fid]
    samples = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    _, idx = cKDTree(samples).query(pts, k=k)
    cand = fid[idx]                                                 # (n, k) face ids
    P = np.repeat(pts, k, axis=0)
    cp = trimesh.triangles.closest_point(tri[cand.ravel()], P)
    return np.linalg.norm(cp - P, axis=1).reshape(len(pts), k).min(1)


def extra(ws, executor, baseline: bool) -> dict:
    out: dict = {}
    rep = ws.report_path("ground")
    if rep.exists():
        r = json.loads(rep.read_text())
        out["ground.time_s"] = r.get("wall_time_s")
        for k in ("keyframes", "segments", "dense_points", "map_points", "tracking_fps",
                  "dense_time_per_keyframe_s"):
            if k in r.get("counts", {}):
                out[f"ground.{k}"] = r["counts"][k]
        for k, v in r.get("timings_s", {}).items():
            out[f"ground.phase_{k}_s"] = v
    t = time.perf_counter()
    out.update(dense_accuracy(ws))
    out["ground.dense_eval_s"] = round(time.perf_counter() - t, 1)
    if baseline:
        from crossview.ground.baseline import run_baseline

        out.update(run_baseline(ws))
        out.update(real_data())
    return out


def real_data() -> dict:
    """Strecha's fountain-P11 and Herz-Jesus-P8 (the issue's real data), ours beside
    pycolmap, when $CROSSVIEW_DATA holds them (benchmark data is never downloaded)."""
    import os
    from pathlib import Path

    from crossview.ground.strecha import compare

    root = os.environ.get("CROSSVIEW_DATA")
    out: dict = {}
    for name in ("fountain-P11", "Herz-Jesus-P8") if root else ():
        folder = Path(root) / "strecha" / name
        if not folder.is_dir():
            continue
        r = compare(folder)
        for who in ("ours", "pycolmap"):
            for k, v in r[who].items():
                out[f"ground.strecha.{name}.{who}_{k}"] = v
        if r["pycolmap"]["rmse_m"] > 0:
            out[f"ground.strecha.{name}.ratio_to_pycolmap"] = round(r["ours"]["rmse_m"] / r["pycolmap"]["rmse_m"], 3)
    return out

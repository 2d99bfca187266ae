"""Bench-only registration metrics (`crossview bench register`): the share of ground
segments registered within tolerance of the truth, and the RMSE of every
registered dense point against its true position. Reads the truth; the stage never does."""
from __future__ import annotations

import json

import numpy as np

from crossview.geometry.transforms import Sim2, umeyama_2d


def _truth(ws):
    from crossview.geometry.geodesy import LocalFrame

    npz = np.load(ws.truth("isolated_ground.npz"))
    frame = LocalFrame.load(ws.truth("frame.json"))
    return frame.local_to_utm(npz["true_xyz"])


def segment_truth(levelled_xy: np.ndarray, true_xy: np.ndarray) -> Sim2:
    """The truth transform of one segment: the least-squares Sim2 from its points'
    levelled positions to their true map positions."""
    return umeyama_2d(levelled_xy, true_xy, with_scale=True)


def extra(ws, executor, baseline) -> dict:
    from crossview.geometry.transforms import Sim3
    from crossview.io.pointcloud import read_las

    cfg = ws.load_config()
    tol_m, tol_deg = cfg.evaluation.registration_tol_m, cfg.evaluation.registration_tol_deg
    true_utm = _truth(ws)
    reg = read_las(ws.registration("ground_registered.las"))
    out: dict = {}
    if len(reg) == len(true_utm):
        d = np.linalg.norm(reg.xyz - true_utm, axis=1)
        out["registration.point_rmse_m"] = float(np.sqrt(np.mean(d ** 2)))
        out["registration.point_median_m"] = float(np.median(d))
    doc = json.loads(ws.registration("transforms.json").read_text())
    ground = read_las(ws.ground("dense.las"))
    lf = Sim3.from_dict(doc["level_frame"]["sim3"])
    q = lf.apply(ground.xyz)
    point_segment = np.load(ws.registration("segments.npz"))["point_segment"]
    correct, errs = 0, []
    for entry in doc["segments"]:
        i = entry["id"]
        sel = point_segment == i
        if "sim2" not in entry or not entry["matched"] or sel.sum() < 3:
            continue
        T = Sim2.from_dict(entry["sim2"])
        Tt = segment_truth(q[sel, :2], true_utm[sel, :2])
        # Compared where the segment is: its points' positions and the rotation angle.
        dpos = float(np.sqrt(np.mean(np.sum((T(q[sel, :2]) - Tt(q[sel, :2])) ** 2, axis=1))))
        dang = float(np.degrees(T.angle_to(Tt)))
        errs.append((i, round(dpos, 3), round(dang, 3)))
        correct += dpos <= tol_m and dang <= tol_deg
    total = len(doc["segments"])
    out["registration.segments_correct"] = correct / total if total else 0.0
    out["registration.segment_errors"] = errs
    rep = json.loads(ws.report_path("register").read_text())
    c = rep.get("counts", {})
    if "hypotheses_per_second" in c:
        out["registration.hypotheses_per_second"] = c["hypotheses_per_second"]
    return out

"""Bench-only mesh metrics: throughput and façade recall in the band the ground cameras saw."""
from __future__ import annotations

import json

import numpy as np

FACADE_MAX_NZ = 0.3        # |n_z| below this: a vertical (façade) face of the truth mesh
BAND_RADIUS_M = 30.0       # horizontal distance to the nearest ground camera
BAND_HEIGHT_M = 12.0       # above the camera


def facade_band(ref_v: np.ndarray, ref_f: np.ndarray, cam_xyz: np.ndarray) -> tuple[np.ndarray, callable]:
    """(façade faces of the truth, region mask of the band the cameras saw)."""
    from scipy.spatial import cKDTree

    a, b, c = ref_v[ref_f[:, 0]], ref_v[ref_f[:, 1]], ref_v[ref_f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    facade = ref_f[np.abs(n[:, 2]) < FACADE_MAX_NZ]
    tree = cKDTree(cam_xyz[:, :2])

    def region(p: np.ndarray) -> np.ndarray:
        d, k = tree.query(p[:, :2], k=1)
        return (d <= BAND_RADIUS_M) & (p[:, 2] <= cam_xyz[k, 2] + BAND_HEIGHT_M)

    return facade, region


def extra(ws, executor, baseline: bool) -> dict:
    from crossview.config import Config
    from crossview.evaluation.metrics import mesh_accuracy
    from crossview.geometry.geodesy import LocalFrame
    from crossview.io.colmap import read_colmap_model
    from crossview.io.mesh import read_mesh
    from crossview.mesh.stage import camera_centres

    out: dict = {}
    rep = json.loads(ws.report_path("mesh").read_text())
    out["mesh.points"] = rep["counts"].get("points")
    out["mesh.time_s"] = rep.get("wall_time_s")
    tiles_s = sum(v for k, v in rep["timings_s"].items() if k != "poisson")
    out["mesh.points_per_s"] = round(rep["counts"]["points"] / max(tiles_s, 1e-9), 1)
    out["mesh.phases_s"] = rep["timings_s"]
    if not (ws.truth("mesh.ply").exists() and ws.truth("frame.json").exists()):
        return out
    cfg = ws.load_config() if ws.config_path.exists() else Config()
    truth_frame = LocalFrame.load(ws.truth("frame.json"))
    ref = read_mesh(ws.truth("mesh.ply"))
    est = read_mesh(ws.mesh("mesh.ply"))
    to_truth = lambda v: truth_frame.utm_to_local(LocalFrame.load(ws.mesh("offset.json")).local_to_utm(v))  # noqa: E731
    centres, _ = camera_centres(read_colmap_model(ws.registration("cameras")))
    facade, region = facade_band(ref.vertices, ref.faces, truth_frame.utm_to_local(centres))
    prf = mesh_accuracy(to_truth(est.vertices), est.faces, ref.vertices, facade, cfg.evaluation.facade_tau_m,
                        region=region)
    out["mesh.facade_recall"] = prf.recall
    if ws.mesh("poisson.ply").exists():
        pm = read_mesh(ws.mesh("poisson.ply"))
        pprf = mesh_accuracy(to_truth(pm.vertices), pm.faces, ref.vertices, facade, cfg.evaluation.facade_tau_m,
                             region=region)
        out["mesh.poisson_facade_recall"] = pprf.recall
    return out

"""Bench-only mesh metrics: throughput and façade recall in the band the ground cameras saw.

Two façade recalls are reported. `facade_recall` is measured on the truth façade
area a ground camera actually saw: rays through a pixel grid of every registered
image are cast against the truth mesh, and the truth façade samples within
SEEN_RADIUS_M of a first hit no further than SEEN_RANGE_M from its camera count.
That is the issue's "band the ground cameras saw": the back of a building, or a
wall behind another one, is not in it. `facade_recall_proxy` is the older purely
geometric band (every façade face within BAND_RADIUS_M horizontally and
BAND_HEIGHT_M above a camera), kept for comparison with earlier numbers; it counts
occluded walls no ray of the cloud could reach.
"""
from __future__ import annotations

import json

import numpy as np

FACADE_MAX_NZ = 0.3        # |n_z| below this: a vertical (façade) face of the truth mesh
BAND_RADIUS_M = 30.0       # proxy band: horizontal distance to the nearest ground camera
BAND_HEIGHT_M = 12.0       # proxy band: above the camera
SEEN_RANGE_M = 40.0        # first hits further than this from the camera are not "seen"
SEEN_PIXEL_STRIDE = 8      # one ray every this many pixels (≈ 0.3 m apart at 40 m for fx ~ 1000)
SEEN_RADIUS_M = 0.5        # a truth sample this close to a seen hit is seen
EXTERIOR_DIRECTIONS = 24   # rays over the upper hemisphere that test whether a truth point is exterior
EXTERIOR_EPS_M = 0.02      # rays start this far along their direction (off the surface itself)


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


def seen_facade_region(ref_v: np.ndarray, ref_f: np.ndarray, model, to_local) -> tuple[np.ndarray, callable]:
    """(façade faces of the truth, mask of the points near a façade hit of some camera ray).

    `model` is the COLMAP model of the ground cameras (UTM poses), `to_local` maps
    UTM to the truth mesh's frame. Lens distortion is ignored: it moves rays by a
    few pixels, far below the ray spacing.
    """
    from scipy.spatial import cKDTree

    from crossview.synthetic.render import RayCaster

    a, b, c = ref_v[ref_f[:, 0]], ref_v[ref_f[:, 1]], ref_v[ref_f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    is_facade = np.abs(n[:, 2]) < FACADE_MAX_NZ
    caster = RayCaster(ref_v, ref_f)
    hits = []
    for im in model.images:
        K = model.cameras[im.camera_id]
        u, v = np.meshgrid(np.arange(0.5, K.width, SEEN_PIXEL_STRIDE), np.arange(0.5, K.height, SEEN_PIXEL_STRIDE))
        d_cam = np.stack([(u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy, np.ones(u.size)], axis=1)
        R, t = im.pose.R, im.pose.t
        centre_utm = -R.T @ t
        # Directions are rotations, the same in UTM and the truth frame (a translation apart).
        d = d_cam @ R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.tile(to_local(centre_utm[None])[0], (len(d), 1))
        h = caster.cast(o, d)
        ok = (h.tri >= 0) & (h.t <= SEEN_RANGE_M)
        ok[ok] &= is_facade[h.tri[ok]]
        hits.append(h.points[ok])
    pts = np.vstack(hits) if hits else np.zeros((0, 3))
    tree = cKDTree(pts) if len(pts) else None

    def region(p: np.ndarray) -> np.ndarray:
        if tree is None:
            return np.zeros(len(p), bool)
        d, _ = tree.query(p, k=1, distance_upper_bound=SEEN_RADIUS_M)
        return np.isfinite(d)

    return ref_f[is_facade], region


def exterior_region(ref_v: np.ndarray, ref_f: np.ndarray) -> callable:
    """Mask of the points from which some ray over the upper hemisphere escapes the truth mesh.

    The synthetic truth mesh is a union of closed building blocks: it holds their
    bottoms, the faces where two blocks of one building meet and the roofs of
    lower blocks under upper ones. Those are inside matter and no method can
    recover them, yet they count against recall (and are a good part of the
    "vertical" truth area). A point is exterior when at least one of
    EXTERIOR_DIRECTIONS rays (elevations 5-85 degrees, a golden-angle spiral of
    azimuths) leaves the scene without a hit: streets, roofs, walls and courtyards
    are, the inside of a building is not.
    """
    from crossview.synthetic.render import RayCaster

    caster = RayCaster(ref_v, ref_f)
    k = np.arange(EXTERIOR_DIRECTIONS)
    el = np.radians(5 + 80 * (k + 0.5) / EXTERIOR_DIRECTIONS)
    az = k * np.pi * (3 - np.sqrt(5))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)

    def region(p: np.ndarray) -> np.ndarray:
        out = np.zeros(len(p), bool)
        for d in dirs:
            todo = np.flatnonzero(~out)
            if not todo.size:
                break
            dd = np.tile(d, (todo.size, 1))
            out[todo] = ~caster.occluded(p[todo] + EXTERIOR_EPS_M * d, dd)
        return out

    return region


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
    # F-score against the exterior of the truth only (see exterior_region): precision
    # on every estimate sample, recall on the truth samples something outside could see.
    exterior = exterior_region(ref.vertices, ref.faces)
    ev = {"": (to_truth(est.vertices), est.faces)}
    if ws.mesh("poisson.ply").exists():
        pm0 = read_mesh(ws.mesh("poisson.ply"))
        ev["poisson_"] = (to_truth(pm0.vertices), pm0.faces)
    for prefix, (v, f) in ev.items():
        p_all = mesh_accuracy(v, f, ref.vertices, ref.faces, cfg.evaluation.mesh_tau_m).precision
        r_ext = mesh_accuracy(v, f, ref.vertices, ref.faces, cfg.evaluation.mesh_tau_m, region=exterior).recall
        out[f"mesh.{prefix}recall_exterior"] = r_ext
        out[f"mesh.{prefix}fscore_exterior"] = 0.0 if not (p_all and r_ext) else 2 * p_all * r_ext / (p_all + r_ext)
    model = read_colmap_model(ws.registration("cameras"))
    centres, _ = camera_centres(model)
    tau = cfg.evaluation.facade_tau_m
    bands = {"": seen_facade_region(ref.vertices, ref.faces, model, truth_frame.utm_to_local),
             "_proxy": facade_band(ref.vertices, ref.faces, truth_frame.utm_to_local(centres))}
    meshes = {"": (to_truth(est.vertices), est.faces)}
    if ws.mesh("poisson.ply").exists():
        pm = read_mesh(ws.mesh("poisson.ply"))
        meshes["poisson_"] = (to_truth(pm.vertices), pm.faces)
    for suffix, (facade, region) in bands.items():
        for prefix, (v, f) in meshes.items():
            prf = mesh_accuracy(v, f, ref.vertices, facade, tau, region=region)
            out[f"mesh.{prefix}facade_recall{suffix}"] = prf.recall
            if not suffix and not prefix:
                out["mesh.facade_samples_seen"] = prf.n_ref
    return out

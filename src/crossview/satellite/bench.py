"""Bench-only measurements of the satellite stage (`crossview bench satellite`).

The matcher against OpenCV's StereoSGBM in MODE_HH (8 paths), on the same rectified
tiles of the best pair in the same run: million disparity evaluations per second
(`matcher_mdes`: the evaluations actually computed; `*_effective_mdes`: the tile's
full search volume, valid pixels x disparity range, over the same time — the
hierarchy's saving shows there) and the share of pixels more than 1 px from the
truth disparity. Truth disparities come
from the truth mesh: each left rectified pixel's ray of the true (bias-free) camera
hits the surface, the hit is projected into the true right camera and through the
right rectification; hits the right camera does not see are left out.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from crossview.workspace import Workspace


def _true_camera(view: dict):
    from crossview.geometry.pinhole import Intrinsics, PinholeCamera
    from crossview.geometry.transforms import SE3

    p = view["cam_from_world"]
    return PinholeCamera(Intrinsics.from_dict(view["intrinsics"]), SE3(np.array(p["R"]), np.array(p["t"])))


def _near_origins(cam, dirs: np.ndarray, z_top: float) -> np.ndarray:
    """Ray origins moved from orbit down to just above the scene (float32 in Embree)."""
    c = cam.center
    t = (c[2] - z_top) / -dirs[:, 2]
    return c + dirs * t[:, None]


def truth_disparity(rt, cam_l, cam_r, caster) -> np.ndarray:
    from crossview.satellite.rectify import apply_affine

    H, W = rt.left.shape
    yy, xx = np.mgrid[0:H, 0:W]
    ok = rt.left_mask.ravel()
    x, y = xx.ravel()[ok].astype(float), yy.ravel()[ok].astype(float)
    u, v = apply_affine(rt.rect.left_source(), x, y)
    d = cam_l.ray_directions(np.c_[u, v])
    hit = caster.cast(_near_origins(cam_l, d, caster.zmax + 20), d)
    X = hit.points
    good = hit.hit
    pr, _ = cam_r.project(np.where(good[:, None], X, 0.0))
    dr = X - cam_r.center
    dist = np.linalg.norm(dr, axis=1)
    dr /= np.maximum(dist, 1e-9)[:, None]
    o = _near_origins(cam_r, dr, caster.zmax + 20)
    seen = caster.cast(o, dr)
    visible = good & seen.hit & (np.linalg.norm(seen.points - X, axis=1) < 0.3)
    xr, yr = apply_affine(rt.rect.HR, pr[:, 0], pr[:, 1])
    out = np.full(H * W, np.nan, np.float32)
    idx = np.flatnonzero(ok)[visible]
    out[idx] = (xr - x)[visible]
    return out.reshape(H, W)


def _bad(disp: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    has_t = np.isfinite(truth)
    est = has_t & np.isfinite(disp)
    bad = np.abs(disp[est] - truth[est]) > 1.0
    return float(bad.mean()) if est.any() else float("nan"), float(est.sum() / max(has_t.sum(), 1))


def matcher_comparison(ws: Workspace, max_tiles: int = 2) -> dict:
    """Both matchers on the best pair's tiles (rebuilt exactly as the stage did)."""
    from crossview.config import Config
    from crossview.io.mesh import read_mesh
    from crossview.satellite.grid import Grid, tiles
    from crossview.satellite.pair_tile import PairTileTask, matcher, rectified_tile
    from crossview.synthetic.render import RayCaster
    from affine import Affine

    pairs = json.loads(ws.satellite("pairs.json").read_text())
    rep = json.loads(ws.report_path("satellite").read_text())
    cfg = Config.model_validate({"satellite": rep["parameters"]}).satellite
    best = pairs["selected"][0]
    g = rep["extra"]["grid"]
    grid = Grid(Affine(*g["transform"]), g["width"], g["height"], g["epsg"])
    views = {v["name"]: v for v in json.loads(ws.truth("satellite_views.json").read_text())["views"]}
    corr = pairs["bias_correction"]
    from crossview.io.rpc_files import read_rpc

    def image(name):
        return next(p for p in ws.satellite_images() if p.stem.startswith(name) and "_MS" not in p.name.upper())

    def rpc(name):
        return read_rpc(image(name)).with_bias(np.array(corr[name]["A"]), np.array(corr[name]["b_px"]))

    mesh = read_mesh(ws.truth("mesh.ply"))
    caster = RayCaster(mesh.vertices, mesh.faces)
    cam_l, cam_r = _true_camera(views[best["left"]]), _true_camera(views[best["right"]])
    # SGBM checks left-right inside its one aggregation (disp12MaxDiff); the stage's default
    # check matches a second time from the right image. Our matcher with the same kind of
    # check as SGBM's ("volume") is the like-for-like throughput; both are printed.
    # name -> (matcher, its config, the keys of its throughput and bad-pixel rate)
    runs = {"matcher": ("sgm", cfg.sgm, "matcher_mdes", "bad_pixel_rate"),
            "sgbm": ("sgbm", cfg.sgm, "sgbm_hh_mdes", "sgbm_bad_pixel_rate")}
    if cfg.sgm.lr_check != "volume":
        runs["matcher_volume_check"] = ("sgm", cfg.sgm.model_copy(update={"lr_check": "volume"}),
                                        "matcher_volume_check_mdes", "matcher_volume_check_bad_pixel_rate")
    stats = {k: {"evals": 0, "full": 0, "secs": 0.0, "bad": [], "density": []} for k in runs}
    for t in tiles(grid, cfg.sgm.tile_size_px, cfg.sgm.tile_overlap_px)[:max_tiles]:
        task = PairTileTask(0, image(best["left"]), image(best["right"]), rpc(best["left"]), rpc(best["right"]),
                            grid, t, tuple(rep["extra"]["height_range_m"]), cfg.sgm)
        rt = rectified_tile(task)
        truth = truth_disparity(rt, cam_l, cam_r, caster)
        for name, (kind, mcfg, _, _) in runs.items():
            m = matcher(kind)(rt.left, rt.right, rt.rect.d_min, rt.rect.d_max, mcfg, rt.left_mask, rt.right_mask)
            s = stats[name]
            s["evals"] += m.evaluations
            s["full"] += int(rt.left_mask.sum()) * int(np.ceil(rt.rect.d_max - rt.rect.d_min))
            s["secs"] += m.seconds
            bad, dens = _bad(m.disparity, truth)
            s["bad"].append(bad)
            s["density"].append(dens)
    out = {}
    for key, s in stats.items():
        mdes, bad = runs[key][2:]
        out[f"satellite.{mdes}"] = s["evals"] / max(s["secs"], 1e-9) / 1e6
        out[f"satellite.{bad}"] = float(np.mean(s["bad"]))
        # the full search volume over the time: what a single-level matcher would have had to do
        out[f"satellite.{key}_effective_mdes"] = s["full"] / max(s["secs"], 1e-9) / 1e6
        out[f"satellite.{key}_density"] = float(np.mean(s["density"]))
        out[f"satellite.{key}_seconds"] = s["secs"]
    return out


def extra(ws: Workspace, executor, baseline: bool) -> dict:
    rep = json.loads(ws.report_path("satellite").read_text())
    out = {"satellite.tie_residual_before_px": rep["extra"]["tie_residual_before_px"],
           "satellite.tie_residual_after_px": rep["extra"]["tie_residual_after_px"],
           "satellite.pairs": rep["counts"]["pairs"], "satellite.tiles": rep["counts"]["tiles"]}
    out["satellite.phase_seconds"] = rep["timings_s"]
    if Path(ws.truth("satellite_views.json")).exists():
        out.update(matcher_comparison(ws))
    return out

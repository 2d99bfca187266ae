"""Bench-only texture metrics: PSNR without the colour adjustment (a second run of the
stage with both seam steps off), the seam differences, and how many roofs the
orthophoto textured (truth building footprints)."""
from __future__ import annotations

import json
import logging
import os
import shutil

import numpy as np

ROOF_MIN_HEIGHT_M = 2.0     # a roof face lies this far above its building's base


def _sibling(ws, name: str):
    """A workspace beside ws sharing its inputs and upstream outputs (symlinks)."""
    from crossview.workspace import Workspace

    root = ws.root / name
    if root.exists():
        shutil.rmtree(root)
    root.mkdir()
    for part in ("inputs", "truth", "satellite", "registration", "mesh"):
        if (ws.root / part).exists():
            os.symlink(ws.root / part, root / part)
    if ws.config_path.exists():
        shutil.copy2(ws.config_path, root / "config.yaml")
    return Workspace(root)


def roof_from_ortho(ws) -> dict:
    """Share of the roof faces (up-facing, inside a truth footprint, above its base) from the ortho."""
    from shapely import contains_xy
    from shapely.geometry import shape

    from crossview.geometry.geodesy import LocalFrame
    from crossview.config import Config

    fv = ws.texture("face_views.npz")
    if not (fv.exists() and ws.truth("buildings.geojson").exists() and ws.truth("frame.json").exists()):
        return {}
    d = np.load(fv)
    cfg = ws.load_config() if ws.config_path.exists() else Config()
    up = d["normal_z"] >= np.cos(np.radians(cfg.texture.up_facing_deg))
    cen = LocalFrame.load(ws.texture("offset.json")).local_to_utm(d["centroid"].astype(np.float64))
    tf = LocalFrame.load(ws.truth("frame.json"))
    roof = np.zeros(len(cen), bool)
    for feat in json.loads(ws.truth("buildings.geojson").read_text())["features"]:
        ring = np.asarray(feat["geometry"]["coordinates"][0], np.float64)
        xy = tf.utm_to_local(np.column_stack([*_lonlat_to_utm(ring, tf.epsg), np.zeros(len(ring))]))[:, :2]
        poly = shape({"type": "Polygon", "coordinates": [xy.tolist()]})
        base = float(feat["properties"].get("base_z", -np.inf))
        c = tf.utm_to_local(cen)
        roof |= contains_xy(poly, c[:, 0], c[:, 1]) & (c[:, 2] > base + ROOF_MIN_HEIGHT_M)
    roof &= up
    names = d["names"]
    ortho = np.flatnonzero(names == "ortho")
    lab = d["labels"]
    if not roof.any():
        return {"texture.roof_faces": 0}
    return {"texture.roof_faces": int(roof.sum()),
            "texture.roof_from_ortho_ratio": float(np.isin(lab[roof], ortho).mean()),
            "texture.roof_textured_ratio": float((lab[roof] >= 0).mean())}


def _lonlat_to_utm(ring: np.ndarray, epsg: int):
    from crossview.geometry.geodesy import lonlat_to_utm

    return lonlat_to_utm(ring[:, 0], ring[:, 1], epsg)


def extra(ws, executor, baseline: bool) -> dict:
    from crossview.evaluation.stage import evaluate_texture
    from crossview.report import PeakMemory, StageReport
    from crossview.texture.stage import texture_workspace
    from crossview.texture.texturing import TextureParams

    out: dict = {}
    rep = json.loads(ws.report_path("texture").read_text())
    c = rep["counts"]
    for k in ("seam_diff_before", "seam_diff_after", "seam_diff_global", "seam_texel_diff_before",
              "seam_texel_diff_after", "cpu_time_s", "faces_after_split", "faces_seen",
              "faces_textured", "faces_unseen_neutral", "views_ground_used_for_visibility", "view_stride",
              "views_used", "patches", "pages", "photo_outliers", "up_facing_from_ortho"):
        if k in c:
            out[f"texture.{k}"] = c[k]
    if c.get("seam_diff_before"):
        out["texture.seam_diff_reduction"] = 1.0 - c["seam_diff_after"] / c["seam_diff_before"]
    out["texture.time_s"] = rep.get("wall_time_s")
    out["texture.peak_rss_mb"] = rep.get("peak_rss_mb")
    out["texture.phases_s"] = rep.get("timings_s")
    out.update(roof_from_ortho(ws))
    # the same stage without global adjustment and Poisson editing
    cfg = (ws.load_config() if ws.config_path.exists() else None)
    tcfg = (cfg.texture if cfg is not None else None)
    if tcfg is None:
        from crossview.config import Config

        tcfg = Config().texture
    tcfg = tcfg.model_copy(update={"global_adjustment": False, "local_poisson": False, "glb": False})
    sib = _sibling(ws, "texture_no_adjust")
    sib.stage_dir("texture").mkdir(parents=True, exist_ok=True)
    srep = StageReport("texture")
    with PeakMemory():
        counts = texture_workspace(sib.without_truth(), TextureParams.from_config(tcfg), tcfg, srep,
                                   logging.getLogger("crossview.texture"))
    srep.counts.update(counts)
    srep.write(sib.report_path("texture"))
    ev = evaluate_texture(sib)
    if "psnr_db" in ev:
        out["texture.psnr_db_no_adjust"] = ev["psnr_db"]
    return out

"""`crossview mesh WS`: registration/fused.las + registration/cameras -> mesh/mesh.ply + offset.json.

The mesh is written in a local frame (UTM minus a rounded origin, recorded in
mesh/offset.json) so float64 vertices keep millimetres and float32 viewers work.
With `mesh.poisson_baseline` and open3d installed, mesh/poisson.ply is the
screened-Poisson surface of the same prepared points, for the side-by-side.
"""
from __future__ import annotations

import numpy as np

from crossview.errors import InputError
from crossview.geometry.geodesy import LocalFrame
from crossview.io.atomic import scratch_dir
from crossview.io.colmap import read_colmap_model
from crossview.io.mesh import Mesh, write_mesh
from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE, read_las, read_las_crs
from crossview.mesh import poisson
from crossview.mesh.pointstore import save_points
from crossview.mesh.prepare import grid_spacing, prepare_points
from crossview.mesh.reconstruct import check_points, params_for_data, wall_step
from crossview.mesh.tiles import run_tile, stitch, tile_tasks


def camera_centres(model) -> tuple[np.ndarray, dict[int, int]]:
    """Centres (UTM) of the model's images and the row of each COLMAP image id."""
    rows = {im.image_id: k for k, im in enumerate(model.images)}
    centres = np.array([-im.pose.R.T @ im.pose.t for im in model.images]).reshape(-1, 3)
    return centres, rows


def visibility_rows(ids: np.ndarray, rows: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP image ids -> camera rows; (rows, mask of the ids the model has)."""
    lut_size = max(max(rows, default=0), int(ids.max()) if ids.size else 0) + 1
    lut = np.full(lut_size, -1, np.int64)
    for iid, r in rows.items():
        lut[iid] = r
    mapped = lut[ids] if ids.size else np.zeros(0, np.int64)
    return mapped, mapped >= 0


def local_frame(xyz: np.ndarray, crs_wkt: str | None, path) -> LocalFrame:
    import pyproj

    if crs_wkt is None:
        raise InputError("the fused cloud has no CRS: cannot record the UTM offset of the mesh", path)
    epsg = pyproj.CRS.from_wkt(crs_wkt).to_epsg()
    if epsg is None:
        raise InputError("the fused cloud's CRS has no EPSG code", path)
    lo = xyz.min(axis=0)
    return LocalFrame(int(epsg), (float(np.floor(lo[0] / 100) * 100), float(np.floor(lo[1] / 100) * 100),
                                  float(np.floor(lo[2]))))


def read_inputs(las_path, cameras_dir, log) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, LocalFrame]:
    """The fused cloud and the camera centres in the mesh's local frame:
    (xyz, source, visibility offsets, camera rows, camera centres, frame)."""
    cloud = read_las(las_path)
    if len(cloud) == 0:
        raise InputError("the fused cloud is empty", las_path)
    model = read_colmap_model(cameras_dir)
    frame = local_frame(cloud.xyz, read_las_crs(las_path), las_path)
    xyz = frame.utm_to_local(cloud.xyz)
    centres_utm, rows = camera_centres(model)
    centres = frame.utm_to_local(centres_utm)
    if cloud.visibility is None:
        offsets, ids = np.zeros(len(cloud) + 1, np.int64), np.zeros(0, np.int32)
    else:
        offsets, ids = cloud.visibility.offsets, cloud.visibility.ids
    if cloud.source is None:
        # No source dimension: a point with cameras is a ground point, one without is treated as satellite.
        source = np.where(np.diff(offsets) > 0, SOURCE_GROUND, SOURCE_SATELLITE).astype(np.uint8)
    else:
        source = cloud.source
    mapped, known = visibility_rows(ids, rows)
    if ids.size and not known.all():
        log.warning("%d visibility entries name cameras absent from registration/cameras: ignored",
                    int((~known).sum()))
        owner = np.repeat(np.arange(len(cloud)), np.diff(offsets))[known]
        offsets = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=len(cloud)))]).astype(np.int64)
    return xyz, source, offsets, mapped[known].astype(np.int32), centres, frame


def run(ctx) -> None:
    ws, cfg, rep = ctx.ws, ctx.cfg.mesh, ctx.report
    las_path = ws.registration("fused.las")
    with rep.phase("read"):
        xyz, source, offsets, ids, centres, frame = read_inputs(las_path, ws.registration("cameras"), ctx.log)
    n_input, n_cameras = len(xyz), len(centres)
    n_sat, n_ground = int((source == SOURCE_SATELLITE).sum()), int((source == SOURCE_GROUND).sum())
    if n_ground and not n_sat:
        ctx.log.info("no satellite points: meshing from the ground cameras alone")
    if n_sat and not n_ground:
        ctx.log.info("no ground points: meshing from vertical rays alone (a 2.5D surface)")

    with rep.phase("prepare"):
        sat_xy = xyz[source == SOURCE_SATELLITE, :2]
        cell = cfg.satellite_grid_m or grid_spacing(sat_xy) if len(sat_xy) else (cfg.satellite_grid_m or 1.0)
        points, prep = prepare_points(xyz, source, offsets, ids, cfg.merge_distance_m, cell,
                                      cfg.satellite_median_radius,
                                      wall_step(cfg), cfg.wall_spacing_m)
        try:
            check_points(points)
        except InputError as e:
            raise InputError(str(e), las_path) from None
        # The area term's unit: a satellite grid cell (the coarsest sampling), so it stays
        # small next to one ray however dense the ground points are.
        spacing = float(cell)
    n_points = len(points)
    del xyz, source, offsets, ids, sat_xy     # the main process keeps only the prepared points
    params = params_for_data(cfg, prep, cell)
    with scratch_dir(ws.stage_dir("mesh"), "points") as store:
        save_points(points, store)
        tasks = tile_tasks(points.xyz[:, :2], store, centres, params, spacing, cfg.tile_size_m, cfg.tile_overlap_m)
        tile_points = [int(len(t.point_ids)) for t in tasks]
        with rep.phase("tiles"):
            try:
                parts = ctx.executor.map(run_tile, tasks, desc="mesh tiles", unit="tile")
            except InputError as e:
                raise InputError(str(e), las_path) from None
        del tasks
    vertices = points.xyz
    del points
    with rep.phase("stitch_cleanup"):
        v, f, used, face_counts = stitch(vertices, parts, params)
    del vertices
    if not len(f):
        raise InputError("the cut left no surface (no rays cross the points?)", las_path)
    with rep.phase("write"):
        write_mesh(ws.mesh("mesh.ply"), Mesh(v, f))
        frame.save(ws.mesh("offset.json"))

    phases: dict[str, float] = {}
    for p in parts:
        for k, t in p.timings_s.items():
            phases[k] = phases.get(k, 0.0) + t
    for k, t in phases.items():
        rep.timings_s[f"tile_{k}"] = round(t, 4)
    summed = lambda key: int(sum(p.counts.get(key, 0) for p in parts))  # noqa: E731
    rep.counts.update({
        "input_points": n_input, "satellite_points": n_sat, "ground_points": n_ground,
        "cameras": n_cameras, "satellite_grid_m": float(cell), "prepare": prep,
        "satellite_sigma_vertical_m": round(params.satellite_sigma, 4),
        "height_margin_m": round(params.height_margin, 4),
        "height_full_cells": summed("height_full_cells"), "height_free_cells": summed("height_free_cells"),
        "points": n_points, "tiles": len(tile_points),
        "cells": summed("cells"), "rays": summed("rays"), "rays_vertical": summed("rays_vertical"),
        "cells_visited": summed("cells_visited"), "graph_nodes": summed("graph_nodes"),
        "graph_edges": summed("graph_edges"), "filled_cells": summed("filled_cells"),
        "faces": face_counts, "vertices": int(len(v)),
        "tile_points": tile_points,
    })

    if cfg.poisson_baseline:
        if not poisson.available():
            ctx.log.info("open3d not installed: screened-Poisson baseline skipped (pip install crossview[baselines])")
            rep.counts["poisson"] = "skipped: open3d not installed"
        else:
            with rep.phase("poisson"):
                # The input cloud itself, not our prepared points: the wall points and the
                # denoised satellite heights are part of our method, not of the cloud.
                cloud = read_las(las_path)
                normals = None if cloud.normals is None else cloud.normals.astype(np.float64)
                pv, pf = poisson.screened_poisson(frame.utm_to_local(cloud.xyz), normals, cfg.poisson_depth)
                write_mesh(ws.mesh("poisson.ply"), Mesh(pv, pf))
            rep.counts["poisson_faces"] = int(len(pf))

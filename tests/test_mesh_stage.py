"""The mesh stage end to end through the pipeline on a tiny workspace."""
from __future__ import annotations

import json

import numpy as np
import pytest

from crossview import pipeline
from crossview.config import Config
from crossview.errors import InputError
from crossview.executor import Executor
from crossview.geometry.geodesy import LocalFrame
from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.io.colmap import ColmapImage, write_colmap_model
from crossview.io.mesh import read_mesh
from crossview.io.pointcloud import PointCloud, Visibility, write_las
from crossview.workspace import Workspace

ORIGIN = np.array([500_000.0, 4_400_000.0, 200.0])
EPSG = 32617


def _look_at(c, target):
    f = target - c
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])  # rows: camera x (right), y (down), z (forward) in world
    return SE3(R, -R @ c)


def _tiny_ws(tmp_path, with_ground=True) -> Workspace:
    """A 20 m x 20 m terrain with a 4 m block: satellite grid points and, on the block's
    south face, ground points seen by three cameras on the street."""
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(0, 20, 0.5) + 0.25, np.arange(0, 20, 0.5) + 0.25)
    block = (np.abs(x - 10) < 3) & (np.abs(y - 12) < 3)
    z = np.where(block, 4.0, 0.0) + rng.normal(0, 0.02, x.shape)
    sat = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    parts = [PointCloud(sat + ORIGIN, source=np.zeros(len(sat), np.uint8),
                        visibility=Visibility.from_lists([[]] * len(sat)))]
    cams = [np.array([cx, 3.0, 1.5]) for cx in (6.0, 10.0, 14.0)]
    if with_ground:
        gx, gz = np.meshgrid(np.arange(7.1, 13, 0.15), np.arange(0.1, 4, 0.15))
        g = np.column_stack([gx.ravel(), np.full(gx.size, 9.0), gz.ravel()])
        parts.append(PointCloud(g + ORIGIN, source=np.ones(len(g), np.uint8),
                                visibility=Visibility.from_lists([[1, 2, 3]] * len(g))))
    cloud = parts[0].concat(parts[1:])
    ws = Workspace(tmp_path / "ws")
    ws.registration("x").parent.mkdir(parents=True, exist_ok=True)
    write_las(ws.registration("fused.las"), cloud, crs_wkt=LocalFrame(EPSG, (0, 0, 0)).crs_wkt)
    K = Intrinsics(width=640, height=480, fx=400, fy=400, cx=320, cy=240)
    images = [ColmapImage(i + 1, 1, f"f{i}.png", _look_at(c + ORIGIN, np.array([10, 9, 2.0]) + ORIGIN))
              for i, c in enumerate(cams)]
    write_colmap_model(ws.registration("cameras"), {1: K}, images)
    return ws


def _cfg():
    cfg = Config()
    cfg.mesh.poisson_baseline = False
    cfg.mesh.min_component_faces = 10
    return cfg


def test_stage_writes_mesh_offset_and_report(tmp_path):
    ws = _tiny_ws(tmp_path)
    with Executor("sync") as ex:
        rep = pipeline.run_stage(pipeline.STAGES["mesh"], ws, _cfg(), ex)
    mesh = read_mesh(ws.mesh("mesh.ply"))
    frame = LocalFrame.load(ws.mesh("offset.json"))
    assert frame.epsg == EPSG
    v = frame.local_to_utm(mesh.vertices) - ORIGIN
    # The block's south wall (y = 9), seen by the cameras, is in the mesh with its points.
    wall = (np.abs(v[:, 1] - 9.0) < 0.05) & (v[:, 2] > 0.5) & (v[:, 2] < 3.5)
    assert wall.sum() > 200
    # The roof and the terrain are there, within the noise.
    roof = (np.abs(v[:, 0] - 10) < 2.5) & (np.abs(v[:, 1] - 12) < 2.5)
    assert np.abs(v[roof, 2] - 4.0).max() < 0.1
    assert np.abs(v[(v[:, 0] < 5) | (v[:, 0] > 15), 2]).max() < 0.1
    report = json.loads(ws.report_path("mesh").read_text())
    for key in ("points", "cells", "rays", "graph_edges"):
        assert report["counts"][key] > 0
    assert {"prepare", "tiles", "tile_delaunay", "tile_visibility", "tile_mincut"} <= set(report["timings_s"])
    assert rep.counts["rays_vertical"] == 1600
    # The tiles' point store is gone once the mesh is written.
    assert sorted(p.name for p in ws.stage_dir("mesh").iterdir()) == ["mesh.ply", "offset.json", "report.json"]


def test_stage_refuses_an_empty_cloud(tmp_path):
    ws = _tiny_ws(tmp_path)
    write_las(ws.registration("fused.las"), PointCloud(np.zeros((0, 3))), crs_wkt=LocalFrame(EPSG, (0, 0, 0)).crs_wkt)
    with Executor("sync") as ex, pytest.raises(InputError, match="empty"):
        pipeline.run_stage(pipeline.STAGES["mesh"], ws, _cfg(), ex)
    assert not ws.mesh("mesh.ply").exists()


def test_stage_meshes_satellite_only_as_a_height_field(tmp_path):
    ws = _tiny_ws(tmp_path, with_ground=False)
    with Executor("sync") as ex:
        pipeline.run_stage(pipeline.STAGES["mesh"], ws, _cfg(), ex)
    assert len(read_mesh(ws.mesh("mesh.ply")).faces) > 2000

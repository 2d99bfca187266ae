"""Scale: a synthetic fused cloud of ~1 million points through `crossview mesh` (slow).

Run with `.venv/bin/pytest -m slow tests/test_mesh_scale.py -s`; it prints the
points, the wall time, points per second, every phase and the peak memory. The
issue's target is a cleaned mesh in <= 3 minutes and <= 6 GB on a 2-core machine;
the assertion is looser (contention from other processes on the machine inflates
timings), the printed numbers are the measurement.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from crossview import pipeline
from crossview.config import Config
from crossview.executor import Executor
from crossview.geometry.geodesy import LocalFrame
from crossview.io.colmap import ColmapImage, write_colmap_model
from crossview.geometry.pinhole import Intrinsics
from crossview.io.pointcloud import PointCloud, Visibility, write_las
from crossview.workspace import Workspace

from test_mesh_stage import EPSG, ORIGIN, _look_at


def city_cloud(n_target: int, seed: int = 0):
    """Satellite grid (0.5 m, 0.4 m noise) over random blocks plus façade points of the
    blocks along a street (2 cm noise) seen by cameras on it: ~n_target points."""
    rng = np.random.default_rng(seed)
    n_sat = int(0.65 * n_target)
    side = np.sqrt(n_sat) * 0.5
    x, y = np.meshgrid(np.arange(0.25, side, 0.5), np.arange(0.25, side, 0.5))
    x, y = x.ravel(), y.ravel()
    z = np.zeros_like(x)
    blocks = []
    for bx in np.arange(10, side - 30, 40.0):
        for by in np.arange(10, side - 30, 40.0):
            w, d, h = rng.uniform(12, 28), rng.uniform(12, 28), rng.uniform(6, 40)
            blocks.append((bx, bx + w, by, by + d, h))
            z[(x > bx) & (x < bx + w) & (y > by) & (y < by + d)] = h
    sat = np.column_stack([x, y, z + rng.normal(0, 0.4, x.size)])
    n_ground = n_target - len(sat)
    # Façade points on the south faces (y = by) of the blocks, cameras 8 m south of them.
    per = max(1, n_ground // len(blocks))
    g, cams, vis = [], [], []
    for k, (x0, x1, y0, _, h) in enumerate(blocks):
        p = np.column_stack([rng.uniform(x0, x1, per), np.full(per, y0), rng.uniform(0, min(h, 15), per)])
        g.append(p + rng.normal(0, 0.02, p.shape))
        c0 = len(cams)
        cams += [np.array([cx, y0 - 8, 1.5]) for cx in np.linspace(x0, x1, 4)]
        vis.append(np.tile(np.arange(c0, c0 + 4), (per, 1)))
    ground = np.vstack(g)
    return sat, ground, np.array(cams), np.vstack(vis)


def write_city(ws: Workspace, n_target: int) -> int:
    sat, ground, cams, vis = city_cloud(n_target)
    parts = [PointCloud(sat + ORIGIN, source=np.zeros(len(sat), np.uint8),
                        visibility=Visibility(np.zeros(len(sat) + 1, np.int64), np.zeros(0, np.int32))),
             PointCloud(ground + ORIGIN, source=np.ones(len(ground), np.uint8),
                        visibility=Visibility(np.arange(0, 4 * len(ground) + 1, 4, dtype=np.int64),
                                              (vis.ravel() + 1).astype(np.int32)))]
    ws.registration("x").parent.mkdir(parents=True, exist_ok=True)
    write_las(ws.registration("fused.las"), parts[0].concat(parts[1:]), crs_wkt=LocalFrame(EPSG, (0, 0, 0)).crs_wkt)
    K = Intrinsics(width=640, height=480, fx=400, fy=400, cx=320, cy=240)
    images = [ColmapImage(i + 1, 1, f"f{i}.png", _look_at(c + ORIGIN, c + ORIGIN + np.array([0, 8, 1.0])))
              for i, c in enumerate(cams)]
    write_colmap_model(ws.registration("cameras"), {1: K}, images)
    return len(sat) + len(ground)


@pytest.mark.slow
def test_one_million_points_to_a_cleaned_mesh(tmp_path):
    ws = Workspace(tmp_path / "ws")
    n = write_city(ws, 1_000_000)
    cfg = Config()
    cfg.mesh.poisson_baseline = False
    t0 = time.perf_counter()
    with Executor(None, cfg.executor) as ex:
        rep = pipeline.run_stage(pipeline.STAGES["mesh"], ws, cfg, ex)
    wall = time.perf_counter() - t0
    report = json.loads(ws.report_path("mesh").read_text())
    print(json.dumps({"input_points": n, "points": report["counts"]["points"], "wall_s": round(wall, 1),
                      "points_per_s": round(n / wall, 1), "peak_rss_mb": report.get("peak_rss_mb"),
                      "phases_s": report["timings_s"], "faces": report["counts"]["faces"]}))
    assert rep.counts["faces"]["after_components"] > 0.5 * rep.counts["points"]
    assert wall < 3 * 180 and report.get("peak_rss_mb", 0) < 6000

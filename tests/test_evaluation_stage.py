"""`crossview evaluate` on hand-made workspaces with known answers."""
import json

import numpy as np
import pytest
from affine import Affine

from crossview.geometry.geodesy import LocalFrame
from crossview.geometry.transforms import SE3, Sim3, rotation_from_axis_angle
from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE, PointCloud, write_las
from crossview.io.raster import Raster, write_raster
from crossview.io.trajectory import write_tum

from conftest import run_cli

FRAME = LocalFrame(32617, (330000.0, 4428000.0, 190.0))
T = Affine(0.5, 0, 330000.0 - 50, 0, -0.5, 4428000.0 + 50)


def _truth_dsm(ws):
    yy, xx = np.mgrid[0:200, 0:200]
    z = 190 + 3 * np.sin(xx / 17) + 2 * np.cos(yy / 23)
    z[60:120, 60:120] += 15
    write_raster(ws / "truth" / "dsm.tif", Raster(z.astype(np.float32), T, "EPSG:32617", float("nan")))
    FRAME.save(ws / "truth" / "frame.json")
    return z


def test_dsm_metrics_known_answer(tmp_path):
    z = _truth_dsm(tmp_path)
    est = (z + 1.0).astype(np.float32)
    est[:, :100] = np.nan                       # half the area without evidence
    write_raster(tmp_path / "satellite" / "dsm.tif", Raster(est, T, "EPSG:32617", float("nan")))
    r = run_cli("evaluate", tmp_path)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())
    # a constant offset is the RPCs' pointing error: aligned away, and reported
    assert m["satellite"]["dsm_offset_m"] == pytest.approx([0.0, 0.0, 1.0], abs=1e-2)
    assert m["satellite"]["dsm_rmse_unaligned_m"] == pytest.approx(1.0, abs=1e-4)
    assert m["satellite"]["dsm_rmse_m"] == pytest.approx(0.0, abs=2e-2)
    assert m["satellite"]["dsm_nmad_m"] == pytest.approx(0.0, abs=2e-2)
    assert m["satellite"]["coverage"] == pytest.approx(0.5, abs=0.01)
    assert m["satellite"]["completeness"] == pytest.approx(0.5, abs=0.01)     # within 1 m after alignment


def test_dsm_alignment_recovers_a_horizontal_shift(tmp_path):
    z = _truth_dsm(tmp_path)
    est = np.full_like(z, np.nan)
    est[:, 3:] = z[:, :-3] - 0.5                     # 3 cells east, 0.5 m low
    est[::7, ::5] += 4.0                             # blunders stay blunders
    write_raster(tmp_path / "satellite" / "dsm.tif", Raster(est.astype(np.float32), T, "EPSG:32617", float("nan")))
    assert run_cli("evaluate", tmp_path).returncode == 0
    m = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())["satellite"]
    cell = T.a
    assert m["dsm_offset_m"] == pytest.approx([3 * cell, 0.0, -0.5], abs=0.05)
    assert m["dsm_median_abs_m"] < 0.05 and 0.1 < m["dsm_rmse_m"] < 1.5
    assert m["completeness"] == pytest.approx(1 - 1 / 35, abs=0.03)
    page = (tmp_path / "evaluation" / "report.html").read_text()
    assert "data:image/png;base64," in page and 'src="http' not in page
    assert (tmp_path / "evaluation" / "figures" / "dsm_errors.png").exists()
    rep = json.loads((tmp_path / "evaluation" / "report.json").read_text())
    assert rep["stage"] == "evaluate" and rep["wall_time_s"] > 0 and "metrics" in rep["timings_s"]
    assert "evaluate: done" in (tmp_path / "log.txt").read_text()     # the run log of the workspace


def test_dsm_on_another_grid_is_resampled(tmp_path):
    z = _truth_dsm(tmp_path)
    # a coarser 1 m DSM of a flat-topped world: compare on the truth grid
    T2 = Affine(1.0, 0, 330000.0 - 50, 0, -1.0, 4428000.0 + 50)
    est = np.full((100, 100), 200.0, np.float32)
    write_raster(tmp_path / "satellite" / "dsm.tif", Raster(est, T2, "EPSG:32617", float("nan")))
    run_cli("evaluate", tmp_path)
    m = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())
    ref_err = np.sqrt(np.mean((200.0 - z[1:-1, 1:-1]) ** 2))
    assert m["satellite"]["dsm_rmse_unaligned_m"] == pytest.approx(ref_err, rel=0.02)


def test_trajectory_under_known_sim3_has_zero_ate(tmp_path):
    (tmp_path / "truth").mkdir()
    FRAME.save(tmp_path / "truth" / "frame.json")
    t = np.arange(100) / 30.0
    centers = np.stack([np.linspace(0, 60, 100), 5 * np.sin(np.linspace(0, 3, 100)), np.full(100, 2.0)], axis=1)
    poses = [SE3(rotation_from_axis_angle([0, 0, 0.01 * i]), c) for i, c in enumerate(centers)]  # world_from_cam
    write_tum(tmp_path / "truth" / "trajectory.tum", t, poses)
    S = Sim3(rotation_from_axis_angle([0.1, -0.2, 1.3]), [100.0, -40.0, 3.0], 0.37)
    est = [SE3(S.R @ p.R, S.apply(p.t[None])[0]) for p in poses]
    write_tum(tmp_path / "ground" / "trajectory.tum", t[5:], est[5:])
    # the registered trajectory in UTM, 0.3 m off in x
    utm = [SE3(p.R, FRAME.local_to_utm(p.t[None])[0] + [0.3, 0, 0]) for p in poses]
    write_tum(tmp_path / "registration" / "trajectory_utm.tum", t, utm)
    r = run_cli("evaluate", tmp_path)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())
    assert m["ground"]["ate_rmse_m"] < 1e-6
    assert m["ground"]["frames"] == 100 and m["ground"]["frames_registered"] == 95
    assert m["ground"]["path_length_m"] == pytest.approx(np.linalg.norm(np.diff(centers, axis=0), axis=1).sum())
    assert m["registration"]["rmse_m"] == pytest.approx(0.3, abs=1e-6)


def test_combined_dsm_beats_satellite_where_ground_points_are_exact(tmp_path):
    z = _truth_dsm(tmp_path)
    sat = z + np.random.default_rng(0).normal(0, 1.0, z.shape)
    write_raster(tmp_path / "satellite" / "dsm.tif", Raster(sat.astype(np.float32), T, "EPSG:32617", float("nan")))
    rows, cols = np.mgrid[0:200, 0:200]
    x, y = T @ (cols.ravel() + 0.5, rows.ravel() + 0.5)
    zz = np.where(cols.ravel() < 100, z.ravel(), sat.ravel())    # exact ground-view points in the west half
    src = np.where(cols.ravel() < 100, SOURCE_GROUND, SOURCE_SATELLITE).astype(np.uint8)
    write_las(tmp_path / "registration" / "fused.las", PointCloud(np.c_[x, y, zz], source=src))
    run_cli("evaluate", tmp_path)
    m = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())
    c = m["combined"]
    assert c["satellite_dsm_rmse_m"] == pytest.approx(1.0, rel=0.05)
    assert c["dsm_rmse_m"] == pytest.approx(np.sqrt(0.5), rel=0.06)
    # the cells the ground saw: exact there, the satellite's 1 m noise beside it
    assert c["band_cells"] == pytest.approx(200 * 100, rel=0.02)
    assert c["band_dsm_rmse_m"] < 0.05 and c["band_satellite_dsm_rmse_m"] == pytest.approx(1.0, rel=0.05)
    assert "Seed Table 3" in (tmp_path / "evaluation" / "report.html").read_text()
    assert "model_dsm_rmse_m" not in c                      # no mesh yet

    # the combined model (mesh) resampled on the grid: here the truth surface itself
    from crossview.io.mesh import Mesh, write_mesh

    vx = np.c_[x - FRAME.origin[0], y - FRAME.origin[1], z.ravel() - FRAME.origin[2]]
    i = (rows[:-1, :-1] * 200 + cols[:-1, :-1]).ravel()
    faces = np.r_[np.c_[i, i + 200, i + 1], np.c_[i + 1, i + 200, i + 201]]
    write_mesh(tmp_path / "mesh" / "mesh.ply", Mesh(vx, faces))
    FRAME.save(tmp_path / "mesh" / "offset.json")
    run_cli("evaluate", tmp_path)
    c = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())["combined"]
    assert c["model_dsm_rmse_m"] < 0.05 and c["model_satellite_dsm_rmse_m"] == pytest.approx(1.0, rel=0.05)
    assert c["band_model_dsm_rmse_m"] < 0.05


def test_evaluate_without_truth_is_exit_2(tmp_path):
    r = run_cli("evaluate", tmp_path)
    assert r.returncode == 2 and "truth" in r.stderr


def test_report_maps_the_satellite_dsm_by_its_measured_cells(tmp_path):
    from crossview.evaluation.report import dsm_layers
    from crossview.evaluation.stage import _truth_dsm as truth_of
    from crossview.io.raster import FILL_MASK_TAG, FILLED_CELLS_TAG
    from crossview.workspace import Workspace

    z = _truth_dsm(tmp_path)
    mask = np.zeros(z.shape, np.uint8)
    mask[10:30, 10:30] = 1                          # cells the stage filled
    tags = {FILLED_CELLS_TAG: str(int(mask.sum())), FILL_MASK_TAG: "dsm_fill_mask.tif"}
    write_raster(tmp_path / "satellite" / "dsm.tif", Raster(z.astype(np.float32), T, "EPSG:32617", float("nan"),
                                                           tags=tags))
    write_raster(tmp_path / "satellite" / "dsm_fill_mask.tif", Raster(mask, T, "EPSG:32617", None))
    ws = Workspace(tmp_path)
    sat = dsm_layers(ws, truth_of(ws))["satellite-only"]
    assert np.isnan(sat[mask == 1]).all() and np.isfinite(sat[mask == 0]).all()

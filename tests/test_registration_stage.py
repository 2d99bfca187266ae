"""The register stage end to end on the small bench's stage-isolated inputs, and its
bad-input paths (no buildings, degenerate cloud): exit-2 errors, nothing half-written."""
import json
import shutil

import numpy as np
import pytest

from crossview.bench import cache_root
from crossview.config import ExecutorConfig
from crossview.errors import InputError
from crossview.executor import Executor
from crossview.pipeline import STAGES, run_stage
from crossview.workspace import Workspace


@pytest.fixture(scope="module")
def small_ws(tmp_path_factory):
    from crossview.synthetic import isolated
    from crossview.synthetic.generate import is_current

    world = cache_root() / "small-0" / "world"
    # A cache made by a video-free bench (satellite, mesh) has no drive, GPS or video yet.
    if not is_current(world, "small", 0, video=isolated.needs_video("register")):
        pytest.skip("small bench world with its video not generated (crossview bench register --scene small)")

    root = tmp_path_factory.mktemp("reg") / "ws"
    for part in ("inputs", "truth"):
        shutil.copytree(world / part, root / part)
    shutil.copy2(world / "config.yaml", root / "config.yaml")
    ws = Workspace(root)
    with Executor(None, ExecutorConfig()) as ex:
        isolated.prepare_for("register", ws, "small", 0, ex)
    return ws


def _run(ws):
    with Executor(None, ExecutorConfig()) as ex:
        return run_stage(STAGES["register"], ws, ws.load_config(), ex)


def test_register_small_end_to_end(small_ws):
    from crossview.evaluation.stage import evaluate_registration
    from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE, read_las
    from crossview.registration import bench

    rep = _run(small_ws)
    for name in ("transforms.json", "ground_registered.las", "fused.las", "dsm_combined.tif", "trajectory_utm.tum",
                 "trajectory_utm_icp.tum", "cameras", "buildings_over.geojson", "buildings_ground.geojson"):
        assert small_ws.registration(name).exists(), name
    assert rep.counts["segments_matched"] >= 0.7 * rep.counts["segments_total"]
    assert rep.counts["pose_refinement_skipped"] == 1          # the bench model has cameras only
    fused = read_las(small_ws.registration("fused.las"))
    assert set(np.unique(fused.source)) == {SOURCE_SATELLITE, SOURCE_GROUND}
    reg = read_las(small_ws.registration("ground_registered.las"))
    assert reg.visibility is not None and reg.visibility.ids.size > 0
    gj = json.loads(small_ws.registration("buildings_over.geojson").read_text())
    lon, lat = np.array(gj["features"][0]["geometry"]["coordinates"][0]).T
    assert -180 <= lon.min() and lon.max() <= 180 and -90 <= lat.min() and lat.max() <= 90
    # the combined DSM: the satellite DSM's grid, its heights where no ground point landed
    from crossview.io.raster import highest_per_cell, read_raster

    sat, comb = read_raster(small_ws.satellite("dsm.tif")), read_raster(small_ws.registration("dsm_combined.tif"))
    assert comb.transform == sat.transform and comb.crs == sat.crs
    s, c = np.squeeze(sat.data), np.squeeze(comb.data)
    g = highest_per_cell(fused.xyz[fused.source == SOURCE_GROUND], sat.transform, s.shape)
    untouched = np.isfinite(s) & ~np.isfinite(g)
    # (LAS stores millimetres: a few ground points move across a cell edge when read back)
    assert untouched.mean() > 0.5 and np.mean(np.abs(c[untouched] - s[untouched]) > 1e-3) < 1e-3
    assert np.isfinite(c[np.isfinite(g)]).all()
    metrics = evaluate_registration(small_ws)
    assert metrics["rmse_m"] < 1.5
    extra = bench.extra(small_ws, None, False)
    assert extra["registration.point_rmse_m"] < 1.5


def test_register_refuses_a_dsm_without_buildings(small_ws, tmp_path):
    from crossview.io.raster import Raster, read_raster, write_raster

    ws = Workspace(tmp_path / "flat")
    shutil.copytree(small_ws.root / "satellite", ws.root / "satellite")
    shutil.copytree(small_ws.root / "ground", ws.root / "ground")
    r = read_raster(ws.satellite("dsm.tif"), bands=1)
    flat = np.full(np.asarray(r.data).squeeze().shape, 200.0, np.float32)
    write_raster(ws.satellite("dsm.tif"), Raster(flat, r.transform, r.crs, float("nan"), ("height",)))
    with pytest.raises(InputError, match="no buildings") as err:
        _run(ws)
    assert err.value.path.name == "dsm.tif"
    assert not ws.registration("transforms.json").exists()


def test_register_refuses_a_degenerate_ground_cloud(small_ws, tmp_path):
    from crossview.io.pointcloud import read_las, write_las

    ws = Workspace(tmp_path / "line")
    shutil.copytree(small_ws.root / "satellite", ws.root / "satellite")
    shutil.copytree(small_ws.root / "ground", ws.root / "ground")
    c = read_las(ws.ground("dense.las"))
    t = np.linspace(0, 1, len(c))
    write_las(ws.ground("dense.las"), type(c)(np.c_[t, 2 * t, 3 * t], c.rgb, c.normals, c.source, c.visibility))
    with pytest.raises(InputError, match="degenerate"):
        _run(ws)
    assert not ws.registration("fused.las").exists()


def test_too_few_segments_with_gps_fall_back_to_gps_and_icp(small_ws, tmp_path):
    """Below `min_matched_segments` the boundary match is not trusted: with a GPS
    track the cameras are the GPS start refined by ICP, said in the report, then
    each stretch of the path lifted onto the DSM's terrain (the ICP baseline beside
    it keeps the one rigid transform)."""
    from crossview.io.trajectory import read_tum

    ws = _with_config(small_ws, tmp_path / "ws", min_matched_segments=10_000)
    assert ws.gps_path.exists()
    rep = _run(ws)
    assert rep.counts["method"].startswith("gps + icp")
    _, ours = read_tum(ws.registration("trajectory_utm.tum"))
    _, icp = read_tum(ws.registration("trajectory_utm_icp.tum"))
    ours, icp = np.array([p.t for p in ours]), np.array([p.t for p in icp])
    assert np.allclose(ours[:, :2], icp[:, :2])
    assert rep.counts["vertical_reference"] in ("terrain cells", "interpolated terrain")
    dz = ours[:, 2] - icp[:, 2]
    assert np.abs(dz).max() < 1.0 and np.ptp(dz) > 0       # per camera, and small
    from crossview.evaluation.stage import evaluate_registration

    assert evaluate_registration(ws)["rmse_m"] < 5.0


def _with_config(small_ws, root, **registration):
    import yaml

    shutil.copytree(small_ws.root, root, ignore=shutil.ignore_patterns("registration"))
    cfg = yaml.safe_load((root / "config.yaml").read_text()) or {}
    cfg.setdefault("registration", {}).update(registration)
    (root / "config.yaml").write_text(yaml.safe_dump(cfg))
    return Workspace(root)


def test_no_facades_with_gps_fall_back_to_gps_and_icp(small_ws, tmp_path):
    """A ground cloud without façade segments (here: the size threshold above every
    wall) still registers through its GPS track, and says so."""
    ws = _with_config(small_ws, tmp_path / "ws", min_segment_points=10 ** 9)
    from crossview.geometry.transforms import Sim3
    from crossview.io.trajectory import read_tum

    rep = _run(ws)
    assert rep.counts["segments_total"] == 0 and "anchors" not in rep.counts
    assert rep.counts["method"] == "gps + icp (no building-boundary match)"
    assert "façade" in rep.extra["boundary_failure"]
    doc = json.loads(ws.registration("transforms.json").read_text())
    assert doc["method"] == rep.counts["method"]
    # the transforms recorded are the ones the cameras moved by
    from crossview.geometry.transforms import rotation_from_quaternion

    _, ground = read_tum(ws.ground("trajectory.tum"))
    _, utm = read_tum(ws.registration("trajectory_utm.tum"))
    rows = np.array(doc["frame_sim3"]["rows"])
    assert len(rows) == len(ground)
    moved = [Sim3(rotation_from_quaternion(r[1:5]), r[5:], r[0]).apply(p.t[None])[0] for r, p in zip(rows, ground)]
    assert np.allclose(moved, [p.t for p in utm], atol=1e-3)
    # the GPS + ICP answer itself is recorded too, and the road match moved it by less than its search
    S = Sim3.from_dict(doc["applied_sim3"])
    dz = np.array(doc["applied_vertical_offsets_m"])
    icp = S.apply(np.array([p.t for p in ground])) + np.c_[0 * dz, 0 * dz, dz]
    assert np.abs(icp - np.array([p.t for p in utm]))[:, :2].max() < 4.0
    from crossview.evaluation.stage import evaluate_registration

    assert evaluate_registration(ws)["rmse_m"] < 5.0


def test_a_dsm_without_buildings_with_gps_falls_back_to_gps_and_icp(small_ws, tmp_path):
    from crossview.io.raster import Raster, read_raster, write_raster

    ws = _with_config(small_ws, tmp_path / "ws")
    r = read_raster(ws.satellite("dsm.tif"), bands=1)
    flat = np.full(np.asarray(r.data).squeeze().shape, 200.0, np.float32)
    write_raster(ws.satellite("dsm.tif"), Raster(flat, r.transform, r.crs, float("nan"), ("height",)))
    rep = _run(ws)
    assert rep.counts["overview_segments"] == 0
    assert rep.counts["method"] == "gps + icp (no building-boundary match)"


def test_no_facades_without_gps_is_an_input_error(small_ws, tmp_path):
    ws = _with_config(small_ws, tmp_path / "ws", min_segment_points=10 ** 9)
    ws.gps_path.unlink()
    with pytest.raises(InputError, match="no building façades") as err:
        _run(ws)
    assert err.value.path.name == "dense.las"
    assert not ws.registration("transforms.json").exists()

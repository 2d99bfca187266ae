"""The generated small city as a workspace: RPC fit, truth <-> image agreement,
video frame count and intrinsics, determinism of the parts, truth isolation."""
import hashlib
import json
import re

import numpy as np
import pytest

from crossview.executor import Executor

SCENE, SEED = "small", 0


def test_layout_and_rpc_fit(synth_ws):
    from crossview.workspace import Workspace

    root, summary = synth_ws
    ws = Workspace(root)
    names = sorted(p.name for p in ws.satellite_images())
    assert len(names) == 8 and names[0] == "view_00_MS.tif" and names[1] == "view_00_PAN.tif"
    assert all(v["rpc_fit_max_px"] < 0.01 for v in summary["views"])
    for f in ("dsm.tif", "mesh.ply", "trajectory.tum", "intrinsics.json", "buildings.geojson",
              "satellite_views.json", "frame.json"):
        assert (root / "truth" / f).exists(), f
    assert (root / "inputs" / "ground" / "video.mp4").exists() and (root / "inputs" / "ground" / "gps.csv").exists()
    gj = json.loads((root / "truth" / "buildings.geojson").read_text())
    assert len(gj["features"]) >= 5


def test_satellite_pixels_agree_with_truth(synth_ws):
    """Truth points (where the true camera's pixel rays meet the truth mesh, checked
    against the truth DSM) projected through the carried RPC land on pixels whose
    values match the truth's shading there; ignoring the RPC bias breaks it."""
    from crossview.io.raster import read_raster
    from crossview.io.rpc_files import read_rpc
    from crossview.synthetic.generate import get_views
    from crossview.synthetic.render import Lighting, shade
    from crossview.synthetic.satellite_views import PAN_WEIGHTS
    from crossview.synthetic.world import get_world

    root, _ = synth_ws
    w = get_world(SCENE, SEED)
    view = get_views(SCENE, SEED)[0]
    K = view.camera.intrinsics
    rng = np.random.default_rng(0)
    px = np.stack([rng.integers(20, K.width - 20, 3000), rng.integers(20, K.height - 20, 3000)], axis=1).astype(float)
    d = view.camera.ray_directions(px)
    C = view.camera.center
    t0 = (C[2] - (w.caster.zmax + 5.0)) / -d[:, 2]
    hits = w.caster.cast(C + d * t0[:, None], d)
    keep = hits.hit
    pts = hits.points[keep]
    # the truth points are on the truth DSM where they face up (roofs, ground)
    dsm = read_raster(root / "truth" / "dsm.tif", bands=1)
    o = w.frame.origin
    col, row = dsm.colrow_of(pts[:, 0] + o[0], pts[:, 1] + o[1])
    up = hits.normals[keep][:, 2] > 0.9
    zd = dsm.data[np.round(row[up]).astype(int).clip(0, dsm.shape[0] - 1),
                  np.round(col[up]).astype(int).clip(0, dsm.shape[1] - 1)] - o[2]
    assert np.median(np.abs(zd - pts[up, 2])) < 0.05
    sub = type(hits)(hits.tri[keep], hits.t[keep], pts, hits.normals[keep])
    import functools

    albedo = functools.partial(w.albedo, min_feature_m=view.gsd_m)
    expected = shade(w.caster, sub, albedo, Lighting(view.sun_grid, 1.0, 0.22), 4) @ PAN_WEIGHTS
    rpc = read_rpc(root / "inputs" / "satellite" / "view_00_PAN.tif")
    pan = read_raster(root / "inputs" / "satellite" / "view_00_PAN.tif", bands=1).data.astype(np.float64)
    lon, lat, h = w.frame.local_to_lonlath(pts)
    c, r = rpc.project(lon, lat, h)
    assert np.max(np.abs(c - view.bias_px[0] - px[keep, 0])) < 0.01
    assert np.max(np.abs(r - view.bias_px[1] - px[keep, 1])) < 0.01

    def corr(c, r):
        ci, ri = np.round(c).astype(int), np.round(r).astype(int)
        ok = (ci >= 0) & (ri >= 0) & (ci < pan.shape[1]) & (ri < pan.shape[0])
        return np.corrcoef(pan[ri[ok], ci[ok]], expected[ok])[0, 1]

    right = corr(c - view.bias_px[0], r - view.bias_px[1])
    wrong = corr(c, r)
    assert right > 0.9 and right > wrong + 0.2, (right, wrong)


def test_video_matches_its_truth(synth_ws):
    from crossview.geometry.pinhole import Intrinsics
    from crossview.io.trajectory import read_tum
    from crossview.io.video import probe_video

    root, summary = synth_ws
    info = probe_video(root / "inputs" / "ground" / "video.mp4")
    K = Intrinsics.from_dict(json.loads((root / "truth" / "intrinsics.json").read_text()))
    t, poses = read_tum(root / "truth" / "trajectory.tum")
    assert info.n_frames == len(t) == summary["video"]["frames"]
    assert (info.width, info.height) == (K.width, K.height)
    assert info.fps == pytest.approx(30.0) and K.k1 < -0.1 and K.p1 != 0
    from crossview.synthetic.materials import ROAD, ROAD_MARKING
    from crossview.synthetic.world import get_world

    c = np.array([p.t for p in poses])
    on_road = np.isin(get_world(SCENE, SEED).city.ground_class(c[:, 0], c[:, 1]), (ROAD, ROAD_MARKING))
    assert on_road.mean() > 0.97                  # the vehicle stays on the carriageway
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert 0.1 < np.median(step) < 0.5           # 3-15 m/s at 30 fps
    assert np.all(np.abs(np.diff(t) - 1 / 30) < 1e-6)


def test_parts_are_deterministic():
    from crossview.synthetic.generate import _frame_block, _sat_block, get_drive

    a = _sat_block((SCENE, SEED, 1, 0, 64))
    b = _sat_block((SCENE, SEED, 1, 0, 64))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    d = get_drive(SCENE, SEED)
    f1 = _frame_block((SCENE, SEED, [5, 6], d.poses[5:7], [1.0, 1.0]))
    f2 = _frame_block((SCENE, SEED, [5, 6], d.poses[5:7], [1.0, 1.0]))
    assert all(np.array_equal(x, y) for x, y in zip(f1, f2))
    other = _sat_block((SCENE, SEED + 1, 1, 0, 64))
    assert other[0].shape != a[0].shape or not np.array_equal(other[0], a[0])


def test_regenerating_same_seed_is_a_no_op(synth_ws):
    from crossview.synthetic.generate import generate

    root, summary = synth_ws
    before = hashlib.sha256((root / "inputs" / "ground" / "video.mp4").read_bytes()).hexdigest()
    with Executor("sync") as ex:
        again = generate(root, SCENE, SEED, ex)
    assert again["views"] == summary["views"]
    assert hashlib.sha256((root / "inputs" / "ground" / "video.mp4").read_bytes()).hexdigest() == before


def test_check_sees_the_synthetic_inputs(synth_ws):
    from conftest import run_cli

    root, _ = synth_ws
    r = run_cli("check", root, "--json", "--scheduler", "sync")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    pans = [s for s in info["satellite"] if s["path"].endswith("_PAN.tif")]
    assert all(0.28 < s["gsd_m"] < 0.55 for s in pans)
    assert all(2 <= s["off_nadir_deg"] <= 31 for s in pans)
    assert info["ground"]["videos"][0]["frames"] > 100 and info["ground"]["gps_fixes"] > 10


# the whole pipeline: 8-10 min on 2 cores, over the suite's 600 s per-test default
@pytest.mark.timeout(2400)
def test_demo_runs_what_exists_and_names_the_rest(synth_ws):
    """`crossview demo` on the already generated city (synth is then a no-op)."""
    from conftest import run_cli
    from crossview.pipeline import STAGES

    root, _ = synth_ws
    r = run_cli("demo", root, timeout=2400)         # the whole pipeline on the small city
    assert r.returncode == 0, r.stderr
    for name, spec in STAGES.items():
        if not spec.built:
            assert f"{name:<10} not built yet" in r.stdout
    assert "report:" in r.stdout and (root / "evaluation" / "report.html").exists()
    assert (root / "evaluation" / "metrics.json").exists()
    # The demo records a failed stage and carries on; that must not pass for a result.
    for name in STAGES:
        assert not re.search(rf"{name}\s+[│|]\s+(failed|blocked)", r.stdout), r.stdout
    # Loose bounds, far from the targets, that a broken chain misses by far (the
    # registration was once 82 m off with every stage "ran").
    m = json.loads((root / "evaluation" / "metrics.json").read_text())
    assert m["satellite"]["completeness"] > 0.4
    # ground ATE on this city: 0.28 % with the GPS prior, 0.29 % without (0.43-0.71 % while
    # the video still differed between generations); it was 22 % before the self-calibration guard
    assert m["ground"]["ate_pct"] < 2.0 and m["ground"]["frames_registered"] >= 0.95 * m["ground"]["frames"]
    # the vehicle camera's height levels the scale drift of the (one) segment
    hs = json.loads((root / "ground" / "report.json").read_text())["extra"]["height_scale"]
    assert hs and hs[0]["ok"] and hs[0]["keyframes_with_plane"] > 0.9 * hs[0]["keyframes"]
    assert m["registration"]["rmse_in_dsm_frame_m"] < 6.0
    assert m["mesh"]["fscore_in_dsm_frame"] > 0.3
    assert m["texture"]["textured_face_ratio"] > 0.9


@pytest.mark.slow
def test_whole_generation_is_byte_identical(tmp_path, synth_ws):
    from crossview.synthetic.generate import generate

    root, _ = synth_ws
    with Executor(None) as ex:
        generate(tmp_path / "again", SCENE, SEED, ex)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        q = tmp_path / "again" / p.relative_to(root)
        assert hashlib.sha256(p.read_bytes()).digest() == hashlib.sha256(q.read_bytes()).digest(), p

"""The GPS track as a weak prior on the ground reconstruction: alignment and drift warp
on hand-made paths with known answers, the prior in the bundle adjustment, the wiring
in the stage."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from test_ground_bundle import K_TRUE, build_map, scene  # noqa: E402

from crossview.geometry.transforms import SE3, Sim3, rotation_from_axis_angle  # noqa: E402
from crossview.ground import bundle, gps_prior  # noqa: E402
from crossview.ground.slam_map import Keyframe, SlamMap  # noqa: E402


def _drive(n=300, step=1.0):
    """An L-shaped, slightly wavy drive of n keyframes at `step` metres, 1.5 m above z=0."""
    heading = np.where(np.arange(n) < n // 2, 0.0, np.pi / 2) + 0.05 * np.sin(np.arange(n) / 15)
    d = np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], 1) * step
    return np.cumsum(d, axis=0) + [0, 0, 1.5]


def _cameras(centres, pitch_deg=3.0):
    """cam_from_world rotations of a vehicle camera looking along the path, pitched down."""
    f = np.gradient(centres, axis=0)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    p = np.radians(pitch_deg)
    z = f * np.cos(p) - np.array([0, 0, 1.0]) * np.sin(p)
    x = np.cross(f, [0, 0, 1.0])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _drifted(truth, scale_end=1.35, yaw_end_deg=4.0):
    """What a monocular tracker makes of it: steps shrinking and turning as it goes, in
    an arbitrary frame and unit. (centres, cam_from_world rotations)."""
    n = len(truth)
    f = np.linspace(0, 1, n - 1)
    steps = np.diff(truth, axis=0) / (1 + (scale_end - 1) * f)[:, None]
    yaw = np.radians(yaw_end_deg) * f
    c, s = np.cos(yaw), np.sin(yaw)
    steps = np.stack([c * steps[:, 0] - s * steps[:, 1], s * steps[:, 0] + c * steps[:, 1], steps[:, 2]], 1)
    local = np.vstack([truth[:1], truth[:1] + np.cumsum(steps, axis=0)])
    S = Sim3(rotation_from_axis_angle(np.array([0.3, -1.2, 0.5])), np.array([3.0, -7.0, 2.0]), 0.2)
    Rcw = _cameras(truth)
    yaw = np.r_[0.0, yaw]
    Rz = np.stack([rotation_from_axis_angle(np.array([0, 0, a])) for a in yaw])
    R = np.einsum("nij,nkj,lk->nil", Rcw, Rz, S.R)          # R_cw Rz^T S.R^T
    return S.apply(local), R


def _track(truth, rng, sigma=5.0, noise=1.0, z_bias_m=0.0):
    """Fixes every 0.1 s with white noise and heights drifting by z_bias_m along the way."""
    t = np.arange(len(truth)) * 0.1
    xyz = truth + rng.normal(0, noise, truth.shape)
    xyz[:, 2] += np.linspace(0, z_bias_m, len(truth))
    return t, gps_prior.GpsTrack(t, xyz, 32633, np.zeros(3), sigma)


def test_align_takes_the_scale_drift_out():
    rng = np.random.default_rng(0)
    truth = _drive()
    est, R = _drifted(truth)
    t, track = _track(truth, rng, z_bias_m=6.0)
    al, per = gps_prior.align(est, R, t, track)
    assert al.ok and len(al.priors) == len(truth) and len(per) == len(truth)
    mapped = np.array([T.apply(c[None])[0] for T, c in zip(per, est)])
    err = np.linalg.norm(mapped[:, :2] - truth[:, :2], axis=1)
    # one similarity leaves the drift (metres); the warp leaves about the fixes' noise
    assert al.rms_rigid_m > 4.0
    assert np.sqrt(np.mean(err ** 2)) < 1.0 and al.rms_warped_m < 1.8
    assert np.all(np.isfinite(mapped)) and abs(np.median(mapped[:, 2] - truth[:, 2]) - 3.0) < 1.0
    # level from the cameras, not tilted to the fixes' noisy heights
    assert np.ptp(mapped[:, 2]) < 0.3
    truth_R = _cameras(truth)
    for k in (0, len(truth) // 2, len(truth) - 1):
        R_mapped = R[k] @ per[k].R.T
        down_err = np.degrees(np.arccos(np.clip((R_mapped.T @ [0, 1, 0]) @ (truth_R[k].T @ [0, 1, 0]), -1, 1)))
        assert down_err < 0.3


def test_align_refuses_a_straight_track_and_too_few_fixes():
    rng = np.random.default_rng(1)
    straight = np.stack([np.arange(200.0), np.zeros(200), np.full(200, 1.5)], 1)
    t, track = _track(straight, rng, noise=0.5)
    al, per = gps_prior.align(*_drifted(straight), t, track)
    assert not al.ok and "line" in al.reason and per == []
    truth = _drive()
    t, track = _track(truth, rng)
    est, R = _drifted(truth)
    al, _ = gps_prior.align(est[:5], R[:5], t[:5] + 1000.0, track)      # outside the track's time span
    assert not al.ok and "0 keyframes" in al.reason


def test_gps_track_interpolation_respects_gaps():
    tr = gps_prior.GpsTrack(np.array([0.0, 1.0, 20.0]), np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float),
                            32633, np.zeros(3), 5.0)
    pos, ok = tr.at(np.array([0.5, 10.0, 25.0]))
    assert ok.tolist() == [True, False, False]
    assert np.allclose(pos[0], [0.5, 0, 0])


def test_apply_to_map_keeps_every_observation_where_it_was():
    """A point moves with the keyframe that made it: in that keyframe's image it stays put."""
    rng = np.random.default_rng(2)
    truth = _drive(80)
    est, Rs = _drifted(truth)
    smap = SlamMap()
    for k, (c, R) in enumerate(zip(est, Rs)):
        smap.add_keyframe(Keyframe(k, SE3(R, -R @ c), np.zeros((0, 2)), np.zeros((0, 32), np.uint8),
                                   np.zeros(0, np.int64), np.zeros((0, 3), np.uint8)))
    # three points per keyframe pair, in front of the newer keyframe
    for k in range(1, len(est)):
        X = smap.keyframes[k].pose.inverse().apply(rng.uniform([-1, -1, 1], [1, 1, 3], (3, 3)) * 0.2)
        smap.keyframes[k - 1].kp = np.zeros((3, 2))
        smap.keyframes[k - 1].pids = np.full(3, -1)
        smap.keyframes[k].kp = np.zeros((3, 2))
        smap.keyframes[k].pids = np.full(3, -1)
        smap.add_points(X, np.zeros((3, 32), np.uint8), np.zeros((3, 3), np.uint8), k - 1, np.arange(3), k,
                        np.arange(3))
    before = [smap.keyframes[int(smap.first_kf[i])].pose.apply(smap.xyz[i][None])[0] for i in range(smap.n)]
    t, track = _track(truth, rng, noise=0.3)
    al, per = gps_prior.align(est, Rs, t, track)
    assert al.ok
    tracks, bridged = gps_prior.apply_to_map(smap, per, [], [(99, 9.9, SE3(np.eye(3), np.ones(3)))], len(est) - 1)
    for i in range(smap.n):
        k = int(smap.first_kf[i])
        after = smap.keyframes[k].pose.apply(smap.xyz[i][None])[0]
        # same ray, depth scaled with the map
        assert np.allclose(after / np.linalg.norm(after), before[i] / np.linalg.norm(before[i]), atol=1e-9)
        assert np.isclose(np.linalg.norm(after) / np.linalg.norm(before[i]), per[k].s)
    assert np.allclose(bridged[0][2].t, per[-1].s)
    centres = np.array([kf.pose.center for kf in smap.keyframes])
    assert np.sqrt(np.mean(np.sum((centres[:, :2] - truth[:, :2]) ** 2, 1))) < 1.0


def test_bundle_priors_give_the_map_their_frame_and_scale():
    rng = np.random.default_rng(3)
    pts, poses = scene(rng)
    smap = build_map(K_TRUE, pts, poses, rng, noise=0.3)
    # the map in a wrong gauge: half the scale, rotated, shifted
    S = Sim3(rotation_from_axis_angle(np.array([0.0, 0.0, 0.4])), np.array([5.0, -2.0, 1.0]), 0.5)
    from crossview.geometry.transforms import pose_under

    smap.xyz[:smap.n] = S.apply(smap.xyz[:smap.n])
    for kf in smap.keyframes:
        kf.pose = pose_under(kf.pose, S)
    truth_c = np.array([p.center for p in poses])
    priors = {k: truth_c[k] + rng.normal(0, 0.05, 3) for k in range(len(poses))}
    bundle.adjust(smap, K_TRUE, list(range(len(poses))), refine_focal=False, refine_pp=False, refine_dist=False,
                  max_iterations=50, priors=priors, prior_sigma_m=0.1)
    got = np.array([kf.pose.center for kf in smap.keyframes])
    assert np.sqrt(np.mean(np.sum((got - truth_c) ** 2, 1))) < 0.1
    # without priors the gauge stays where it was (two cameras fixed)
    smap2 = build_map(K_TRUE, pts, poses, rng, noise=0.3)
    smap2.xyz[:smap2.n] = S.apply(smap2.xyz[:smap2.n])
    for kf in smap2.keyframes:
        kf.pose = pose_under(kf.pose, S)
    bundle.adjust(smap2, K_TRUE, list(range(len(poses))), refine_focal=False, refine_pp=False, refine_dist=False)
    got2 = np.array([kf.pose.center for kf in smap2.keyframes])
    assert np.sqrt(np.mean(np.sum((got2 - truth_c) ** 2, 1))) > 1.0


def test_stage_reports_a_track_it_could_not_use(tmp_path):
    """The test corridor drives straight: the fixes cannot orient it, the stage says so
    and keeps its own frame; with gps_prior off the file is not read at all."""
    from test_ground_tracking import _cfg, _ws

    from ground_scene import frames
    from crossview import pipeline
    from crossview.executor import Executor

    imgs, poses = frames(24)
    ws = _ws(tmp_path, imgs)
    C = np.array([p.center for p in poses])
    lines = ["time,lat,lon,alt\n"] + [f"{i / 30:.4f},{48.0 + c[2] * 9e-6:.9f},{11.0 + c[0] * 1.3e-5:.9f},{c[1]:.3f}\n"
                                      for i, c in enumerate(C)]
    (ws.gps_path).write_text("".join(lines))
    with Executor("sync") as ex:
        rep = pipeline.run_stage(pipeline.STAGES["ground"], ws, _cfg(), ex)
    g = json.loads(ws.ground("report.json").read_text())["extra"]["gps"]
    assert g["segments_on_track"] == 0 and g["not_on_track"] and g["epsg"] == 32632
    assert rep.counts["registered"] == 24

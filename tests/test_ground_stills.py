"""Stills mode of the ground stage: incremental SfM of a few wide-baseline photographs."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from ground_scene import K_SCENE, frames  # noqa: E402

from crossview import pipeline  # noqa: E402
from crossview.config import Config  # noqa: E402
from crossview.evaluation.metrics import ate  # noqa: E402
from crossview.executor import Executor  # noqa: E402
from crossview.geometry.pinhole import Intrinsics  # noqa: E402
from crossview.geometry.transforms import SE3, rotation_from_axis_angle  # noqa: E402
from crossview.ground import stills  # noqa: E402
from crossview.io.colmap import read_colmap_model  # noqa: E402
from crossview.io.trajectory import read_tum  # noqa: E402
from crossview.workspace import Workspace  # noqa: E402

K_TRUE = Intrinsics(1000, 700, 820.0, 820.0, 499.5, 349.5)


def _arc_cameras(n: int) -> list[SE3]:
    """Cameras on an arc 12 m from the origin, 6 deg apart, looking near it (optical
    axes through one point are the critical case of focal-from-F)."""
    out = []
    rng = np.random.default_rng(1)
    for i in range(n):
        yaw = np.radians(6.0 * (i - n / 2))
        C = rotation_from_axis_angle(np.array([0.0, yaw, 0.0])) @ np.array([0.0, 0.0, -12.0])
        C[1] += rng.uniform(-1.0, 1.0)
        jitter = np.radians(rng.uniform(-6, 6, 3)) * np.array([1.0, 1.0, 0.5])
        R_wc = rotation_from_axis_angle(np.array([0.0, yaw, 0.0])) @ rotation_from_axis_angle(jitter)
        out.append(SE3(R_wc.T, -R_wc.T @ C))
    return out


def _scene(n_views: int = 6, seed: int = 0, K: Intrinsics = K_TRUE):
    """Points on three planes around the origin, seen by every camera; every point has
    its own descriptor (with a little noise per view), plus clutter keypoints."""
    rng = np.random.default_rng(seed)
    m = 1500
    X = rng.uniform(-4, 4, (m, 3))
    X[: m // 3, 2] = 3.0                      # back wall
    X[m // 3: 2 * m // 3, 1] = 2.0            # floor
    X[2 * m // 3:, 0] = -3.5                  # side wall
    desc = rng.normal(0, 1, (m, 128)).astype(np.float32)
    cams = _arc_cameras(n_views)
    images = []
    for v, P in enumerate(cams):
        px = K.project_cam(P.apply(X)) + rng.normal(0, 0.3, (m, 2))
        inside = (px[:, 0] > 0) & (px[:, 0] < K_TRUE.width) & (px[:, 1] > 0) & (px[:, 1] < K_TRUE.height)
        clutter = 300
        kp = np.vstack([px[inside], rng.uniform([0, 0], [K_TRUE.width, K_TRUE.height], (clutter, 2))])
        d = np.vstack([desc[inside] + rng.normal(0, 0.05, (inside.sum(), 128)),
                       rng.normal(0, 1, (clutter, 128))]).astype(np.float32)
        perm = rng.permutation(len(kp))
        images.append(stills.Image(v, v / 30.0, kp[perm], d[perm], np.zeros((len(kp), 3), np.uint8)))
    return images, cams


def test_focal_from_fundamental_matrices_of_a_known_camera():
    images, cams = _scene(4)
    Fs = []
    for a in range(3):
        ia, ib, F = stills.verified_matches(images[a], images[a + 1], 1.0)
        assert F is not None and len(ia) > 500
        Fs.append(F)
    f = stills.focal_from_fundamentals(Fs, [1.0] * len(Fs), K_TRUE.width, K_TRUE.height)
    assert f == pytest.approx(K_TRUE.fx, rel=0.03)


def test_reconstruct_from_a_bad_focal_guess():
    images, cams = _scene(6)
    guess = Intrinsics(K_TRUE.width, K_TRUE.height, 500.0, 500.0, K_TRUE.cx, K_TRUE.cy)   # 40 % low
    res = stills.reconstruct(images, guess, estimate_focal=True, ransac_px=2.0)
    assert res.stats["registered"] == 6
    assert res.K.fx == pytest.approx(K_TRUE.fx, rel=0.01)
    est = np.array([res.segment.smap.keyframes[t.ref_kf].pose.center for t in res.segment.tracks])
    ref = np.array([cams[t.frame].center for t in res.segment.tracks])
    # cameras 1.25 m apart: the 0.3 px noise leaves millimetres
    assert ate(est, ref)["rmse_m"] < 0.02
    assert all(s == "keyframe" for s in res.status.values())
    again = stills.reconstruct(images, guess, estimate_focal=True, ransac_px=2.0)     # one run, one answer
    assert again.K.fx == res.K.fx
    assert np.array_equal(again.segment.smap.keyframes[-1].pose.t, res.segment.smap.keyframes[-1].pose.t)


def test_principal_point_off_the_centre_is_recovered():
    K_off = Intrinsics(K_TRUE.width, K_TRUE.height, K_TRUE.fx, K_TRUE.fy, K_TRUE.cx + 14.0, K_TRUE.cy - 9.0)
    images, cams = _scene(8, seed=3, K=K_off)
    res = stills.reconstruct(images, K_TRUE, estimate_focal=False, ransac_px=2.0)
    assert res.stats["registered"] == 8
    assert abs(res.K.cx - K_off.cx) < 3.0 and abs(res.K.cy - K_off.cy) < 3.0


def test_unmatched_photograph_is_reported_not_registered():
    images, _ = _scene(4)
    rng = np.random.default_rng(5)
    odd = stills.Image(9, 0.3, rng.uniform(0, 700, (400, 2)), rng.normal(0, 1, (400, 128)).astype(np.float32),
                       np.zeros((400, 3), np.uint8))
    res = stills.reconstruct(images + [odd], K_TRUE, estimate_focal=False, ransac_px=2.0)
    assert res.stats["registered"] == 4
    assert res.status[9] == "not registered: no verified matches"


def test_stage_takes_a_small_frames_folder_as_stills(tmp_path):
    imgs, poses = frames(25)
    ws = Workspace(tmp_path / "ws")
    folder = ws.ground_inputs / "frames"
    folder.mkdir(parents=True)
    keep = list(range(0, 25, 3))                      # 0.75 m apart: photographs, not video
    for n, i in enumerate(keep):
        cv2.imwrite(str(folder / f"{n:04d}.png"), imgs[i])
    cfg = Config()
    # forward motion down a corridor hardly constrains the focal (the BA takes it 15 % off
    # together with k1): the self-calibration is checked on the arc scene above and on Strecha
    cfg = cfg.model_copy(update={"ground": cfg.ground.model_copy(update={"focal_guess_px": 0.95 * K_SCENE.fx})})
    with Executor("sync") as ex:
        rep = pipeline.run_stage(pipeline.STAGES["ground"], ws, cfg, ex)
    assert rep.counts["registered"] == len(keep) and rep.counts["verified_pairs"] > 0
    t, P = read_tum(ws.ground("trajectory.tum"))
    est = np.array([p.t for p in P])
    ref = np.array([poses[keep[int(round(ti * 30))]].center for ti in t])
    assert ate(est, ref)["rmse_m"] < 0.05 * 6.0          # 5 % of the 6 m path
    model = read_colmap_model(ws.ground("sparse"))
    assert len(model.images) == len(keep) and len(model.points) > 100

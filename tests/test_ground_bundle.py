"""Self-calibrating bundle adjustment on a hand-made scene with known answers."""
from __future__ import annotations

import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3, rotation_from_axis_angle
from crossview.ground import bundle
from crossview.ground.slam_map import Keyframe, SlamMap

K_TRUE = Intrinsics(480, 300, 250.0, 250.0, 241.0, 148.0, -0.25, 0.07, 0.0, 0.0)


def scene(rng, n_cams=10, n_pts=600):
    pts = np.column_stack([rng.uniform(-15, 15, n_pts), rng.uniform(-4, 3, n_pts), rng.uniform(6, 40, n_pts)])
    poses = []
    for i in range(n_cams):
        # a drive that turns: forward motion alone cannot fix the focal
        R = rotation_from_axis_angle(np.array([0.01 * np.sin(i), np.radians(3.0 * i), 0.0]))
        C = np.array([0.4 * i, 0.02 * np.cos(i), 1.0 * i])
        poses.append(SE3(R, -R @ C))
    return pts, poses


def build_map(K, pts, poses, rng, noise=0.3):
    smap = SlamMap()
    obs = []
    for i, p in enumerate(poses):
        Xc = p.apply(pts)
        px = K.project_cam(Xc) + rng.normal(0, noise, (len(pts), 2))
        ok = (Xc[:, 2] > 0.5) & K.in_image(px)
        rows = np.full(len(pts), -1)
        rows[ok] = np.arange(ok.sum())
        smap.add_keyframe(Keyframe(i, p, px[ok], np.zeros((ok.sum(), 32), np.uint8),
                                   np.full(ok.sum(), -1, np.int64), np.zeros((ok.sum(), 3), np.uint8)))
        obs.append(rows)
    obs = np.array(obs)
    seen = np.flatnonzero((obs >= 0).sum(0) >= 3)
    for j in seen.tolist():
        ks = np.flatnonzero(obs[:, j] >= 0)
        pid = smap.add_points(pts[j][None], np.zeros((1, 32), np.uint8), np.zeros((1, 3), np.uint8),
                              int(ks[0]), obs[ks[0], j:j + 1], int(ks[1]), obs[ks[1], j:j + 1])
        for k in ks[2:].tolist():
            smap.add_observations(k, pid, obs[k, j:j + 1])
    return smap


def test_self_calibration_recovers_focal_and_distortion():
    rng = np.random.default_rng(0)
    pts, poses = scene(rng)
    smap = build_map(K_TRUE, pts, poses, rng)
    # start 6 % off in focal, without distortion, points and poses perturbed
    K0 = Intrinsics(480, 300, 265.0, 265.0, 239.5, 149.5)
    smap.xyz[:smap.n] += rng.normal(0, 0.05, (smap.n, 3))
    for kf in smap.keyframes[2:]:
        kf.pose = SE3(kf.pose.R, kf.pose.t + rng.normal(0, 0.02, 3))
    for _ in range(3):
        res = bundle.adjust(smap, K0, list(range(len(smap.keyframes))), max_iterations=50, outlier_px=3.0)
        K0 = res.K
    assert abs(K0.fx - K_TRUE.fx) / K_TRUE.fx < 0.005
    assert abs(K0.k1 - K_TRUE.k1) < 0.01
    assert abs(K0.cx - K_TRUE.cx) < 1.0


def test_local_window_keeps_fixed_keyframes():
    rng = np.random.default_rng(1)
    pts, poses = scene(rng, n_cams=8)
    smap = build_map(K_TRUE, pts, poses, rng, noise=0.2)
    before = [kf.pose for kf in smap.keyframes]
    smap.keyframes[7].pose = SE3(poses[7].R, poses[7].t + np.array([0.05, -0.03, 0.04]))
    bundle.adjust(smap, K_TRUE, [6, 7], refine_focal=False, refine_pp=False, refine_dist=False)
    for k in range(6):      # outside the window: untouched
        assert np.allclose(smap.keyframes[k].pose.t, before[k].t)
    assert np.linalg.norm(smap.keyframes[7].pose.t - poses[7].t) < 0.02


def test_outlier_observations_are_removed():
    rng = np.random.default_rng(2)
    pts, poses = scene(rng, n_cams=6)
    smap = build_map(K_TRUE, pts, poses, rng, noise=0.1)
    kf = smap.keyframes[3]
    bad = np.flatnonzero(kf.pids >= 0)[:20]
    kf.kp[bad] += 25.0
    res = bundle.adjust(smap, K_TRUE, list(range(6)), refine_focal=False, refine_pp=False, refine_dist=False)
    assert res.removed >= 20
    assert (kf.pids[bad] < 0).all()


def test_remove_outliers_drops_exactly_the_bad_observations_of_each_keyframe():
    rng = np.random.default_rng(3)
    pts, poses = scene(rng, n_cams=6, n_pts=300)
    smap = build_map(K_TRUE, pts, poses, rng, noise=0.0)
    bad = {}
    for k, shift in ((1, 30.0), (3, -12.0), (5, 8.0)):
        kf = smap.keyframes[k]
        rows = np.flatnonzero(kf.pids >= 0)[k::7][:15]
        kf.kp[rows] += shift
        bad[k] = set(kf.pids[rows].tolist())
    before = {p: dict(o) for p, o in enumerate(smap.obs) if smap.alive[p]}
    removed = bundle.remove_outliers(smap, K_TRUE, list(before), max_px=4.0)
    assert removed == sum(len(s) for s in bad.values())
    for p, o in before.items():
        expect = {k: r for k, r in o.items() if p not in bad.get(k, ())}
        if len(expect) < 2:
            assert not smap.alive[p]
        else:
            assert smap.obs[p] == expect


def test_a_problem_solved_in_another_process_lands_bit_identical():
    """The tracker solves local BAs in a worker process: the problem must travel as
    plain arrays and its solution land exactly as an inline solve's, or runs would not
    be reproducible (the tracking amplifies the last bits)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    rng = np.random.default_rng(4)
    pts, poses = scene(rng, n_cams=8)
    smap = build_map(K_TRUE, pts, poses, rng, noise=0.2)
    smap.keyframes[7].pose = SE3(poses[7].R, poses[7].t + np.array([0.05, -0.03, 0.04]))
    inline, remote = (build_map(K_TRUE, pts, poses, np.random.default_rng(4), noise=0.2) for _ in range(2))
    for m in (inline, remote):
        m.keyframes[7].pose = smap.keyframes[7].pose
    kw = dict(refine_focal=False, refine_pp=False, refine_dist=False, outlier_px=2.0)
    p_in, p_re = (bundle.prepare(m, K_TRUE, [5, 6, 7], **kw) for m in (inline, remote))
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        sol_re = pool.submit(bundle.solve, p_re).result()
    r_in = bundle.apply(inline, p_in, bundle.solve(p_in))
    r_re = bundle.apply(remote, p_re, sol_re)
    assert r_in == r_re and r_in.observations > 0
    assert np.array_equal(inline.xyz[:inline.n], remote.xyz[:remote.n])
    for a, b in zip(inline.keyframes, remote.keyframes):
        assert np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t)
    assert np.linalg.norm(remote.keyframes[7].pose.t - poses[7].t) < 0.02
    # the map outside the window is untouched, and nothing is read back from it
    assert np.array_equal(remote.keyframes[0].pose.t, poses[0].t)


def test_final_calibration_keeps_square_pixels_and_the_tangential_terms(monkeypatch):
    """The closing BA's OPENCV pass may split fx and fy along a direction the data
    hardly see; then the pixels are made square at their mean and p1 p2 are kept,
    instead of falling back to the RADIAL pass (no tangential terms)."""
    from crossview.config import GroundConfig
    from crossview.ground.tracker import Segment, Tracker

    K_tan = Intrinsics(480, 300, 250.0, 250.2, 241.0, 148.0, -0.25, 0.07, 0.0008, -0.0005)
    rng = np.random.default_rng(1)
    pts, poses = scene(rng, n_cams=12, n_pts=800)
    smap = build_map(K_tan, pts, poses, rng, noise=0.5)
    tracker = Tracker(Intrinsics(480, 300, 255.0, 255.0, 239.5, 149.5), GroundConfig())
    tracker.seg = Segment(smap)
    tracker.seg.full_bas = 3
    opencv, solve = [], bundle.solve

    def spy(problem):
        sol = solve(problem)
        if problem.model == "OPENCV":
            opencv.append(sol)
        return sol

    monkeypatch.setattr(bundle, "solve", spy)
    tracker._full(max_iterations=50, final=True)
    free = opencv[0].K
    assert abs(free.fx - free.fy) > 0.005 * free.fx      # the case this is about
    K = tracker.K
    assert K.fx == K.fy == 0.5 * (free.fx + free.fy)
    assert abs(K.fx - 250.1) / 250.1 < 0.01
    assert K.p1 > 0.0003 and K.p2 < -0.0002

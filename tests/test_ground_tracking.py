"""Tracking and the ground stage end to end on a tiny rendered corridor."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from ground_scene import K_SCENE, frames  # noqa: E402

from crossview import pipeline  # noqa: E402
from crossview.config import Config  # noqa: E402
from crossview.errors import InputError  # noqa: E402
from crossview.evaluation.metrics import ate  # noqa: E402
from crossview.executor import Executor  # noqa: E402
from crossview.ground import features, frames as frame_checks, klt, twoview  # noqa: E402
from crossview.ground.finalize import segment_poses  # noqa: E402
from crossview.ground.tracker import Tracker  # noqa: E402
from crossview.geometry.pinhole import Intrinsics  # noqa: E402
from crossview.io.colmap import read_colmap_model  # noqa: E402
from crossview.io.pointcloud import read_las  # noqa: E402
from crossview.io.trajectory import read_tum  # noqa: E402
from crossview.io.video import write_video  # noqa: E402
from crossview.workspace import Workspace  # noqa: E402

N = 30


@pytest.fixture(scope="module")
def corridor():
    return frames(N)


def _cfg(**ground):
    cfg = Config()
    g = cfg.ground.model_copy(update={"n_features": 1200, "focal_guess_px": K_SCENE.fx, **ground})
    return cfg.model_copy(update={"ground": g})


def test_window_match_finds_shifted_keypoints():
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 300, (400, 2))
    desc = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    proj = kp[:100] + rng.normal(0, 2, (100, 2))
    q, k = features.window_match(proj, desc[:100], kp, desc, radius=8.0)
    assert len(q) >= 95 and np.all(q == k)


def test_rotation_ransac_recovers_the_rotation_past_outliers():
    rng = np.random.default_rng(3)
    ra = rng.normal(size=(300, 3)) + [0, 0, 3]
    R_true, _ = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))
    rb = ra @ R_true.T + rng.normal(0, 0.002, (300, 3))
    rb[:120] = rng.normal(size=(120, 3)) + [0, 0, 3]         # 40 % outliers
    R = twoview.rotation_ransac(ra, rb, 0.01, iters=60)
    assert R is not None and np.degrees(np.arccos((np.trace(R @ R_true.T) - 1) / 2)) < 0.1
    # rays with no common rotation: no hypothesis gathers 30 % of them
    noise = rng.normal(size=(300, 3)) + [0, 0, 3]
    assert twoview.rotation_ransac(ra, noise, 0.01, iters=60) is None


def test_frame_checks():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (60, 80), dtype=np.uint8)
    assert frame_checks.frame_problem(np.zeros_like(img), None).startswith("black")
    assert frame_checks.frame_problem(img, img).startswith("frozen")
    assert frame_checks.frame_problem(img, 255 - img) is None


def test_tracker_registers_every_frame(corridor):
    imgs, poses = corridor
    tr = Tracker(K_SCENE, _cfg().ground)
    for i, im in enumerate(imgs):
        tr.feed(i, i / 30, cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), im)
    segs = tr.finish()
    assert len(segs) == 1
    fp = segment_poses(segs[0], tr.K)
    assert [p.frame for p in fp] == list(range(N))
    c = np.array([p.pose.center for p in fp])
    ref = np.array([poses[p.frame].center for p in fp])
    path = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert ate(c, ref)["rmse_m"] < 0.03 * path
    # frames that cannot be keyframes are posed by the flow alone; on the others the
    # descriptor matches are refined by it
    assert tr.stats["flow_tracked"] >= N // 2
    assert tr.stats["flow_refined"] > 20 * (N - tr.stats["flow_tracked"])


def test_a_frame_the_flow_does_not_hold_takes_the_descriptor_path(corridor, monkeypatch):
    imgs, poses = corridor
    tr = Tracker(K_SCENE, _cfg().ground)
    status, refine = [], klt.refine
    for i, im in enumerate(imgs):
        if i == 13:     # the flow loses every point of this frame
            monkeypatch.setattr(klt, "refine", lambda p0, p1, prev, px, **kw: (np.asarray(px, float),
                                                                               np.zeros(len(px), bool)))
        status.append(tr.feed(i, i / 30, cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), im))
        monkeypatch.setattr(klt, "refine", refine)
    assert status[12:15] == ["tracked (flow)", "tracked", "tracked (flow)"]
    fp = segment_poses(tr.finish()[0], tr.K)
    assert [p.frame for p in fp] == list(range(N))


@pytest.mark.parametrize("join", [None, 2])
def test_background_local_ba_is_reproducible(corridor, join):
    """The local BAs solve in a worker process and land at a fixed frame (the next
    keyframe, or `join` frames after theirs), never when they happen to finish: two
    runs give the same poses to the last bit, and they are as good as inline."""
    imgs, poses = corridor
    runs = []
    for _ in range(2):
        g = _cfg().ground
        b = g.bundle.model_copy(update={"local_in_background": True, "local_join_frames": join})
        tr = Tracker(K_SCENE, g.model_copy(update={"bundle": b}))
        for i, im in enumerate(imgs):
            tr.feed(i, i / 30, cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), im)
        segs = tr.finish()
        fp = segment_poses(segs[0], tr.K)
        runs.append(np.array([p.pose.t for p in fp]))
        assert tr.stats["local_ba"] > 0 and "local_ba_wait_s" in tr.stats
        assert len(segs) == 1 and len(fp) == N
        c = np.array([p.pose.center for p in fp])
        ref = np.array([poses[p.frame].center for p in fp])
        assert ate(c, ref)["rmse_m"] < 0.03 * np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
    assert np.array_equal(runs[0], runs[1])


def _ws(tmp_path, imgs) -> Workspace:
    ws = Workspace(tmp_path / "ws")
    ws.ground_inputs.mkdir(parents=True)
    write_video(ws.ground_inputs / "video.mp4", imgs, fps=30, crf=12)
    return ws


def test_stage_outputs_and_bad_frames(tmp_path, corridor):
    imgs, _ = corridor
    imgs = list(imgs)
    imgs[12] = np.zeros_like(imgs[12])          # a black frame
    imgs[20] = imgs[19].copy()                  # a frozen one
    ws = _ws(tmp_path, imgs)
    with Executor("sync") as ex:
        rep = pipeline.run_stage(pipeline.STAGES["ground"], ws, _cfg(), ex)
    c = rep.counts
    assert c["frames"] == N and c["registered"] == N - 2 and c["segments"] == 1
    t, P = read_tum(ws.ground("trajectory.tum"))
    assert len(t) == N - 2
    assert np.allclose(t[:3], np.arange(3) / 30, atol=1e-3)
    status = ws.ground("frames.csv").read_text()
    assert "black" in status and "frozen" in status
    model = read_colmap_model(ws.ground("sparse"))
    ids = {im.image_id for im in model.images}
    assert 1 in ids and 13 not in ids and 21 not in ids
    assert model.images[0].name == "frame_000000.png"
    assert model.points is not None and len(model.points) > 100
    dense = read_las(ws.ground("dense.las"))
    assert c["dense_keyframes"] >= 2 and len(dense) > 100 and dense.visibility is not None
    assert set(np.unique(dense.visibility.ids)) <= ids
    intr = json.loads(ws.ground("intrinsics.json").read_text())
    assert intr["width"] == K_SCENE.width


def test_no_usable_frame_is_input_error(tmp_path):
    ws = _ws(tmp_path, [np.zeros((96, 160, 3), np.uint8)] * 5)
    with Executor("sync") as ex, pytest.raises(InputError):
        pipeline.run_stage(pipeline.STAGES["ground"], ws, _cfg(), ex)


def test_undecodable_video_is_input_error(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.ground_inputs.mkdir(parents=True)
    (ws.ground_inputs / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    with Executor("sync") as ex, pytest.raises(InputError):
        pipeline.run_stage(pipeline.STAGES["ground"], ws, _cfg(), ex)


def test_plane_sweep_depth_on_known_poses(corridor):
    """Depth maps with the true poses land on the corridor's planes."""
    from crossview.ground import dense

    imgs, poses = corridor
    Kn, m1, m2 = dense.undistorter(K_SCENE, 960, 2)
    g = [cv2.cvtColor(cv2.remap(im, m1, m2, cv2.INTER_LINEAR), cv2.COLOR_BGR2GRAY) for im in imgs[:9]]
    r = dense.depth_map({"K": Kn, "image": g[4], "pose": poses[4], "depth_range": (1.0, 80.0), "planes": 64,
                         "nb_images": [g[2], g[6]], "nb_poses": [poses[2], poses[6]]})
    assert np.isfinite(r["depth"]).mean() > 0.3
    X, _, _ = dense._backproject(Kn, r["depth"], poses[4], stride=2)
    # distance to the nearest of the walls x = +-4, floor y = 1.6, ceiling y = -4, far wall z = 80
    d = np.min(np.abs(np.stack([X[:, 0] + 4, X[:, 0] - 4, X[:, 1] - 1.6, X[:, 1] + 4, X[:, 2] - 80], 1)), axis=1)
    assert np.median(d) < 0.08
    assert np.mean(d < 0.3) > 0.8


def test_one_glitched_pose_does_not_make_the_next_frame_implausible():
    """A local BA that moved one keyframe forward leaves a tiny last step; the next,
    ordinary frame must still pass (on the small city this lost the track and split
    the trajectory into two segments whose link scale was 20-500 % off)."""
    from crossview.geometry.transforms import SE3
    from crossview.ground.tracker import Tracker

    tr = Tracker(K_SCENE, Config().ground)
    at = lambda x: SE3(np.eye(3), -np.array([0.0, 0.0, x]))  # noqa: E731  (camera centre at z = x)
    tr.steps = [0.33] * 8
    # the numbers of the small city's frames 205-207: 205 moved 1.22 ahead, then 0.075, then 0.47
    tr.last = [(205, at(68.54)), (206, at(68.615))]
    assert tr._plausible(at(69.085), 207)
    assert not tr._plausible(at(74.0), 207)                  # a real jump still is not
    tr.steps = []
    assert not tr._plausible(at(69.085), 207)                # what the last step alone said


def test_tracking_continues_through_a_ba_that_moves_the_map(corridor):
    """A full BA moves the whole map (its gauge drifts: the newest end by metres on the
    medium city). The velocity model must not see that as motion: there, two frames
    after such a BA kept 80 of 600 matches and the scale halved from then on."""
    from crossview.geometry.transforms import SE3, rotation_from_axis_angle

    imgs, poses = corridor
    tr = Tracker(K_SCENE, _cfg(keyframe_min_gap=3).ground)     # keyframe 4 early in the 30 frames
    plain_bundle = tr._bundle
    T = SE3(rotation_from_axis_angle(np.array([0.0, np.radians(0.3), 0.0])), np.array([1.0, 0.0, -2.0]))

    def moving_bundle(k):
        plain_bundle(k)
        if k == 4:                  # world_new = T(world_old): the same map, another frame
            tr._join_bundle()       # as a full BA does: it never runs beside a local one
            smap = tr.seg.smap
            for kf in smap.keyframes:
                kf.pose = kf.pose.compose(T.inverse())
            smap.xyz[:smap.n] = T.apply(smap.xyz[:smap.n])

    tr._bundle = moving_bundle
    for i, im in enumerate(imgs):
        tr.feed(i, i / 30, cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), im)
    assert len(tr.seg.smap.keyframes) > 5
    assert tr.stats["fallbacks"] == 0 and tr.stats["lost"] == 0
    matched = [len(t.pids) for t in tr.seg.tracks if not t.is_keyframe][2:]     # after the init's frames
    # no dip from one frame to the next (the flow extension makes the counts grow along the run)
    assert min(b / a for a, b in zip(matched[:-1], matched[1:])) > 0.7
    segs = tr.finish()
    fp = segment_poses(segs[0], tr.K)
    c = np.array([p.pose.center for p in fp])
    ref = np.array([poses[p.frame].center for p in fp])
    assert len(segs) == 1 and len(fp) == N
    assert ate(c, ref)["rmse_m"] < 0.03 * np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()


def test_plausible_lens():
    from dataclasses import replace

    from crossview.ground.tracker import plausible_lens

    assert plausible_lens(K_SCENE)
    small_city = Intrinsics(480, 300, 246.3, 246.5, 242.7, 147.4, -0.26, 0.075)
    assert plausible_lens(small_city)
    assert not plausible_lens(replace(small_city, k1=0.95, k2=0.0))     # where its first BAs went
    assert not plausible_lens(replace(small_city, k1=-0.9, k2=0.0))     # the image folds over


def test_the_parallax_gate_does_not_pull_new_points_near():
    """Keyframes 1.5 m apart driving forward, points 5-60 m ahead, 0.7 px noise. A point
    is kept when its *measured* ray angle passes the gate, so a high gate keeps the
    points whose noise widened the angle: too near, by 3.5 % on average at 0.5 deg. The
    next keyframe's PnP on those points then underestimates the motion; on the medium
    city the scale shrank 27 % over 1000 frames at 0.5 deg, 14 % at the default."""
    from crossview.geometry.transforms import SE3
    from crossview.ground import twoview

    K = Intrinsics(480, 300, 246.0, 246.0, 240.0, 150.0, 0.0, 0.0, 0.0, 0.0)
    rng = np.random.default_rng(0)
    n = 20000
    Z = rng.uniform(5, 60, n)
    X = np.c_[rng.uniform(-0.9, 0.9, n) * Z, rng.uniform(-0.27, 0.27, n) * Z, Z]
    pa, pb = SE3(np.eye(3), np.zeros(3)), SE3(np.eye(3), np.array([0.0, 0.0, -1.5]))
    px_a = K.project_cam(pa.apply(X)) + rng.normal(0, 0.7, (n, 2))
    px_b = K.project_cam(pb.apply(X)) + rng.normal(0, 0.7, (n, 2))
    seen = K.in_image(px_a) & K.in_image(px_b)
    gate = Config().ground.triangulation_min_parallax_deg
    Xe, ok = twoview.triangulate(K, pa, pb, px_a[seen], px_b[seen], max_px=3.0, min_parallax_deg=gate)
    log_ratio = np.log(Xe[ok, 2] / X[seen][ok, 2])
    assert ok.mean() > 0.95
    assert abs(np.median(log_ratio)) < 0.005
    assert abs(np.mean(np.clip(log_ratio, -1, 1))) < 0.015


def test_flow_refinement_recovers_a_subpixel_shift():
    """Keypoints known to within a pixel, the image shifted by a known sub-pixel
    amount: Lucas-Kanade puts them within a tenth of a pixel; a point whose
    keypoint is far from where the flow goes is refused (another feature)."""
    from crossview.ground import klt

    img = frames(1)[0][0]
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    shift = np.array([1.3, -0.7])
    moved = cv2.warpAffine(gray, np.float64([[1, 0, shift[0]], [0, 1, shift[1]]]), gray.shape[::-1],
                           flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    corners = cv2.goodFeaturesToTrack(gray, 80, 0.01, 8, blockSize=5).reshape(-1, 2).astype(np.float64)
    inner = (corners[:, 0] > 20) & (corners[:, 0] < gray.shape[1] - 20) & (corners[:, 1] > 20) & \
        (corners[:, 1] < gray.shape[0] - 20)
    corners = corners[inner]
    rng = np.random.default_rng(0)
    start = corners + shift + rng.uniform(-0.8, 0.8, corners.shape)
    start[0] += 6.0                      # a keypoint of some other feature
    px, ok = klt.refine(gray, moved, corners, start)
    assert not ok[0]
    assert ok[1:].mean() > 0.9
    err = np.linalg.norm(px[1:][ok[1:]] - (corners[1:][ok[1:]] + shift), axis=1)
    assert np.median(err) < 0.1 and err.max() < 0.3


def test_flow_extension_makes_tracks_longer(corridor):
    """Points the detector loses are followed by optical flow: on the corridor the map
    points are seen by a third more keyframes with it (4.0 against 3.0 on average)."""
    imgs, _ = corridor

    def mean_track(extend: bool) -> float:
        tr = Tracker(K_SCENE, _cfg(flow_extend=extend).ground)
        for i, im in enumerate(imgs):
            tr.feed(i, i / 30, cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), im)
        sm = tr.seg.smap
        return float(np.mean([len(sm.obs[p]) for p in range(sm.n) if sm.alive[p]]))

    assert mean_track(True) > 1.2 * mean_track(False)


def test_ground_and_side_plane_families_fit_the_corridor_better(corridor):
    """Sweeping the floor's and the walls' planes as well as fronto-parallel ones
    (Gallup et al. 2007) puts the corridor's slanted surfaces closer to the truth; the
    families found from the sparse points are the floor (camera down) and the walls."""
    from crossview.ground import dense

    imgs, poses = corridor
    Kn, m1, m2 = dense.undistorter(K_SCENE, 960, 1)
    g = [cv2.cvtColor(cv2.remap(im, m1, m2, cv2.INTER_LINEAR), cv2.COLOR_BGR2GRAY) for im in imgs[:9]]
    rng = np.random.default_rng(0)
    sparse = np.vstack([np.c_[np.full(200, s), rng.uniform(-4, 1.6, 200), rng.uniform(2, 40, 200)] for s in (-4, 4)]
                       + [np.c_[rng.uniform(-4, 4, 200), np.full(200, 1.6), rng.uniform(2, 40, 200)]])
    pose = poses[4]
    fam = dense.plane_families(pose, sparse, pose.R[1], (1.0, 80.0), 64, 32, ["fronto", "ground", "sides"])
    normals = np.array([f[0] for f in fam])
    assert len(fam) == 4 and np.allclose(np.abs(normals[1:]) @ np.abs(pose.R[:, 0]), [0, 1, 1], atol=0.05)
    ground_d = 1 / fam[1][1]
    assert ground_d.min() < 1.6 < ground_d.max()
    assert all((1 / f[1]).min() < 4 < (1 / f[1]).max() for f in fam[2:])

    def error(families):
        r = dense.depth_map({"K": Kn, "image": g[4], "pose": pose, "depth_range": (1.0, 80.0), "families": families,
                             "nb_images": [g[2], g[6]], "nb_poses": [poses[2], poses[6]]})
        X, _, _ = dense._backproject(Kn, r["depth"], pose)
        return np.min(np.abs(np.stack([X[:, 0] + 4, X[:, 0] - 4, X[:, 1] - 1.6, X[:, 1] + 4, X[:, 2] - 80], 1)), 1)

    fronto, every = error(fam[:1]), error(fam)
    assert len(every) >= len(fronto)
    assert np.median(every) < 0.9 * np.median(fronto)


def test_top_k_neighbours_survive_one_that_cannot_see(corridor):
    """A neighbour that does not see the pixel (here: a blank frame) must not veto
    it: the mean of the two best neighbours keeps the depth, the plain mean loses it."""
    from crossview.ground import dense

    imgs, poses = corridor
    Kn, m1, m2 = dense.undistorter(K_SCENE, 960, 2)
    g = [cv2.cvtColor(cv2.remap(im, m1, m2, cv2.INTER_LINEAR), cv2.COLOR_BGR2GRAY) for im in imgs[:9]]
    blank = np.full_like(g[0], 128)
    task = {"K": Kn, "image": g[4], "pose": poses[4], "depth_range": (1.0, 80.0), "planes": 64,
            "nb_images": [g[2], g[6], blank], "nb_poses": [poses[2], poses[6], poses[3]]}
    top2 = dense.depth_map({**task, "top_k": 2})
    mean = dense.depth_map({**task, "top_k": 3})
    assert np.isfinite(top2["depth"]).mean() > 0.3
    assert np.isfinite(top2["depth"]).mean() > 2 * np.isfinite(mean["depth"]).mean()
    X, _, _ = dense._backproject(Kn, top2["depth"], poses[4], stride=2)
    d = np.min(np.abs(np.stack([X[:, 0] + 4, X[:, 0] - 4, X[:, 1] - 1.6, X[:, 1] + 4, X[:, 2] - 80], 1)), axis=1)
    assert np.median(d) < 0.08


def test_fusion_drops_points_beyond_the_max_depth(corridor):
    """With the true poses, the fused cloud keeps points deeper than 6 m without a depth
    limit, and none with one."""
    import logging

    from crossview.executor import Executor
    from crossview.ground import dense
    from crossview.ground.slam_map import Keyframe, SlamMap

    imgs, poses = corridor
    rng = np.random.default_rng(0)
    # sparse points on the side walls for the plane sweep's depth range
    pts = np.c_[rng.choice([-4.0, 4.0], 200), rng.uniform(-3, 1.5, 200), rng.uniform(2, 60, 200)]
    smap = SlamMap()
    smap._grow(len(pts))
    smap.xyz[:len(pts)], smap.alive[:len(pts)], smap.n = pts, True, len(pts)
    smap.obs = [{} for _ in pts]
    for i in range(0, 9, 2):
        smap.add_keyframe(Keyframe(i, poses[i], np.zeros((len(pts), 2)), np.zeros((len(pts), 32), np.uint8),
                                   np.arange(len(pts)), np.zeros((len(pts), 3), np.uint8)))
    cfg = Config().ground.dense.model_copy(update={"neighbours": 4, "keyframe_step": 1, "consistency_views": 1})
    images = {i: imgs[i] for i in range(9)}
    log = logging.getLogger("test")
    with Executor("sync") as ex:
        full, _ = dense.reconstruct(smap, K_SCENE, images, cfg, ex, log)
        near, _ = dense.reconstruct(smap, K_SCENE, images, cfg, ex, log, max_depth=6.0)
    assert len(full) > 200 and 0 < len(near) < len(full)
    own = near.visibility.ids[near.visibility.offsets[:-1]] - 1          # each point's own keyframe (frame)
    z = np.array([poses[f].apply(x[None])[0, 2] for f, x in zip(own, near.xyz)])
    assert z.max() <= 6.0 + 1e-6
    own_f = full.visibility.ids[full.visibility.offsets[:-1]] - 1
    zf = np.array([poses[f].apply(x[None])[0, 2] for f, x in zip(own_f, full.xyz)])
    assert (zf > 6.0).sum() > 0.1 * len(full)

"""Pose-refinement BA (seed 3.3.4) on a small model with real 2D-3D tracks."""
import numpy as np

from crossview.geometry.pinhole import Intrinsics, PinholeCamera
from crossview.geometry.transforms import SE3, Sim3, rotation_from_axis_angle
from crossview.io.colmap import ColmapImage, PointTracks, read_colmap_model, write_colmap_model
from crossview.registration.pose_refine import refine


def _model(tmp_path):
    rng = np.random.default_rng(0)
    K = Intrinsics(640, 480, 500, 500, 319.5, 239.5)
    X = np.c_[rng.uniform(-10, 10, 300), rng.uniform(15, 30, 300), rng.uniform(-3, 5, 300)]
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)        # looking along +y
    poses = [SE3(R, -R @ np.array([i * 1.0, 0, 0])) for i in range(8)]
    images, tracks = [], [[] for _ in range(len(X))]
    for i, p in enumerate(poses):
        px, d = PinholeCamera(K, p).project(X)
        ok = np.flatnonzero((d > 0) & K.in_image(px))
        for n, j in enumerate(ok):
            tracks[j].append((i + 1, n))
        images.append(ColmapImage(i + 1, 1, f"frame_{i:06d}.png", p, px[ok], ok + 1))
    write_colmap_model(tmp_path / "sparse", {1: K}, images,
                       PointTracks(X, np.full((len(X), 3), 128, np.uint8), np.zeros(len(X)),
                                   [np.array(t) for t in tracks]))
    return K, X, poses


def test_bent_targets_become_a_consistent_trajectory(tmp_path):
    K, X, poses = _model(tmp_path)
    base = Sim3(rotation_from_axis_angle([0, 0, 0.4]), [300.0, -20.0, 5.0], 1.3)
    # per-camera targets that disagree a little, as a warp along the path gives
    targets = {i + 1: Sim3(rotation_from_axis_angle([0, 0, 0.4 + 0.004 * (i % 2)]),
                           base.t + np.array([0.25 * (i % 3), 0.0, 0.0]), 1.3) for i in range(8)}
    res = refine(tmp_path / "sparse", targets, sigma_m=0.5)
    assert res.poses is not None and res.observations > 1000, res.reason
    assert "CONVERGENCE" in res.reason
    # the refined cameras stay near their targets...
    for i in range(8):
        target_c = targets[i + 1].apply(poses[i].center[None])[0]
        assert np.linalg.norm(res.poses[i + 1].center - target_c) < 0.6
    # ...and form one rigid-with-scale copy of the true rig (epipolar consistency back)
    C = np.array([res.poses[i + 1].center for i in range(8)])
    true_c = base.apply(np.array([p.center for p in poses]))
    steps = np.linalg.norm(np.diff(C, axis=0), axis=1)
    assert np.std(steps) / np.mean(steps) < 0.05 and abs(np.mean(steps) - 1.3) < 0.1
    assert np.linalg.norm(C.mean(0) - true_c.mean(0)) < 0.5


def test_model_without_tracks_is_skipped_with_a_reason(tmp_path):
    K = Intrinsics(64, 48, 50, 50, 31.5, 23.5)
    write_colmap_model(tmp_path / "sparse", {1: K}, [ColmapImage(1, 1, "a.png", SE3(np.eye(3), np.zeros(3)))])
    res = refine(tmp_path / "sparse", {1: Sim3.identity()}, 0.5)
    assert res.poses is None and "no 2D-3D observations" in res.reason
    assert len(read_colmap_model(tmp_path / "sparse").images) == 1

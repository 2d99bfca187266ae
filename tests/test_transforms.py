"""Transforms against SciPy's Rotation and OpenCV's Rodrigues."""
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from crossview.geometry.transforms import (SE3, Sim2, Sim3, axis_angle_from_rotation, quaternion_from_rotation,
                                           rotation_from_axis_angle, rotation_from_quaternion, umeyama, umeyama_2d)

rng = np.random.default_rng(7)


def test_rotation_conversions_match_references():
    for _ in range(50):
        r = Rotation.random(random_state=rng.integers(1 << 30))
        R = r.as_matrix()
        rvec = r.as_rotvec()
        np.testing.assert_allclose(rotation_from_axis_angle(rvec), cv2.Rodrigues(rvec)[0], atol=1e-12)
        np.testing.assert_allclose(rotation_from_axis_angle(axis_angle_from_rotation(R)), R, atol=1e-9)
        x, y, z, w = r.as_quat()
        q = quaternion_from_rotation(R)
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        np.testing.assert_allclose(q, ref, atol=1e-9)
        np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-12)


def test_axis_angle_near_pi():
    R = Rotation.from_rotvec([0, np.pi - 1e-8, 0]).as_matrix()
    np.testing.assert_allclose(rotation_from_axis_angle(axis_angle_from_rotation(R)), R, atol=1e-6)


def test_sim3_algebra():
    a = Sim3(Rotation.random(random_state=1).as_matrix(), rng.normal(size=3), 2.5)
    b = Sim3(Rotation.random(random_state=2).as_matrix(), rng.normal(size=3), 0.3)
    x = rng.normal(size=(20, 3))
    np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
    np.testing.assert_allclose(Sim3.from_matrix(a.matrix()).apply(x), a.apply(x), atol=1e-12)
    assert Sim3.from_dict(a.to_dict()).s == a.s


def test_se3_stays_rigid_and_centre():
    R = Rotation.random(random_state=3).as_matrix()
    C = np.array([10.0, -2.0, 1.5])
    pose = SE3(R, -R @ C)                       # cam_from_world
    np.testing.assert_allclose(pose.center, C, atol=1e-12)
    assert isinstance(pose.inverse(), SE3) and isinstance(pose @ pose, SE3)
    assert not isinstance(Sim3(np.eye(3), np.zeros(3), 2.0) @ pose, SE3)
    with pytest.raises(ValueError):
        SE3(np.eye(3), np.zeros(3), 2.0)


def test_umeyama_recovers_a_similarity_under_noise():
    truth = Sim3(Rotation.random(random_state=4).as_matrix(), np.array([500.0, -20.0, 3.0]), 3.7)
    src = rng.normal(scale=50, size=(500, 3))
    dst = truth.apply(src) + rng.normal(scale=0.01, size=(500, 3))
    est = umeyama(src, dst)
    assert est.s == pytest.approx(3.7, rel=1e-4)
    np.testing.assert_allclose(est.R, truth.R, atol=1e-5)
    np.testing.assert_allclose(est.t, truth.t, atol=0.05)
    rigid = umeyama(src, truth.apply(src) / 3.7, with_scale=False)  # wrong scale model still rigid
    assert isinstance(rigid, SE3)


def test_umeyama_handles_reflection_case():
    src = rng.normal(size=(50, 3))
    src[:, 2] = 0  # planar input is where the sign fix matters
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    est = umeyama(src, src @ R.T)
    assert np.linalg.det(est.R) == pytest.approx(1.0)
    np.testing.assert_allclose(est.R, R, atol=1e-9)


def test_sim2_matches_seed_form_and_lifts():
    T = Sim2(1.2, np.radians(33.0), [4.0, -7.0])
    x = rng.normal(size=(10, 2))
    c, s = np.cos(T.theta), np.sin(T.theta)
    np.testing.assert_allclose(T.apply(x), 1.2 * x @ np.array([[c, -s], [s, c]]).T + [4.0, -7.0])
    np.testing.assert_allclose(T.inverse().apply(T.apply(x)), x, atol=1e-12)
    U = Sim2(0.9, -1.0, [1.0, 2.0])
    np.testing.assert_allclose((T @ U).apply(x), T.apply(U.apply(x)), atol=1e-12)
    lifted = T.to_sim3(dz=2.0)
    x3 = np.c_[x, np.ones(10)]
    np.testing.assert_allclose(lifted.apply(x3)[:, :2], T.apply(x), atol=1e-12)
    np.testing.assert_allclose(lifted.apply(x3)[:, 2], 1.2 + 2.0)
    assert Sim2(1, np.radians(359), [0, 0]).angle_to(Sim2(1, np.radians(1), [0, 0])) == pytest.approx(np.radians(2))
    est = umeyama_2d(x, T.apply(x))
    assert est.s == pytest.approx(1.2) and est.angle_to(T) < 1e-9

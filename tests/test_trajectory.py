"""TUM trajectory I/O: round trip, agreement with evo's reader, malformed files."""
import numpy as np
import pytest
from evo.tools import file_interface

from crossview.errors import InputError
from crossview.geometry.transforms import SE3, quaternion_from_rotation, rotation_from_axis_angle
from crossview.io.trajectory import read_tum, write_tum


def _trajectory(n=25, seed=0):
    rng = np.random.default_rng(seed)
    stamps = 1_305_031_102.175304 + np.cumsum(rng.uniform(0.02, 0.05, n))
    # Include rotations near pi, where the quaternion's w is close to 0 and its sign flips.
    axes = rng.normal(size=(n, 3))
    angles = np.r_[rng.uniform(0, np.pi, n - 2), np.pi - 1e-9, np.pi]
    poses = [SE3.from_Rt(rotation_from_axis_angle(a / np.linalg.norm(a) * th), rng.normal(size=3) * 20)
             for a, th in zip(axes, angles)]
    return stamps, poses


def test_round_trip(tmp_path):
    stamps, poses = _trajectory()
    path = write_tum(tmp_path / "traj.txt", stamps, poses)
    t2, p2 = read_tum(path)
    np.testing.assert_array_equal(t2, stamps)
    for a, b in zip(poses, p2):
        np.testing.assert_allclose(b.R, a.R, atol=1e-12)
        np.testing.assert_array_equal(b.t, a.t)


def test_evo_reads_the_same_poses(tmp_path):
    stamps, poses = _trajectory(seed=1)
    path = write_tum(tmp_path / "traj.tum", stamps, poses)
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.timestamps, stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.positions_xyz, [p.t for p in poses], atol=1e-12)
    for T, pose in zip(traj.poses_se3, poses):
        np.testing.assert_allclose(T[:3, :3], pose.R, atol=1e-12)
    # Quaternions agree up to the sign ambiguity.
    q_evo = traj.orientations_quat_wxyz
    _, ours = read_tum(path)
    for q, pose in zip(q_evo, ours):
        qo = quaternion_from_rotation(pose.R)
        assert min(np.abs(q - qo).max(), np.abs(q + qo).max()) < 1e-12


def test_comments_and_blank_lines(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text("# a comment\n\n1.0 1 2 3 0 0 0 1\n   # indented comment\n2.0 4 5 6 0 0 1 0\n")
    t, poses = read_tum(p)
    np.testing.assert_array_equal(t, [1.0, 2.0])
    np.testing.assert_allclose(poses[1].R, np.diag([-1.0, -1.0, 1.0]), atol=1e-15)
    np.testing.assert_array_equal(poses[1].t, [4, 5, 6])


@pytest.mark.parametrize("bad,msg", [
    ("1.0 1 2 3 0 0 0", "line 3: expected 8 values"),
    ("1.0 1 2 x 0 0 0 1", "line 3: not a number"),
    ("1.0 1 2 nan 0 0 0 1", "line 3: non-finite"),
    ("1.0 1 2 3 0 0 0 2", "line 3: quaternion norm"),
])
def test_malformed_lines_name_file_and_line(tmp_path, bad, msg):
    p = tmp_path / "bad.txt"
    p.write_text(f"# header\n0.5 0 0 0 0 0 0 1\n{bad}\n")
    with pytest.raises(InputError, match=msg) as e:
        read_tum(p)
    assert e.value.path == p and str(p) in str(e.value)


def test_missing_file_and_length_mismatch(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_tum(tmp_path / "nope.txt")
    with pytest.raises(ValueError):
        write_tum(tmp_path / "x.txt", [0.0, 1.0], [SE3.identity()])

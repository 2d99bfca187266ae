"""The synthetic drive turns like a vehicle: no heading spins at corners."""
import numpy as np

from crossview.synthetic.drive import drive_along


def _heading_steps(drive):
    fw = np.array([p.R[2] for p in drive.poses])          # camera z (forward) in the world
    h = np.unwrap(np.arctan2(fw[:, 1], fw[:, 0]))
    c = drive.centers
    ahead = np.einsum("ij,ij->i", np.diff(c[:, :2], axis=0), fw[:-1, :2])
    return np.degrees(np.abs(np.diff(h))), ahead, h


def test_tight_corners_turn_smoothly_and_keep_going_forward():
    # a zig-zag of right-angle street corners: the lane offset alone makes cusps there
    centre = np.array([[0, 0], [60, 0], [60, 40], [20, 40], [20, 80], [90, 80]], float)
    d = drive_along(centre, lambda x, y: np.zeros_like(x), np.random.default_rng(0), vibration_deg=0.0)
    steps, ahead, h = _heading_steps(d)
    assert steps.max() < 3.0, steps.max()                   # at 30 fps: < 90 deg/s
    assert (ahead > 0).all()
    # four right-angle corners, left and right turns: the net heading change is kept
    assert abs(np.degrees(h[-1] - h[0])) < 10
    assert np.degrees(np.ptp(h)) > 80

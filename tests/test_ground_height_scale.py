"""Scale drift levelled by the camera height (ground/height_scale.py): known answers."""
import numpy as np

from crossview.geometry.transforms import SE3
from crossview.ground import height_scale

# a camera looking along world +x, x right (= -y world), y down (= -z world)
R_FWD = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _street(rng, centre, height, scale=1.0, n_road=150, n_wall=150):
    """World points around a camera at `centre`: a road `height` below it and two
    facades 8 m to the sides, all shrunk by `scale` about the camera (a map whose
    unit drifted)."""
    road = np.c_[rng.uniform(2, 25, n_road), rng.uniform(-6, 6, n_road), np.full(n_road, -height)]
    wall = np.c_[rng.uniform(2, 25, n_wall), rng.choice([-8.0, 8.0], n_wall), rng.uniform(-height, 10, n_wall)]
    pts = np.vstack([road, wall])
    pts[:, :2] += rng.normal(0, 0.01, (len(pts), 2))
    pts[:, 2] += rng.normal(0, 0.01, len(pts))
    return centre + scale * pts


def test_road_height_finds_the_plane_under_the_camera_among_facades():
    rng = np.random.default_rng(1)
    P = SE3(R_FWD, np.zeros(3))
    X = _street(rng, np.zeros(3), 1.7)
    h, n = height_scale.road_height(X @ P.R.T + P.t, np.random.default_rng(0))
    assert abs(h - 1.7) < 0.02 and n >= 100
    # a pitched camera (the normal is tilted in its frame) still finds it
    a = np.radians(8.0)
    Rp = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]) @ R_FWD
    h, _ = height_scale.road_height(X @ Rp.T, np.random.default_rng(0))
    assert abs(h - 1.7) < 0.02


def test_road_height_is_nan_without_a_road():
    rng = np.random.default_rng(2)
    X = _street(rng, np.zeros(3), 2.0, n_road=0)
    X = X[X[:, 2] > -1.0]            # the facades above the road only
    h, n = height_scale.road_height(X @ R_FWD.T, np.random.default_rng(0))
    assert np.isnan(h) and n == 0


def _drifting_drive(nk=80, drift=1.6, height=2.0):
    """A straight drive of 1 m keyframe steps whose map unit shrinks linearly by
    `drift` over the drive: the map's step k is 1 / scale_k."""
    rng = np.random.default_rng(3)
    scale = np.linspace(1.0, 1.0 / drift, nk)           # map units per metre
    C = np.zeros((nk, 3))
    C[1:, 0] = np.cumsum(0.5 * (scale[1:] + scale[:-1]))
    poses = [SE3(R_FWD, -R_FWD @ c) for c in C]
    pts = [_street(rng, C[k], height, scale[k]) for k in range(nk)]
    return poses, pts, C


def test_estimate_levels_a_drifting_scale_and_makes_it_metric():
    poses, pts, C = _drifting_drive()
    steps = np.linalg.norm(np.diff(C, axis=0), axis=1)
    assert steps[-1] / steps[0] < 0.65                    # the map's drift
    hs, per = height_scale.estimate(poses, pts, window=9, camera_height_m=2.0, min_coverage=0.5)
    assert hs.ok and len(per) == len(poses)
    C2 = np.array([per[k].apply(C[k][None])[0] for k in range(len(C))])
    steps2 = np.linalg.norm(np.diff(C2, axis=0), axis=1)
    assert np.all(np.abs(steps2 - 1.0) < 0.03)            # metric, 1 m per keyframe everywhere
    assert np.allclose([hs.priors[k] for k in range(len(C))], C2)
    # a point moves with its keyframe: the road under keyframe 60 is 2 m below it again
    k = 60
    road = pts[k][:150]
    moved = per[k].apply(road)
    assert abs(np.median(C2[k, 2] - moved[:, 2]) - 2.0) < 0.03
    # without a metric height the map keeps its unit but loses the drift
    hs2, per2 = height_scale.estimate(poses, pts, window=9, camera_height_m=None, min_coverage=0.5)
    C3 = np.array([per2[k].apply(C[k][None])[0] for k in range(len(C))])
    s3 = np.linalg.norm(np.diff(C3, axis=0), axis=1)
    assert s3.max() / s3.min() < 1.06


def test_estimate_refuses_short_or_roadless_segments():
    poses, pts, _ = _drifting_drive(nk=20)
    hs, per = height_scale.estimate(poses, pts, window=41, camera_height_m=None, min_coverage=0.5)
    assert not hs.ok and per == [] and "41" in hs.reason
    walls = [p[150:] for p in pts]
    walls = [w[w[:, 2] > w[:, 2].min() + 0.5] for w in walls]
    hs, per = height_scale.estimate(poses, walls, window=9, camera_height_m=None, min_coverage=0.5)
    assert not hs.ok and per == [] and "road plane" in hs.reason

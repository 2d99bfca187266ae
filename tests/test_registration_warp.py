"""Per-camera transform blending and vertical alignment on known answers."""
import numpy as np
from affine import Affine

from crossview.geometry.transforms import Sim2
from crossview.geometry import path_warp as tw
from crossview.registration import vertical as vt


def test_arc_length_and_nearest_arc():
    path = np.c_[np.linspace(0, 100, 101), np.zeros(101)]
    s = tw.arc_length(path)
    assert np.isclose(s[-1], 100.0)
    assert np.allclose(tw.nearest_arc(np.array([[30.2, 5.0], [99.0, -3.0]]), path, s), [30.0, 99.0])


def test_warp_reproduces_one_transform_and_blends_two():
    T = Sim2(1.02, np.radians(33.0), np.array([500100.0, 4400200.0]))
    xy = np.c_[np.linspace(0, 200, 21), np.zeros(21)]
    s = tw.arc_length(xy)
    one = tw.PathWarp(np.array([50.0]), [T], np.ones(1), 25.0)
    for Ti, p in zip(one.at(s, xy), xy):
        assert np.allclose(Ti(p), T(p)) and np.isclose(Ti.theta, T.theta) and np.isclose(Ti.s, T.s)
    # two anchors 3 deg apart: the blend passes through each near its anchor, halfway between
    Tb = Sim2(1.02, np.radians(36.0), T.t + np.array([1.0, -2.0]))
    two = tw.PathWarp(np.array([0.0, 200.0]), [T, Tb], np.ones(2), 25.0)
    out = two.at(s, xy)
    assert np.allclose(out[0](xy[0]), T(xy[0]), atol=1e-6)
    assert np.allclose(out[-1](xy[-1]), Tb(xy[-1]), atol=1e-6)
    mid = out[10]
    assert np.isclose(np.degrees(mid.theta), 34.5, atol=1e-6)
    assert np.allclose(mid(xy[10]), 0.5 * (T(xy[10]) + Tb(xy[10])))
    # smooth: consecutive cameras never jump by more than the two transforms differ
    th = np.degrees([o.theta for o in out])
    assert np.all(np.diff(th) >= -1e-9) and np.diff(th).max() < 0.2


def test_inconsistent_anchor_is_dropped():
    rng = np.random.default_rng(0)
    s = np.linspace(0, 300, 8)
    cen = np.c_[s, np.zeros(8)]
    base = Sim2(1.0, 0.4, np.array([1000.0, 2000.0]))
    Ts = [Sim2(1.0, base.theta + 1e-4 * k, base.t + rng.normal(0, 0.05, 2)) for k in range(8)]
    Ts[3] = Sim2(1.0, base.theta + np.pi / 2, base.t + np.array([40.0, -30.0]))   # registered to the wrong building
    keep = tw.consistent_anchors(s, Ts, cen, np.ones(8), 60.0, 3.0, np.radians(5))
    assert not keep[3] and keep.sum() == 7


def test_vertical_offset_on_sloping_terrain():
    gsd = 0.5
    rows, cols = np.mgrid[0:200, 0:400]
    tf = Affine(gsd, 0, 500000.0, 0, -gsd, 4400100.0)
    x = tf.c + (cols + 0.5) * gsd
    dsm = 200.0 + 0.02 * (x - tf.c)                        # terrain rising 2 m per 100 m
    dsm[50:80, 100:160] += 12.0                            # a building: not terrain
    tophat = np.where(dsm - (200.0 + 0.02 * (x - tf.c)) > 1, 12.0, 0.0)
    labels = (tophat > 1).astype(np.int32)
    rng = np.random.default_rng(1)
    sampler = vt.terrain_sampler(dsm + rng.normal(0, 0.3, dsm.shape), tf, tophat, 1.5, labels)
    # a road along y = 4400050 seen by 40 cameras, heights in a datum 7.3 m too low
    n = 8000
    px = rng.uniform(500005, 500195, n)
    py = np.full(n, 4400050.0) + rng.uniform(-3, 3, n)
    pz = 200.0 + 0.02 * (px - tf.c) - 7.3 + rng.normal(0, 0.03, n)
    cam_x = np.linspace(500005, 500195, 40)
    cam = np.abs(px[:, None] - cam_x[None]).argmin(axis=1)
    cam_s = cam_x - cam_x[0]
    fit = vt.vertical_offsets(np.c_[px, py, pz], cam, cam_s, sampler, cam_s, 20.0)
    assert np.allclose(fit.offset, 7.3, atol=0.15)


def _drifting_path(n=400, length=600.0):
    """A curved levelled path and a drift like the bench's: yaw and scale growing
    linearly along it, the mapped path integrated from the drifted steps."""
    u = np.linspace(0, 1, n)
    path = np.c_[length / 2 * np.sin(np.pi * u), 150.0 * (1 - np.cos(2 * np.pi * u))]
    s = tw.arc_length(path)
    yaw = np.radians(3.0) * s / s[-1] + np.radians(40.0)
    k = 0.9 * (1 + 0.03 * s / s[-1])
    step = np.diff(path, axis=0)
    c, sn = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    moved = np.c_[c * step[:, 0] - sn * step[:, 1], sn * step[:, 0] + c * step[:, 1]] * k[:-1, None]
    mapped = np.array([431000.0, 4420000.0]) + np.vstack([[0, 0], np.cumsum(moved, axis=0)])
    return path, s, yaw, k, mapped


def test_smooth_warp_follows_a_drifting_path_and_drops_a_wrong_segment():
    rng = np.random.default_rng(3)
    path, s, yaw, k, mapped = _drifting_path()
    # "segments": a few points beside the path at every 25th camera, each seen from it
    cams = np.arange(0, len(s), 25)
    f = np.repeat(cams, 30)
    xy = path[f] + rng.normal(0, 8, (len(f), 2))
    d = xy - path[f]
    c, sn = np.cos(yaw[f]), np.sin(yaw[f])
    target = mapped[f] + np.c_[c * d[:, 0] - sn * d[:, 1], sn * d[:, 0] + c * d[:, 1]] * k[f, None]
    group = np.repeat(np.arange(len(cams)), 30)
    bad = group == 7
    target[bad] += np.array([6.0, -4.0])          # one segment registered to the wrong building
    origin = path.mean(axis=0)
    from crossview.config import RegistrationConfig

    smooth = RegistrationConfig().warp_smoothness      # the default must reject a lone wrong segment
    warp, kept = tw.fit_smooth_warp(s[f], origin, xy, target, group, s[-1], spacing_m=10.0, smoothness=smooth,
                                    inlier_m=1.0, reject_m=3.0)
    assert not kept[7] and kept.sum() == len(cams) - 1
    # every camera, with or without a segment near it, lands within a few decimetres
    # (the default is stiff: on the bench's noisy segments that beats following each)
    cam = np.array([T(p) for T, p in zip(warp.at(s), path)])
    assert np.abs(cam - mapped).max() < 0.25
    assert np.allclose(warp.apply(s[f], xy)[~bad], target[~bad], atol=0.25)
    th = np.array([T.theta for T in warp.at(s)])
    assert np.degrees(np.abs(th - yaw).max()) < 1.0        # the segment tolerance is 2 deg


def test_distance_map_nearest():
    from crossview.registration import local_search as ls

    boundary = np.zeros((20, 20), bool)
    boundary[10, 5:15] = True
    dm = ls.distance_map(boundary, Affine(0.5, 0, 1000.0, 0, -0.5, 2000.0))
    q = np.array([[1004.0, 1994.0], [500.0, 500.0]])
    near, dist = dm.nearest(q)
    assert np.isfinite(dist[0]) and not np.isfinite(dist[1])
    assert np.isclose(dist[0], np.linalg.norm(near[0] - q[0]))
    assert np.isclose(dm.lookup(near[:1])[0], 0.0, atol=1e-6)


def test_segment_arc_is_where_its_points_were_seen():
    """A building passed twice sits at the arc length of the cameras that saw it,
    not at the nearest point of the path (which may be on the other pass)."""
    from crossview.registration.boundary import _segment_arcs

    path = np.c_[np.r_[np.linspace(0, 100, 101), np.linspace(100, 0, 101)],
                 np.r_[np.zeros(101), np.full(101, 2.0)]]
    s = tw.arc_length(path)
    point_segment = np.array([0, 0, 0, 1, 1, -1])
    point_frame = np.array([150, 151, 152, 10, 12, 0])   # segment 0 seen on the way back only
    cen = np.array([[50.0, -1.0], [10.0, -1.0]])          # nearest path point: the way out
    arc = _segment_arcs(point_segment, point_frame, s, 2, cen, np.c_[path, np.zeros(len(path))])
    assert np.isclose(arc[0], s[151]) and np.isclose(arc[1], s[12])

"""Per-camera transform blending and vertical alignment on known answers."""
import numpy as np
from affine import Affine

from crossview.geometry.transforms import Sim2
from crossview.registration import trajectory_warp as tw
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

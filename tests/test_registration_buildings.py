"""Over-view and ground-view building extraction on hand-made rasters and clouds."""
import numpy as np
from affine import Affine

from crossview.registration import ground_buildings as gb
from crossview.registration import overview_buildings as ob

GSD = 0.5
X0, Y0 = 500000.0, 4400100.0          # top-left corner of a 100 m x 100 m grid


def _scene():
    rows, cols = np.mgrid[0:200, 0:200]
    x, y = X0 + (cols + 0.5) * GSD, Y0 - (rows + 0.5) * GSD
    dsm = 100 + 0.02 * (x - X0) + 0.01 * (Y0 - y)          # sloping terrain
    a = (x > X0 + 10) & (x < X0 + 40) & (y < Y0 - 10) & (y > Y0 - 30)
    b = (x > X0 + 55) & (x < X0 + 85) & (y < Y0 - 50) & (y > Y0 - 90)
    tree = (x - (X0 + 25)) ** 2 + (y - (Y0 - 70)) ** 2 < 5 ** 2
    dsm = dsm + 12 * a + 20 * b + 8 * tree
    ndvi = np.where(tree, 0.6, 0.05)
    rng = np.random.default_rng(1)
    return dsm + rng.normal(0, 0.2, dsm.shape), ndvi, Affine(GSD, 0, X0, 0, -GSD, Y0)


def test_overview_segments_are_the_buildings_and_not_the_tree():
    dsm, ndvi, tf = _scene()
    o = ob.extract_overview_buildings(dsm, tf, tophat_size_m=60, min_height_m=2.5, min_area_m2=40, ndvi=ndvi)
    assert o.count == 2
    areas = np.sort(o.areas_m2)
    assert abs(areas[0] - 600) < 60 and abs(areas[1] - 1200) < 100
    # every boundary point lies on a true wall line (within a cell)
    bx, by = o.boundary_xy[:, 0] - X0, Y0 - o.boundary_xy[:, 1]
    da = np.minimum.reduce([abs(bx - 10), abs(bx - 40), abs(by - 10), abs(by - 30)])
    db = np.minimum.reduce([abs(bx - 55), abs(bx - 85), abs(by - 50), abs(by - 90)])
    assert np.percentile(np.minimum(da, db), 95) <= GSD


def test_overview_tree_kept_without_ndvi():
    dsm, _, tf = _scene()
    o = ob.extract_overview_buildings(dsm, tf, tophat_size_m=60, min_height_m=2.5, min_area_m2=40)
    assert o.count == 3


def _ground_cloud(rng):
    """A street: road plane, an L-shaped wall (20 m + 12 m, 8 m tall), a floating tree
    crown, cameras 2 m above the road along the street."""
    road = np.c_[rng.uniform(-5, 40, 20000), rng.uniform(-6, 6, 20000), np.zeros(20000)]
    wall1 = np.c_[rng.uniform(0, 20, 8000), np.full(8000, 8.0), rng.uniform(0, 8, 8000)]
    wall2 = np.c_[np.full(5000, 20.0), rng.uniform(8, 20, 5000), rng.uniform(0, 8, 5000)]
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 1] = -np.abs(d[:, 1])
    crown = np.array([30.0, 10.0, 6.0]) + 3 * d
    xyz = np.vstack([road, wall1, wall2, crown]) + rng.normal(0, 0.01, (36000, 3))
    cams = np.c_[np.linspace(0, 35, 50), np.zeros(50), np.full(50, 2.0)]
    return xyz, cams, len(road), len(road) + 13000


def _random_similarity(rng, tilt_deg=0.0):
    from crossview.geometry.transforms import rotation_from_axis_angle

    R = rotation_from_axis_angle([0, 0, rng.uniform(0, 2 * np.pi)])
    if tilt_deg:
        R = rotation_from_axis_angle([np.radians(tilt_deg), 0, 0]) @ R
    return R, rng.uniform(-50, 50, 3), 0.37


def test_ground_vertical_scale_and_segments():
    rng = np.random.default_rng(2)
    xyz, cams, n_road, n_walls = _ground_cloud(rng)
    R, t, s = _random_similarity(rng, tilt_deg=20.0)
    p = s * xyz @ R.T + t
    c = s * cams @ R.T + t
    normals, var = gb.pca_normals(p, 16)
    lf = gb.level_frame(p, normals, c, tolerance_deg=15, camera_height_m=2.0, camera_up=R[:, 2], planar=var < 0.02)
    true_up = R[:, 2]
    assert np.degrees(np.arccos(np.clip(lf.B[2] @ true_up, -1, 1))) < 0.5
    assert abs(lf.scale * s - 1) < 0.02
    q = lf.apply(p)
    nq = normals @ lf.B.T
    ground = np.abs(nq[:, 2]) > np.cos(np.radians(15))
    hag = gb.height_above_ground(q, ground)
    seg = gb.facade_segments(q, nq, tolerance_deg=15, grid_m=0.5, min_points=200, height_above_ground=hag)
    # region growing with the smoothness criterion splits the L at its corner; the crown is no segment
    assert seg.count == 2
    assert sorted(np.round(seg.point_counts / 1000)) == [5, 8]
    on_seg = seg.point_segment >= 0
    assert on_seg[n_road:n_walls].mean() > 0.8
    assert not on_seg[n_walls:].any() and on_seg[:n_road].mean() < 0.01


def test_vertical_prior_breaks_the_street_ambiguity():
    """Along a straight street both façades and the road are perpendicular to the street
    direction: without a prior that direction ties the vote; with the camera up it cannot win."""
    rng = np.random.default_rng(3)
    n = np.vstack([np.tile([0, 0, 1.0], (5000, 1)), np.tile([0, 1.0, 0], (5000, 1))]) + rng.normal(0, 0.02, (10000, 3))
    v = gb.vertical_direction(n, 15, prior=np.array([0.1, 0, 1.0]))
    assert abs(v[2]) > np.cos(np.radians(1))


def test_dsm_holes_on_a_slope_do_not_raise_false_buildings():
    """Occlusion holes all along the streets of a hillside: filled with a city-wide
    low value they put a pit in every disk, the opening sinks to that value and the
    whole upper slope reads as a building; filled with the local minimum of the
    valid cells, it stays terrain."""
    rows, cols = np.mgrid[0:200, 0:400]
    rng = np.random.default_rng(2)
    dsm = 100 + 0.04 * cols * GSD + rng.normal(0, 0.2, (200, 400))    # 8 m of climb over 200 m
    holes = np.zeros((200, 400), bool)
    for r, c in zip(rng.integers(0, 198, 1500), rng.integers(0, 398, 1500)):
        holes[r:r + 3, c:c + 3] = True                                  # about a fifth of the cells
    dsm[holes] = np.nan
    tf = Affine(GSD, 0, X0, 0, -GSD, Y0)
    o = ob.extract_overview_buildings(dsm, tf, tophat_size_m=60, min_height_m=2.5, min_area_m2=40)
    assert o.count == 0
    th = ob.white_tophat(dsm, GSD, 60)
    assert np.percentile(th[np.isfinite(dsm)], 99) < 2.5

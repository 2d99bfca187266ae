"""Fusion keeps ground points where both sources exist; point-to-plane ICP recovers a known motion."""
import numpy as np
from affine import Affine

from crossview.geometry.transforms import SE3, rotation_from_axis_angle
from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE, PointCloud, Visibility
from crossview.registration import fusion, icp


def test_fusion_replaces_satellite_points_in_shared_voxels_only():
    g = np.mgrid[0:20, 0:20].reshape(2, -1).T * 1.0 + 0.5
    sat = PointCloud(np.c_[g, np.zeros(len(g))], np.full((len(g), 3), 90, np.uint8), None,
                     np.full(len(g), SOURCE_SATELLITE, np.uint8))
    # ground points cover x < 5 on the road, plus a façade at x = 10 from 2 m up (the roof cell stays)
    road = np.c_[np.random.default_rng(0).uniform(0, 5, (500, 2)), np.zeros(500) + 0.1]
    wall = np.c_[np.full(50, 10.2), np.linspace(0, 20, 50), np.full(50, 3.0)]
    gp = np.vstack([road, wall])
    ground = PointCloud(gp, np.full((len(gp), 3), 200, np.uint8), np.tile(np.float32([0, 0, 1]), (len(gp), 1)),
                        np.full(len(gp), SOURCE_GROUND, np.uint8), Visibility.from_lists([[7]] * len(gp)))
    fused, replaced, _ = fusion.fuse(sat, ground, 1.0)
    assert replaced == 25                       # the 5 x 5 road cells
    assert len(fused) == 400 - 25 + len(gp)
    assert (fused.source == SOURCE_GROUND).sum() == len(gp)
    s = fused.xyz[fused.source == SOURCE_SATELLITE]
    assert not ((s[:, 0] < 5) & (s[:, 1] < 5)).any() and ((s[:, 0] > 10) & (s[:, 0] < 11)).sum() == 20
    assert fused.visibility.counts[fused.source == SOURCE_SATELLITE].max() == 0
    assert (fused.visibility.counts[fused.source == SOURCE_GROUND] == 1).all()


def test_dsm_normals_of_a_slope():
    tf = Affine(0.5, 0, 1000.0, 0, -0.5, 2000.0)
    rows, cols = np.mgrid[0:40, 0:40]
    dsm = 0.1 * (cols * 0.5)                    # rises 0.1 m per metre eastwards
    n = fusion.dsm_normals(np.array([[1010.0, 1990.0, 0.0]]), dsm, tf)[0]
    assert np.allclose(n, np.array([-0.1, 0, 1]) / np.linalg.norm([-0.1, 0, 1]), atol=1e-5)


def _box_scene(rng):
    """Ground plane, two perpendicular walls and a slanted roof: all six DoF observable."""
    pts = [np.c_[rng.uniform(0, 40, (4000, 2)), np.zeros(4000)],
           np.c_[rng.uniform(0, 40, 2000), np.full(2000, 30.0), rng.uniform(0, 10, 2000)],
           np.c_[np.full(2000, 35.0), rng.uniform(0, 30, 2000), rng.uniform(0, 10, 2000)]]
    xy = rng.uniform(5, 20, (2000, 2))
    pts.append(np.c_[xy, 10 + 0.3 * xy[:, 0]])
    nrm = [np.tile([0, 0, 1.0], (4000, 1)), np.tile([0, 1.0, 0], (2000, 1)), np.tile([1.0, 0, 0], (2000, 1)),
           np.tile(np.array([-0.3, 0, 1.0]) / np.linalg.norm([-0.3, 0, 1]), (2000, 1))]
    return np.vstack(pts) + np.array([500000.0, 4400000.0, 200.0]), np.vstack(nrm)


def test_point_to_plane_icp_recovers_a_small_motion():
    rng = np.random.default_rng(3)
    dst, nrm = _box_scene(rng)
    truth = SE3(rotation_from_axis_angle(np.radians([0.5, -0.4, 2.0])), np.array([1.2, -0.8, 0.5]))
    src_true = _box_scene(np.random.default_rng(4))[0]
    mu = src_true.mean(0)
    # the source is the true cloud moved by the inverse motion (about its centroid)
    inv = truth.inverse()
    src = (src_true - mu) @ inv.R.T + inv.t + mu
    res = icp.point_to_plane(src, dst, nrm, max_distance_m=5.0, iterations=50)
    back = res.transform.apply(src)
    assert np.sqrt(np.mean(np.sum((back - src_true) ** 2, axis=1))) < 0.05
    assert res.rmse_m < 0.05


def test_free_space_carving_lowers_a_fattened_edge_and_spares_the_roof():
    from rasterio.transform import Affine

    from crossview.registration import carve

    T = Affine(0.5, 0, 0.0, 0, -0.5, 50.0)           # 100 x 100 cells of 0.5 m, y from 50 down to 0
    dsm = np.zeros((100, 100))
    dsm[:, 60:] = 12.0                                # a building from x = 30 m on
    dsm[:, 40:60] = 12.0                              # ... fattened 10 m over the street by the matcher
    rng = np.random.default_rng(0)
    # a camera driving along x = 10 m at 2 m height, seeing the street (to x = 18 m) and the
    # true façade at x = 30 m up to 8 m
    cams, pts = [], []
    for y in np.linspace(5, 45, 40):
        c = np.array([10.0, y, 2.0])
        for _ in range(10):
            cams.append(c)
            pts.append([30.0, y + rng.uniform(-2, 2), rng.uniform(0.5, 8.0)])
    cams, pts = np.array(cams), np.array(pts)
    cv = carve.carve(dsm, T, pts, cams, margin_m=1.5, tol_m=1.0, min_rays=2)
    cols = np.flatnonzero(np.isfinite(cv.ceiling[50]))
    # the fattened strip (x 20..30 m) is carved, down to below 8.5 m; the roof (x >= 30) is not
    assert cols.min() <= 42 and cols.max() < 60
    assert np.isfinite(cv.ceiling[20:80, 42:57]).mean() > 0.9
    assert np.nanmax(cv.ceiling[20:80, 42:57]) < 8.5 and not np.isfinite(cv.ceiling[:, 60:]).any()

    # applied in the fusion: satellite points there come down, elsewhere they stay
    rows, cc = np.mgrid[0:100, 0:100]
    x, y = T @ (cc.ravel() + 0.5, rows.ravel() + 0.5)
    sat = PointCloud(np.c_[x, y, dsm.ravel()])
    road = PointCloud(np.c_[np.linspace(11, 18, 50), np.full(50, 25.0), np.zeros(50)])
    fused, _, stats = fusion.fuse(sat, road, 1.0, cv)
    assert stats["satellite_points_lowered"] == cv.cells
    s = fused.xyz[fused.source == 0]
    in_strip = (s[:, 0] > 21) & (s[:, 0] < 28.5) & (s[:, 1] > 10) & (s[:, 1] < 40)
    assert np.mean(s[in_strip, 2] < 8.5) > 0.9
    assert np.all(s[s[:, 0] > 30.25, 2] == 12.0)


def test_ground_points_in_the_space_the_satellite_saw_empty_are_found():
    tf = Affine(0.5, 0, 1000.0, 0, -0.5, 2000.0)
    dsm = np.zeros((40, 40))
    dsm[:, 20:30] = 10.0                        # a building, x 1010-1015
    dsm[30:, :10] = np.nan                      # a hole: no satellite evidence there
    y = 1990.0
    pts = np.array([[1005.0, y, 0.3],           # road
                    [1009.6, y, 6.0],           # façade point 0.4 m off its wall: the roof is within 1 m
                    [1007.0, y, 6.0],           # 3 m out over the street: the satellite saw that empty
                    [1012.0, y, 10.8],          # on the roof, within the tolerance
                    [1012.0, y, 11.5],          # over the roof
                    [1002.0, 1982.0, 8.0],      # over the hole
                    [990.0, y, 50.0]])          # off the grid
    above = fusion.above_satellite_surface(pts, dsm, tf, tolerance_m=1.0, radius_m=1.0)
    assert above.tolist() == [False, False, True, False, True, False, False]
    # without a radius the façade point 0.4 m off the wall goes too
    assert fusion.above_satellite_surface(pts, dsm, tf, tolerance_m=1.0, radius_m=0.0)[1]

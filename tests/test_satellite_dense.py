"""Satellite dense pieces on hand-made cases with known answers: rectification,
disparity triangulation, gridding, co-registration, fusion, occlusion."""
import numpy as np
import pytest

from conftest import make_rpc


def _pair():
    return make_rpc(tilt=(0.05, -0.12)), make_rpc(tilt=(-0.18, 0.06))


def _box(r):
    return ((r.lon_off - 0.5 * r.lon_scale, r.lon_off + 0.5 * r.lon_scale),
            (r.lat_off - 0.5 * r.lat_scale, r.lat_off + 0.5 * r.lat_scale))


def test_rectification_puts_matches_on_one_row_and_bounds_the_disparity():
    from crossview.satellite.rectify import apply_affine, rectify_tile

    a, b = _pair()
    lon, lat = _box(a)
    rect = rectify_tile(a, b, lon, lat, (180.0, 260.0), margin_px=4)
    assert rect.vertical_residual_px < 0.1
    rng = np.random.default_rng(0)
    g = np.c_[rng.uniform(*lon, 500), rng.uniform(*lat, 500), rng.uniform(185, 255, 500)]
    xl, yl = apply_affine(rect.HL, *a.project(*g.T))
    xr, yr = apply_affine(rect.HR, *b.project(*g.T))
    assert np.abs(yl - yr).max() < 0.3
    d = xr - xl
    assert d.min() > rect.d_min and d.max() < rect.d_max
    assert np.all((xl >= 0) & (xl < rect.width) & (yl >= 0) & (yl < rect.height))
    # disparity grows with height: it is what the matcher measures
    assert np.corrcoef(d, g[:, 2])[0, 1] ** 2 > 0.95
    # no mirror: rectified left keeps the image's handedness
    assert np.linalg.det(rect.HL[:, :2]) > 0


def test_lattice_triangulation_matches_exact_rpc_intersection():
    from crossview.satellite.disparity_to_points import disparity_points, triangulate_exact
    from crossview.satellite.rectify import rectify_tile

    a, b = _pair()
    lon, lat = _box(a)
    rect = rectify_tile(a, b, lon, lat, (180.0, 260.0))
    rng = np.random.default_rng(1)
    disp = rng.uniform(rect.d_min, rect.d_max, (rect.height, rect.width)).astype(np.float32)
    disp[::3] = np.nan
    p = disparity_points(rect, disp, a, b)
    assert p.h.size == np.isfinite(disp).sum()
    sel = rng.choice(p.h.size, 3000, replace=False)
    d = disp[p.y[sel].astype(int), p.x[sel].astype(int)].astype(float)
    ex = triangulate_exact(rect, p.x[sel], p.y[sel], d, a, b)
    assert np.abs(ex.h - p.h[sel]).max() < 0.01
    assert np.abs(ex.lat - p.lat[sel]).max() * 111e3 < 0.01
    assert np.nanmax(p.residual_px) < 0.2              # rays of a rectified match do intersect


def test_median_grid_and_hole_filling():
    from crossview.satellite.rasterize import fill_small_holes, median_grid

    rows = np.array([0, 0, 0, 1, 2, -1])
    cols = np.array([0, 0, 0, 1, 2, 0])
    z = np.array([1.0, 5.0, 2.0, 7.0, np.nan, 9.0])
    g, n = median_grid(rows, cols, z, (3, 3))
    assert g[0, 0] == 2.0 and g[1, 1] == 7.0 and np.isnan(g[2, 2]) and n[0, 0] == 3
    full = 0.1 * np.arange(25, dtype=np.float32).reshape(5, 5)      # a gentle slope
    holes = full.copy()
    holes[2, 2] = np.nan                      # an aliasing hole: closed
    holes[0:2, 3:5] = np.nan                  # a real gap at the corner: its corner cell stays
    f = fill_small_holes(holes)
    assert f[2, 2] == pytest.approx(1.3) and np.isnan(f[0, 4])      # median of its 7 neighbours
    # beside a roof edge a hole takes the surface most of its neighbours are on, not a
    # median of roof and ground that would grow the roof over the ground
    edge = np.zeros((5, 6), np.float32)
    edge[:, 3:] = 20.0
    edge[2, 2] = edge[2, 3] = np.nan
    f = fill_small_holes(edge)
    assert f[2, 2] == 0.0 and f[2, 3] == 20.0
    edge[1, 1] = edge[3, 1] = np.nan          # now 3 ground neighbours and 2 roof: left empty
    assert np.isnan(fill_small_holes(edge)[2, 2])


def _city(shape=(160, 160), seed=0):
    rng = np.random.default_rng(seed)
    z = np.full(shape, 200.0) + np.linspace(0, 3, shape[1])[None]
    for _ in range(8):
        r, c = rng.integers(10, shape[0] - 40, 2)
        z[r:r + rng.integers(12, 30), c:c + rng.integers(12, 30)] += rng.uniform(6, 30)
    return z


def test_coregistration_finds_a_known_shift():
    from crossview.satellite.coregister import apply_shift, estimate_shift

    z = _city()
    moved = apply_shift(z, 3.4, -2.2, 1.5)               # moved(r, c) = z(r + 2.2, c - 3.4) + 1.5
    s = estimate_shift(z, moved, 8)
    assert s.dx_cells == pytest.approx(-3.4, abs=0.25) and s.dy_cells == pytest.approx(2.2, abs=0.25)
    assert s.dz_m == pytest.approx(-1.5, abs=0.1)
    back = apply_shift(moved, s.dx_cells, s.dy_cells, s.dz_m)
    inner = np.s_[10:-10, 10:-10]
    assert np.nanmedian(np.abs(back - z)[inner]) < 0.1


def test_adaptive_fusion_beats_the_median_where_pairs_fail_at_edges():
    from crossview.satellite.fusion import adaptive_fusion, median_fusion

    z = _city()
    roof = z > 203.5
    guide = np.where(roof, 180.0, 60.0) + np.random.default_rng(3).normal(0, 3, z.shape)
    rng = np.random.default_rng(4)
    pairs = []
    for k in range(4):
        p = z + rng.normal(0, 0.3, z.shape)
        # each pair fattens roofs by two cells towards its own side, and has holes
        fat = np.roll(np.where(roof, z, 0), (2 * (k % 2) - 1) * 2, axis=k // 2)
        grow = (fat > 0) & ~roof
        p[grow] = fat[grow]
        p[rng.random(z.shape) < 0.15] = np.nan
        pairs.append(p)
    stack = np.stack(pairs).astype(np.float32)
    med = median_fusion(stack, 2)
    ada, support = adaptive_fusion(stack, guide, window_px=5, color_sigma=12.0, height_sigma_m=1.0)
    rmse = lambda e: float(np.sqrt(np.nanmean((e - z) ** 2)))  # noqa: E731
    assert rmse(ada) < 0.8 * rmse(med), (rmse(ada), rmse(med))
    assert np.isfinite(ada).mean() >= np.isfinite(med).mean() - 0.01
    assert support.max() == 4
    # no evidence anywhere near: nodata
    empty = stack.copy()
    empty[:, 50:70, 50:70] = np.nan
    a2, _ = adaptive_fusion(empty, guide, window_px=5)
    assert np.isnan(a2[57:63, 57:63]).all()


def test_occlusion_behind_a_tower():
    from affine import Affine

    from crossview.satellite.grid import Grid
    from crossview.satellite.orthophoto import occlusion_mask

    z = np.full((60, 60), 100.0, np.float32)
    z[25:35, 25:35] = 120.0                              # 20 m tower, 1 m cells
    grid = Grid(Affine(1.0, 0, 0, 0, -1.0, 60.0), 60, 60, 32617)
    rise = np.array([0.5, 0.0])                          # the satellite is to the east, 26.6 deg off nadir
    hid = occlusion_mask(z, grid, rise)
    # west of the tower, within 20 m * 0.5 = 10 m: hidden; east of it and on top: seen
    assert hid[28:32, 17:24].all() and not hid[28:32, :13].any()
    assert not hid[28:32, 36:].any() and not hid[25:35, 25:35].any()


def test_photo_consistency_keeps_the_height_the_images_agree_on():
    from scipy.ndimage import gaussian_filter

    from crossview.geometry.geodesy import lonlat_to_utm
    from crossview.satellite.consistency import reject_inconsistent
    from crossview.satellite.grid import Grid

    rpcs = [make_rpc(size=256, tilt=t) for t in ((0.05, -0.12), (-0.18, 0.06), (0.12, 0.15))]
    r0 = rpcs[0]
    epsg = 32617
    e0, n0 = lonlat_to_utm(r0.lon_off, r0.lat_off, epsg)
    tex = gaussian_filter(np.random.default_rng(0).normal(0, 1, (400, 400)), 1.0) * 300 + 1000

    def render(rpc):        # a flat textured ground at 200 m, seen through the RPC
        rows, cols = np.mgrid[0:256, 0:256]
        lon, lat = rpc.localize(cols.ravel().astype(float), rows.ravel().astype(float), 200.0)
        e, n = lonlat_to_utm(lon, lat, epsg)
        i = np.clip(((n0 + 100 - n) / 0.5).astype(int), 0, 399)
        j = np.clip(((e - (e0 - 100)) / 0.5).astype(int), 0, 399)
        return tex[i, j].reshape(256, 256).astype(np.float32)

    images = [render(r) for r in rpcs]
    grid = Grid.covering(e0 - 40, n0 - 40, e0 + 40, n0 + 40, 0.5, epsg)
    stack = np.full((3, *grid.shape), 200.0, np.float32)
    stack[1, 20:60, 20:60] = 212.0                      # one pair wrong over a block
    stack[:, 100:106, 100:106] = 208.0                   # every pair wrong on a small patch (a fattened edge)
    out, info = reject_inconsistent(stack, grid, images, rpcs, (190.0, 220.0), edge_radius=6)
    assert info["affine_camera_residual_px"] < 0.2        # this test RPC is strongly non-linear
    assert np.isnan(out[1, 25:55, 25:55]).mean() > 0.9          # the wrong pair is taken out there
    assert np.nanmedian(np.abs(out[[0, 2], 25:55, 25:55] - 200.0)) < 1e-3
    fixed = out[:, 101:105, 101:105]
    assert np.nanmedian(np.abs(fixed - 200.0)) < 0.5             # the neighbourhood's surface wins


@pytest.mark.parametrize("k", [1, 2, 5])
def test_median_fusion_is_the_nan_median_of_the_supported_cells(k):
    import warnings

    from crossview.satellite.fusion import median_fusion

    rng = np.random.default_rng(k)
    stack = rng.normal(200, 5, (k, 60, 70)).astype(np.float32)
    stack[rng.random(stack.shape) < 0.4] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        want = np.nanmedian(stack, axis=0).astype(np.float32)
    n = np.isfinite(stack).sum(axis=0)
    for support in (1, 2, 3):
        got = median_fusion(stack, support)
        w = want.copy()
        w[n < min(support, k)] = np.nan
        np.testing.assert_array_equal(got, w)

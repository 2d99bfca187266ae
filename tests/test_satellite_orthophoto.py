"""True orthophoto: each cell from the first view in preference order that sees it."""
import numpy as np

from crossview.geometry import rpc as rpc_module
from crossview.geometry.geodesy import lonlat_to_utm, utm_to_lonlat
from crossview.satellite import orthophoto
from crossview.satellite.grid import Grid
from crossview.satellite.orthophoto import OrthoView, occlusion_mask, rise_direction, true_ortho

from conftest import make_rpc

EPSG = 32617


def _scene():
    a = make_rpc(size=256, tilt=(0.0, -0.6))
    b = make_rpc(size=256, tilt=(0.0, 0.6))
    lon = a.lon_off + np.array([-0.6, 0.6]) * a.lon_scale
    lat = a.lat_off + np.array([-0.6, 0.6]) * a.lat_scale
    e, n = lonlat_to_utm(lon, lat, EPSG)
    grid = Grid.covering(e[0], n[0], e[1], n[1], 1.0, EPSG)
    dsm = np.full(grid.shape, a.height_off, np.float32)
    h, w = grid.shape
    dsm[h // 2 - 8:h // 2 + 8, w // 2 - 8:w // 2 + 8] += 25.0       # a block that hides the street beside it
    dsm[:3, :3] = np.nan
    cols = np.tile(np.arange(256, dtype=np.float32), (256, 1))
    # Each image holds its own column coordinate (view b's offset by 1000): bilinear samples are exact.
    views = [OrthoView(cols, a), OrthoView(cols + 1000.0, b)]
    return grid, dsm, views


def test_cells_take_the_first_view_that_sees_them_with_its_pixel():
    grid, dsm, views = _scene()
    pan, ms, used = true_ortho(dsm, grid, views, [0, 1])
    assert ms is None
    hmed = float(np.nanmedian(dsm))
    hidden_a = occlusion_mask(dsm, grid, rise_direction(views[0].rpc, grid, hmed))
    assert hidden_a.sum() > 50                                    # the block really hides cells from view a
    x, y = grid.cell_centres()
    lon, lat = utm_to_lonlat(x.ravel(), y.ravel(), EPSG)
    z = np.nan_to_num(dsm.ravel(), nan=hmed)
    col_a = views[0].rpc.project(lon, lat, z)[0].reshape(dsm.shape)
    col_b = views[1].rpc.project(lon, lat, z)[0].reshape(dsm.shape)
    inside_a = (col_a >= 0) & (col_a <= 255)
    a = np.isfinite(dsm) & ~hidden_a & inside_a
    assert (used[a] == 0).all()
    np.testing.assert_allclose(pan[a], col_a[a], atol=2e-2)
    b = np.isfinite(dsm) & hidden_a
    assert (used[b] == 1).all()
    np.testing.assert_allclose(pan[b], col_b[b] + 1000.0, atol=2e-2)
    assert np.isnan(pan[:3, :3]).all() and (used[:3, :3] == -1).all()


def test_sampling_and_projection_in_chunks_give_the_same_values(monkeypatch):
    grid, dsm, views = _scene()
    want = true_ortho(dsm, grid, views, [0, 1])
    monkeypatch.setattr(orthophoto, "_REMAP_WIDTH", 7)
    monkeypatch.setattr(orthophoto, "_REMAP_ROWS", 3)
    monkeypatch.setattr(rpc_module, "_CHUNK", 1000)
    got = true_ortho(dsm, grid, views, [0, 1])
    for g, w in zip(got, want):
        if w is not None:
            np.testing.assert_array_equal(g, w)

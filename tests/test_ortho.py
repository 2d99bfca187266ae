"""OrthoCamera against rasterio's own pixel <-> map conversions."""
import numpy as np
import pytest
from rasterio.transform import Affine, from_bounds, rowcol, xy

from crossview.geometry.ortho import OrthoCamera

# A UTM-like north-up grid, 0.3 m pixels, corner deliberately off the pixel lattice of the origin.
ORIGIN = (500_000.0, 4_200_000.0)
NORTH_UP = Affine(0.3, 0.0, 499_950.15, 0.0, -0.3, 4_200_040.35)
ROTATED = Affine.translation(499_950.0, 4_200_040.0) @ Affine.rotation(17.0) @ Affine.scale(0.3, -0.3)


@pytest.mark.parametrize("T", [NORTH_UP, ROTATED])
def test_cell_centre_lands_on_its_pixel(T):
    cam = OrthoCamera.from_raster_grid(T, 400, 300, ORIGIN)
    rows, cols = np.array([0, 37, 299]), np.array([0, 81, 399])
    X, Y = xy(T, rows, cols, offset="center")
    z = np.array([5.0, 12.5, -3.0])
    pts = np.column_stack([np.asarray(X) - ORIGIN[0], np.asarray(Y) - ORIGIN[1], z])
    px, depth = cam.project(pts)
    np.testing.assert_allclose(px, np.column_stack([cols, rows]), atol=1e-6)
    np.testing.assert_allclose(depth, cam.z_top - z)
    np.testing.assert_allclose(cam.unproject(px, z), pts, atol=1e-6)
    assert cam.in_image(px).all()


@pytest.mark.parametrize("T", [NORTH_UP, ROTATED])
def test_agrees_with_rasterio_rowcol(T):
    cam = OrthoCamera.from_raster_grid(T, 400, 300, ORIGIN)
    rng = np.random.default_rng(0)
    # Random map points inside the raster, generated through rasterio's corner convention.
    gc = rng.uniform(0, 400, 1000)
    gr = rng.uniform(0, 300, 1000)
    X, Y = T @ (gc, gr)
    rows, cols = rowcol(T, X, Y)
    px, _ = cam.project(np.column_stack([X - ORIGIN[0], Y - ORIGIN[1], np.zeros_like(X)]))
    # The pixel whose centre is nearest is the one whose footprint contains the point.
    np.testing.assert_array_equal(np.floor(px + 0.5).astype(int), np.column_stack([cols, rows]))
    np.testing.assert_allclose(px, np.column_stack([gc, gr]) - 0.5, atol=1e-6)


# rasterio 1.4's from_bounds still uses the Affine `*` operator that affine 3 deprecates.
@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")
def test_upsampled_keeps_footprint():
    cam = OrthoCamera.from_raster_grid(NORTH_UP, 400, 300, ORIGIN)
    up = cam.upsampled(4)
    assert (up.width, up.height) == (1600, 1200)
    np.testing.assert_allclose(up.footprint, cam.footprint, atol=1e-9)
    assert up.gsd == pytest.approx(cam.gsd / 4)

    # rasterio's grid over the same bounds with 4x the pixels.
    west, north = NORTH_UP @ (0, 0)
    east, south = NORTH_UP @ (400, 300)
    ref = from_bounds(west, south, east, north, 1600, 1200)
    assert np.allclose(tuple(up.transform)[:6], tuple(ref)[:6], rtol=0, atol=1e-9)

    # Original pixel centre (c, r) is the centre of the 4x4 block starting at (4c, 4r).
    p = cam.unproject(np.array([[81.0, 37.0]]), 0.0)
    px, _ = up.project(p)
    np.testing.assert_allclose(px, [[4 * 81 + 1.5, 4 * 37 + 1.5]], atol=1e-6)

    odd = cam.upsampled(2.5)
    np.testing.assert_allclose(odd.footprint, cam.footprint, atol=1e-9)
    assert (odd.width, odd.height) == (1000, 750)


def test_view_direction_gsd_and_gdal_tuple():
    cam = OrthoCamera.from_raster_grid(NORTH_UP.to_gdal(), 400, 300, ORIGIN, z_top=500.0)
    assert cam.transform == NORTH_UP
    np.testing.assert_array_equal(cam.view_direction, [0, 0, -1])
    assert cam.gsd == pytest.approx(0.3)
    assert OrthoCamera.from_raster_grid(ROTATED, 10, 10).gsd == pytest.approx(0.3)
    _, depth = cam.project(np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 10.0]]))
    assert depth[0] < depth[1]  # higher surfaces are seen first
    assert cam.in_image(np.array([[-0.5, -0.5], [399.5, 0], [399.49, 299.49]])).tolist() == [True, False, True]

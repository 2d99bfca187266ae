"""Hole filling of the fused DSM from the lowest surface around each hole."""
import numpy as np
import pytest

from crossview.satellite.inpaint import fill_from_lowest


def _block_beside_an_occlusion():
    rng = np.random.default_rng(0)
    z = 100 + rng.normal(0, 0.2, (60, 60)).astype(np.float32)    # ground, noisy
    z[20:40, 20:35] = 115.0                                       # a building
    truth = z.copy()
    z[20:40, 35:41] = np.nan        # the street east of it, hidden from one view of every pair
    z[22:26, 25:29] = np.nan        # a textureless patch on the roof
    return z, truth


def test_an_occluded_street_takes_the_ground_and_a_roof_hole_the_roof():
    z, truth = _block_beside_an_occlusion()
    f, filled = fill_from_lowest(z, 0.5)
    street = np.s_[20:40, 35:41]
    # the nearest height westward is the roof: the ground must still win
    assert np.all(np.abs(f[street] - 100) < 0.6), f[street].max()
    # the roof hole is enclosed by roof in every direction
    assert np.allclose(f[22:26, 25:29], 115.0)
    assert np.array_equal(filled, np.isnan(z))


def test_a_flat_noisy_hole_takes_the_plane_through_its_surroundings():
    rng = np.random.default_rng(1)
    z = (50 + rng.normal(0, 0.3, (41, 41))).astype(np.float32)
    z[15:26, 15:26] = np.nan
    f, _ = fill_from_lowest(z, 0.5)
    assert abs(np.median(f[15:26, 15:26]) - 50.0) < 0.15, np.median(f[15:26, 15:26])


def test_beside_a_step_the_fill_is_the_lowest_surface_not_its_lowest_sample():
    rng = np.random.default_rng(3)
    z = (50 + rng.normal(0, 0.3, (41, 41))).astype(np.float32)
    z[:, 26:] = 62.0                     # a roof east of the hole: no plane fits the rays
    z[15:26, 15:26] = np.nan
    f, _ = fill_from_lowest(z, 0.5)
    hole = f[15:26, 15:26]
    # the median of the rays within 1 m of the lowest, not their minimum (~0.5 m low)
    assert abs(np.median(hole) - 50.0) < 0.2 and hole.max() < 51.0, (np.median(hole), hole.max())


def test_a_ray_stops_at_a_one_cell_thick_line_of_heights():
    z = np.full((21, 21), np.nan, np.float32)
    z[:, 12] = 30.0                      # a thin line of heights east of the hole
    z[:, 0] = 30.0
    z[0, :] = 30.0
    z[20, :] = 30.0
    z[:, 14:] = 10.0                     # lower ground beyond the line
    f, filled = fill_from_lowest(z, 1.0, min_directions=8)
    # a knight's move from column 11 would land on column 13 (low ground) and jump the line
    assert filled[10, 11] and abs(f[10, 11] - 30.0) < 1e-3, f[10, 11]


def test_no_extrapolation_past_the_data_and_far_holes_stay_empty():
    z = np.full((50, 50), 10.0, np.float32)
    z[:, 30:] = np.nan                  # outside the images' footprint: only the west has heights
    f, filled = fill_from_lowest(z, 1.0)
    assert not filled.any() and np.isnan(f[:, 30:]).all()
    z = np.full((80, 80), 10.0, np.float32)
    z[10:70, 10:70] = np.nan
    f, filled = fill_from_lowest(z, 1.0, max_distance_m=20.0)
    assert np.isnan(f[40, 40])                   # the centre is 30 m from any height
    assert np.array_equal(np.isfinite(f), np.isfinite(z) | filled)
    f, filled = fill_from_lowest(z, 1.0, max_distance_m=100.0)
    assert filled[10:70, 10:70].all() and np.allclose(f, 10.0)


def test_bad_direction_count_is_refused():
    with pytest.raises(ValueError):
        fill_from_lowest(np.zeros((3, 3), np.float32), 1.0, min_directions=17)


def test_a_hole_on_a_slope_takes_the_slope_not_its_downhill_side():
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:100, 0:100]
    terrain = (0.2 * xx + 0.002 * (xx - 50) ** 2).astype(np.float32)     # a curved 20 % slope
    z = terrain + rng.normal(0, 0.2, terrain.shape).astype(np.float32)
    z[30:70, 30:70] = np.nan
    f, _ = fill_from_lowest(z, 1.0)
    err = (f - terrain)[30:70, 30:70]
    # the lowest ray alone is the downhill one: 3.5 m low on average here
    assert abs(err.mean()) < 0.5 and np.sqrt((err ** 2).mean()) < 1.0, (err.mean(), np.sqrt((err ** 2).mean()))

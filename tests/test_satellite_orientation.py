"""Pair ranking, RPC triangulation and bias correction (relative orientation)."""
import json

import numpy as np
import pytest

from crossview.config import PairRankingConfig
from crossview.satellite.pairs import ViewGeometry, rank_pairs, score_pair
from crossview.satellite.rpc_adjust import estimate_bias, gauge_residual, ground_jacobians, triangulate

from conftest import make_rpc


def _pair():
    return [make_rpc(tilt=(0.05, -0.12)), make_rpc(tilt=(-0.18, 0.06)), make_rpc(tilt=(0.1, 0.15))]


def _ground(n=400, seed=0):
    rng = np.random.default_rng(seed)
    r = make_rpc()
    lon = r.lon_off + rng.uniform(-0.6, 0.6, n) * r.lon_scale
    lat = r.lat_off + rng.uniform(-0.6, 0.6, n) * r.lat_scale
    h = r.height_off + rng.uniform(-40, 40, n)
    return lon, lat, h


def test_triangulation_recovers_ground_points():
    rpcs = _pair()
    lon, lat, h = _ground()
    obs = np.stack([np.stack(r.project(lon, lat, h), -1) for r in rpcs])
    obs[2, ::3] = np.nan                                  # not every image sees every point
    t = triangulate(rpcs, obs)
    assert np.max(np.abs(t.h - h)) < 1e-4 and np.max(np.abs(t.lon - lon)) < 1e-9
    assert np.nanmax(t.residual_px) < 1e-6 and t.n_views.min() == 2


def test_bias_correction_recovers_relative_shifts():
    rpcs = _pair()
    lon, lat, h = _ground(600, 1)
    shifts = [np.zeros(2), np.array([3.2, -1.7]), np.array([-2.5, 4.1])]
    rng = np.random.default_rng(2)
    obs = np.stack([np.stack(r.project(lon, lat, h), -1) + s + rng.normal(0, 0.1, (len(lon), 2))
                    for r, s in zip(rpcs, shifts)])
    obs[1, :20] += 40                                     # gross mismatches
    bc = estimate_bias(rpcs, obs, gauge="reference")
    assert bc.residual_before_px > 1.0 and bc.residual_after_px < 0.2
    # with the reference held, the shifts are recovered up to the gauge
    left, _ = gauge_residual([b - s for b, s in zip(bc.b, shifts)], ground_jacobians(rpcs, lon[0], lat[0], h[0]))
    assert np.abs(left).max() < 0.1
    mn = estimate_bias(rpcs, obs)                         # min-norm gauge: same fit, smaller corrections
    assert mn.residual_after_px < 0.2
    assert sum(np.sum(b ** 2) for b in mn.b) <= sum(np.sum(b ** 2) for b in bc.b) + 1e-6
    assert bc.n_inliers >= 560
    affine = estimate_bias(rpcs, obs, model="affine")
    assert affine.residual_after_px < 0.2


def test_pair_ranking_prefers_good_geometry_and_same_season():
    cfg = PairRankingConfig()
    v = [ViewGeometry("a", 10, 0, 50, 160, 0), ViewGeometry("b", 12, 180, 50, 160, 0),   # ~22 deg, same pass
         ViewGeometry("c", 11, 5, 50, 160, 0),                                           # ~1 deg: too narrow
         ViewGeometry("d", 12, 180, 25, 170, 900)]                                       # other season, years
    p_ab = score_pair(v[0], v[1], cfg)
    assert p_ab.intersection_deg == pytest.approx(22, abs=0.5) and p_ab.time_difference_days == 0
    ranked = rank_pairs(v, cfg)
    assert (ranked[0].left, ranked[0].right) in ((0, 1), (1, 2))
    names = {(r.left, r.right) for r in ranked}
    assert (0, 2) not in names                                                           # below the minimum angle
    ad = next(r for r in ranked if (r.left, r.right) == (0, 3))
    assert ad.score < p_ab.score * 0.2 and ad.sun_difference_deg == pytest.approx(25.4, abs=1)


def test_synthetic_views_tie_points_and_bias(synth_ws):
    """On the small city: tie points across the PAN views, and relative biases recovered
    against the truth (each image's bias minus the reference's)."""
    from crossview.io.raster import read_raster
    from crossview.io.rpc_files import read_rpc
    from crossview.satellite.tiepoints import tie_points, to_uint8

    root, _ = synth_ws
    pans = sorted((root / "inputs" / "satellite").glob("*_PAN.tif"))
    rpcs = [read_rpc(p) for p in pans]
    obs = tie_points([to_uint8(read_raster(p, bands=1).data) for p in pans])
    assert obs.shape[1] > 150
    bc = estimate_bias(rpcs, obs)
    # with the NCC sub-pixel refinement of the SIFT matches: 0.25 px here, 0.30 on medium
    assert bc.residual_before_px > 1.0 and bc.residual_after_px < 0.3, (bc.residual_before_px, bc.residual_after_px)
    truth = json.loads((root / "truth" / "satellite_views.json").read_text())["views"]
    true_b = [np.array(v["bias_px"]) for v in truth]
    # the corrections undo the carried biases up to the gauge (a common ground displacement)
    J = ground_jacobians(rpcs, rpcs[0].lon_off, rpcs[0].lat_off, rpcs[0].height_off)
    left, d = gauge_residual([b + tb for b, tb in zip(bc.b, true_b)], J)
    assert np.abs(left).max() < 0.3, left


def test_subpixel_refinement_finds_a_known_shift():
    from scipy.ndimage import gaussian_filter, shift

    from crossview.satellite.tiepoints import refine_subpixel

    rng = np.random.default_rng(0)
    a = gaussian_filter(rng.normal(0, 1, (200, 200)), 1.5) * 100 + 500
    b = shift(a, (0.37, -0.61), order=3, mode="nearest")           # b(y, x) = a(y - 0.37, x + 0.61)
    pts = rng.uniform(30, 170, (50, 2))
    guess = np.round(pts + np.array([-0.61, 0.37]))                # integer start, as after SIFT
    xy, ok = refine_subpixel(a, b, pts, guess)
    assert ok.mean() > 0.9
    err = xy[ok] - (pts[ok] + np.array([-0.61, 0.37]))
    assert np.abs(err).max() < 0.1, np.abs(err).max()


def test_real_pair_relative_orientation(shared_data):
    from crossview.io.raster import read_raster
    from crossview.io.rpc_files import read_rpc
    from crossview.satellite.tiepoints import tie_points, to_uint8

    paths = [shared_data / "s2p_pair" / f"img_0{i}.tif" for i in (1, 2)]
    rpcs = [read_rpc(p) for p in paths]
    obs = tie_points([to_uint8(read_raster(p, bands=1).data) for p in paths])
    assert obs.shape[1] > 200
    bc = estimate_bias(rpcs, obs)
    print(f"s2p pair: {bc.n_inliers} tie points, residual {bc.residual_before_px:.3f} -> {bc.residual_after_px:.3f} px")
    assert bc.residual_after_px < 0.3

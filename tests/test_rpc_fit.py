from __future__ import annotations

import numpy as np
import pytest

from crossview.geometry.geodesy import WGS84_A, WGS84_E2, meters_per_degree
from crossview.geometry.transforms import rotation_from_axis_angle
from crossview.synthetic.rpc_fit import RpcFit, _grid, fit_rpc

LON0, LAT0, H0 = -83.015, 40.0, 220.0
ALT = 600e3
SPEED = 7.56e3  # m/s, circular orbit at 600 km


def ecef(lon, lat, h):
    lam, phi = np.radians(lon), np.radians(lat)
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(phi) ** 2)
    return np.stack([(n + h) * np.cos(phi) * np.cos(lam), (n + h) * np.cos(phi) * np.sin(lam),
                     (n * (1 - WGS84_E2) + h) * np.sin(phi)], axis=-1)


def enu_basis(lon, lat):
    lam, phi = np.radians(lon), np.radians(lat)
    e = np.array([-np.sin(lam), np.cos(lam), 0.0])
    n = np.array([-np.sin(phi) * np.cos(lam), -np.sin(phi) * np.sin(lam), np.cos(phi)])
    u = np.array([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
    return e, n, u


def satellite_view(off_nadir_deg, azimuth_deg, yaw_deg, alt=ALT):
    """Satellite centre and camera axes (rows: x = columns, y = rows, z = optical axis)
    looking at the scene centre from `alt` metres up, `off_nadir_deg` away from the vertical."""
    e, n, u = enu_basis(LON0, LAT0)
    X0 = ecef(LON0, LAT0, H0)
    z_, a_ = np.radians(off_nadir_deg), np.radians(azimuth_deg)
    slant = alt / np.cos(z_)
    C = X0 + slant * (np.sin(z_) * np.sin(a_) * e + np.sin(z_) * np.cos(a_) * n + np.cos(z_) * u)
    zc = (X0 - C) / np.linalg.norm(X0 - C)
    east = e - (e @ zc) * zc
    xc = east / np.linalg.norm(east)
    xc = rotation_from_axis_angle(zc * np.radians(yaw_deg)) @ xc
    yc = np.cross(zc, xc)
    return C, np.stack([xc, yc, zc]), slant


def frame_camera(off_nadir_deg, azimuth_deg, gsd, size=2000, yaw_deg=12.0, alt=ALT):
    C, R, slant = satellite_view(off_nadir_deg, azimuth_deg, yaw_deg, alt)
    f = slant / gsd
    c0 = (size - 1) / 2

    def project(lon, lat, h):
        p = (ecef(lon, lat, h) - C) @ R.T
        return f * p[:, 0] / p[:, 2] + c0, f * p[:, 1] / p[:, 2] + c0

    return project


def pushbroom_camera(off_nadir_deg, azimuth_deg, gsd, size=2000, yaw_deg=-8.0,
                     drift_rad_s=(2e-5, -1e-5, 3e-5), line_offset_rad=2e-4):
    """One perspective line per row: the centre moves along the orbit and the attitude
    drifts slowly during the scan; the sensor line sits slightly off the optical axis."""
    C0, R0, slant = satellite_view(off_nadir_deg, azimuth_deg, yaw_deg)
    f = slant / gsd
    c0 = (size - 1) / 2
    v = R0[1] - (R0[1] @ R0[2]) * R0[2]  # fly along the row direction, across the line
    v = SPEED * v / np.linalg.norm(v)
    dt_line = gsd / SPEED
    w = np.asarray(drift_rad_s)
    rate = np.linalg.norm(w)
    k = w / rate
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])

    def axes(t):
        # Rodrigues about the fixed drift axis, for every time at once
        th = (rate * t)[:, None, None]
        rot = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)
        return np.einsum("nij,kj->nki", rot, R0)  # (n, 3 axes, 3)

    def project(lon, lat, h):
        X = ecef(lon, lat, h)
        t = np.zeros(len(X))
        for _ in range(8):
            R = axes(t)
            d = X - (C0 + t[:, None] * v)
            g = np.einsum("ni,ni->n", R[:, 1], d) - np.tan(line_offset_rad) * np.einsum("ni,ni->n", R[:, 2], d)
            dg = -(R[:, 1] - np.tan(line_offset_rad) * R[:, 2]) @ v
            t = t - g / dg
        R = axes(t)
        d = X - (C0 + t[:, None] * v)
        col = f * np.einsum("ni,ni->n", R[:, 0], d) / np.einsum("ni,ni->n", R[:, 2], d) + c0
        return col, t / dt_line + c0

    return project


def volume(half_m=300.0, h_lo=H0 - 30.0, h_hi=H0 + 120.0):
    mx, my = meters_per_degree(LAT0)
    return ((LON0 - half_m / mx, LON0 + half_m / mx), (LAT0 - half_m / my, LAT0 + half_m / my), (h_lo, h_hi))


CASES = [(2.0, 30.0, 0.3), (15.0, 200.0, 0.4), (30.0, 110.0, 0.5), (25.0, 300.0, 0.3)]


@pytest.mark.parametrize("off_nadir,azimuth,gsd", CASES)
def test_far_perspective_camera_fits_below_a_hundredth_of_a_pixel(off_nadir, azimuth, gsd):
    cam = frame_camera(off_nadir, azimuth, gsd)
    fit = fit_rpc(cam, *volume())
    assert isinstance(fit, RpcFit)
    assert fit.max_px < 0.01, fit
    assert fit.rms_px <= fit.max_px
    # the volume fills an image of the advertised size
    assert 1100 < 2 * fit.model.samp_scale < 2600


@pytest.mark.parametrize("off_nadir,azimuth,gsd", CASES)
def test_pushbroom_camera_fits_below_a_hundredth_of_a_pixel(off_nadir, azimuth, gsd):
    cam = pushbroom_camera(off_nadir, azimuth, gsd)
    fit = fit_rpc(cam, *volume())
    assert fit.max_px < 0.01, fit
    assert 1100 < 2 * fit.model.line_scale < 2600


def test_the_denominator_carries_a_close_perspective_camera():
    """From 2 km the perspective is far from polynomial: the rational part must do the work."""
    from crossview.geometry.rpc import _terms

    cam = frame_camera(25.0, 60.0, 0.05, alt=2e3)
    lon, lat, h = _grid(*volume(), 21, 9, staggered=False)
    col, row = cam(lon, lat, h)
    A = _terms(*((a - a.mean()) / np.ptp(a) for a in (lon, lat, h))).T
    poly_px = max(np.max(np.abs(A @ np.linalg.lstsq(A, y, rcond=None)[0] - y)) for y in (col, row))
    assert poly_px > 1.0
    fit = fit_rpc(cam, *volume())
    assert fit.max_px < 0.01, fit


def test_check_grid_is_denser_and_shares_no_node_with_the_fitting_grid():
    rng = volume()
    fit_pts = np.stack(_grid(*rng, 21, 9, staggered=False), axis=1)
    chk_pts = np.stack(_grid(*rng, 21, 9, staggered=True), axis=1)
    assert len(chk_pts) > len(fit_pts)
    scale = np.array([r[1] - r[0] for r in rng])
    from scipy.spatial import cKDTree

    d, _ = cKDTree(fit_pts / scale).query(chk_pts / scale)
    assert d.min() > 1e-3


def test_fitted_model_behaves_as_an_rpc_model():
    cam = pushbroom_camera(20.0, 45.0, 0.4)
    (lo0, lo1), (la0, la1), (h0, h1) = volume()
    fit = fit_rpc(cam, (lo0, lo1), (la0, la1), (h0, h1))
    m = fit.model
    assert m.line_den[0] == 1.0 and m.samp_den[0] == 1.0
    gen = np.random.default_rng(1)
    lon = gen.uniform(lo0, lo1, 500)
    lat = gen.uniform(la0, la1, 500)
    h = gen.uniform(h0, h1, 500)
    col, row = cam(lon, lat, h)
    # survives the GDAL metadata round trip and inverts through localize
    m2 = type(m).from_dict(m.to_dict())
    c2, r2 = m2.project(lon, lat, h)
    assert np.max(np.hypot(c2 - col, r2 - row)) < 0.01
    lon2, lat2 = m2.localize(col, row, h)
    mx, my = meters_per_degree(LAT0)
    assert np.max(np.hypot((lon2 - lon) * mx, (lat2 - lat) * my)) < 0.01 * 0.4


def test_an_rpc_is_recovered_from_itself():
    from conftest import make_rpc

    true = make_rpc()
    rng = ((true.lon_off - true.lon_scale, true.lon_off + true.lon_scale),
           (true.lat_off - true.lat_scale, true.lat_off + true.lat_scale),
           (true.height_off - true.height_scale, true.height_off + true.height_scale))
    fit = fit_rpc(true.project, *rng)
    assert fit.max_px < 1e-6


@pytest.mark.parametrize("bad", [dict(lon_range=(1.0, 1.0)), dict(n_h=3), dict(reg=-1.0)])
def test_invalid_arguments_are_rejected(bad):
    kw = dict(zip(("lon_range", "lat_range", "h_range"), volume()))
    kw.update(bad)
    with pytest.raises(ValueError):
        fit_rpc(frame_camera(10.0, 0.0, 0.4), **kw)


def test_non_finite_camera_output_is_rejected():
    def broken(lon, lat, h):
        col = np.zeros_like(lon)
        col[0] = np.nan
        return col, np.zeros_like(lon)

    with pytest.raises(ValueError, match="non-finite"):
        fit_rpc(broken, *volume())

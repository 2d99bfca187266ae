"""Geodesy against pyproj's own UTM zone query and geodesic distances."""
import numpy as np
import pytest
from pyproj import Geod
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

from crossview.geometry.geodesy import LocalFrame, lonlat_to_utm, meters_per_degree, utm_epsg, utm_to_lonlat


@pytest.mark.parametrize("lon,lat", [(-83.015, 40.0), (55.71, -21.23), (2.35, 48.85), (151.2, -33.9),
                                     (-179.9, 10.0), (179.9, -10.0), (139.7, 35.7)])
def test_zone_agrees_with_pyproj(lon, lat):
    infos = query_utm_crs_info(datum_name="WGS 84",
                               area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    codes = {int(i.code) for i in infos if i.name.startswith("WGS 84 / UTM zone")}
    assert utm_epsg(lon, lat) in codes


def test_norway_exception():
    # pyproj's areas of use ignore the 32V widening; the standard has it
    assert utm_epsg(5.0, 60.0) == 32632


def test_meters_per_degree_against_geodesic():
    g = Geod(ellps="WGS84")
    for lat in (0.0, 40.0, -21.2, 60.0):
        mx, my = meters_per_degree(lat)
        _, _, dx = g.inv(10.0, lat, 10.001, lat)
        _, _, dy = g.inv(10.0, lat - 0.0005, 10.0, lat + 0.0005)
        assert mx * 0.001 == pytest.approx(dx, rel=1e-6)
        assert my * 0.001 == pytest.approx(dy, rel=1e-6)


def test_utm_round_trip_and_distances():
    lon = np.array([-83.02, -83.01, -83.0])
    lat = np.array([40.0, 40.005, 40.01])
    epsg = utm_epsg(-83.01, 40.0)
    e, n = lonlat_to_utm(lon, lat, epsg)
    lo2, la2 = utm_to_lonlat(e, n, epsg)
    np.testing.assert_allclose(lo2, lon, atol=1e-10)
    np.testing.assert_allclose(la2, lat, atol=1e-10)
    # UTM distance near the centre of a zone matches the geodesic to the scale factor (~0.9996..1.0004)
    _, _, d = Geod(ellps="WGS84").inv(lon[0], lat[0], lon[2], lat[2])
    assert np.hypot(e[2] - e[0], n[2] - n[0]) == pytest.approx(d, rel=1e-3)


def test_local_frame_keeps_millimetres(tmp_path):
    f = LocalFrame.around(-83.015, 40.0, 220.4)
    assert f.epsg == 32617
    xyz = f.lonlath_to_local(np.array([-83.015]), np.array([40.0]), np.array([220.4]))
    assert np.all(np.abs(xyz[0, :2]) < 100) and abs(xyz[0, 2] - 0.4) < 1e-9
    lon, lat, h = f.local_to_lonlath(xyz + np.array([0.001, 0.0, 0.0]))
    back = f.lonlath_to_local(lon, lat, h)
    np.testing.assert_allclose(back - xyz, [[0.001, 0.0, 0.0]], atol=1e-6)
    f.save(tmp_path / "offset.json")
    assert LocalFrame.load(tmp_path / "offset.json") == f
    # float32 meshes stay exact to a millimetre in the local frame, not in raw UTM
    utm = f.local_to_utm(xyz)
    assert abs(np.float32(utm[0, 1]) - utm[0, 1]) > 1e-3
    assert abs(np.float32(xyz[0, 1] + 0.001) - (xyz[0, 1] + 0.001)) < 1e-5

"""RPC camera against GDAL's RPC transformer (rasterio.transform.RPCTransformer).

GDAL puts pixel corners at integers; crossview (like RPC00B and OpenCV) puts pixel
centres there, so GDAL's (col, row) = ours + 0.5 — asserted, not assumed.
"""
import numpy as np
import pytest
import rasterio
from rasterio.transform import RPCTransformer

from crossview.errors import InputError
from crossview.geometry.rpc import RPCModel
from crossview.io.rpc_files import parse_dg_xml, parse_rpb, parse_rpc_txt, read_rpc, write_rpc_txt

from conftest import make_rpc, write_rpc_tiff


def _compare_with_gdal(model: RPCModel, rpcs, width, height, h0, h_range):
    rng = np.random.default_rng(1)
    n = 2000
    col = rng.uniform(0, width - 1, n)
    row = rng.uniform(0, height - 1, n)
    h = rng.uniform(h0 - h_range, h0 + h_range, n)
    lon, lat = model.localize(col, row, h)
    gdal = RPCTransformer(rpcs, RPC_PIXEL_ERROR_THRESHOLD=1e-7)
    # projection: ours vs GDAL at the same ground points
    grow, gcol = gdal.rowcol(lon, lat, zs=h, op=lambda a: a)
    assert np.max(np.abs(np.asarray(gcol) - 0.5 - col)) < 0.01
    assert np.max(np.abs(np.asarray(grow) - 0.5 - row)) < 0.01
    # localisation: GDAL's ground point for the same pixel, measured in pixels of our projection
    glon, glat = gdal.xy(row + 0.5, col + 0.5, zs=h, offset="ul")
    c2, r2 = model.project(np.asarray(glon), np.asarray(glat), h)
    assert np.max(np.abs(c2 - col)) < 0.01
    assert np.max(np.abs(r2 - row)) < 0.01
    # and our own round trip is exact
    c3, r3 = model.project(lon, lat, h)
    assert np.max(np.abs(c3 - col)) < 1e-6 and np.max(np.abs(r3 - row)) < 1e-6


def test_real_pair_matches_gdal(shared_data):
    for name in ("img_01.tif", "img_02.tif"):
        path = shared_data / "s2p_pair" / name
        model = read_rpc(path)
        with rasterio.open(path) as src:
            _compare_with_gdal(model, src.rpcs, src.width, src.height, model.height_off, 300.0)


def test_synthetic_rpc_matches_gdal(tmp_path):
    path = write_rpc_tiff(tmp_path / "a.tif")
    model = read_rpc(path)
    with rasterio.open(path) as src:
        _compare_with_gdal(model, src.rpcs, src.width, src.height, model.height_off, 90.0)


def test_bias_is_inverted_by_localize():
    m = make_rpc().with_bias(np.array([[1.0, 0.001], [-0.002, 1.0]]), np.array([2.5, -1.25]))
    col, row = np.array([10.0, 300.0]), np.array([50.0, 400.0])
    lon, lat = m.localize(col, row, 220.0)
    c, r = m.project(lon, lat, 220.0)
    np.testing.assert_allclose(c, col, atol=1e-7)
    np.testing.assert_allclose(r, row, atol=1e-7)
    # the shift moves the projection by exactly b
    p = make_rpc()
    c0, r0 = p.project(lon, lat, 220.0)
    c1, r1 = p.with_bias(b=np.array([3.0, -2.0])).project(lon, lat, 220.0)
    np.testing.assert_allclose(c1 - c0, 3.0)
    np.testing.assert_allclose(r1 - r0, -2.0)


def test_view_angles_and_gsd():
    m = make_rpc(gsd=0.5, tilt=(0.0, 0.0))
    zen, _ = m.view_direction(255.5, 255.5)
    assert zen < 0.5
    assert m.gsd_m(255.5, 255.5) == pytest.approx(0.5, rel=0.02)
    tilted = make_rpc(tilt=(0.2, 0.0))
    zen, az = tilted.view_direction(255.5, 255.5)
    # col grows east: a point higher up appears further east -> the satellite is to the west
    assert zen == pytest.approx(np.degrees(np.arctan(0.2)), abs=0.5)
    assert az == pytest.approx(270.0, abs=2.0)


def _rpb_text(d):
    def coef(k):
        return "(\n" + ",\n".join(f"\t\t\t{float(v):+.15e}" for v in d[k].split()) + ");"
    return f"""satId = "WV02";
bandId = "P";
SpecId = "RPC00B";
BEGIN_GROUP = IMAGE
\terrBias = 1.0;
\terrRand = 0.1;
\tlineOffset = {d['LINE_OFF']};
\tsampOffset = {d['SAMP_OFF']};
\tlatOffset = {d['LAT_OFF']};
\tlongOffset = {d['LONG_OFF']};
\theightOffset = {d['HEIGHT_OFF']};
\tlineScale = {d['LINE_SCALE']};
\tsampScale = {d['SAMP_SCALE']};
\tlatScale = {d['LAT_SCALE']};
\tlongScale = {d['LONG_SCALE']};
\theightScale = {d['HEIGHT_SCALE']};
\tlineNumCoef = {coef('LINE_NUM_COEFF')}
\tlineDenCoef = {coef('LINE_DEN_COEFF')}
\tsampNumCoef = {coef('SAMP_NUM_COEFF')}
\tsampDenCoef = {coef('SAMP_DEN_COEFF')}
END_GROUP = IMAGE
END;
"""


def _xml_text(d):
    lst = lambda k, tag: f"<{tag}List><{tag}>{d[k]}</{tag}></{tag}List>"
    return f"""<?xml version="1.0"?><isd><RPB><SATID>WV02</SATID><IMAGE>
<LINEOFFSET>{d['LINE_OFF']}</LINEOFFSET><SAMPOFFSET>{d['SAMP_OFF']}</SAMPOFFSET>
<LATOFFSET>{d['LAT_OFF']}</LATOFFSET><LONGOFFSET>{d['LONG_OFF']}</LONGOFFSET>
<HEIGHTOFFSET>{d['HEIGHT_OFF']}</HEIGHTOFFSET><LINESCALE>{d['LINE_SCALE']}</LINESCALE>
<SAMPSCALE>{d['SAMP_SCALE']}</SAMPSCALE><LATSCALE>{d['LAT_SCALE']}</LATSCALE>
<LONGSCALE>{d['LONG_SCALE']}</LONGSCALE><HEIGHTSCALE>{d['HEIGHT_SCALE']}</HEIGHTSCALE>
{lst('LINE_NUM_COEFF', 'LINENUMCOEF')}{lst('LINE_DEN_COEFF', 'LINEDENCOEF')}
{lst('SAMP_NUM_COEFF', 'SAMPNUMCOEF')}{lst('SAMP_DEN_COEFF', 'SAMPDENCOEF')}
</IMAGE></RPB></isd>"""


@pytest.mark.parametrize("kind", ["rpb", "txt", "xml"])
def test_sidecars_give_the_same_model(tmp_path, kind):
    rpc = make_rpc()
    img = write_rpc_tiff(tmp_path / "IMG.tif", with_rpc=False)
    d = rpc.to_dict()
    if kind == "rpb":
        (tmp_path / "IMG.RPB").write_text(_rpb_text(d))
    elif kind == "txt":
        write_rpc_txt(tmp_path / "IMG_RPC.TXT", rpc)
    else:
        (tmp_path / "IMG.XML").write_text(_xml_text(d))
    got = read_rpc(img)
    lon, lat = np.array([-83.015, -83.0149]), np.array([40.0, 40.0002])
    np.testing.assert_allclose(np.array(got.project(lon, lat, 230.0)), np.array(rpc.project(lon, lat, 230.0)),
                               atol=1e-9)


def test_gdal_reads_our_rpc_txt_sidecar(tmp_path):
    """Independent check of the sidecar writer: GDAL itself picks up `_RPC.TXT`."""
    rpc = make_rpc()
    img = write_rpc_tiff(tmp_path / "scene.tif", with_rpc=False)
    write_rpc_txt(tmp_path / "scene_RPC.TXT", rpc)
    with rasterio.open(img) as src:
        assert src.rpcs is not None
        assert src.rpcs.line_off == pytest.approx(rpc.line_off)


def test_parsers_tolerate_their_formats():
    d = make_rpc().to_dict()
    assert parse_rpb(_rpb_text(d))["LINE_NUM_COEFF"].count(" ") == 19
    assert set(parse_dg_xml(_xml_text(d))) == set(d)
    assert parse_rpc_txt("LINE_OFF: 12.5 pixels\nLINE_NUM_COEFF_2: 3\nLINE_NUM_COEFF_1: 1\n") == {
        "LINE_OFF": "12.5", "LINE_NUM_COEFF": "1 3"}


def test_tiff_without_rpc_is_an_input_error(tmp_path):
    img = write_rpc_tiff(tmp_path / "plain.tif", with_rpc=False)
    with pytest.raises(InputError, match="no RPC metadata") as e:
        read_rpc(img)
    assert e.value.path == img


def test_broken_rpc_is_an_input_error(tmp_path):
    img = write_rpc_tiff(tmp_path / "b.tif", with_rpc=False)
    (tmp_path / "b_RPC.TXT").write_text("LINE_OFF: 1\nSAMP_OFF: 2\n")
    with pytest.raises(InputError, match="invalid RPC"):
        read_rpc(img)

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from affine import Affine
from PIL import Image

import crossview.io.raster as raster_mod
from crossview.errors import InputError
from crossview.geometry.rpc import RPCModel
from crossview.io.raster import (Raster, grid_for_bounds, read_raster, read_window, write_png_quicklook,
                                 write_raster)
from conftest import make_rpc

T = Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 4400000.0)


def _dsm(rows=600, cols=700, bands=2) -> Raster:
    rng = np.random.default_rng(0)
    data = rng.normal(200, 10, (bands, rows, cols)).astype(np.float32)
    data[:, :20, :30] = -9999.0
    return Raster(data, T, "EPSG:32617", -9999.0, tuple(f"b{i}" for i in range(bands)), {"PRODUCT": "dsm"})


def test_round_trip_keeps_data_and_georeferencing(tmp_path):
    r = _dsm()
    out = write_raster(tmp_path / "dsm.tif", r)
    back = read_raster(out)
    assert back.data.dtype == np.float32 and np.array_equal(back.data, r.data)
    assert back.transform == T
    assert back.crs == "EPSG:32617"
    assert back.nodata == -9999.0
    assert back.band_names == ("b0", "b1")
    assert back.tags == {"PRODUCT": "dsm"}
    assert back.bounds == (500000.0, 4400000.0 - 300.0, 500000.0 + 350.0, 4400000.0)
    # rasterio, independently of our reader
    with rasterio.open(out) as src:
        assert src.crs.to_epsg() == 32617 and src.nodata == -9999.0
        assert src.descriptions == ("b0", "b1")
        assert np.array_equal(src.read(2), r.data[1])


def test_single_band_and_band_selection(tmp_path):
    img = np.arange(300 * 200, dtype=np.uint16).reshape(300, 200)
    write_raster(tmp_path / "a.tif", Raster(img, T, "EPSG:32617"))
    back = read_raster(tmp_path / "a.tif")
    assert back.data.shape == (300, 200) and back.count == 1 and back.nodata is None
    assert back.band_names is None and np.array_equal(back.data, img)
    r = _dsm(rows=64, cols=64, bands=3)
    write_raster(tmp_path / "b.tif", r)
    assert read_raster(tmp_path / "b.tif", bands=2).data.shape == (64, 64)
    two = read_raster(tmp_path / "b.tif", bands=[3, 1])
    assert np.array_equal(two.data, r.data[[2, 0]]) and two.band_names == ("b2", "b0")


def test_file_is_a_cloud_optimized_geotiff(tmp_path):
    out = write_raster(tmp_path / "dsm.tif", _dsm(1200, 1300, 1))
    with rasterio.open(out) as src:
        prof = src.profile
        assert prof["tiled"] and prof["blockxsize"] == 512 and prof["compress"] == "deflate"
        assert src.overviews(1) == [2, 4]
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        # What GDAL's validate_cloud_optimized_geotiff.py checks: every IFD comes
        # before any image data, and overview data comes before full-resolution data.
        ifd = [int(src.get_tag_item("IFD_OFFSET", "TIFF", bidx=1, ovr=o)) for o in (None, 0, 1)]
        data = [int(src.get_tag_item("BLOCK_OFFSET_0_0", "TIFF", bidx=1, ovr=o)) for o in (None, 0, 1)]
    assert ifd == sorted(ifd) and max(ifd) < min(data)
    assert data[2] < data[1] < data[0]
    head = out.read_bytes()[:400]
    assert b"LAYOUT=IFDS_BEFORE_DATA" in head


def test_plain_gtiff_is_tiled_with_overviews(tmp_path):
    out = write_raster(tmp_path / "a.tif", _dsm(1200, 1300, 1), cog=False)
    with rasterio.open(out) as src:
        assert src.profile["tiled"] and src.overviews(1) == [2, 4]
        assert "LAYOUT" not in src.tags(ns="IMAGE_STRUCTURE")


@pytest.mark.parametrize("cog", [True, False])
def test_rpc_tags_survive(tmp_path, cog):
    model = make_rpc(size=600)
    out = write_raster(tmp_path / "img.tif", Raster(np.zeros((600, 600), np.uint16), Affine.identity()),
                       rpc=model, cog=cog)
    assert not list(tmp_path.glob("*.RPB")) and not list(tmp_path.glob("*.aux.xml"))
    with rasterio.open(out) as src:
        rpcs = src.rpcs
        assert rpcs is not None
        assert rpcs.line_off == pytest.approx(model.line_off) and rpcs.long_scale == pytest.approx(model.lon_scale)
        assert np.allclose(rpcs.samp_num_coeff, model.samp_num, rtol=1e-14, atol=0)
        back = RPCModel.from_dict(src.tags(ns="RPC"))
    lon = model.lon_off + np.linspace(-1, 1, 7) * model.lon_scale * 0.8
    lat = model.lat_off + np.linspace(1, -1, 7) * model.lat_scale * 0.8
    h = model.height_off + np.linspace(-50, 50, 7)
    assert np.allclose(np.stack(back.project(lon, lat, h)), np.stack(model.project(lon, lat, h)), atol=1e-9)


def test_pixel_convention_is_centre_based():
    r = Raster(np.zeros((10, 20), np.float32), T)
    x, y = r.xy_of(0, 0)
    assert (x, y) == (500000.25, 4399999.75)
    c, rr = r.colrow_of(500000.0, 4400000.0)  # top-left corner of the top-left cell
    assert (c, rr) == (-0.5, -0.5)
    cols, rows = np.array([0.0, 3.25, 19.0]), np.array([0.0, 7.5, 9.0])
    assert np.allclose(np.stack(r.colrow_of(*r.xy_of(cols, rows))), np.stack([cols, rows]))
    assert r.shape == (10, 20)


def test_valid_mask_uses_nodata_and_nan():
    d = np.ones((2, 3, 3), np.float32)
    d[:, 0, 0] = -1  # nodata in every band: invalid
    d[0, 1, 1] = -1  # nodata in one band only: still valid, as GDAL's dataset mask
    d[:, 2, 2] = np.nan
    m = Raster(d, T, nodata=-1).valid_mask()
    assert m.sum() == 7 and not m[0, 0] and m[1, 1] and not m[2, 2]


def test_grid_for_bounds_snaps_to_gsd():
    t, w, h = grid_for_bounds(500000.3, 4399700.2, 500349.6, 4399999.9, 0.5)
    assert (t.c, t.f, t.a, t.e) == (500000.0, 4400000.0, 0.5, -0.5)
    assert (w, h) == (700, 600)
    # bounds already on the lattice gain no extra cell
    t, w, h = grid_for_bounds(10.0, 20.0, 13.0, 23.0, 0.1)
    assert (w, h) == (30, 30) and t.c == 10.0 and t.f == pytest.approx(23.0)


def test_read_window_fills_outside_with_nodata(tmp_path):
    r = _dsm(100, 120, 1)
    write_raster(tmp_path / "a.tif", r)
    w = read_window(tmp_path / "a.tif", 110, -5, 20, 10)
    assert w.data.shape == (10, 20) and w.band_names == ("b0",)
    assert np.array_equal(w.data[5:, :10], r.data[0, :5, 110:])
    assert np.all(w.data[:5] == -9999) and np.all(w.data[:, 10:] == -9999)
    assert w.transform == T @ Affine.translation(110, -5)
    inner = read_raster(tmp_path / "a.tif", window=(10, 20, 30, 40))
    assert np.array_equal(inner.data, r.data[0, 20:60, 10:40]) and inner.transform == T @ Affine.translation(10, 20)


def test_unreadable_files_are_input_errors(tmp_path):
    out = write_raster(tmp_path / "dsm.tif", _dsm(600, 700, 1))
    blob = out.read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(InputError, match="not a readable raster") as e:
        read_raster(cut)
    assert e.value.path == cut and "cut.tif" in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "empty.tif").write_bytes(b"")
    with pytest.raises(InputError, match="empty file"):
        read_raster(tmp_path / "empty.tif")
    with pytest.raises(InputError, match="no such file"):
        read_raster(tmp_path / "missing.tif")
    (tmp_path / "junk.tif").write_bytes(b"II*\x00" + b"\x00" * 50)
    with pytest.raises(InputError, match="not a readable raster"):
        read_raster(tmp_path / "junk.tif")


def test_interrupted_write_leaves_nothing_under_the_final_name(tmp_path, monkeypatch):
    def dies_half_way(src, dst, **kw):
        with open(dst, "wb") as f:
            f.write(b"II*\x00" + b"\x00" * 1000)
        raise RuntimeError("killed")

    monkeypatch.setattr(raster_mod.rio_shutil, "copy", dies_half_way)
    with pytest.raises(RuntimeError, match="killed"):
        write_raster(tmp_path / "new.tif", _dsm(64, 64, 1))
    assert list(tmp_path.iterdir()) == []
    # An older complete file keeps its content.
    monkeypatch.undo()
    old = write_raster(tmp_path / "old.tif", _dsm(64, 64, 1))
    before = old.read_bytes()
    monkeypatch.setattr(raster_mod.rio_shutil, "copy", dies_half_way)
    with pytest.raises(RuntimeError):
        write_raster(old, _dsm(64, 64, 2))
    assert old.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["old.tif"]


def test_quicklook_png(tmp_path):
    d = np.linspace(0, 100, 50 * 40, dtype=np.float32).reshape(50, 40)
    d[0, 0] = -9999
    d[1, 1] = np.nan
    out = write_png_quicklook(tmp_path / "q.png", Raster(d, T, nodata=-9999), cmap="viridis")
    im = np.asarray(Image.open(out))
    assert im.shape == (50, 40, 4) and im.dtype == np.uint8
    assert im[0, 0, 3] == 0 and im[1, 1, 3] == 0 and np.all(im[2:, :, 3] == 255)
    g = np.asarray(Image.open(write_png_quicklook(tmp_path / "g.png", d, vmin=0, vmax=100, nodata=-9999)))
    assert g[-1, -1, 0] == 255 and g[0, 1, 0] == 0  # explicit limits, gray
    rgb = np.stack([d, d * 0, 100 - d])
    c = np.asarray(Image.open(write_png_quicklook(tmp_path / "c.png", rgb, nodata=-9999)))
    assert c.shape == (50, 40, 4) and c[-1, -1, 0] == 255 and c[-1, -1, 2] == 0
    assert [p.name for p in sorted(tmp_path.iterdir())] == ["c.png", "g.png", "q.png"]


def test_quicklook_of_a_large_raster_is_decimated_to_fit(tmp_path):
    d = np.arange(90 * 50, dtype=np.float32).reshape(90, 50)
    d[6, 9] = np.nan                               # a kept cell (step 3): transparent in the preview
    im = np.asarray(Image.open(write_png_quicklook(tmp_path / "q.png", d, vmin=0, vmax=4500, max_side=40)))
    assert im.shape == (30, 17, 4)                 # step 3 along both axes
    assert im[2, 3, 3] == 0 and im[2, 2, 3] == 255
    full = np.asarray(Image.open(write_png_quicklook(tmp_path / "f.png", d, vmin=0, vmax=4500, max_side=None)))
    assert full.shape == (90, 50, 4)
    np.testing.assert_array_equal(im[..., :3], full[::3, ::3, :3])


@pytest.mark.parametrize("cog", [True, False])
def test_threaded_compression_writes_the_same_bytes(tmp_path, cog):
    rng = np.random.default_rng(5)
    data = np.cumsum(rng.normal(0, 0.2, (3, 1100, 900)), axis=2).astype(np.float32)
    r = Raster(data, Affine(0.5, 0, 500000.0, 0, -0.5, 4400000.0), "EPSG:32617", float("nan"), ("a", "b", "c"))
    paths = [write_raster(tmp_path / f"r{i}.tif", r, cog=cog) for i in range(3)]
    blobs = [p.read_bytes() for p in paths]
    assert blobs[0] == blobs[1] == blobs[2]
    np.testing.assert_array_equal(read_raster(paths[0]).data, data)


def test_read_heights_leaves_out_the_masked_cells(tmp_path):
    from crossview.io.raster import read_heights

    t = Affine(0.5, 0, 500000, 0, -0.5, 4100000)
    z = np.arange(12, dtype=np.float32).reshape(3, 4)
    z[0, 0] = -9999
    write_raster(tmp_path / "dsm.tif", Raster(z, t, "EPSG:32617", -9999, ("height",)))
    m = np.zeros((3, 4), np.uint8)
    m[1, 2] = 1
    write_raster(tmp_path / "mask.tif", Raster(m, t, "EPSG:32617", None, ("filled",)))
    h, r = read_heights(tmp_path / "dsm.tif", tmp_path / "mask.tif")
    assert np.isnan(h[0, 0]) and np.isnan(h[1, 2]) and np.isfinite(h).sum() == 10 and r.shape == (3, 4)
    h, _ = read_heights(tmp_path / "dsm.tif", tmp_path / "absent.tif")     # no mask: every height
    assert np.isfinite(h).sum() == 11
    write_raster(tmp_path / "other.tif", Raster(np.zeros((2, 2), np.uint8), t, "EPSG:32617", None))
    with pytest.raises(InputError, match="other.tif"):
        read_heights(tmp_path / "dsm.tif", tmp_path / "other.tif")
    write_raster(tmp_path / "utm18.tif", Raster(m, t, "EPSG:32618", None))      # same grid, other zone
    with pytest.raises(InputError, match="CRS"):
        read_heights(tmp_path / "dsm.tif", tmp_path / "utm18.tif")
    # a DSM that says it was filled cannot be read as measured without its mask
    from crossview.io.raster import FILLED_CELLS_TAG
    write_raster(tmp_path / "filled.tif", Raster(z, t, "EPSG:32617", -9999, ("height",), {FILLED_CELLS_TAG: "1"}))
    with pytest.raises(InputError, match="absent.tif"):
        read_heights(tmp_path / "filled.tif", tmp_path / "absent.tif")
    assert np.isfinite(read_heights(tmp_path / "filled.tif")[0]).sum() == 11          # all heights asked for

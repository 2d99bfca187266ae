"""`crossview satellite` end to end on the small city, and its bad-input behaviour."""
import json
import os
import shutil

import numpy as np

from conftest import make_rpc, run_cli, write_rpc_tiff


def _link_inputs(src, dst):
    for p in (src / "inputs" / "satellite").iterdir():
        q = dst / "inputs" / "satellite" / p.name
        q.parent.mkdir(parents=True, exist_ok=True)
        os.link(p, q)
    shutil.copytree(src / "truth", dst / "truth")


def test_satellite_stage_on_the_small_city(synth_ws, tmp_path):
    import rasterio

    root, _ = synth_ws
    ws = tmp_path / "ws"
    _link_inputs(root, ws)
    bad = ws / "inputs" / "satellite" / "broken_PAN.tif"
    bad.write_bytes(b"II*\x00garbage")                         # a corrupt image among good ones
    r = run_cli("satellite", ws, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    sat = ws / "satellite"
    for name in ("dsm.tif", "dsm_fill_mask.tif", "dsm_median.tif", "ortho.tif", "pan_ortho.tif", "ndvi.tif", "cloud.las", "pairs.json",
                 "pair_00/dsm.tif", "pair_00/cloud.las", "report.json", "dsm.png", "ortho.png"):
        assert (sat / name).exists(), name
    with rasterio.open(sat / "dsm.tif") as d, rasterio.open(sat / "ortho.tif") as o:
        assert d.crs.to_epsg() == 32617 and d.overviews(1) is not None
        assert o.count == 4 and o.descriptions == ("R", "G", "B", "NIR")
    pairs = json.loads((sat / "pairs.json").read_text())
    assert "broken_PAN.tif" in pairs["dropped_images"]
    assert len(pairs["selected"]) >= 2 and pairs["tie_residual_after_px"] < 0.3 < pairs["tie_residual_before_px"]
    rep = json.loads((sat / "report.json").read_text())
    assert rep["counts"]["disparity_evaluations"] > 0 and "dense_matching" in rep["timings_s"]
    assert run_cli("evaluate", ws).returncode == 0
    m = json.loads((ws / "evaluation" / "metrics.json").read_text())["satellite"]
    # the independent left-right check trades cells for blunders: 3.10 m / 54.8 % within 1 m
    # with the check read from one summed volume, 2.57 m / 49.3 % with it
    assert m["measured_completeness"] > 0.45 and m["measured_rmse_m"] < 2.9, m
    assert -0.2 < m["fusion_gain_vs_median_same_cells"] < 0.2 and -0.2 < m["fusion_gain_vs_best_pair_same_cells"] < 0.3, m
    # the holes filled from the lowest surface around them: most are occluded ground
    assert m["dsm_median_abs_m"] < 0.4 and m["completeness"] > m["measured_completeness"] + 0.15, m
    assert m["coverage"] > 0.95 and m["dsm_rmse_m"] < 1.5 * m["measured_rmse_m"], m
    # the cloud holds the measured cells only
    with rasterio.open(sat / "dsm_fill_mask.tif") as f, rasterio.open(sat / "dsm.tif") as d:
        n_measured = int((np.isfinite(d.read(1)) & (f.read(1) == 0)).sum())
    assert rep["counts"]["cloud_points"] == n_measured and rep["counts"]["dsm_cells_filled"] > 0
    ndvi = rasterio.open(sat / "ndvi.tif").read(1)
    assert np.nanmax(ndvi) > 0.5 and np.nanmin(ndvi) < 0.2         # trees and roofs both there


def test_two_images_that_do_not_overlap_exit_2(tmp_path):
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    write_rpc_tiff(d / "a.tif", make_rpc(lon0=-83.0, tilt=(0.1, -0.1)), size=256)
    write_rpc_tiff(d / "b.tif", make_rpc(lon0=-82.0, tilt=(-0.2, 0.1)), size=256)
    r = run_cli("satellite", tmp_path / "ws")
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "no usable stereo pair" in line and "overlap" in line
    assert not (tmp_path / "ws" / "satellite").exists() or not any((tmp_path / "ws" / "satellite").iterdir())


def test_one_usable_image_exit_2(tmp_path):
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    write_rpc_tiff(d / "a.tif", make_rpc(), size=256)
    write_rpc_tiff(d / "b.tif", make_rpc(), size=256, with_rpc=False)
    r = run_cli("satellite", tmp_path / "ws")
    assert r.returncode == 2
    assert "fewer than two usable images" in r.stderr and "b.tif" in r.stderr


def test_real_pleiades_pair_end_to_end(shared_data, tmp_path):
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    for p in (shared_data / "s2p_pair").glob("*.tif"):
        shutil.copy(p, d / p.name)
    r = run_cli("satellite", tmp_path / "ws", timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    sat = tmp_path / "ws" / "satellite"
    pairs = json.loads((sat / "pairs.json").read_text())
    print(f"s2p pair: tie residual {pairs['tie_residual_before_px']} -> {pairs['tie_residual_after_px']} px")
    assert pairs["tie_residual_after_px"] < 0.3
    rep = json.loads((sat / "report.json").read_text())
    assert rep["counts"]["dsm_cells_measured"] > 0.6 * rep["counts"]["dsm_cells"]     # before any filling
    import rasterio
    z = rasterio.open(sat / "dsm.tif").read(1)
    lo, hi = rep["extra"]["height_range_m"]
    assert lo <= np.nanpercentile(z, 1) and np.nanpercentile(z, 99) <= hi

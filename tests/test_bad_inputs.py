"""Bad-input sweep through `crossview run` and the single-stage verbs: each case is exit 2,
exactly one stderr line naming the file and the problem, no traceback, and nothing left
in the workspace but the inputs (and log.txt). tests/test_cli.py and tests/test_config.py
hold the single cases (mostly via `check`); this runs them all through the pipeline verbs."""
import numpy as np
import pytest

from conftest import run_cli, write_rpc_tiff


def _sat(ws):
    d = ws / "inputs" / "satellite"
    d.mkdir(parents=True)
    return d


def truncated_tiff(ws, tmp):
    d = _sat(ws)
    write_rpc_tiff(d / "good.tif", size=128)
    data = write_rpc_tiff(tmp / "full.tif", size=128).read_bytes()
    (d / "cut.tif").write_bytes(data[: len(data) // 2])
    return ["cut.tif", "truncated"]


def tiff_cut_by_a_few_bytes(ws, tmp):
    d = _sat(ws)
    write_rpc_tiff(d / "good.tif", size=128)
    data = write_rpc_tiff(tmp / "full.tif", size=128).read_bytes()
    # GDAL puts the RPC tag block last: this file still opens, only the RPC is gone
    (d / "cut.tif").write_bytes(data[:-16])
    return ["cut.tif", "truncated", "past the end"]


def tiffs_without_rpc(ws, tmp):
    d = _sat(ws)
    write_rpc_tiff(d / "a.tif", size=64, with_rpc=False)
    write_rpc_tiff(d / "b.tif", size=64, with_rpc=False)
    return ["a.tif", "b.tif", "no RPC"]


def zero_byte_video(ws, tmp):
    g = ws / "inputs" / "ground"
    g.mkdir(parents=True)
    (g / "video.mp4").write_bytes(b"")
    return ["video.mp4", "empty"]


def _config(ws, text):
    _sat(ws)
    write_rpc_tiff(ws / "inputs" / "satellite" / "a.tif", size=64)
    (ws / "config.yaml").write_text(text)


def config_wrong_type(ws, tmp):
    _config(ws, "satellite:\n  gsd_m: abc\n")
    return ["config.yaml", "satellite.gsd_m"]


def config_unknown_key(ws, tmp):
    _config(ws, "satellite:\n  gsd: 0.5\n")
    return ["config.yaml", "unknown key 'satellite.gsd'"]


def workspace_without_inputs(ws, tmp):
    ws.mkdir()
    return ["inputs", "no inputs"]


def empty_frames_folder(ws, tmp):
    (ws / "inputs" / "ground" / "frames").mkdir(parents=True)
    return ["frames", "no .jpg"]


def unreadable_frame(ws, tmp):
    f = ws / "inputs" / "ground" / "frames"
    f.mkdir(parents=True)
    (f / "0001.jpg").write_bytes(b"not a jpeg")
    return ["0001.jpg", "not a readable"]


def bad_gps_line(ws, tmp):
    from crossview.io.video import write_video

    g = ws / "inputs" / "ground"
    g.mkdir(parents=True)
    write_video(g / "video.mp4", [np.full((64, 96, 3), i * 20, np.uint8) for i in range(5)], fps=10)
    (g / "gps.csv").write_text("time_s,lat,lon\n0,40.0,-83.0\n1,forty,-83.0\n")
    return ["gps.csv", "line 3"]


# case -> the single-stage verb that reads the bad input
CASES = {
    truncated_tiff: "satellite", tiff_cut_by_a_few_bytes: "satellite", tiffs_without_rpc: "satellite",
    zero_byte_video: "ground", config_wrong_type: "satellite", config_unknown_key: "mesh",
    workspace_without_inputs: "satellite", empty_frames_folder: "ground", unreadable_frame: "ground",
    bad_gps_line: "ground",
}


def _snapshot(ws):
    return sorted(str(p.relative_to(ws)) for p in ws.rglob("*") if p.name != "log.txt")


@pytest.mark.parametrize("case,verb", CASES.items(), ids=[c.__name__ for c in CASES])
def test_bad_input_is_exit_2_one_line_and_writes_nothing(tmp_path, case, verb):
    ws = tmp_path / "ws"
    needles = case(ws, tmp_path)
    before = _snapshot(ws)
    for args in (["run", ws, "--scheduler", "sync"], [verb, ws, "--scheduler", "sync"]):
        r = run_cli(*args, timeout=120)
        assert r.returncode == 2, (args, r.returncode, r.stdout, r.stderr)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert len(lines) == 1, (args, r.stderr)
        assert "Traceback" not in r.stderr
        for n in needles:
            assert n in lines[0], (args, n, lines[0])
        assert _snapshot(ws) == before, (args, "left behind", set(_snapshot(ws)) - set(before))


@pytest.mark.parametrize("opts", [{}, {"INTERLEAVE": "BAND"}, {"TILED": "YES", "BLOCKXSIZE": 32, "BLOCKYSIZE": 32},
                                  {"BIGTIFF": "YES", "COMPRESS": "DEFLATE"}])
def test_tiff_layout_check_finds_every_cut(tmp_path, opts):
    import rasterio

    from crossview.io.tiff_layout import tiff_truncation

    p = tmp_path / "a.tif"
    data = np.arange(4 * 96 * 64, dtype=np.uint16).reshape(4, 96, 64)
    with rasterio.open(p, "w", driver="GTiff", width=64, height=96, count=4, dtype="uint16", **opts) as dst:
        dst.write(data)
        dst.update_tags(ns="RPC", **{"LINE_OFF": "1"})
    whole = p.read_bytes()
    assert tiff_truncation(p) is None
    cut = tmp_path / "cut.tif"
    for k in range(16, len(whole), max(1, len(whole) // 97)):   # every ~1 % of the file
        cut.write_bytes(whole[:k])
        assert tiff_truncation(cut) is not None, k
    (tmp_path / "x.jp2").write_bytes(b"\x00\x00\x00\x0cjP  ")
    assert tiff_truncation(tmp_path / "x.jp2") is None   # not a TIFF: left to its reader

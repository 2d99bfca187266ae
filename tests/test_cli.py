"""The command line as a user meets it: every verb has --help, bad input is exit 2
with one line naming the file, and nothing is written into the workspace."""
import json
import os

import numpy as np
import pytest

from crossview.io.video import write_video

from conftest import run_cli, write_rpc_tiff

DESIGN_VERBS = ["synth", "run", "satellite", "ground", "register", "mesh", "texture", "evaluate", "bench", "demo"]


def test_help_lists_every_design_verb():
    r = run_cli("--help")
    assert r.returncode == 0
    for verb in DESIGN_VERBS + ["check"]:
        assert f"    {verb}" in r.stdout, verb


@pytest.mark.parametrize("verb", DESIGN_VERBS + ["check", "view"])
def test_every_verb_has_help(verb):
    from crossview.cli import main

    with pytest.raises(SystemExit) as e:
        main([verb, "--help"])
    assert e.value.code == 0


def _stage_dirs(ws):
    return sorted(p.name for p in ws.iterdir() if p.is_dir() and p.name not in ("inputs", "truth"))


def _assert_one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = [l for l in r.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def _sat_ws(tmp_path):
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    return tmp_path / "ws", d


def test_missing_workspace(tmp_path):
    _assert_one_line_error(run_cli("run", tmp_path / "nope", "--scheduler", "sync"), "nope", "not found")


def test_workspace_without_inputs(tmp_path):
    r = run_cli("run", tmp_path, "--scheduler", "sync")
    _assert_one_line_error(r, "inputs", "no inputs")
    assert _stage_dirs(tmp_path) == []


def test_empty_satellite_folder(tmp_path):
    ws, d = _sat_ws(tmp_path)
    _assert_one_line_error(run_cli("run", ws, "--scheduler", "sync"), "no satellite images")


def test_tiff_without_rpc(tmp_path):
    ws, d = _sat_ws(tmp_path)
    write_rpc_tiff(d / "a.tif", size=64)
    write_rpc_tiff(d / "b.tif", size=64, with_rpc=False)
    r = run_cli("run", ws, "--scheduler", "sync")
    _assert_one_line_error(r, "b.tif", "no RPC")
    assert _stage_dirs(ws) == []


def test_truncated_tiff(tmp_path):
    ws, d = _sat_ws(tmp_path)
    good = write_rpc_tiff(tmp_path / "full.tif", size=256)
    data = good.read_bytes()
    (d / "cut.tif").write_bytes(data[: len(data) // 3])
    _assert_one_line_error(run_cli("check", ws, "--scheduler", "sync"), "cut.tif")


def test_zero_byte_tiff(tmp_path):
    ws, d = _sat_ws(tmp_path)
    (d / "zero.tif").write_bytes(b"")
    _assert_one_line_error(run_cli("check", ws, "--scheduler", "sync"), "zero.tif", "empty")


def test_zero_byte_and_garbage_video(tmp_path):
    g = tmp_path / "ws" / "inputs" / "ground"
    g.mkdir(parents=True)
    (g / "video.mp4").write_bytes(b"")
    _assert_one_line_error(run_cli("run", tmp_path / "ws", "--scheduler", "sync"), "video.mp4", "empty")
    (g / "video.mp4").write_bytes(os.urandom(4096))
    _assert_one_line_error(run_cli("run", tmp_path / "ws", "--scheduler", "sync"), "video.mp4", "video")
    assert _stage_dirs(tmp_path / "ws") == []


def test_empty_frames_folder_and_bad_frame(tmp_path):
    f = tmp_path / "ws" / "inputs" / "ground" / "frames"
    f.mkdir(parents=True)
    _assert_one_line_error(run_cli("check", tmp_path / "ws", "--scheduler", "sync"), "frames", "no .jpg")
    (f / "0001.jpg").write_bytes(b"not a jpeg")
    _assert_one_line_error(run_cli("check", tmp_path / "ws", "--scheduler", "sync"), "0001.jpg", "not a readable")


def test_bad_gps_file(tmp_path):
    g = tmp_path / "ws" / "inputs" / "ground"
    g.mkdir(parents=True)
    write_video(g / "video.mp4", [np.full((64, 96, 3), i * 20, np.uint8) for i in range(5)], fps=10)
    (g / "gps.csv").write_text("time_s,lat,lon\n0,40.0,-83.0\n1,forty,-83.0\n")
    _assert_one_line_error(run_cli("check", tmp_path / "ws", "--scheduler", "sync"), "gps.csv", "line 3")


def test_unknown_stage_name(tmp_path):
    ws, d = _sat_ws(tmp_path)
    _assert_one_line_error(run_cli("run", ws, "--stages", "satelite", "--scheduler", "sync"), "satelite")


def _unbuilt_stage():
    from crossview.pipeline import STAGES

    name = next((n for n in ("texture", "ground", "satellite", "register", "mesh") if not STAGES[n].built), None)
    if name is None:
        pytest.skip("every stage is built")
    return name


def test_bench_of_an_unbuilt_stage_says_so():
    name = _unbuilt_stage()
    r = run_cli("bench", name, "--scene", "small")
    assert r.returncode == 2 and f"stage not built: {name}" in r.stderr


def test_synth_refuses_a_folder_with_other_inputs(tmp_path):
    d = tmp_path / "inputs" / "satellite"
    d.mkdir(parents=True)
    write_rpc_tiff(d / "mine.tif", size=32)
    r = run_cli("synth", tmp_path, "--scene", "small")
    _assert_one_line_error(r, "already holds inputs")


def test_unbuilt_verbs_say_so(tmp_path):
    name = _unbuilt_stage()
    r = run_cli(name, tmp_path, "--scheduler", "sync")
    assert r.returncode == 2 and "not built" in r.stderr


def test_check_reports_inputs_as_json(tmp_path):
    ws, d = _sat_ws(tmp_path)
    write_rpc_tiff(d / "a.tif", size=128, tags={"ACQUISITION_DATETIME": "2019-01-05T16:20:00Z",
                                               "SUN_ELEVATION": "26.6", "SUN_AZIMUTH": "160.1"})
    g = ws / "inputs" / "ground"
    g.mkdir()
    write_video(g / "video.mp4", [np.full((64, 96, 3), i * 20, np.uint8) for i in range(7)], fps=30)
    (g / "gps.csv").write_text("time_s,lat,lon,alt\n0,40.0,-83.0,220\n1,40.00001,-83.0,220\n")
    r = run_cli("check", ws, "--json", "--scheduler", "sync")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    sat = info["satellite"][0]
    assert sat["size"] == [128, 128] and sat["gsd_m"] == pytest.approx(0.5, rel=0.05)
    assert sat["acquisition"]["sun_elevation_deg"] == 26.6
    assert sat["acquisition"]["acquired"].startswith("2019-01-05T16:20")
    assert info["ground"]["videos"][0]["frames"] == 7 and info["ground"]["gps_fixes"] == 2
    assert _stage_dirs(ws) == []

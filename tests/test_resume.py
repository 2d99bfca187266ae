"""Interrupted and distributed runs give the metrics of an uninterrupted local run (slow:
four pipeline runs on the small city, about 20 minutes on 2 cores).

- `kill -9` of the whole run in the middle of the ground stage, and again in the middle
  of meshing, then `crossview run` again: it completes, and nothing under a final name
  is ever corrupt;
- `--scheduler` against a real `dask scheduler` with two `dask worker` processes, one of
  them killed in the middle of the satellite stage: the run completes.

Run with `.venv/bin/pytest -m slow tests/test_resume.py -s`."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import run_cli

EXE = Path(sys.executable).with_name("crossview")
# metrics that are clocks or memory, not results
VOLATILE = ("time", "seconds", "_s", "rss", "mb", "fps", "per_s", "mdes")


def _copy_world(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for part in ("inputs", "truth"):
        shutil.copytree(src / part, dst / part)
    if (src / "config.yaml").exists():
        shutil.copy2(src / "config.yaml", dst / "config.yaml")
    return dst


def _results(metrics: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in metrics.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_results(v, name + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and not any(t in name for t in VOLATILE):
            out[name] = float(v)
    return out


def _check_final_files(root: Path) -> None:
    """Every product under its final name opens: nothing half-written survives a kill."""
    import laspy
    import rasterio
    import trimesh

    for p in root.rglob("*"):
        if not p.is_file() or "inputs" in p.parts or "truth" in p.parts:
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".tif":
            with rasterio.open(p) as ds:
                ds.read(1, window=((0, 1), (0, 1)))
        elif p.suffix == ".las":
            with laspy.open(p) as f:
                assert f.header.point_count >= 0
        elif p.suffix in (".ply", ".glb"):
            trimesh.load(p, process=False)


def _kill_during(root: Path, stage: str, after: str, log) -> None:
    """Start `crossview run`, SIGKILL its process group a few seconds into `stage`
    (once `after`'s report exists and `stage`'s does not)."""
    proc = subprocess.Popen([str(EXE), "run", str(root)], stdout=log, stderr=log, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.time() + 1800
        while time.time() < deadline and proc.poll() is None:
            if (root / after / "report.json").exists() and not (root / stage / "report.json").exists():
                time.sleep(8)
                break
            time.sleep(0.5)
        assert proc.poll() is None, f"the run ended before {stage} could be interrupted"
        assert not (root / stage / "report.json").exists()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _same_metrics(ref: Path, ws: Path) -> None:
    a = _results(json.loads((ref / "evaluation" / "metrics.json").read_text()))
    b = _results(json.loads((ws / "evaluation" / "metrics.json").read_text()))
    assert len(a) > 10 and set(a) == set(b)
    differ = {k: (a[k], b[k]) for k in a if a[k] != pytest.approx(b[k], rel=1e-6, abs=1e-9)}
    assert not differ, differ


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, synth_ws):
    src, _ = synth_ws
    ref = _copy_world(src, tmp_path_factory.mktemp("resume") / "uninterrupted")
    r = run_cli("run", ref, timeout=3600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert run_cli("evaluate", ref, timeout=1200).returncode == 0
    return ref


# Both pass since 2026-12-15 (28 min on 2 cores): the mesh's ray evidence is summed in
# fixed point (the same bits for any thread count), the Poisson baseline and the
# registration's pose-prior BA run on one thread. Before that, a resumed or distributed
# run matched satellite, ground and registration metrics but the mesh F only to its
# fourth digit.
# the module fixture (synthesis and a whole run) counts towards the first test's limit
LONG = pytest.mark.timeout(5400)


@pytest.mark.slow
@LONG
def test_kill_9_mid_stage_then_rerun_gives_the_uninterrupted_metrics(tmp_path, synth_ws, uninterrupted):
    src, _ = synth_ws

    ws = _copy_world(src, tmp_path / "killed")
    with open(tmp_path / "killed.log", "w") as log:
        _kill_during(ws, "ground", "satellite", log)
        _check_final_files(ws)
        _kill_during(ws, "mesh", "registration", log)      # stage folders, not verbs
        _check_final_files(ws)
    r = run_cli("run", ws, timeout=3600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "satellite" in r.stdout
    assert run_cli("evaluate", ws, timeout=1200).returncode == 0
    _check_final_files(ws)
    _same_metrics(uninterrupted, ws)


@pytest.mark.slow
@LONG
def test_distributed_run_with_a_worker_killed_mid_satellite(tmp_path, synth_ws, uninterrupted, cluster):
    addr, client, procs = cluster
    src, _ = synth_ws
    ws = _copy_world(src, tmp_path / "distributed")
    with open(tmp_path / "distributed.log", "w") as log:
        proc = subprocess.Popen([str(EXE), "run", str(ws), "--scheduler", addr], stdout=log, stderr=log,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            deadline = time.time() + 600
            # kill once the satellite stage's dense matching tasks are on the workers
            def matching(dask_scheduler):
                return any("run_pair_tile" in str(t[0]) for t in dask_scheduler.transition_log)

            while time.time() < deadline and proc.poll() is None and not client.run_on_scheduler(matching):
                time.sleep(1.0)
            time.sleep(3)
            assert proc.poll() is None, (tmp_path / "distributed.log").read_text()[-2000:]
            os.killpg(procs[2].pid, signal.SIGKILL)
            assert proc.wait(timeout=3600) == 0, (tmp_path / "distributed.log").read_text()[-2000:]
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    assert run_cli("evaluate", ws, timeout=1200).returncode == 0
    _same_metrics(uninterrupted, ws)

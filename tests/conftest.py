from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    return Path(os.environ.get("CROSSVIEW_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def shared_data() -> Path:
    d = data_dir()
    if not d.is_dir():
        pytest.skip(f"benchmark data not present at {d} (set CROSSVIEW_DATA)")
    return d


def make_rpc(lon0=-83.015, lat0=40.0, h0=220.0, size=512, gsd=0.5, tilt=(0.08, -0.15)):
    """A realistic-looking RPC: a slightly tilted, slightly non-linear push-broom view
    of a 2-D footprint of `size` pixels at `gsd` metres."""
    from crossview.geometry.geodesy import meters_per_degree
    from crossview.geometry.rpc import RPCModel

    mx, my = meters_per_degree(lat0)
    half = size / 2
    lon_s = half * gsd / mx
    lat_s = half * gsd / my
    h_s = 100.0
    ln = np.zeros(20); ld = np.zeros(20); sn = np.zeros(20); sd = np.zeros(20)
    ld[0] = sd[0] = 1.0
    # row grows southwards, col eastwards; height displaces along the view tilt
    ln[2] = -1.0; ln[3] = tilt[1] * h_s / (half * gsd); ln[4] = 0.002; ln[9] = 1e-4
    sn[1] = 1.0; sn[3] = tilt[0] * h_s / (half * gsd); sn[7] = 0.003; sn[11] = 1e-4
    ld[1] = 1e-4; sd[2] = -2e-4
    return RPCModel(half - 0.5, half - 0.5, lat0, lon0, h0, half, half, lat_s, lon_s, h_s, ln, ld, sn, sd)


def write_rpc_tiff(path: Path, rpc=None, size=512, bands=1, tags=None, with_rpc=True) -> Path:
    import rasterio

    rpc = rpc or make_rpc(size=size)
    rng = np.random.default_rng(0)
    data = rng.integers(0, 2000, (bands, size, size), dtype=np.uint16)
    with rasterio.open(path, "w", driver="GTiff", width=size, height=size, count=bands, dtype="uint16") as dst:
        dst.write(data)
        if with_rpc:
            dst.update_tags(ns="RPC", **rpc.to_dict())
        if tags:
            dst.update_tags(**tags)
    return path


def install_stage_module(monkeypatch, name: str, fn) -> str:
    """A throwaway module with `run = fn`, importable for the pipeline as a toy stage."""
    import types

    mod = types.ModuleType(f"crossview_toy_{name}")
    mod.run = fn
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    return mod.__name__


def run_cli(*args, cwd=None, timeout=300, env=None):
    """The installed console entry point in a subprocess: what a user runs."""
    exe = Path(sys.executable).with_name("crossview")
    e = dict(os.environ, **(env or {}))
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env=e, stdin=subprocess.DEVNULL)


@pytest.fixture(scope="session")
def synth_ws(tmp_path_factory):
    """The small synthetic city (scene small, seed 0), generated once per test session."""
    from crossview.executor import Executor
    from crossview.synthetic.generate import generate

    root = tmp_path_factory.mktemp("synth") / "ws"
    with Executor(None) as ex:
        summary = generate(root, "small", 0, ex)
    return root, summary


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cluster(tmp_path):
    """A `dask scheduler` and two single-thread `dask worker` processes on 127.0.0.1:
    (address, client, [scheduler, worker 0, worker 1] Popen)."""
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    log = open(tmp_path / "dask.log", "w")
    dask = str(Path(sys.executable).parent / "dask")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=log, stderr=log, start_new_session=True)]
    for i in range(2):
        procs.append(subprocess.Popen([dask, "worker", addr, "--nthreads", "1", "--nworkers", "1",
                                       "--no-dashboard", "--name", f"w{i}", "--local-directory", str(tmp_path)],
                                      stdout=log, stderr=log, start_new_session=True))
    from dask.distributed import Client

    client = None
    try:
        deadline = time.time() + 90
        while time.time() < deadline:
            try:
                client = Client(addr, timeout="5s")
                client.wait_for_workers(2, timeout=60)
                break
            except (OSError, TimeoutError):
                time.sleep(0.5)
        assert client is not None, (tmp_path / "dask.log").read_text()
        yield addr, client, procs
    finally:
        if client is not None:
            client.close()
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        log.close()

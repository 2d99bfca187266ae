"""A real `dask scheduler` and two `dask worker` processes on 127.0.0.1: the CLI's
work goes through them, and a worker killed mid-job does not lose the job."""
import json
import os
import signal
from pathlib import Path


from conftest import free_port, run_cli, write_rpc_tiff

def test_cli_job_runs_on_the_cluster(tmp_path, cluster):
    addr, client, _ = cluster
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    for i in range(4):
        write_rpc_tiff(d / f"img_{i}.tif", size=128)
    r = run_cli("check", tmp_path / "ws", "--json", "--scheduler", addr)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["executor"]["workers"] == 2 and info["executor"]["scheduler"] == addr
    assert [Path(s["path"]).name for s in info["satellite"]] == [f"img_{i}.tif" for i in range(4)]
    keys = client.run_on_scheduler(lambda dask_scheduler: [str(t[0]) for t in dask_scheduler.transition_log])
    assert any("inspect_satellite_image" in k for k in keys)


def test_bad_input_raised_on_a_worker_is_still_exit_2(tmp_path, cluster):
    addr, _, _ = cluster
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    write_rpc_tiff(d / "a.tif", size=64)
    write_rpc_tiff(d / "b.tif", size=64, with_rpc=False)
    r = run_cli("check", tmp_path / "ws", "--scheduler", addr)
    assert r.returncode == 2 and "b.tif" in r.stderr and "Traceback" not in r.stderr


def test_killed_worker_does_not_lose_the_map(cluster):
    from crossview.executor import Executor

    addr, _, procs = cluster

    def slow_square(x):
        import time as _t

        _t.sleep(0.5)
        return x * x

    with Executor(addr) as ex:
        ex.client  # connect first so the kill lands mid-map
        import threading

        killer = threading.Timer(1.0, lambda: os.killpg(procs[1].pid, signal.SIGKILL))
        killer.start()
        try:
            out = ex.map(slow_square, range(12), desc="squares")
        finally:
            killer.cancel()
    assert out == [x * x for x in range(12)]


def test_imap_streams_in_order_on_the_cluster(cluster):
    from crossview.executor import Executor

    addr, _, _ = cluster

    def jittery(x):
        import random
        import time as _t

        _t.sleep(random.random() * 0.05)
        return x * 10

    with Executor(addr) as ex:
        assert list(ex.imap(jittery, range(15), in_flight=3)) == [x * 10 for x in range(15)]
    with Executor("sync") as ex:
        assert list(ex.imap(jittery, range(4))) == [0, 10, 20, 30]


def test_unreachable_scheduler_is_exit_2(tmp_path):
    d = tmp_path / "ws" / "inputs" / "satellite"
    d.mkdir(parents=True)
    write_rpc_tiff(d / "a.tif", size=64)
    write_rpc_tiff(d / "b.tif", size=64)
    r = run_cli("check", tmp_path / "ws", "--scheduler", f"tcp://127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "scheduler" in r.stderr

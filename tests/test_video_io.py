import numpy as np
import pytest

from crossview.errors import InputError
from crossview.io.gps import GpsTrack, read_gps_csv, write_gps_csv
from crossview.io.video import iter_video_frames, probe_video, write_video


def _frames(n, w=160, h=96):
    # smooth content: H.264 with 4:2:0 chroma cannot keep per-pixel colour noise
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([128 + 100 * np.sin(xx / 9.0), 128 + 100 * np.cos(yy / 7.0),
                     128 + 60 * np.sin((xx + yy) / 13.0)], axis=-1).astype(np.uint8)
    return [np.roll(base, 4 * i, axis=1) for i in range(n)]


def test_written_video_probes_and_decodes(tmp_path):
    path = write_video(tmp_path / "v.mp4", _frames(12), fps=30)
    info = probe_video(path)
    assert (info.width, info.height, info.n_frames) == (160, 96, 12)
    assert info.fps == pytest.approx(30, rel=1e-3) and info.codec == "h264"
    got = list(iter_video_frames(path, stride=3))
    assert [i for i, _, _ in got] == [0, 3, 6, 9]
    assert got[1][1] == pytest.approx(0.1, abs=1e-3)
    # H.264 is lossy but close to the source
    assert np.abs(got[0][2].astype(int) - _frames(1)[0]).mean() < 6
    assert len(list(iter_video_frames(path, max_frames=2))) == 2


def test_missing_and_empty_video(tmp_path):
    with pytest.raises(InputError, match="not found"):
        probe_video(tmp_path / "none.mp4")
    (tmp_path / "e.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        probe_video(tmp_path / "e.mp4")


def test_gps_round_trip_and_aliases(tmp_path):
    t = GpsTrack(np.array([1.0, 0.0]), np.array([40.1, 40.0]), np.array([-83.1, -83.0]), np.array([220.0, 221.0]))
    write_gps_csv(tmp_path / "gps.csv", t)
    back = read_gps_csv(tmp_path / "gps.csv")
    np.testing.assert_allclose(back.time_s, [0.0, 1.0])      # sorted by time
    np.testing.assert_allclose(back.lat, [40.0, 40.1])
    (tmp_path / "g2.csv").write_text("Timestamp, Latitude, Longitude\n0, 40, -83\n")
    assert len(read_gps_csv(tmp_path / "g2.csv")) == 1
    (tmp_path / "g3.csv").write_text("t,lat\n0,40\n")
    with pytest.raises(InputError, match="no 'lon' column"):
        read_gps_csv(tmp_path / "g3.csv")
    (tmp_path / "g4.csv").write_text("t,lat,lon\n0,400,-83\n")
    with pytest.raises(InputError, match="out of range"):
        read_gps_csv(tmp_path / "g4.csv")


_WRITE_ONE = """
import sys
import numpy as np
from crossview.io.video import write_video
rng = np.random.default_rng(5)
yy, xx = np.mgrid[0:304, 0:480]
base = np.stack([128 + 100 * np.sin(xx / 9.0), 128 + 100 * np.cos(yy / 7.0), 128 + 60 * np.sin((xx + yy) / 13.0)], -1)
write_video(sys.argv[1], [np.clip(np.roll(base, 3 * i, axis=1) + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
                          for i in range(60)])
"""


def test_same_frames_give_the_same_file(tmp_path):
    # The synthetic city's video must be reproducible: x264's threads and PyAV's BGR ->
    # YUV conversion made the bytes differ between processes, one run in 4 to 12 on the
    # city's frames (timing-dependent, so this check catches a regression only sometimes).
    import subprocess
    import sys

    paths = [tmp_path / f"v{i}.mp4" for i in range(4)]
    procs = [subprocess.Popen([sys.executable, "-c", _WRITE_ONE, str(p)]) for p in paths]
    assert [p.wait(timeout=120) for p in procs] == [0] * 4
    data = [p.read_bytes() for p in paths]
    assert all(d == data[0] for d in data[1:])


def test_video_bytes_do_not_depend_on_heap_contents(tmp_path):
    # The synthetic ground video still changed between `crossview synth` runs of
    # identical frames: x264's AVX-512 macroblock-tree code reads heap memory it never
    # wrote, and in the generator that memory held whatever the run's Dask messages had
    # left. Processes that only encode start from the same heap, so the test above
    # agrees either way; MALLOC_PERTURB_ makes glibc fill new allocations with a chosen
    # byte, which exposes the dependence (on a CPU with AVX-512; elsewhere it passes).
    import os
    import subprocess
    import sys

    paths = [tmp_path / f"v{k}.mp4" for k in (1, 200)]
    for k, p in zip((1, 200), paths):
        env = {**os.environ, "MALLOC_PERTURB_": str(k)}
        subprocess.run([sys.executable, "-c", _WRITE_ONE, str(p)], env=env, check=True, timeout=120)
    assert paths[0].read_bytes() == paths[1].read_bytes()

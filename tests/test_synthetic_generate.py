"""A bench world generated without the video: enough for the satellite and mesh
benches, incomplete for a stage that needs the video, which adds only the video."""
import json

import pytest

from crossview.executor import Executor

SCENE, SEED = "small", 0


def test_world_without_video_is_completed_by_a_video_stage(tmp_path, monkeypatch):
    from crossview import bench
    from crossview.synthetic import generate as gen
    from crossview.synthetic.isolated import needs_video

    assert not needs_video("satellite") and not needs_video("mesh")
    assert needs_video("ground") and needs_video("register") and needs_video("texture")
    monkeypatch.setenv("CROSSVIEW_BENCH_CACHE", str(tmp_path))
    world = tmp_path / f"{SCENE}-{SEED}" / "world"
    with Executor("sync") as ex:
        ws = bench.prepare("satellite", SCENE, SEED, ex)
        assert ws.satellite_images() and ws.truth("dsm.tif").exists() and ws.truth("mesh.ply").exists()
        assert not list(world.rglob("*.mp4")) and not (world / "truth" / "trajectory.tum").exists()
        marker = json.loads((world / "truth" / "synth.json").read_text())
        assert marker["video"] is None
        assert gen.is_current(world, SCENE, SEED, video=False)
        assert not gen.is_current(world, SCENE, SEED)           # video=True is the default

        # mesh needs no video either: the cache is used as it is
        monkeypatch.setattr(gen, "_write_video", lambda *a, **k: pytest.fail("mesh needs no video"))
        gen.generate(world, SCENE, SEED, ex, video=False)

        # a video stage adds the video (here a stand-in, the real one takes minutes) and
        # redoes nothing of the satellite part
        calls = []

        def fake_video(ws_, executor, scene, seed, w):
            calls.append(scene)
            return {"frames": 1, "length_m": 0.0, "size": [2, 2], "fps": 30}

        def no_render(*a, **k):
            raise AssertionError("the satellite part was already there")

        monkeypatch.setattr(gen, "_write_video", fake_video)
        monkeypatch.setattr(gen, "_render_full_views", no_render)
        monkeypatch.setattr(gen, "_truth_dsm", no_render)
        bench.prepare("ground", SCENE, SEED, ex)
        assert calls == [SCENE]
        done = json.loads((world / "truth" / "synth.json").read_text())
        assert done == {**marker, "video": {"frames": 1, "length_m": 0.0, "size": [2, 2], "fps": 30}}
        assert gen.is_current(world, SCENE, SEED)
        gen.generate(world, SCENE, SEED, ex)                      # complete now: nothing regenerated
        assert calls == [SCENE]

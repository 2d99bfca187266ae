"""Resumption, staleness, atomic stage completion and truth isolation, on toy stages
plugged into the real pipeline machinery."""
import json
import time

import pytest
from conftest import install_stage_module

from crossview import pipeline
from crossview.config import Config, parse_config
from crossview.errors import InputError, StageNotBuilt
from crossview.executor import Executor
from crossview.io.atomic import write_text
from crossview.pipeline import StageSpec, parse_stage_list, run_pipeline, staleness
from crossview.workspace import Workspace

CALLS: list[str] = []


@pytest.fixture
def toy(monkeypatch, tmp_path):
    """Two stages: 'satellite' writes a.txt from the input; 'mesh' writes b.txt from a.txt."""
    ws = Workspace(tmp_path)
    (tmp_path / "inputs" / "satellite").mkdir(parents=True)
    src = tmp_path / "inputs" / "satellite" / "x.tif"
    src.write_text("input")

    def sat(ctx):
        CALLS.append("satellite")
        ctx.report.counts["n"] = 1
        write_text(ctx.ws.satellite("a.txt"), src.read_text() + "+sat")

    def mesh(ctx):
        CALLS.append("mesh")
        if getattr(ctx.cfg.mesh, "sigma_m") == 9.0:
            write_text(ctx.ws.mesh("partial.txt"), "half")
            raise InputError("bad cloud", ctx.ws.satellite("a.txt"))
        if ctx.cfg.mesh.sigma_m == 8.0:
            ctx.ws.truth("mesh.ply")
        write_text(ctx.ws.mesh("b.txt"), ctx.ws.satellite("a.txt").read_text() + "+mesh")

    specs = {
        "satellite": StageSpec("satellite", install_stage_module(monkeypatch, "sat", sat), "satellite", 4, (),
                               lambda w: [src], lambda w: [w.satellite("a.txt")]),
        "mesh": StageSpec("mesh", install_stage_module(monkeypatch, "mesh", mesh), "mesh", 7, ("satellite",),
                          lambda w: [w.satellite("a.txt")], lambda w: [w.mesh("b.txt")]),
        "texture": StageSpec("texture", "crossview.no_such_stage_package.stage", "texture", 8, ("mesh",),
                             lambda w: [w.mesh("b.txt")], lambda w: [w.texture("model.obj")]),
    }
    monkeypatch.setattr(pipeline, "STAGES", specs)
    CALLS.clear()
    return ws, src


def _run(ws, cfg=None, force=False, stages=("satellite", "mesh")):
    with Executor("sync") as ex:
        return run_pipeline(ws, cfg or Config(), ex, list(stages), force=force)


def test_second_run_skips_fresh_stages(toy):
    ws, _ = toy
    r1 = _run(ws)
    assert [o.status for o in r1.outcomes] == ["ran", "ran"] and CALLS == ["satellite", "mesh"]
    rep = json.loads(ws.report_path("satellite").read_text())
    assert rep["counts"] == {"n": 1} and rep["wall_time_s"] >= 0 and rep["peak_rss_mb"] > 0
    assert "parameters" in rep and rep["config_hash"]
    r2 = _run(ws)
    assert [o.status for o in r2.outcomes] == ["fresh", "fresh"] and CALLS == ["satellite", "mesh"]
    _run(ws, force=True)
    assert CALLS == ["satellite", "mesh"] * 2


def test_newer_input_reruns_it_and_everything_downstream(toy):
    ws, src = toy
    _run(ws)
    time.sleep(0.01)
    src.write_text("changed")
    assert staleness(pipeline.STAGES["satellite"], ws, Config()).startswith("input")
    r = _run(ws)
    assert [o.status for o in r.outcomes] == ["ran", "ran"]
    assert ws.mesh("b.txt").read_text() == "changed+sat+mesh"


def test_config_change_reruns_only_its_stage(toy):
    ws, _ = toy
    _run(ws)
    CALLS.clear()
    r = _run(ws, parse_config({"mesh": {"sigma_m": 0.4}}))
    assert [o.status for o in r.outcomes] == ["fresh", "ran"] and CALLS == ["mesh"]
    assert "config section 'mesh' changed" in r.outcomes[1].detail


def test_interrupted_stage_is_rerun(toy):
    ws, _ = toy
    _run(ws)
    ws.report_path("mesh").unlink()          # what a kill before the report looks like
    CALLS.clear()
    r = _run(ws)
    assert [o.status for o in r.outcomes] == ["fresh", "ran"] and CALLS == ["mesh"]
    ws.mesh("b.txt").unlink()                # or an output gone missing
    assert staleness(pipeline.STAGES["mesh"], ws, Config()).startswith("missing")


def test_bad_input_inside_a_stage_leaves_nothing_behind(toy):
    ws, _ = toy
    with pytest.raises(InputError, match="bad cloud"):
        _run(ws, parse_config({"mesh": {"sigma_m": 9.0}}))
    assert not ws.stage_dir("mesh").exists()
    assert ws.satellite("a.txt").exists()   # the completed upstream stage is kept


def test_stages_cannot_read_truth(toy):
    ws, _ = toy
    with pytest.raises(PermissionError):
        _run(ws, parse_config({"mesh": {"sigma_m": 8.0}}))


def test_unbuilt_stage_is_reported_and_blocks_downstream(toy):
    ws, _ = toy
    r = _run(ws, stages=("satellite", "mesh", "texture"))
    assert [o.status for o in r.outcomes] == ["ran", "ran", "not built"]
    assert r.not_built == ["texture"]
    with pytest.raises(StageNotBuilt):
        with Executor("sync") as ex:
            pipeline.run_stage(pipeline.STAGES["texture"], ws, Config(), ex)


def test_missing_upstream_output_names_the_stage_to_run(toy):
    ws, _ = toy
    with pytest.raises(InputError, match="run `crossview satellite"):
        with Executor("sync") as ex:
            pipeline.run_stage(pipeline.STAGES["mesh"], ws, Config(), ex)


def test_stage_list_parsing():
    assert parse_stage_list(None)[0] == "satellite"
    assert parse_stage_list("mesh,registration") == ["register", "mesh"]
    with pytest.raises(InputError, match="unknown stage 'meshing'"):
        parse_stage_list("meshing")


def test_real_registry_declares_design_paths(tmp_path):
    ws = Workspace(tmp_path)
    outs = {n: [p.relative_to(ws.root).as_posix() for p in s.outputs(ws)] for n, s in pipeline.STAGES.items()}
    assert "satellite/dsm.tif" in outs["satellite"] and "ground/sparse" in outs["ground"]
    assert "registration/fused.las" in outs["register"] and "mesh/mesh.ply" in outs["mesh"]
    assert "texture/model.glb" in outs["texture"] and "evaluation/metrics.json" in outs["evaluate"]

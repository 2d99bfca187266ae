"""`crossview run` runs the satellite stage beside the ground stage (neither needs the
other); toy stages in the real pipeline machinery check that they really overlap,
that the stage needing both waits for both, and what a failure on either side does."""
import threading
import time
import types

import pytest
from conftest import install_stage_module

from crossview import pipeline
from crossview.config import Config
from crossview.errors import InputError
from crossview.executor import Executor
from crossview.io.atomic import write_text
from crossview.pipeline import StageSpec, can_overlap, run_pipeline
from crossview.workspace import Workspace


@pytest.fixture
def toy(monkeypatch, tmp_path):
    """'satellite' and 'ground' each write one file; 'register' reads both. `behave`
    says what each of the first two does; `log` records (stage, event, time)."""
    ws = Workspace(tmp_path)
    (tmp_path / "inputs").mkdir()
    src = tmp_path / "inputs" / "x.txt"
    src.write_text("in")
    log: list = []
    behave: dict = {}
    started = {"satellite": threading.Event(), "ground": threading.Event()}

    def stage(name, out):
        def run(ctx):
            log.append((name, "start", time.perf_counter()))
            started[name].set()
            behave.get(name, lambda: None)()
            write_text(out(ctx.ws), name)
            log.append((name, "end", time.perf_counter()))
        return run

    def register(ctx):
        log.append(("register", "start", time.perf_counter()))
        write_text(ctx.ws.registration("r.txt"), ctx.ws.satellite("s.txt").read_text()
                   + ctx.ws.ground("g.txt").read_text())

    def mod(name, fn):
        return install_stage_module(monkeypatch, f"overlap_{name}", fn)

    sat_out, ground_out = (lambda w: w.satellite("s.txt")), (lambda w: w.ground("g.txt"))
    specs = {
        "satellite": StageSpec("satellite", mod("sat", stage("satellite", sat_out)), "satellite", 4, (),
                               lambda w: [src], lambda w: [sat_out(w)]),
        "ground": StageSpec("ground", mod("ground", stage("ground", ground_out)), "ground", 5, (),
                            lambda w: [src], lambda w: [ground_out(w)]),
        "register": StageSpec("register", mod("reg", register), "registration", 6, ("satellite", "ground"),
                              lambda w: [sat_out(w), ground_out(w)], lambda w: [w.registration("r.txt")]),
        "evaluate": StageSpec("evaluate", mod("ev", lambda ctx: None), "evaluation", 3, (),
                              lambda w: [], lambda w: [], reads_truth=True),
    }
    monkeypatch.setattr(pipeline, "STAGES", specs)
    return types.SimpleNamespace(ws=ws, log=log, behave=behave, started=started)


def _run(ws, **kw):
    with Executor("sync") as ex:
        return run_pipeline(ws, Config(), ex, ["satellite", "ground", "register"], **kw)


def _when(log, stage, event):
    return next(t for s, e, t in log if s == stage and e == event)


def test_independent_stages_run_at_the_same_time_and_the_next_waits_for_both(toy):
    # each waits until the other has started: only an overlapped run gets past that
    toy.behave["satellite"] = lambda: (toy.started["ground"].wait(10), time.sleep(0.3))
    toy.behave["ground"] = lambda: toy.started["satellite"].wait(10)
    r = _run(toy.ws)
    assert [(o.stage, o.status) for o in r.outcomes] == [("satellite", "ran"), ("ground", "ran"),
                                                         ("register", "ran")]
    assert _when(toy.log, "ground", "start") < _when(toy.log, "satellite", "end")
    # the satellite stage (the background one) ended last: register still waited for it
    assert _when(toy.log, "register", "start") > _when(toy.log, "satellite", "end")
    assert toy.ws.registration("r.txt").read_text() == "satelliteground"


def test_without_overlap_the_stages_run_one_after_the_other(toy):
    r = _run(toy.ws, overlap=False)
    assert [o.status for o in r.outcomes] == ["ran"] * 3
    assert _when(toy.log, "satellite", "end") < _when(toy.log, "ground", "start")


def test_a_bad_input_beside_stops_the_foreground_stage_at_once(toy):
    def sat():
        toy.started["ground"].wait(10)
        raise InputError("no RPC", "img.tif")

    def ground():
        for _ in range(400):        # 20 s unless interrupted
            time.sleep(0.05)

    toy.behave.update(satellite=sat, ground=ground)
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="no RPC"):
        _run(toy.ws)
    assert time.perf_counter() - t0 < 10
    assert not toy.ws.report_path("ground").exists() and not toy.ws.stage_dir("satellite").exists()
    assert not toy.ws.stage_dir("register").exists()


def test_a_foreground_failure_lets_the_stage_beside_finish_first(toy):
    def ground():
        toy.started["satellite"].wait(10)
        raise InputError("video does not decode", "v.mp4")

    toy.behave.update(satellite=lambda: time.sleep(0.5), ground=ground)
    with pytest.raises(InputError, match="does not decode"):
        _run(toy.ws)
    assert toy.ws.report_path("satellite").exists()      # complete, so a re-run keeps it
    assert not toy.ws.report_path("ground").exists()


def test_keep_going_records_the_failure_beside_and_blocks_what_needs_it(toy):
    toy.behave["satellite"] = lambda: (_ for _ in ()).throw(InputError("no RPC", "img.tif"))
    r = _run(toy.ws, keep_going=True)
    assert [(o.stage, o.status) for o in r.outcomes] == [("satellite", "failed"), ("ground", "ran"),
                                                         ("register", "blocked")]


def test_a_failure_before_the_foreground_begins_stops_it_before_it_starts():
    calls = []

    def fail():
        raise InputError("no RPC", "img.tif")

    bg = pipeline._Background("satellite", fail, interrupt=True)
    bg.thread.join()
    with pytest.raises(InputError, match="no RPC"):
        bg.foreground(lambda: calls.append(1))
    assert calls == []


def test_what_may_overlap():
    assert can_overlap("satellite", "ground")
    assert not can_overlap("ground", "register") and not can_overlap("satellite", "mesh")
    assert not can_overlap("texture", "evaluate")      # the evaluation reads every report

"""The pipeline: stage contracts, staleness, resumption, one stage run.

Each stage is declared here with the workspace paths it reads and must write
(DESIGN.md's contract, in one place); its algorithm lives in its own package as
`crossview.<package>.stage.run(ctx)`. A stage whose package has not landed yet is
reported as "not built" — never faked.

A stage is fresh when its report.json exists, every required output exists and is
newer than every input, and the config section it depends on is unchanged (hash
recorded in the report). Otherwise it is (re)run. The report is written last, so
a stage killed half-way is never taken as done.
"""
from __future__ import annotations

import importlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from crossview.config import Config
from crossview.errors import InputError, StageNotBuilt
from crossview.executor import Executor
from crossview.io.atomic import remove_stale_temporaries
from crossview.report import PeakMemory, StageReport
from crossview.workspace import Workspace

log = logging.getLogger("crossview.pipeline")

PathsFn = Callable[[Workspace], list[Path]]


@dataclass
class StageContext:
    ws: Workspace
    cfg: Config
    executor: Executor
    report: StageReport
    log: logging.Logger


@dataclass(frozen=True)
class StageSpec:
    name: str                 # the CLI verb
    module: str               # crossview.<module> providing run(ctx)
    section: str | None       # config section whose change makes the stage stale
    issue: int                # where it is being built (for the "not built" message)
    depends: tuple[str, ...]
    inputs: PathsFn
    outputs: PathsFn
    reads_truth: bool = False

    def load(self) -> Callable[[StageContext], None] | None:
        try:
            mod = importlib.import_module(self.module)
        except ModuleNotFoundError as err:
            if err.name and (self.module == err.name or self.module.startswith(err.name + ".")):
                return None
            raise
        return getattr(mod, "run", None)

    @property
    def built(self) -> bool:
        return self.load() is not None


def _sat_inputs(ws: Workspace) -> list[Path]:
    imgs = ws.satellite_images()
    side = [p for p in (ws.satellite_inputs.iterdir() if ws.satellite_inputs.is_dir() else [])
            if p.suffix.lower() in (".rpb", ".txt", ".xml", ".imd")]
    return imgs + side


def _ground_inputs(ws: Workspace) -> list[Path]:
    return ws.ground_videos() + ws.ground_frames() + ([ws.gps_path] if ws.gps_path.exists() else [])


STAGES: dict[str, StageSpec] = {s.name: s for s in (
    StageSpec("satellite", "crossview.satellite.stage", "satellite", 4, (),
              _sat_inputs,
              lambda ws: [ws.satellite(n) for n in ("dsm.tif", "ortho.tif", "cloud.las", "pairs.json")]),
    StageSpec("ground", "crossview.ground.stage", "ground", 5, (),
              _ground_inputs,
              lambda ws: [ws.ground(n) for n in ("sparse", "trajectory.tum", "intrinsics.json", "dense.las")]),
    StageSpec("register", "crossview.registration.stage", "registration", 6, ("satellite", "ground"),
              lambda ws: [ws.satellite("dsm.tif"), ws.satellite("ortho.tif"), ws.satellite("cloud.las"),
                          ws.ground("dense.las"), ws.ground("sparse"), ws.ground("trajectory.tum")],
              lambda ws: [ws.registration(n) for n in ("transforms.json", "ground_registered.las", "fused.las",
                                                       "dsm_combined.tif", "trajectory_utm.tum", "cameras")]),
    StageSpec("mesh", "crossview.mesh.stage", "mesh", 7, ("register",),
              lambda ws: [ws.registration("fused.las"), ws.registration("cameras")],
              lambda ws: [ws.mesh("mesh.ply"), ws.mesh("offset.json")]),
    StageSpec("texture", "crossview.texture.stage", "texture", 8, ("mesh",),
              lambda ws: [ws.mesh("mesh.ply"), ws.registration("cameras"), ws.satellite("ortho.tif")],
              lambda ws: [ws.texture("model.obj"), ws.texture("model.glb")]),
    StageSpec("evaluate", "crossview.evaluation.stage", "evaluation", 3, (),
              lambda ws: [p for s in ("satellite", "ground", "register", "mesh", "texture")
                          for p in [ws.report_path(s)] if p.exists()] + [ws.root / "truth"],
              lambda ws: [ws.evaluation("metrics.json"), ws.evaluation("report.html")],
              reads_truth=True),
)}

PIPELINE_ORDER = ("satellite", "ground", "register", "mesh", "texture", "evaluate")


def _mtime(p: Path) -> float:
    """A file's mtime; for a folder, the newest file inside it."""
    if p.is_dir():
        times = [q.stat().st_mtime for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")]
        return max(times, default=p.stat().st_mtime)
    return p.stat().st_mtime


def _oldest(p: Path) -> float:
    if p.is_dir():
        times = [q.stat().st_mtime for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")]
        return min(times, default=p.stat().st_mtime)
    return p.stat().st_mtime


def staleness(spec: StageSpec, ws: Workspace, cfg: Config) -> str | None:
    """None when the stage is fresh, else why it has to run."""
    report = ws.report_path(spec.name)
    if not report.exists():
        return "no finished run yet"
    missing = [p for p in spec.outputs(ws) if not p.exists()]
    if missing:
        return f"missing {missing[0].relative_to(ws.root)}"
    try:
        recorded = json.loads(report.read_text()).get("config_hash", "")
    except (OSError, ValueError):
        return "unreadable report"
    if spec.section and recorded != cfg.section_hash(spec.section):
        return f"config section '{spec.section}' changed"
    out_time = min([_oldest(p) for p in spec.outputs(ws)] + [report.stat().st_mtime])
    newer = [p for p in spec.inputs(ws) if p.exists() and _mtime(p) > out_time]
    if newer:
        return f"input {newer[0].relative_to(ws.root)} is newer"
    return None


def _discard_new_files(folder: Path, since: float) -> None:
    """After bad input: remove what this attempt wrote, so nothing half-done remains."""
    if not folder.exists():
        return
    for p in sorted(folder.rglob("*"), key=lambda q: len(q.parts), reverse=True):
        try:
            if p.is_file() and p.stat().st_mtime >= since:
                p.unlink()
            elif p.is_dir() and not any(p.iterdir()):
                p.rmdir()
        except OSError:
            pass
    if folder.exists() and not any(folder.iterdir()):
        folder.rmdir()


def run_stage(spec: StageSpec, ws: Workspace, cfg: Config, executor: Executor) -> StageReport:
    """Run one stage now (the caller decided it is stale or forced)."""
    fn = spec.load()
    if fn is None:
        raise StageNotBuilt(spec.name)
    if spec.depends:
        for p in spec.inputs(ws):
            if not p.exists():
                upstream = next((s for s in STAGES if ws.stage_dir(s) in p.parents), spec.depends[0])
                raise InputError(f"missing input; run `crossview {upstream} {ws.root}` first", p)
    stage_ws = ws if spec.reads_truth else ws.without_truth()
    folder = ws.stage_dir(spec.name)
    existed = folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)
    ws.report_path(spec.name).unlink(missing_ok=True)
    report = StageReport(spec.name, config_hash=cfg.section_hash(spec.section) if spec.section else "")
    if spec.section:
        report.parameters = getattr(cfg, spec.section).model_dump(mode="json")
    report.inputs = [str(p.relative_to(ws.root)) for p in spec.inputs(ws) if p.exists()]
    ctx = StageContext(stage_ws, cfg, executor, report, logging.getLogger(f"crossview.{spec.name}"))
    started = time.time() - 1e-3
    t0 = time.perf_counter()
    log.info("%s: running", spec.name)
    try:
        with PeakMemory() as mem:
            fn(ctx)
    except InputError:
        _discard_new_files(folder, started if existed else 0.0)
        raise
    missing = [p for p in spec.outputs(ws) if not p.exists()]
    if missing:
        raise RuntimeError(f"stage {spec.name} finished without writing {missing[0]}")
    report.wall_time_s = time.perf_counter() - t0
    report.peak_rss_mb = mem.peak_mb
    if not report.outputs:
        report.outputs = sorted(str(p.relative_to(ws.root)) for p in folder.rglob("*")
                                if p.is_file() and not p.name.startswith(".") and p.name != "report.json")
    report.write(ws.report_path(spec.name))
    log.info("%s: done in %.1f s (peak %.0f MB)", spec.name, report.wall_time_s, report.peak_rss_mb)
    return report


@dataclass
class StageOutcome:
    stage: str
    status: str               # ran | fresh | not built | blocked | failed (keep_going only)
    detail: str = ""
    report: StageReport | None = None


@dataclass
class PipelineResult:
    outcomes: list[StageOutcome] = field(default_factory=list)

    @property
    def not_built(self) -> list[str]:
        return [o.stage for o in self.outcomes if o.status == "not built"]


def parse_stage_list(text: str | None) -> list[str]:
    if not text:
        return list(PIPELINE_ORDER)
    names = [s.strip() for s in text.split(",") if s.strip()]
    aliases = {"registration": "register", "evaluation": "evaluate"}
    names = [aliases.get(n, n) for n in names]
    unknown = [n for n in names if n not in STAGES]
    if unknown:
        raise InputError(f"unknown stage '{unknown[0]}' (stages: {', '.join(PIPELINE_ORDER)})", "--stages")
    return [n for n in PIPELINE_ORDER if n in names]


def _needs(name: str) -> set[str]:
    """Every stage `name` reads outputs of, directly or through another stage."""
    out: set[str] = set()
    todo = list(STAGES[name].depends)
    while todo:
        d = todo.pop()
        if d not in out:
            out.add(d)
            todo.extend(STAGES[d].depends)
    return out


def can_overlap(first: str, second: str) -> bool:
    """Whether `first` may run in the background while `second` runs: neither needs the
    other, and neither is the evaluation (it reads every stage's report)."""
    a, b = STAGES[first], STAGES[second]
    return not (a.reads_truth or b.reads_truth or first in _needs(second) or second in _needs(first))


class _StoppedBeside(Exception):
    """Raised in the main thread when the stage beside it failed."""


def _raise_in(thread_id: int, exc: type[BaseException]) -> None:
    """Raise `exc` in another thread at its next Python step. Not a simulated SIGINT
    (`_thread.interrupt_main`): a process started in the background by a shell without
    job control has SIGINT ignored, and that does nothing there."""
    import ctypes

    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), ctypes.py_object(exc))


class _Background:
    """One stage on a thread beside the foreground one. A failure there stops the
    foreground stage, so the run stops at once as it did before the overlap (with
    keep_going a bad input is only recorded, and nothing is stopped)."""

    def __init__(self, name: str, attempt: Callable[[], StageOutcome], interrupt: bool):
        import threading

        self.name = name
        self.outcome: StageOutcome | None = None
        self.error: BaseException | None = None
        self._interrupt = interrupt
        self._lock = threading.Lock()
        self._foreground: int | None = None     # the thread running the foreground stage

        def body():
            try:
                self.outcome = attempt()
            except BaseException as err:        # noqa: BLE001  (re-raised in the main thread)
                self.error = err
                with self._lock:
                    if self._interrupt and self._foreground is not None:
                        _raise_in(self._foreground, _StoppedBeside)

        # a daemon: Ctrl-C in the foreground ends the process without waiting for it
        self.thread = threading.Thread(target=body, name=f"stage-{name}", daemon=True)
        self.thread.start()

    def foreground(self, fn: Callable[[], StageOutcome]) -> StageOutcome:
        """fn() in this thread; a failure of the stage beside meanwhile stops it with that error."""
        import threading

        try:
            with self._lock:
                self._foreground = threading.get_ident()
            try:
                if self.error is not None:      # it failed before this stage began
                    raise _StoppedBeside
                return fn()
            finally:
                # still inside the try: a stop raised before this reset arrives here
                with self._lock:
                    self._foreground = None
        except _StoppedBeside:
            self.thread.join()
            raise self.error from None
        except KeyboardInterrupt:
            raise
        except BaseException:
            # the foreground failed: this stage is independent and short, it finishes
            # (its outputs complete), then the foreground's error goes up
            self.thread.join()
            raise

    def join(self) -> StageOutcome:
        self.thread.join()
        if self.error is not None:
            raise self.error
        assert self.outcome is not None
        return self.outcome


def run_pipeline(ws: Workspace, cfg: Config, executor: Executor, stages: list[str], *,
                 force: bool = False, on_stage: Callable[[StageOutcome], None] | None = None,
                 keep_going: bool = False, overlap: bool | None = None) -> PipelineResult:
    """Run the requested stages in order. A re-run upstream stage makes the ones after
    it stale through the mtimes of its outputs, which are their inputs. With
    `keep_going` (the demo), a stage refusing its input is recorded as failed, the
    stages needing it are blocked, and the others still run. With `overlap` (default:
    `executor.overlap_stages`), a stage that has to run goes to a thread while the next
    one runs, when neither needs the other; outcomes keep the pipeline's order."""
    overlap = cfg.executor.overlap_stages if overlap is None else overlap
    result = PipelineResult()
    unavailable: dict[str, str] = {}
    done: dict[str, StageOutcome] = {}

    def decide(name: str) -> tuple[StageOutcome | None, str | None]:
        """(outcome, None) when the stage is not to run, else (None, why it runs)."""
        spec = STAGES[name]
        blocker = next((d for d in spec.depends if d in unavailable), None)
        if not spec.built:
            return StageOutcome(name, "not built", f"issue #{spec.issue}"), None
        if blocker is not None:
            return StageOutcome(name, "blocked", f"needs {blocker} ({unavailable[blocker]})"), None
        reason = "forced" if force else staleness(spec, ws, cfg)
        if reason is None:
            return StageOutcome(name, "fresh", "outputs up to date"), None
        return None, reason

    def attempt(name: str, reason: str) -> StageOutcome:
        try:
            return StageOutcome(name, "ran", reason, run_stage(STAGES[name], ws, cfg, executor))
        except InputError as err:
            if not keep_going:
                raise
            log.error("%s failed: %s", name, err.line())
            return StageOutcome(name, "failed", err.line())

    def record(outcome: StageOutcome) -> None:
        done[outcome.stage] = outcome
        if outcome.status in ("not built", "blocked", "failed"):
            unavailable[outcome.stage] = outcome.status
        if on_stage:
            on_stage(outcome)

    background: _Background | None = None

    def join_background() -> None:
        nonlocal background
        if background is not None:
            bg, background = background, None
            record(bg.join())

    for pos, name in enumerate(stages):
        if background is not None and not can_overlap(background.name, name):
            join_background()
        outcome, reason = decide(name)
        if outcome is not None:
            record(outcome)
            continue
        nxt = stages[pos + 1] if pos + 1 < len(stages) else None
        if overlap and background is None and nxt is not None and can_overlap(name, nxt):
            log.info("%s: running beside %s", name, nxt)
            background = _Background(name, lambda n=name, r=reason: attempt(n, r), interrupt=not keep_going)
            continue
        if background is None:
            record(attempt(name, reason))
        else:
            record(background.foreground(lambda n=name, r=reason: attempt(n, r)))
            join_background()
    join_background()
    result.outcomes = [done[n] for n in stages if n in done]
    return result

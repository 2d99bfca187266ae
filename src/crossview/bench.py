"""`crossview bench <stage> --scene S --seed N [--baseline]`: one stage on synthetic
input with truth, isolated from upstream error, evaluated; the last stdout line is
one JSON object (DESIGN.md's metric names).

The synthetic world is generated once per (scene, seed) into a cache folder
(CROSSVIEW_BENCH_CACHE, default ~/.cache/crossview/bench) and linked into a fresh
run folder, where the stage's upstream outputs are built from the truth
(`crossview.synthetic.isolated`). A stage package may add bench-only metrics (a
baseline side by side, throughput) with `crossview.<package>.bench.extra(ws, executor,
baseline) -> dict`.
"""
from __future__ import annotations

import importlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

from crossview.config import ExecutorConfig
from crossview.errors import StageNotBuilt
from crossview.executor import Executor
from crossview.workspace import Workspace

ALIASES = {"registration": "register"}


def cache_root() -> Path:
    return Path(os.environ.get("CROSSVIEW_BENCH_CACHE", Path.home() / ".cache" / "crossview" / "bench"))


def _link_tree(src: Path, dst: Path) -> None:
    """Hard-link (or copy across filesystems) a folder: inputs stay read-only in spirit and cost no space."""
    for p in src.rglob("*"):
        q = dst / p.relative_to(src)
        if p.is_dir():
            q.mkdir(parents=True, exist_ok=True)
            continue
        q.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(p, q)
        except OSError:
            shutil.copy2(p, q)


def prepare(stage: str, scene: str, seed: int, executor: Executor) -> Workspace:
    from crossview.synthetic.generate import generate
    from crossview.synthetic import isolated

    from crossview.synthetic.generate import is_current

    world_dir = cache_root() / f"{scene}-{seed}" / "world"
    if world_dir.exists() and not is_current(world_dir, scene, seed, video=False):
        shutil.rmtree(world_dir)              # a cache from an older generator: rebuild it
    # a cache without the video is completed by the first bench that needs it
    generate(world_dir, scene, seed, executor, video=isolated.needs_video(stage))
    run_dir = cache_root() / f"{scene}-{seed}" / f"run-{stage}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    for part in ("inputs", "truth"):
        _link_tree(world_dir / part, run_dir / part)
    shutil.copy2(world_dir / "config.yaml", run_dir / "config.yaml")
    ws = Workspace(run_dir)
    isolated.prepare_for(stage, ws, scene, seed, executor)
    return ws


def run_bench(stage: str, scene: str, seed: int, scheduler: str | None, baseline: bool) -> dict:
    from crossview.evaluation.stage import evaluate_workspace
    from crossview.pipeline import STAGES, run_stage

    stage = ALIASES.get(stage, stage)
    spec = STAGES[stage]
    if not spec.built:
        raise StageNotBuilt(f"{stage} (issue #{spec.issue})")
    t0 = time.perf_counter()
    with Executor(scheduler, ExecutorConfig()) as ex:
        ws = prepare(stage, scene, seed, ex)
        cfg = ws.load_config()
        run_stage(spec, ws, cfg, ex)
        metrics = evaluate_workspace(ws, cfg, only=(stage,))
        try:
            extra_mod = importlib.import_module(spec.module.rsplit(".", 1)[0] + ".bench")
        except ModuleNotFoundError:
            extra_mod = None
        if extra_mod is not None:
            for key, value in extra_mod.extra(ws, ex, baseline).items():
                group, name = key.split(".", 1)
                metrics.setdefault(group, {})[name] = value
    metrics.setdefault("bench", {}).update({"scene": scene, "seed": seed, "workspace": str(ws.root),
                                            "wall_time_s": round(time.perf_counter() - t0, 2)})
    return metrics


def main(args) -> int:
    out = run_bench(args.stage, args.scene, args.seed, getattr(args, "scheduler", None), args.baseline)
    sys.stdout.write(json.dumps(out) + "\n")
    return 0

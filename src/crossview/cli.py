"""`crossview` command line: parses arguments and calls the pipeline; no algorithm here.

Exit codes: 0 success, 2 bad input or configuration (one line on stderr naming the
file and the problem), 1 internal error (with its traceback).
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import traceback
from pathlib import Path

from crossview import __version__
from crossview.errors import InputError, StageNotBuilt
from crossview.log import attach_workspace_log, detach, setup_logging

log = logging.getLogger("crossview")

STAGE_VERBS = {
    "satellite": "satellite multi-view stereo: DSM, true orthophoto, NDVI, cloud (seed 3.1)",
    "ground": "ground-video reconstruction with self-calibration: poses, dense cloud (seed 3.2)",
    "register": "cross-view registration of the ground cloud to the satellite cloud (seed 3.3)",
    "mesh": "visibility-based meshing with perspective and vertical rays (seed 3.4.1)",
    "texture": "texture mapping with the orthophoto as a parallel-projection view (seed 3.4.2)",
}
# Verbs whose packages land with later issues; the CLI names them now so the
# contract is visible, and says "not built" until they exist.
EXTRA_MODULES = {"synth": ("crossview.synthetic.generate", 3), "bench": ("crossview.bench", 3),
                 "view": ("crossview.viewer_server", 9)}


def _module_or_none(name: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name and (name == err.name or name.startswith(err.name + ".")):
            return None
        raise


def _add_ws(p: argparse.ArgumentParser) -> None:
    p.add_argument("workspace", type=Path, metavar="WS", help="workspace folder")


def _add_exec(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="Dask scheduler (tcp://host:port); default: a local cluster; 'sync' runs in-process")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="crossview",
        description="Fuse satellite images and ground-level video into one geo-registered, textured 3D city model.")
    ap.add_argument("--version", action="version", version=f"crossview {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging on the terminal")
    ap.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = ap.add_subparsers(dest="verb", metavar="VERB", required=True)

    p = sub.add_parser("synth", help="generate a synthetic city workspace with truth for every stage")
    _add_ws(p)
    p.add_argument("--scene", choices=("small", "medium", "large"), default="small")
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("run", help="run the pipeline (resumes: fresh stages are skipped)")
    _add_ws(p)
    p.add_argument("--stages", metavar="a,b", default=None, help="comma-separated subset of stages")
    p.add_argument("--force", action="store_true", help="re-run stages even when their outputs are fresh")
    _add_exec(p)

    for verb, text in STAGE_VERBS.items():
        p = sub.add_parser(verb, help=text)
        _add_ws(p)
        _add_exec(p)

    p = sub.add_parser("evaluate", help="metrics against WS/truth: metrics.json and report.html")
    _add_ws(p)

    p = sub.add_parser("check", help="inspect and validate a workspace's config and inputs (writes nothing)")
    _add_ws(p)
    p.add_argument("--json", action="store_true", help="print the inspection as JSON")
    _add_exec(p)

    p = sub.add_parser("bench", help="one stage on synthetic input with truth; last line is one JSON object")
    p.add_argument("stage", choices=("satellite", "ground", "register", "registration", "mesh", "texture"))
    p.add_argument("--scene", choices=("small", "medium", "large"), default="small")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--baseline", action="store_true", help="also run the stage's baseline (e.g. pycolmap)")
    _add_exec(p)

    p = sub.add_parser("demo", help="synthetic small city -> full pipeline -> report")
    p.add_argument("dir", nargs="?", type=Path, default=Path("demo_ws"), help="workspace to create (default: demo_ws)")

    p = sub.add_parser("view", help="serve a workspace's model viewer on 127.0.0.1")
    _add_ws(p)
    p.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (default 8765; 0 = any free port)")
    p.add_argument("--open", action="store_true", help="also open the page in a web browser (default: do not)")
    return ap


# --- verbs ------------------------------------------------------------------------

def _open_workspace(path: Path):
    from crossview.workspace import Workspace

    ws = Workspace(path)
    if not ws.root.is_dir():
        raise InputError("workspace folder not found", path)
    return ws, ws.load_config()


def _print_outcomes(result, ws) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"crossview run: {ws.root}")
    for col in ("stage", "status", "detail", "time (s)", "peak MB"):
        t.add_column(col)
    for o in result.outcomes:
        rep = o.report
        t.add_row(o.stage, o.status, o.detail,
                  f"{rep.wall_time_s:.1f}" if rep else "", f"{rep.peak_rss_mb:.0f}" if rep else "")
    Console(file=sys.stdout, width=110).print(t)
    for label, path in (("DSM", ws.satellite("dsm.tif")), ("orthophoto", ws.satellite("ortho.tif")),
                        ("fused cloud", ws.registration("fused.las")), ("mesh", ws.mesh("mesh.ply")),
                        ("model", ws.texture("model.glb")), ("viewer", ws.texture("viewer.html"))):
        if path.exists():
            print(f"{label + ':':<13}{path}")
    metrics = ws.evaluation("metrics.json")
    if metrics.exists():
        for line in key_metrics(json.loads(metrics.read_text())):
            print(line)
        print(f"metrics: {metrics}")
        report = ws.evaluation("report.html")
        if report.exists():
            print(f"report:  {report}")


# (group, key, label, format): what a user wants on one screen after a run with truth
_KEY_METRICS = (
    ("satellite", "dsm_rmse_m", "satellite DSM RMSE", "{:.2f} m"),
    ("satellite", "dsm_median_abs_m", "satellite DSM median |error|", "{:.2f} m"),
    ("satellite", "completeness", "satellite DSM within 1 m", "{:.1%}"),
    ("ground", "ate_pct", "ground ATE (Sim3)", "{:.2f} % of the path"),
    ("ground", "focal_rel_err", "ground focal error", "{:.2%}"),
    ("registration", "rmse_m", "registered cameras to truth", "{:.2f} m RMS"),
    ("registration", "rmse_in_dsm_frame_m", "... in the DSM's frame", "{:.2f} m RMS"),
    ("registration", "method", "registration method", "{}"),
    ("combined", "satellite_dsm_rmse_m", "DSM RMSE satellite only", "{:.3f} m"),
    ("combined", "dsm_rmse_m", "DSM RMSE combined", "{:.3f} m"),
    ("combined", "band_satellite_dsm_rmse_m", "... where the ground saw: satellite", "{:.3f} m"),
    ("combined", "band_dsm_rmse_m", "... where the ground saw: combined", "{:.3f} m"),
    ("combined", "model_satellite_dsm_rmse_m", "model cells: satellite DSM RMSE", "{:.3f} m"),
    ("combined", "model_dsm_rmse_m", "model cells: combined model (mesh)", "{:.3f} m"),
    ("combined", "band_model_satellite_dsm_rmse_m", "... where the ground saw: satellite", "{:.3f} m"),
    ("combined", "band_model_dsm_rmse_m", "... where the ground saw: model", "{:.3f} m"),
    ("mesh", "fscore_in_dsm_frame", "mesh F-score (DSM frame)", "{:.3f}"),
    ("texture", "psnr_db", "texture held-out PSNR", "{:.2f} dB"),
)


def key_metrics(metrics: dict) -> list[str]:
    out = []
    for group, key, label, fmt in _KEY_METRICS:
        v = metrics.get(group, {}).get(key)
        if v is not None:
            out.append(f"  {label:<40}{fmt.format(v)}")
    return out


def cmd_run(args, stages: list[str] | None = None, force: bool = False, strict: bool = True) -> int:
    """Run stages; with `strict`, stages left undone (not built, or blocked by one that
    is not) make the exit code 2. The demo is not strict: it runs what can run."""
    from crossview.executor import Executor
    from crossview.inputs import inspect_workspace
    from crossview.pipeline import STAGES, parse_stage_list, run_pipeline

    ws, cfg = _open_workspace(args.workspace)
    names = stages if stages is not None else parse_stage_list(args.stages)
    handler = attach_workspace_log(ws.log_path)
    try:
        with Executor(getattr(args, "scheduler", None), cfg.executor) as ex:
            need = tuple(n for n in ("satellite", "ground") if n in names and STAGES[n].built)
            if any(n in names for n in ("satellite", "ground")):
                inspect_workspace(ws, ex, need=need, tolerate_bad_images=True)
            result = run_pipeline(ws, cfg, ex, names, force=force or getattr(args, "force", False),
                                  keep_going=not strict)
        _print_outcomes(result, ws)
        if result.not_built:
            print(f"not built yet: {', '.join(result.not_built)} "
                  f"(their issues are open; nothing was faked for them)", file=sys.stderr)
        failed = [o for o in result.outcomes if o.status == "failed"]
        for o in failed:
            print(f"failed: {o.stage}: {o.detail}", file=sys.stderr)
        blocked = [o.stage for o in result.outcomes if o.status in ("not built", "blocked", "failed")]
        if len(names) == 1 and blocked:
            raise StageNotBuilt(names[0])
        return 2 if blocked and strict else 0
    finally:
        detach(handler)


def cmd_stage(args) -> int:
    return cmd_run(args, stages=[args.verb], force=True)


def cmd_evaluate(args) -> int:
    return cmd_run(args, stages=["evaluate"], force=True)


def cmd_check(args) -> int:
    from crossview.executor import Executor
    from crossview.inputs import inspect_workspace

    ws, cfg = _open_workspace(args.workspace)
    with Executor(args.scheduler, cfg.executor) as ex:
        summary = inspect_workspace(ws, ex)
        info = ex.info()
    data = {"workspace": str(ws.root), "executor": info, **summary.summary()}
    if args.json:
        print(json.dumps(data))
    else:
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"inputs of {ws.root}")
        for col in ("image", "size", "bands", "GSD m", "off-nadir", "azimuth", "acquired", "sun el/az"):
            t.add_column(col)
        for s in summary.satellite:
            a = s.acquisition
            sun = f"{a.sun_elevation_deg:.1f}/{a.sun_azimuth_deg:.1f}" if a.sun_elevation_deg is not None else "-"
            t.add_row(s.path.name, f"{s.width}x{s.height}", str(s.bands), f"{s.gsd_m:.3f}",
                      f"{s.off_nadir_deg:.1f}", f"{s.view_azimuth_deg:.1f}",
                      a.acquired.date().isoformat() if a.acquired else "-", sun)
        con = Console(file=sys.stdout, width=120)
        if summary.satellite:
            con.print(t)
        g = summary.ground
        if g is not None:
            con.print(f"ground: {len(g.videos)} video(s), {len(g.frames)} frame file(s), {g.n_frames} frames "
                      f"of {g.frame_size[0]}x{g.frame_size[1]}, GPS fixes: {len(g.gps) if g.gps else 0}")
        con.print(f"executor: {info}")
    return 0


def cmd_extra(args) -> int:
    module, issue = EXTRA_MODULES[args.verb]
    mod = _module_or_none(module)
    if mod is None:
        raise StageNotBuilt(f"{args.verb} (issue #{issue})")
    return int(mod.main(args) or 0)


def cmd_demo(args) -> int:
    from crossview.pipeline import PIPELINE_ORDER, STAGES

    synth = _module_or_none(EXTRA_MODULES["synth"][0])
    status = {n: STAGES[n].built for n in PIPELINE_ORDER}
    print("crossview demo: synthetic small city -> full pipeline -> report")
    print(f"  synth      {'built' if synth else 'not built yet (issue #3)'}")
    for n in PIPELINE_ORDER:
        print(f"  {n:<10} {'built' if status[n] else f'not built yet (issue #{STAGES[n].issue})'}")
    if synth is None:
        print("The synthetic city generator is not built yet, so there is no input to run the pipeline on.\n"
              "Nothing was run and no output was faked. `crossview check WS` validates a workspace of your own.")
        return 0
    from crossview.config import ExecutorConfig
    from crossview.executor import Executor

    with Executor(None, ExecutorConfig()) as ex:
        info = synth.generate(args.dir, "small", 0, ex)
    print(f"synthetic city: {args.dir.resolve()} ({len(info['views'])} satellite images, "
          f"{info['video']['frames']} video frames)")
    if not any(status.values()):
        print("no pipeline stage is built yet.")
        return 0
    rc = cmd_run(argparse.Namespace(workspace=args.dir, scheduler=None, force=False),
                 stages=list(PIPELINE_ORDER), strict=False)
    if not (args.dir.resolve() / "evaluation" / "report.html").exists():
        print("no report yet: the evaluation stage is not built")
    return rc


HANDLERS = {"run": cmd_run, "evaluate": cmd_evaluate, "check": cmd_check, "demo": cmd_demo,
            **{v: cmd_stage for v in STAGE_VERBS}, **{v: cmd_extra for v in EXTRA_MODULES}}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(verbose=args.verbose, quiet=args.quiet)
    try:
        return HANDLERS[args.verb](args)
    except InputError as err:
        print(f"crossview: error: {err.line()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("crossview: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    except Exception:
        log.debug("internal error", exc_info=True)
        traceback.print_exc()
        print("crossview: internal error (a bug: please report it with the traceback above)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())

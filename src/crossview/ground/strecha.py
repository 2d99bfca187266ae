"""Real-data check on Strecha's fountain-P11 / Herz-Jesus-P8 as frame folders:
camera-centre error after Sim3 against the ground-truth cameras, for the ground
stage and for pycolmap (SIFT, sequential matching, incremental mapping) on the
same images.

    python -m crossview.ground.strecha /work/shared/data/strecha/fountain-P11 [--focal PX]

The images are wide-baseline stills (a handful of views, 1536 x 1024), not video, so
the stage takes them in its stills mode (`ground/stills.py`: incremental SfM). EXIF
carries no focal: without --focal the stage estimates it from the pairs'
fundamental matrices.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def read_gt_centres(folder: Path) -> dict[str, np.ndarray]:
    """Strecha `.camera` files: K (3 rows), distortion, R (3 rows), camera centre, size."""
    out = {}
    for f in sorted((folder / "gt_cameras").glob("*.camera")):
        rows = [list(map(float, ln.split())) for ln in f.read_text().split("\n") if ln.strip()]
        out[f.name.replace(".camera", "")] = np.array(rows[7])
    return out


def _ate(est: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> dict:
    from crossview.evaluation.metrics import ate

    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        return {"registered": len(names), "rmse_m": float("nan")}
    a = ate(np.array([est[n] for n in names]), np.array([gt[n] for n in names]))
    return {"registered": len(names), "rmse_m": a["rmse_m"]}


def run_ours(folder: Path, work: Path, focal: float | None) -> tuple[dict[str, np.ndarray], float]:
    from crossview import pipeline
    from crossview.config import Config
    from crossview.executor import Executor
    from crossview.io.trajectory import read_tum
    from crossview.workspace import Workspace

    ws = Workspace(work / "ws")
    frames = ws.ground_inputs / "frames"
    frames.mkdir(parents=True)
    names = sorted(p.name for p in (folder / "images").glob("*.jpg"))
    for n in names:
        shutil.copy(folder / "images" / n, frames / n)
    cfg = Config()
    g = cfg.ground.model_copy(update={"focal_guess_px": focal, "min_tracked": 30, "search_window_px": 60.0})
    cfg = cfg.model_copy(update={"ground": g})
    t0 = time.perf_counter()
    with Executor("sync") as ex:
        pipeline.run_stage(pipeline.STAGES["ground"], ws, cfg, ex)
    dt = time.perf_counter() - t0
    t, P = read_tum(ws.ground("trajectory.tum"))
    from crossview.ground.frames import NOMINAL_FPS

    return {names[int(round(ti * NOMINAL_FPS))]: p.t for ti, p in zip(t, P)}, dt


def run_colmap(folder: Path, work: Path) -> tuple[dict[str, np.ndarray], float]:
    from crossview.ground.baseline import centres_by_name, colmap_reconstruct

    names = sorted(p.name for p in (folder / "images").glob("*.jpg"))
    (work / "colmap").mkdir()
    rec, dt = colmap_reconstruct(folder / "images", work / "colmap", names, overlap=len(names), max_features=8000)
    return ({} if rec is None else centres_by_name(rec)), dt


def compare(folder: Path, focal: float | None = None) -> dict:
    gt = read_gt_centres(folder)
    work = Path(tempfile.mkdtemp(prefix="cv_strecha_"))
    try:
        ours, t_ours = run_ours(folder, work, focal)
        theirs, t_colmap = run_colmap(folder, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"dataset": folder.name, "images": len(gt),
            "ours": {**_ate(ours, gt), "time_s": round(t_ours, 1)},
            "pycolmap": {**_ate(theirs, gt), "time_s": round(t_colmap, 1)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--focal", type=float, default=None)
    a = ap.parse_args(argv)
    for f in a.folders:
        sys.stdout.write(json.dumps(compare(f, a.focal)) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

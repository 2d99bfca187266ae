"""`crossview evaluate WS`: every metric whose stage output and truth both exist,
into WS/evaluation/metrics.json (DESIGN.md's names, SI units) and report.html.

A metric whose inputs are absent is absent; nothing is filled in.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from crossview.config import Config
from crossview.io.atomic import write_json
from crossview.workspace import Workspace

log = logging.getLogger("crossview.evaluate")

STAGE_GROUPS = {"satellite": "satellite", "ground": "ground", "register": "registration", "mesh": "mesh",
                "texture": "texture"}


def _dsm_on_truth_grid(path: Path, truth, without: Path | None = None):
    """The DSM at `path` resampled onto the truth grid; cells set in the mask raster
    `without` (same grid as the DSM) are left out first."""
    from crossview.evaluation.metrics import resample_to_grid
    from crossview.io.raster import read_heights

    data, est = read_heights(path, without)
    if est.transform == truth.transform and est.shape == truth.shape:
        return data
    return resample_to_grid(data, est.transform, truth.transform, truth.shape, np.nan)


def _truth_dsm(ws: Workspace):
    from crossview.io.raster import read_raster

    p = ws.truth("dsm.tif")
    if not p.exists():
        return None
    r = read_raster(p, bands=1)
    return r


def align_to_reference(est: np.ndarray, ref: np.ndarray, cell_m: float, search_m: float = 6.0):
    """The reference moved onto the estimate by the 3D translation that fits best, as DSM
    benchmarks do (IARPA MVS, Bosch et al. 2016): without ground control an RPC-only DSM
    is offset by the images' common pointing error, which no matcher can see. Returns
    (moved reference, (dx, dy, dz) in metres of the estimate relative to the truth)."""
    from crossview.satellite.coregister import estimate_shift

    s = estimate_shift(est, ref, int(np.ceil(search_m / cell_m)))
    if not np.isfinite(s.cost_m):
        return ref, (0.0, 0.0, 0.0)
    offset = (s.dx_cells * cell_m, -s.dy_cells * cell_m, s.dz_m)
    return shift_reference(ref, offset, cell_m), offset


def shift_reference(ref: np.ndarray, offset_m, cell_m: float) -> np.ndarray:
    """The reference moved by an offset (east, north, up in metres) found by `align_to_reference`."""
    from crossview.satellite.coregister import apply_shift

    dx, dy, dz = offset_m
    return apply_shift(ref, dx / cell_m, -dy / cell_m, dz)


def evaluate_satellite(ws: Workspace, truth) -> dict:
    """DSM errors after the translation alignment (`align_to_reference`); the offset and
    the unaligned RMSE are reported beside them. Completeness: cells within 1 m.
    Where the stage filled holes, the fused DSM's measured cells alone are scored too
    (`measured_*`): that is the DSM the median fusion and the best pair compare with."""
    from crossview.evaluation.metrics import dsm_errors

    out: dict = {}
    if truth is None or not ws.satellite("dsm.tif").exists():
        return out
    ref = truth.data.astype(np.float64)
    cell = abs(truth.transform.a)

    def errors_of(est):
        moved, offset = align_to_reference(est, ref, cell)
        return dsm_errors(est, moved), offset, dsm_errors(est, ref)

    def gain_on_same_cells(fused, other):
        # the DSMs cover different cells, and dropping doubtful cells lowers an RMSE
        # without improving a height: compared on the cells both have
        both = np.isfinite(fused) & np.isfinite(other)
        f = errors_of(np.where(both, fused, np.nan))[0].rmse_m
        return 1.0 - f / errors_of(np.where(both, other, np.nan))[0].rmse_m

    dsm_path, mask_path = ws.satellite("dsm.tif"), ws.satellite("dsm_fill_mask.tif")
    fused = _dsm_on_truth_grid(dsm_path, truth)
    e, offset, raw = errors_of(fused)
    out.update(dsm_rmse_m=e.rmse_m, dsm_median_abs_m=e.median_abs_m, dsm_nmad_m=e.nmad_m,
               completeness=e.within_1m, coverage=e.completeness, dsm_offset_m=[round(v, 3) for v in offset],
               dsm_rmse_unaligned_m=raw.rmse_m)
    measured = e
    if mask_path.exists():
        fused = _dsm_on_truth_grid(dsm_path, truth, mask_path)
        measured, m_offset, _ = errors_of(fused)
        out.update(measured_rmse_m=measured.rmse_m, measured_completeness=measured.within_1m,
                   measured_coverage=measured.completeness, measured_offset_m=[round(v, 3) for v in m_offset])
    median = ws.satellite("dsm_median.tif")
    if median.exists():
        med = _dsm_on_truth_grid(median, truth)
        out["median_fusion_rmse_m"] = errors_of(med)[0].rmse_m
        out["fusion_gain_vs_median"] = 1.0 - measured.rmse_m / out["median_fusion_rmse_m"]
        out["fusion_gain_vs_median_same_cells"] = gain_on_same_cells(fused, med)
    pairs = [_dsm_on_truth_grid(p, truth) for p in sorted(ws.stage_dir("satellite").glob("pair_*/dsm.tif"))]
    if pairs:
        pair_rmse = [errors_of(p)[0].rmse_m for p in pairs]
        best = int(np.nanargmin(pair_rmse))
        out["best_pair_rmse_m"] = float(pair_rmse[best])
        out["fusion_gain_vs_best_pair"] = 1.0 - measured.rmse_m / out["best_pair_rmse_m"]
        out["fusion_gain_vs_best_pair_same_cells"] = gain_on_same_cells(fused, pairs[best])
    return out


def _associate(t_est: np.ndarray, t_ref: np.ndarray, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of equal timestamps (within tol)."""
    j = np.clip(np.searchsorted(t_ref, t_est), 1, len(t_ref) - 1)
    j = np.where(np.abs(t_ref[j - 1] - t_est) < np.abs(t_ref[j] - t_est), j - 1, j)
    ok = np.abs(t_ref[j] - t_est) <= tol
    return np.flatnonzero(ok), j[ok]


def evaluate_ground(ws: Workspace) -> dict:
    from crossview.evaluation.metrics import ate
    from crossview.geometry.pinhole import Intrinsics
    from crossview.io.trajectory import read_tum

    out: dict = {}
    if not ws.truth("trajectory.tum").exists():
        return out
    t_ref, P_ref = read_tum(ws.truth("trajectory.tum"))
    c_ref = np.array([p.t for p in P_ref])
    out["frames"] = len(t_ref)
    out["path_length_m"] = float(np.linalg.norm(np.diff(c_ref, axis=0), axis=1).sum())
    if not ws.ground("trajectory.tum").exists():
        return out
    t_est, P_est = read_tum(ws.ground("trajectory.tum"))
    i, j = _associate(t_est, t_ref)
    out["frames_registered"] = int(len(i))
    if len(i) >= 3:
        c_est = np.array([P_est[k].t for k in i])
        a = ate(c_est, c_ref[j], align="sim3")
        out["ate_rmse_m"] = a["rmse_m"]
        if out["path_length_m"] > 0:
            out["ate_pct"] = 100.0 * a["rmse_m"] / out["path_length_m"]
    if ws.ground("intrinsics.json").exists() and ws.truth("intrinsics.json").exists():
        est = Intrinsics.from_dict(json.loads(ws.ground("intrinsics.json").read_text()))
        ref = Intrinsics.from_dict(json.loads(ws.truth("intrinsics.json").read_text()))
        s = ref.width / est.width
        out["focal_rel_err"] = abs(est.fx * s - ref.fx) / ref.fx
        out["k1_abs_err"] = abs(est.k1 - ref.k1)
    rep = ws.report_path("ground")
    if rep.exists():
        wall = json.loads(rep.read_text()).get("wall_time_s", 0)
        if wall:
            out["fps"] = out.get("frames_registered", 0) / wall
    return out


def evaluate_registration(ws: Workspace, satellite_offset_m=None) -> dict:
    """Camera centres of the registered trajectory (UTM) against the truth, no alignment.

    The ground cloud is registered to the satellite model, which itself sits off the
    truth by its RPCs' common pointing error (`evaluate_satellite`'s offset, metres
    east, north, up). `*_in_dsm_frame_m` removes that offset: the registration's own
    error, what a user with ground control on the DSM would see."""
    from crossview.geometry.geodesy import LocalFrame
    from crossview.io.trajectory import read_tum

    out: dict = {}
    if not (ws.truth("trajectory.tum").exists() and ws.truth("frame.json").exists()):
        return out
    frame = LocalFrame.load(ws.truth("frame.json"))
    t_ref, P_ref = read_tum(ws.truth("trajectory.tum"))
    c_ref = frame.local_to_utm(np.array([p.t for p in P_ref]))
    for key, name in (("rmse_m", "trajectory_utm.tum"), ("icp_rmse_m", "trajectory_utm_icp.tum")):
        p = ws.registration(name)
        if p.exists():
            t_est, P_est = read_tum(p)
            i, j = _associate(t_est, t_ref)
            if len(i):
                diff = np.array([P_est[k].t for k in i]) - c_ref[j]
                out[key] = float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1))))
                if satellite_offset_m is not None:
                    d = diff - np.asarray(satellite_offset_m, np.float64)
                    out[key.replace("_m", "_in_dsm_frame_m")] = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
    rep = ws.report_path("register")
    if rep.exists():
        counts = json.loads(rep.read_text()).get("counts", {})
        for k in ("segments_matched", "segments_total", "segments_correct", "method"):
            if k in counts:
                out[k] = counts[k]
    return out


def combined_dsm_on_truth_grid(ws: Workspace, truth, cloud=None) -> np.ndarray:
    """The combined DSM (registration/dsm_combined.tif: the fused cloud's first return on
    the satellite DSM's grid) resampled like the satellite DSM, so the two differ only
    where ground points changed a cell. Workspaces from before that raster: the fused
    cloud gridded on the truth grid directly."""
    from crossview.io.pointcloud import read_las
    from crossview.io.raster import highest_per_cell

    if ws.registration("dsm_combined.tif").exists():
        return _dsm_on_truth_grid(ws.registration("dsm_combined.tif"), truth)
    if cloud is None:
        cloud = read_las(ws.registration("fused.las"))
    return highest_per_cell(cloud.xyz, truth.transform, truth.shape)


def evaluate_combined(ws: Workspace, truth, satellite_offset_m=None) -> dict:
    """Seed Table 3: the fused cloud's DSM against the satellite-only DSM, on the truth grid,
    over the cells both cover. `satellite_offset_m`: the satellite DSM's alignment, when
    `evaluate_satellite` already found it."""
    from crossview.evaluation.metrics import dsm_errors
    from crossview.io.pointcloud import SOURCE_GROUND, read_las
    from crossview.io.raster import highest_per_cell

    fused = ws.registration("fused.las")
    if truth is None or not fused.exists() or not ws.satellite("dsm.tif").exists():
        return {}
    cloud = read_las(fused)
    combined = combined_dsm_on_truth_grid(ws, truth, cloud)
    # the satellite's measured heights: the table is about what the ground adds to them
    # (the filled cells are the satellite stage's guess, and the combined DSM's base is
    # the measured DSM registration read)
    sat = _dsm_on_truth_grid(ws.satellite("dsm.tif"), truth, ws.satellite("dsm_fill_mask.tif"))
    both = np.isfinite(combined) & np.isfinite(sat)
    # the ground cloud is registered to the satellite DSM, so both carry its absolute
    # offset: one alignment, found on the satellite DSM, serves both
    ref, cell = truth.data.astype(np.float64), abs(truth.transform.a)
    if satellite_offset_m is not None:
        ref = shift_reference(ref, satellite_offset_m, cell)
    else:
        ref, _ = align_to_reference(sat, ref, cell)
    out = {"dsm_rmse_m": dsm_errors(combined, ref, mask=both).rmse_m,
           "satellite_dsm_rmse_m": dsm_errors(sat, ref, mask=both).rmse_m}
    # the seed's second comparison: only the cells the ground cameras saw (a ground point lies in them)
    band = np.zeros(truth.shape, bool)
    if cloud.source is not None and (cloud.source == SOURCE_GROUND).any():
        band = both & np.isfinite(highest_per_cell(cloud.xyz[cloud.source == SOURCE_GROUND], truth.transform,
                                                   truth.shape))
        if band.any():
            out.update(band_dsm_rmse_m=dsm_errors(combined, ref, mask=band).rmse_m,
                       band_satellite_dsm_rmse_m=dsm_errors(sat, ref, mask=band).rmse_m,
                       band_cells=int(band.sum()))
    model = _mesh_on_truth_grid(ws, truth)
    if model is not None:
        # the seed's Table 3 compares the combined *model* resampled to the DSM grid: the mesh,
        # whose visibility term removes satellite surfaces the ground cameras saw through
        mb = np.isfinite(model) & np.isfinite(sat)
        if mb.any():
            out.update(model_dsm_rmse_m=dsm_errors(model, ref, mask=mb).rmse_m,
                       model_satellite_dsm_rmse_m=dsm_errors(sat, ref, mask=mb).rmse_m)
        if "band_cells" in out:
            mband = mb & band
            if mband.any():
                out.update(band_model_dsm_rmse_m=dsm_errors(model, ref, mask=mband).rmse_m,
                           band_model_satellite_dsm_rmse_m=dsm_errors(sat, ref, mask=mband).rmse_m)
    return out


def _mesh_on_truth_grid(ws: Workspace, truth) -> np.ndarray | None:
    """mesh/mesh.ply as a first-return DSM on the truth grid (vertical rays, Embree)."""
    from crossview.geometry.geodesy import LocalFrame
    from crossview.io.mesh import read_mesh
    from crossview.synthetic.render import RayCaster

    if not (ws.mesh("mesh.ply").exists() and ws.mesh("offset.json").exists()):
        return None
    m = read_mesh(ws.mesh("mesh.ply"))
    if len(m.faces) == 0:
        return None
    origin = np.asarray(LocalFrame.load(ws.mesh("offset.json")).origin, np.float64)
    rows, cols = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    x, y = truth.xy_of(cols, rows)
    with np.errstate(divide="ignore", invalid="ignore"):       # a ray along a wall's plane: no height there
        z = RayCaster(m.vertices, m.faces).heights_from_above(np.asarray(x) - origin[0], np.asarray(y) - origin[1])
    z = z + origin[2]
    return np.where(np.isfinite(z), z, np.nan)


def evaluate_mesh(ws: Workspace, cfg: Config, satellite_offset_m=None) -> dict:
    """F-score against the truth mesh; with the satellite DSM's offset known (see
    `evaluate_registration`) also in the DSM's frame: a model built on an RPC-only DSM
    carries its metres of pointing error, which a 0.5 m tolerance cannot absorb."""
    from crossview.evaluation.metrics import mesh_accuracy
    from crossview.geometry.geodesy import LocalFrame
    from crossview.io.mesh import read_mesh

    if not (ws.mesh("mesh.ply").exists() and ws.truth("mesh.ply").exists() and ws.truth("frame.json").exists()):
        return {}
    tau = cfg.evaluation.mesh_tau_m
    truth_frame = LocalFrame.load(ws.truth("frame.json"))
    ref = read_mesh(ws.truth("mesh.ply"))
    out: dict = {"tau_m": tau}
    for key, name in (("", "mesh.ply"), ("poisson_", "poisson.ply")):
        p = ws.mesh(name)
        if not p.exists():
            continue
        est = read_mesh(p)
        v = est.vertices
        if ws.mesh("offset.json").exists():
            v = truth_frame.utm_to_local(LocalFrame.load(ws.mesh("offset.json")).local_to_utm(v))
        prf = mesh_accuracy(v, est.faces, ref.vertices, ref.faces, tau)
        if key:
            out["poisson_fscore"] = prf.fscore
        else:
            out.update(fscore=prf.fscore, precision=prf.precision, recall=prf.recall)
            if satellite_offset_m is not None:
                moved = v - np.asarray(satellite_offset_m, np.float64)
                out["fscore_in_dsm_frame"] = mesh_accuracy(moved, est.faces, ref.vertices, ref.faces, tau).fscore
    return out


TEXTURE_EVAL_VIEWS = 40   # held-out frames rendered at most (evenly spread)


def evaluate_texture(ws: Workspace, model_dir: Path | None = None, satellite_offset_m=None) -> dict:
    """The textured model rendered (Embree) into the held-out truth cameras, against the
    frames: PSNR over the pixels that hit the model. Held out = truth frames without a
    camera in registration/cameras (the texture bench leaves out every tenth); without
    any, every tenth frame is used and `heldout` is false. Rays follow the truth lens
    model, so the frames are compared as recorded, which equals undistorting both."""
    from crossview.geometry.geodesy import LocalFrame
    from crossview.geometry.pinhole import Intrinsics, PinholeCamera
    from crossview.geometry.transforms import SE3
    from crossview.io.colmap import read_colmap_model
    from crossview.io.trajectory import read_tum
    from crossview.texture.export import read_obj
    from crossview.texture.render import ModelRenderer, psnr
    from crossview.texture.sources import frame_index, iter_frames

    model_dir = Path(model_dir) if model_dir is not None else ws.stage_dir("texture")
    need = [model_dir / "model.obj", model_dir / "offset.json", ws.truth("trajectory.tum"),
            ws.truth("intrinsics.json"), ws.truth("frame.json")]
    if not all(p.exists() for p in need):
        return {}
    out: dict = {}
    rep = model_dir / "report.json"
    if rep.exists():
        counts = json.loads(rep.read_text()).get("counts", {})
        if "textured_ratio_of_seen" in counts:
            out["textured_face_ratio"] = counts["textured_ratio_of_seen"]
        for k in ("seam_diff_before", "seam_diff_after", "up_facing_from_ortho"):
            if k in counts:
                out[k] = counts[k]
    _, poses = read_tum(ws.truth("trajectory.tum"))
    K = Intrinsics.from_dict(json.loads(ws.truth("intrinsics.json").read_text()))
    truth_frame = LocalFrame.load(ws.truth("frame.json"))
    model_frame = LocalFrame.load(model_dir / "offset.json")
    # The model sits where the satellite DSM put it; with its offset known the truth
    # cameras move with it (`evaluate_mesh`), so the colours, not the DSM's pointing
    # error, are measured.
    shift = np.zeros(3) if satellite_offset_m is None else np.asarray(satellite_offset_m, np.float64)
    if satellite_offset_m is not None:
        out["frame"] = "dsm"
    used: set[int] = set()
    if ws.registration("cameras").exists():
        used = {frame_index(im.name) for im in read_colmap_model(ws.registration("cameras")).images}
    held = [i for i in range(len(poses)) if i not in used]
    out["heldout"] = bool(held)
    if not held:
        held = list(range(0, len(poses), 10))
    pick = sorted(set(np.linspace(0, len(held) - 1, min(TEXTURE_EVAL_VIEWS, len(held))).round().astype(int)))
    frames = [held[k] for k in pick]
    renderer = ModelRenderer(read_obj(model_dir / "model.obj"))
    sq, n, hits, total = 0.0, 0, 0, 0
    for fi, rgb in iter_frames(ws, frames):
        wfc = poses[fi]
        c = model_frame.utm_to_local(truth_frame.local_to_utm(wfc.t[None]) + shift)[0]
        cam = PinholeCamera(K, SE3(wfc.R.T, -wfc.R.T @ c))
        img, hit, _ = renderer.render(cam)
        ref = rgb.reshape(-1, 3).astype(np.float32)
        d = img[hit] - ref[hit]
        sq += float((d.astype(np.float64) ** 2).sum()) / 3.0
        n += int(hit.sum())
        hits += int(hit.sum())
        total += hit.size
    out["psnr_db"] = psnr(sq, n)
    out["eval_views"] = len(frames)
    out["eval_hit_fraction"] = hits / max(total, 1)
    return out


def _timings(ws: Workspace) -> tuple[dict, dict]:
    t, m = {}, {}
    for stage in ("satellite", "ground", "register", "mesh", "texture"):
        p = ws.report_path(stage)
        if p.exists():
            rep = json.loads(p.read_text())
            t[stage] = rep.get("wall_time_s")
            m[stage] = rep.get("peak_rss_mb")
    return t, m


def evaluate_workspace(ws: Workspace, cfg: Config, only: tuple[str, ...] | None = None) -> dict:
    """The nested metrics object; `only` restricts to some stages (the bench)."""
    want = lambda s: only is None or s in only  # noqa: E731
    truth = _truth_dsm(ws)
    metrics: dict = {}
    # the satellites' pointing offset, from the measured cells where the DSM was filled
    offset = lambda: metrics.get("satellite", {}).get("measured_offset_m",  # noqa: E731  (known once satellite ran)
                                                      metrics.get("satellite", {}).get("dsm_offset_m"))
    parts = (("satellite", lambda: evaluate_satellite(ws, truth)), ("ground", lambda: evaluate_ground(ws)),
             ("register", lambda: evaluate_registration(ws, offset())),
             ("mesh", lambda: evaluate_mesh(ws, cfg, offset())),
             ("texture", lambda: evaluate_texture(ws, satellite_offset_m=offset())))
    from concurrent.futures import ThreadPoolExecutor

    # The mesh and texture metrics need only the satellite offset and are mostly
    # ray casting and KD-tree queries, which release the GIL: they run side by side.
    with ThreadPoolExecutor(2) as pool:
        pending = {}
        for stage, fn in parts:
            if not want(stage):
                continue
            if stage in ("mesh", "texture"):
                pending[stage] = pool.submit(fn)
                continue
            vals = fn()
            if vals:
                metrics[STAGE_GROUPS[stage]] = vals
        for stage, fut in pending.items():
            vals = fut.result()
            if vals:
                metrics[STAGE_GROUPS[stage]] = vals
    if want("register"):
        comb = evaluate_combined(ws, truth, offset())
        if comb:
            metrics["combined"] = comb
    t, m = _timings(ws)
    if t:
        metrics["timings_s"] = {k: v for k, v in t.items() if want(k)}
        metrics["peak_rss_mb"] = {k: v for k, v in m.items() if want(k)}
    return metrics


def run(ctx) -> None:
    ws, cfg = ctx.ws, ctx.cfg
    if not ws.truth_dir.is_dir():
        from crossview.errors import InputError

        raise InputError("no truth folder: evaluation needs reference data (dsm.tif, trajectory.tum, mesh.ply, ...)",
                         ws.truth_dir)
    with ctx.report.phase("metrics"):
        metrics = evaluate_workspace(ws, cfg)
    with ctx.report.phase("report"):
        from crossview.evaluation.report import write_report

        write_report(ws, metrics)
    write_json(ws.evaluation("metrics.json"), metrics)
    ctx.report.counts["metric_groups"] = len(metrics)

"""The pycolmap baseline of the ground bench: SIFT, sequential matching and
incremental mapping on the same frames (one OPENCV camera, self-calibrated).
Subsampled to at most BASELINE_MAX_FRAMES frames (COLMAP on 2 cores takes well
over 20 minutes on a few thousand frames); the subsampling is reported."""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

BASELINE_MAX_FRAMES = 600


def colmap_reconstruct(image_dir: Path, work: Path, names: list[str], overlap: int = 10,
                       max_features: int = 4000, single_camera: bool = True):
    """-> the largest pycolmap Reconstruction (or None) and its time in s."""
    import pycolmap

    t0 = time.perf_counter()
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = max_features
    ext.num_threads = 2
    pycolmap.extract_features(db, image_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    pycolmap.match_sequential(db, pairing_options=pairing, device=pycolmap.Device.cpu)
    out = work / "sparse"
    out.mkdir(exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    recs = pycolmap.incremental_mapping(db, image_dir, out, options=opts)
    best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
    return best, time.perf_counter() - t0


def centres_by_name(rec) -> dict[str, np.ndarray]:
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            p = im.cam_from_world()
            R = p.rotation.matrix()
            out[im.name] = -R.T @ np.asarray(p.translation)
    return out


def run_baseline(ws) -> dict:
    from crossview.evaluation.metrics import ate
    from crossview.io.trajectory import read_tum
    from crossview.io.video import iter_video_frames

    videos = ws.ground_videos()
    if not videos:
        return {"ground.baseline_note": "no video input"}
    t_ref, P_ref = read_tum(ws.truth("trajectory.tum"))
    n = len(t_ref)
    step = max(1, int(np.ceil(n / BASELINE_MAX_FRAMES)))
    work = Path(tempfile.mkdtemp(prefix="cv_colmap_"))
    try:
        imgs = work / "images"
        imgs.mkdir()
        names = []
        for i, _, img in iter_video_frames(videos[0], stride=step):
            name = f"frame_{i:06d}.png"
            cv2.imwrite(str(imgs / name), img)
            names.append(name)
        rec, dt = colmap_reconstruct(imgs, work, names)
        out = {"ground.baseline_time_s": round(dt, 1), "ground.baseline_frame_step": step,
               "ground.baseline_frames": len(names)}
        if step > 1:
            out["ground.baseline_note"] = (f"pycolmap on every {step}th frame ({len(names)} of {n}): "
                                           f"all frames would take well over 20 minutes on 2 cores")
        if rec is None:
            out["ground.baseline_registered"] = 0
            return out
        cs = centres_by_name(rec)
        idx = np.array(sorted(int(k[6:12]) for k in cs))
        est = np.array([cs[f"frame_{i:06d}.png"] for i in idx])
        ref = np.array([P_ref[i].t for i in idx])
        a = ate(est, ref, align="sim3")
        out.update({"ground.baseline_registered": int(len(idx)), "ground.baseline_ate_rmse_m": a["rmse_m"]})
        cam = next(iter(rec.cameras.values()))
        out["ground.baseline_focal_px"] = float(cam.params[0])
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)

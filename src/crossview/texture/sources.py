"""Where the texturing views come from: the registered cameras (COLMAP, UTM), the
ground frames (a frame folder or the video, frame index from the image name) and
the orthophoto (GeoTIFF). I/O only; the algorithm modules see arrays."""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from crossview.errors import InputError
from crossview.geometry.geodesy import LocalFrame
from crossview.geometry.ortho import OrthoCamera
from crossview.geometry.transforms import SE3
from crossview.texture.views import Undistorter, View, ground_view, ortho_rgb, ortho_view
from crossview.workspace import Workspace

log = logging.getLogger("crossview.texture")
_FRAME_RE = re.compile(r"(\d+)(?=\.[A-Za-z0-9]+$)")


@dataclass(frozen=True, eq=False)
class GroundViews:
    views: list[View]
    frame_index: list[int]            # video frame of each view
    names: list[str]
    undistort: dict[int, Undistorter]  # camera id -> its undistorter
    camera_of: list[int]
    registered: int                   # images in the model
    broken: list[str]                 # images skipped for a broken camera
    stride: int                       # every stride-th usable image was taken


def frame_index(name: str) -> int | None:
    m = _FRAME_RE.search(Path(name).name)
    return int(m.group(1)) if m else None


def _camera_ok(K, pose: SE3) -> str | None:
    vals = [K.fx, K.fy, K.cx, K.cy, K.k1, K.k2, K.p1, K.p2]
    if not all(math.isfinite(v) for v in vals):
        return "non-finite intrinsics"
    if not (np.isfinite(pose.R).all() and np.isfinite(pose.t).all()):
        return "non-finite pose"
    if abs(np.linalg.det(pose.R) - 1.0) > 1e-3:
        return "pose rotation is not a rotation"
    if not (0 < K.cx < K.width and 0 < K.cy < K.height):
        return "principal point outside the image"
    return None


def select_ground_views(model, frame: LocalFrame, max_views: int, stride: int | None) -> GroundViews:
    """Every n-th registered image (by frame index), in the mesh's local frame."""
    named = []
    broken = []
    for im in model.images:
        fi = frame_index(im.name)
        if fi is None:
            broken.append(f"{im.name}: no frame index in the name")
            continue
        K = model.cameras[im.camera_id]
        why = _camera_ok(K, im.pose)
        if why:
            broken.append(f"{im.name}: {why}")
            continue
        named.append((fi, im))
    for b in broken:
        log.warning("texture: skipping view %s", b)
    named.sort(key=lambda t: t[0])
    step = stride or max(1, math.ceil(len(named) / max_views))
    chosen = named[::step]
    views, idx, names, cam_of = [], [], [], []
    und: dict[int, Undistorter] = {}
    for fi, im in chosen:
        K = model.cameras[im.camera_id]
        if im.camera_id not in und:
            und[im.camera_id] = Undistorter.for_camera(K)
        c_local = frame.utm_to_local((-im.pose.R.T @ im.pose.t)[None])[0]
        views.append(ground_view(im.name, K, SE3(im.pose.R, -im.pose.R @ c_local)))
        idx.append(fi)
        names.append(im.name)
        cam_of.append(im.camera_id)
    return GroundViews(views, idx, names, und, cam_of, len(model.images), broken, step)


def iter_frames(ws: Workspace, wanted: list[int]) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, RGB uint8) of the wanted frames, in increasing frame order."""
    from crossview.io.video import iter_video_frames, read_frame

    want = set(wanted)
    frames = ws.ground_frames()
    if frames:
        by_index = {}
        for k, p in enumerate(frames):
            fi = frame_index(p.name)
            by_index[fi if fi is not None else k] = p
        for fi in sorted(want):
            if fi not in by_index:
                raise InputError(f"no frame {fi} in the frame folder", ws.ground_inputs / "frames")
            yield fi, read_frame(by_index[fi])[..., ::-1]
        return
    videos = ws.ground_videos()
    if not videos:
        raise InputError("no ground video or frames folder: the views cannot be read", ws.ground_inputs)
    last = max(want) if want else -1
    seen = set()
    for fi, _, bgr in iter_video_frames(videos[0]):
        if fi in want:
            seen.add(fi)
            yield fi, bgr[..., ::-1]
        if fi >= last:
            break
    missing = want - seen
    if missing:
        raise InputError(f"the video ends before frame {min(missing)} of a registered camera", videos[0])


@dataclass(frozen=True, eq=False)
class OrthoSource:
    view: View
    image: np.ndarray          # (H, W, 3) float32 upsampled, raw radiometry
    valid: np.ndarray          # (H, W) bool
    native_gsd: float


def read_ortho(path: Path, frame: LocalFrame, upsample: int) -> OrthoSource:
    import cv2

    from crossview.io.raster import read_raster

    if not path.exists():
        raise InputError("no orthophoto; run `crossview satellite WS` first (the texture uses it for roofs)", path)
    r = read_raster(path)
    if r.count < 3:
        raise InputError(f"the orthophoto has {r.count} band(s), RGB needs 3", path)
    rgb, valid = ortho_rgb(r.bands, r.nodata)
    if not valid.any():
        raise InputError("the orthophoto has no valid pixel", path)
    cam = OrthoCamera(r.transform, rgb.shape[1], rgb.shape[0], (frame.origin[0], frame.origin[1]))
    up = cam.upsampled(upsample)
    big = cv2.resize(rgb, (up.width, up.height), interpolation=cv2.INTER_CUBIC)
    ok = cv2.resize(valid.astype(np.uint8), (up.width, up.height), interpolation=cv2.INTER_NEAREST) > 0
    return OrthoSource(ortho_view(up), np.maximum(big, 0), ok, cam.gsd)

"""COLMAP sparse models (binary) through pycolmap, with crossview types at the edge.

pycolmap >= 3.12 models poses through rigs and frames: every camera gets a
trivial rig (rig_id = camera_id) and every image a trivial frame (frame_id =
image_id) holding its pose, and `write_binary` also writes rigs.bin and
frames.bin. Only registered (posed) images are written, so every image read
back has a pose.

Keypoints are in crossview pixels (top-left pixel centre at (0, 0)); COLMAP's
are +0.5, and `pinhole` does the shift, as it does for the principal point.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from crossview.errors import InputError
from crossview.geometry.pinhole import Intrinsics, from_colmap_pixels, to_colmap_pixels
from crossview.geometry.transforms import SE3
from crossview.io.atomic import atomic_dir

NO_POINT = -1  # crossview's "keypoint without a 3D point" (COLMAP uses 2^64 - 1)


# eq=False: the generated __eq__ would compare arrays and raise.
@dataclass(frozen=True, eq=False)
class ColmapImage:
    image_id: int
    camera_id: int
    name: str
    pose: SE3  # cam_from_world
    keypoints: np.ndarray | None = None  # (n, 2), crossview pixel convention
    point3D_ids: np.ndarray | None = None  # (n,) int64, NO_POINT where unobserved

    def __post_init__(self):
        object.__setattr__(self, "image_id", int(self.image_id))
        object.__setattr__(self, "camera_id", int(self.camera_id))
        if self.keypoints is not None:
            kp = np.asarray(self.keypoints, np.float64).reshape(-1, 2)
            object.__setattr__(self, "keypoints", kp)
        if self.point3D_ids is not None:
            ids = np.asarray(self.point3D_ids, np.int64).reshape(-1)
            if self.keypoints is None or len(ids) != len(self.keypoints):
                raise ValueError(f"image {self.image_id}: point3D_ids need one entry per keypoint")
            object.__setattr__(self, "point3D_ids", ids)


# eq=False: the generated __eq__ would compare arrays and raise.
@dataclass(frozen=True, eq=False)
class PointTracks:
    """3D points as arrays; `tracks[i]` is an (m, 2) int array of (image_id, keypoint index)."""

    xyz: np.ndarray  # (n, 3)
    rgb: np.ndarray  # (n, 3) uint8
    error: np.ndarray  # (n,) mean reprojection error in pixels, -1 when unknown (COLMAP's default)
    tracks: tuple[np.ndarray, ...]
    ids: np.ndarray | None = None  # (n,) point3D ids; 1..n when not given

    def __post_init__(self):
        xyz = np.asarray(self.xyz, np.float64).reshape(-1, 3)
        n = len(xyz)
        rgb = np.asarray(self.rgb, np.uint8).reshape(-1, 3)
        err = np.asarray(self.error, np.float64).reshape(-1)
        tracks = tuple(np.asarray(t, np.int64).reshape(-1, 2) for t in self.tracks)
        ids = np.arange(1, n + 1, dtype=np.int64) if self.ids is None else np.asarray(self.ids, np.int64).reshape(-1)
        if not (len(rgb) == len(err) == len(tracks) == len(ids) == n):
            raise ValueError("xyz, rgb, error, tracks and ids must have one entry per point")
        if n and (ids.min() < 0 or len(np.unique(ids)) != n):
            raise ValueError("point3D ids must be unique and non-negative")
        for name, v in (("xyz", xyz), ("rgb", rgb), ("error", err), ("tracks", tracks), ("ids", ids)):
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return len(self.xyz)


class ColmapModel(NamedTuple):
    cameras: dict[int, Intrinsics]
    images: list[ColmapImage]
    points: PointTracks | None


def _rigid(pose: SE3):
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t)


def _check_observations(images: list[ColmapImage], points: PointTracks | None) -> None:
    """Validate the tracks before pycolmap sees them: its own checks fire part-way
    through building the model, with C++ messages that do not name the point."""
    by_id = {im.image_id: im for im in images}
    owner = {im.image_id: np.full(0 if im.keypoints is None else len(im.keypoints), NO_POINT, np.int64)
             for im in images}
    if points is not None:
        for pid, track in zip(points.ids.tolist(), points.tracks):
            for iid, k in track.tolist():
                if iid not in by_id:
                    raise ValueError(f"point {pid} is observed in unknown image {iid}")
                if not 0 <= k < len(owner[iid]):
                    raise ValueError(f"point {pid}: image {iid} has no keypoint {k} ({len(owner[iid])} keypoints)")
                if owner[iid][k] != NO_POINT:
                    raise ValueError(f"keypoint {k} of image {iid} is in the tracks of points {owner[iid][k]} and {pid}")
                owner[iid][k] = pid
    for im in images:
        if im.point3D_ids is not None and not np.array_equal(owner[im.image_id], im.point3D_ids):
            raise ValueError(f"image {im.image_id}: point3D_ids disagree with the point tracks")


def write_colmap_model(folder: str | Path, cameras: dict[int, Intrinsics], images: list[ColmapImage],
                       points: PointTracks | None = None) -> Path:
    """Write cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin into `folder`.

    The tracks are the one source of observations; an image's `point3D_ids`, when
    given, must agree with them.
    """
    import pycolmap

    ids = [im.image_id for im in images]
    if len(set(ids)) != len(ids):
        raise ValueError("image ids must be unique")
    for im in images:
        if im.camera_id not in cameras:
            raise ValueError(f"image {im.image_id} uses unknown camera {im.camera_id}")
    _check_observations(images, points)

    rec = pycolmap.Reconstruction()
    for cid, intr in sorted(cameras.items()):
        rec.add_camera_with_trivial_rig(intr.to_pycolmap(camera_id=cid))
    for im in images:
        kp = np.zeros((0, 2)) if im.keypoints is None else to_colmap_pixels(im.keypoints)
        pim = pycolmap.Image(name=im.name, keypoints=kp, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(pim, _rigid(im.pose))
    if points is not None:
        for i, pid in enumerate(points.ids.tolist()):
            track = pycolmap.Track([pycolmap.TrackElement(iid, k) for iid, k in points.tracks[i].tolist()])
            p = pycolmap.Point3D(xyz=points.xyz[i], color=points.rgb[i], error=float(points.error[i]), track=track)
            rec.add_point3D_with_id(pid, p)

    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        rec.write_binary(str(tmp))
    return folder


def read_colmap_model(folder: str | Path) -> ColmapModel:
    """Read a binary (or text) COLMAP model; images sorted by id, points by id."""
    import pycolmap

    folder = Path(folder)
    if not (folder / "cameras.bin").exists() and not (folder / "cameras.txt").exists():
        raise InputError("not a COLMAP model (no cameras.bin or cameras.txt)", folder)
    rec = pycolmap.Reconstruction()
    try:
        rec.read(str(folder))
    except Exception as e:  # pycolmap raises bare RuntimeError / ValueError on broken files
        raise InputError(f"cannot read COLMAP model: {e}", folder) from e

    cameras = {}
    for cid, cam in rec.cameras.items():
        try:
            cameras[int(cid)] = Intrinsics.from_pycolmap(cam)
        except ValueError as e:
            raise InputError(f"camera {cid}: {e}", folder) from e

    images = []
    for iid in sorted(rec.images.keys()):
        im = rec.images[iid]
        pose = im.cam_from_world()
        pts = im.points2D
        kp = ids = None
        if len(pts):
            kp = from_colmap_pixels(np.array([p.xy for p in pts], np.float64))
            ids = np.array([p.point3D_id if p.has_point3D() else NO_POINT for p in pts], np.int64)
        images.append(ColmapImage(int(iid), int(im.camera_id), im.name,
                                  SE3(pose.rotation.matrix(), np.asarray(pose.translation)), kp, ids))

    pids = sorted(rec.points3D.keys())
    if not pids:
        return ColmapModel(cameras, images, None)
    pts3 = [rec.points3D[pid] for pid in pids]
    points = PointTracks(
        xyz=np.array([p.xyz for p in pts3]),
        rgb=np.array([p.color for p in pts3], np.uint8),
        error=np.array([p.error for p in pts3]),
        tracks=tuple(np.array([(e.image_id, e.point2D_idx) for e in p.track.elements], np.int64).reshape(-1, 2)
                     for p in pts3),
        ids=np.array(pids, np.int64),
    )
    return ColmapModel(cameras, images, points)

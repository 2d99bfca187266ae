"""TUM trajectories: one pose per line, `timestamp tx ty tz qx qy qz qw`.

TUM stores world_from_cam (the camera's position and orientation in the world)
with the quaternion scalar *last*; `transforms` uses (w, x, y, z), so the
reordering happens here and only here. Lines starting with '#' are comments.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from crossview.errors import InputError
from crossview.geometry.transforms import SE3, quaternion_from_rotation, rotation_from_quaternion
from crossview.io.atomic import write_text

HEADER = "# timestamp tx ty tz qx qy qz qw\n"
# Quaternions in text files carry a few digits only; a norm this far from 1
# means the columns are not a quaternion at all.
_QUAT_NORM_TOL = 1e-3


def write_tum(path: str | Path, timestamps: Sequence[float], poses_world_from_cam: Sequence[SE3]) -> Path:
    timestamps = np.asarray(timestamps, np.float64).reshape(-1)
    if len(timestamps) != len(poses_world_from_cam):
        raise ValueError(f"{len(timestamps)} timestamps for {len(poses_world_from_cam)} poses")
    lines = [HEADER]
    for t, pose in zip(timestamps.tolist(), poses_world_from_cam):
        w, x, y, z = quaternion_from_rotation(pose.R)
        # repr gives the shortest text that parses back to the same double.
        fields = (t, *pose.t.tolist(), float(x), float(y), float(z), float(w))
        lines.append(" ".join(repr(float(v)) for v in fields) + "\n")
    return write_text(path, "".join(lines))


def read_tum(path: str | Path) -> tuple[np.ndarray, list[SE3]]:
    """-> (timestamps (n,), world_from_cam poses). Malformed lines raise InputError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read trajectory: {e}", path) from e
    stamps, poses = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise InputError(f"line {lineno}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(parts)}", path)
        try:
            v = np.array([float(p) for p in parts])
        except ValueError:
            raise InputError(f"line {lineno}: not a number in {line!r}", path) from None
        if not np.all(np.isfinite(v)):
            raise InputError(f"line {lineno}: non-finite value in {line!r}", path)
        q_wxyz = np.array([v[7], v[4], v[5], v[6]])
        norm = np.linalg.norm(q_wxyz)
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise InputError(f"line {lineno}: quaternion norm {norm:.6g} is not 1", path)
        stamps.append(v[0])
        poses.append(SE3.from_Rt(rotation_from_quaternion(q_wxyz), v[1:4]))
    return np.array(stamps, np.float64), poses

"""The prepared points on disk, written once per stage run.

Tile tasks then carry the ids of their points and read them memory-mapped (as s2p
and CARS hand tiles a path, not pixels): the task graph stays small however large
the city, and the main process never holds a second copy of every tile's points.
Workers must see the workspace's filesystem (local workers do; a cluster needs a
shared mount, as for the inputs themselves).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from crossview.mesh.prepare import RayPoints

_FIELDS = ("xyz", "source", "vis_offsets", "vis_ids", "vertical")


def save_points(points: RayPoints, folder: Path) -> None:
    for name in _FIELDS:
        np.save(Path(folder) / f"{name}.npy", getattr(points, name), allow_pickle=False)


def load_subset(folder: Path, ids: np.ndarray) -> RayPoints:
    """The rows `ids` of the stored points, read through a memory map (only their pages)."""
    stored = RayPoints(*(np.load(Path(folder) / f"{name}.npy", mmap_mode="r", allow_pickle=False)
                         for name in _FIELDS))
    sub = stored.subset(ids)
    # Fancy indexing of a memmap already copies; the arrays are plain, the file closable.
    return RayPoints(*(np.asarray(getattr(sub, name)) for name in _FIELDS))

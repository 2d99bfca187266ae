"""The map of one tracking segment: keyframes (pose, ORB keypoints, the map point
each keypoint observes) and map points (position, latest descriptor, colour,
observations). Plain arrays grown by doubling; no I/O."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.transforms import SE3


@dataclass(eq=False)
class Keyframe:
    frame: int                      # frame index (COLMAP image id - 1)
    pose: SE3                       # cam_from_world
    kp: np.ndarray                  # (m, 2) pixels
    desc: np.ndarray                # (m, 32) uint8
    pids: np.ndarray                # (m,) map point per keypoint, -1 for none
    rgb: np.ndarray                 # (m, 3) uint8 colour at the keypoints


@dataclass(eq=False)
class FrameTrack:
    """What a tracked frame saw: enough to refine its pose against the final map."""
    frame: int
    time: float
    pose: SE3
    ref_kf: int                     # keyframe index the pose is relative to
    rel: SE3                        # pose @ keyframes[ref_kf].pose^-1 at tracking time
    pids: np.ndarray
    px: np.ndarray
    is_keyframe: bool = False


class SlamMap:
    def __init__(self):
        self.keyframes: list[Keyframe] = []
        self.n = 0
        self.xyz = np.zeros((256, 3))
        self.desc = np.zeros((256, 32), np.uint8)
        self.rgb = np.zeros((256, 3), np.uint8)
        self.alive = np.zeros(256, bool)
        self.first_kf = np.zeros(256, np.int64)
        self.obs: list[dict[int, int]] = []         # per point: keyframe index -> keypoint row

    def _grow(self, extra: int) -> None:
        need = self.n + extra
        if need <= len(self.xyz):
            return
        cap = max(need, 2 * len(self.xyz))
        for name in ("xyz", "desc", "rgb", "alive", "first_kf"):
            a = getattr(self, name)
            b = np.zeros((cap,) + a.shape[1:], a.dtype)
            b[:self.n] = a[:self.n]
            setattr(self, name, b)

    def add_keyframe(self, kf: Keyframe) -> int:
        self.keyframes.append(kf)
        return len(self.keyframes) - 1

    def add_points(self, xyz: np.ndarray, desc: np.ndarray, rgb: np.ndarray, kf_a: int, rows_a: np.ndarray,
                   kf_b: int, rows_b: np.ndarray) -> np.ndarray:
        """New points seen by keypoints rows_a of keyframe kf_a and rows_b of kf_b."""
        m = len(xyz)
        self._grow(m)
        ids = np.arange(self.n, self.n + m)
        self.xyz[ids], self.desc[ids], self.rgb[ids] = xyz, desc, rgb
        self.alive[ids] = True
        self.first_kf[ids] = max(kf_a, kf_b)
        self.n += m
        for pid, ra, rb in zip(ids.tolist(), rows_a.tolist(), rows_b.tolist()):
            self.obs.append({kf_a: ra, kf_b: rb})
        self.keyframes[kf_a].pids[rows_a] = ids
        self.keyframes[kf_b].pids[rows_b] = ids
        return ids

    def add_observations(self, kf: int, pids: np.ndarray, rows: np.ndarray) -> None:
        k = self.keyframes[kf]
        for pid, r in zip(pids.tolist(), rows.tolist()):
            if self.alive[pid] and kf not in self.obs[pid]:
                self.obs[pid][kf] = r
                k.pids[r] = pid

    def remove_observation(self, pid: int, kf: int) -> None:
        r = self.obs[pid].pop(kf, None)
        if r is not None:
            self.keyframes[kf].pids[r] = -1
        if len(self.obs[pid]) < 2:
            self.kill([pid])

    def kill(self, pids) -> None:
        for pid in np.asarray(pids, int).tolist():
            if not self.alive[pid]:
                continue
            self.alive[pid] = False
            for kf, r in self.obs[pid].items():
                if self.keyframes[kf].pids[r] == pid:
                    self.keyframes[kf].pids[r] = -1
            self.obs[pid] = {}

    def geometry(self) -> tuple[np.ndarray, list]:
        """Point positions and keyframe poses, to restore after a rejected adjustment
        (observations removed meanwhile stay removed)."""
        return self.xyz.copy(), [kf.pose for kf in self.keyframes]

    def restore_geometry(self, saved: tuple[np.ndarray, list]) -> None:
        xyz, poses = saved
        self.xyz[:len(xyz)] = xyz
        for kf, pose in zip(self.keyframes, poses):
            kf.pose = pose

    def points_of(self, kf_indices) -> np.ndarray:
        """Alive map points observed by any of the keyframes."""
        ids = [k.pids[k.pids >= 0] for k in (self.keyframes[i] for i in kf_indices)]
        if not ids:
            return np.zeros(0, int)
        u = np.unique(np.concatenate(ids))
        return u[self.alive[u]]

    def observations(self, pids) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point, keyframe, keypoint row) of every observation of `pids`, in point order."""
        pids = np.asarray(pids, np.int64)
        obs = self.obs
        lens = np.fromiter((len(obs[p]) for p in pids.tolist()), np.int64, len(pids))
        n = int(lens.sum())
        return (np.repeat(pids, lens), np.fromiter((k for p in pids.tolist() for k in obs[p]), np.int64, n),
                np.fromiter((r for p in pids.tolist() for r in obs[p].values()), np.int64, n))

    def n_alive(self) -> int:
        return int(self.alive[:self.n].sum())

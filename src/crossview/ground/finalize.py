"""Poses of every tracked frame against the final (fully adjusted) map.

Keyframes take their adjusted pose. A non-keyframe is re-resected: its pose
relative to its reference keyframe at tracking time is carried onto that
keyframe's adjusted pose, then refined motion-only (LM) on the 2D-3D matches it
had, with the final points and intrinsics. Only when fewer than `min_matches`
of those points survived is the carried pose kept as it is (the seed
interpolates every non-keyframe; we refine because it is cheap and exact)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3, Sim3, pose_under
from crossview.ground import twoview
from crossview.ground.tracker import Segment


@dataclass
class FramePose:
    frame: int
    time: float
    pose: SE3               # cam_from_world
    kind: str               # "keyframe", "refined", "carried"


def segment_poses(seg: Segment, K: Intrinsics, max_px: float = 4.0, min_matches: int = 12) -> list[FramePose]:
    smap = seg.smap
    out: dict[int, FramePose] = {}
    for tr in seg.tracks:
        kf = smap.keyframes[tr.ref_kf]
        if tr.is_keyframe:
            out[tr.frame] = FramePose(tr.frame, tr.time, kf.pose, "keyframe")
            continue
        carried = tr.rel.compose(kf.pose)
        carried = SE3(carried.R, carried.t)
        alive = smap.alive[tr.pids] if len(tr.pids) else np.zeros(0, bool)
        if alive.sum() >= min_matches:
            pose, inl = twoview.refine_pose(K, smap.xyz[tr.pids[alive]], tr.px[alive], carried, max_px)
            if inl.sum() >= min_matches:
                out[tr.frame] = FramePose(tr.frame, tr.time, pose, "refined")
                continue
        out[tr.frame] = FramePose(tr.frame, tr.time, carried, "carried")
    if seg.anchor_kf >= 0:
        P = smap.keyframes[seg.anchor_kf].pose
        for frame, t, B in seg.bridged:
            if frame not in out:
                q = B.compose(P)
                out[frame] = FramePose(frame, t, SE3(q.R, q.t), "bridged")
    return [out[f] for f in sorted(out)]


def link_transform(prev: Segment, seg: Segment) -> Sim3 | None:
    """Sim3 from `seg`'s map frame into `prev`'s, from the dead-reckoned poses of seg's
    first keyframe and of its last keyframe the dead reckoning reached (scale: the
    distances between the two, dead-reckoned and in seg's map)."""
    L = seg.link
    if L is None or prev.anchor_kf < 0 or len(seg.smap.keyframes) < 2:
        return None
    kfs = seg.smap.keyframes
    poses = L["poses"]
    if kfs[0].frame not in poses:
        return None
    far = [k for k in kfs[1:] if k.frame in poses]
    if not far:
        return None
    Pa, Pb = kfs[0].pose, far[-1].pose
    A, B = poses[kfs[0].frame], poses[far[-1].frame]
    d_new = np.linalg.norm(Pb.center - Pa.center)
    d_old = np.linalg.norm(B.center - A.center)
    if d_new <= 0 or d_old <= 0:
        return None
    to_anchor = Sim3(A.R.T, A.center, d_old / d_new)
    anchor_to_old = prev.smap.keyframes[prev.anchor_kf].pose.inverse()
    return Sim3.compose(anchor_to_old, Sim3.compose(to_anchor, Pa))


def chain(segments: list[Segment]) -> list[tuple[int, Sim3]]:
    """For each segment: (group id, Sim3 into the group's first segment). Segments put
    on the GPS track share its frame: one group, no link needed."""
    out: list[tuple[int, Sim3]] = []
    gps_group = None
    for i, seg in enumerate(segments):
        if seg.gps is not None and seg.gps.ok:
            gps_group = i if gps_group is None else gps_group
            out.append((gps_group, Sim3.identity()))
            continue
        S = None
        if seg.link is not None and seg.link["prev"] < i:
            S = link_transform(segments[seg.link["prev"]], seg)
        if S is None:
            out.append((i, Sim3.identity()))
        else:
            g, S_prev = out[seg.link["prev"]]
            out.append((g, Sim3.compose(S_prev, S)))
    return out


def transform_segment(seg: Segment, S: Sim3, poses: list[FramePose]) -> list[FramePose]:
    """Map a segment (its map in place, and its frame poses) through S."""
    smap = seg.smap
    smap.xyz[:smap.n] = S.apply(smap.xyz[:smap.n])
    for kf in smap.keyframes:
        kf.pose = pose_under(kf.pose, S)
    return [FramePose(p.frame, p.time, pose_under(p.pose, S), p.kind) for p in poses]

"""Frame-by-frame tracking of one video into map segments (seed 3.2.2, Figure 5).

init: a reference frame is matched to each new frame until the essential matrix
gives enough inliers and parallax; the frames in between are then resected.
tracking: the pose is predicted with a constant-velocity model, local map points
are projected and matched inside a window around their prediction, the pose
comes from PnP-RANSAC seeded with the prediction and a motion-only refinement,
redone after optical flow from the previous frame has refined the matched
keypoints (`klt`). A frame that cannot become a keyframe is posed on that flow
alone, without features (`flow_track`).
A frame with too few matches falls back to brute-force matching against the last
keyframes + PnP-RANSAC and becomes a keyframe; when that fails too the segment
ends and a new one is initialized (never an exception).
keyframes: when the tracked count drops below `keyframe_min_ratio` of the
reference keyframe's, or after `keyframe_max_gap` frames; new points are
triangulated against earlier keyframes (`triangulation_keyframes`, the widest
baseline first), weak points culled, then a local BA
runs, and every `full_every` keyframes (once the map has grown by `full_growth`
since the last) a full one, both self-calibrating.
closing a segment: its scale drift is levelled by the camera height
(`height_scale`), it is put on the GPS track when there is one (`gps_prior`), and
the final BA holds its keyframes to where those put them.
"""
from __future__ import annotations

import logging
import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from time import perf_counter

import numpy as np
from scipy.spatial import cKDTree

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.ground import bundle, features, gps_prior, height_scale, klt, twoview
from crossview.ground.slam_map import FrameTrack, Keyframe, SlamMap

log = logging.getLogger("crossview.ground")
BRIDGE_SPEED_FRAMES = 10    # dead reckoning keeps the velocity of the last this many frames
PLAUSIBLE_STEPS = 10        # the plausible jump of a frame scales with the median step of this many
LINK_FRAMES = 15            # dead reckoning into a new segment: the baseline of its link scale
MAX_TURN_DEG = 30.0         # per frame: the synthetic drive turns corners at ~16 deg per frame
CORNER_SCALE = (0.5, 1.1)   # plausible radial scale 1 + k1 r^2 + k2 r^4 at the image corner


@dataclass
class Segment:
    smap: SlamMap
    tracks: list[FrameTrack] = field(default_factory=list)
    full_bas: int = 0
    bridged: list[tuple[int, float, SE3]] = field(default_factory=list)   # dead-reckoned frames after the segment
    anchor_kf: int = -1             # keyframe the bridged poses are relative to
    link: dict | None = None        # how this segment hangs on the previous one (see Tracker._link)
    gps: gps_prior.Alignment | None = None   # with a GPS track: how the segment was put on it
    height: height_scale.HeightScale | None = None   # how its scale drift was levelled by the camera height


@dataclass
class _Obs:
    frame: int
    time: float
    kp: np.ndarray
    desc: np.ndarray
    rgb: np.ndarray
    gray: np.ndarray


def _rgb_at(bgr: np.ndarray, kp: np.ndarray) -> np.ndarray:
    r = np.clip(np.round(kp[:, 1]).astype(int), 0, bgr.shape[0] - 1)
    c = np.clip(np.round(kp[:, 0]).astype(int), 0, bgr.shape[1] - 1)
    return bgr[r, c, ::-1].copy()


def plausible_lens(K: Intrinsics) -> bool:
    """Radial scale between CORNER_SCALE everywhere out to the image corner."""
    rc2 = max(((x - K.cx) / K.fx) ** 2 + ((y - K.cy) / K.fy) ** 2 for x in (0, K.width) for y in (0, K.height))
    r2 = np.linspace(0.0, rc2, 16)
    s = 1 + K.k1 * r2 + K.k2 * r2 * r2
    return bool(np.all((s >= CORNER_SCALE[0]) & (s <= CORNER_SCALE[1])))


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


class Tracker:
    def __init__(self, K: Intrinsics, cfg, extractor=None, gps: gps_prior.GpsTrack | None = None,
                 camera_height_m: float | None = None):
        self.K, self.cfg, self.b = K, cfg, cfg.bundle
        self.gps = gps
        self.camera_height_m = camera_height_m     # the height-scale reference (None: the map's own unit)
        self.extract = extractor or features.OrbExtractor(cfg.n_features)
        self.segments: list[Segment] = []
        self.seg: Segment | None = None
        self.ref: _Obs | None = None          # init reference
        self.pending: list[_Obs] = []         # frames between the reference and the init frame
        self.last: list[tuple[int, SE3]] = []  # (frame, pose) of the last two tracked frames
        self.steps: list[float] = []           # per-frame camera steps of the recent tracked frames
        self.ref_kf_tracked = 0
        self.since_kf = 0
        self.kfs_since_full = 0
        self.focal_free = False
        self.bridge: dict | None = None
        self.prev_obs: _Obs | None = None
        self.prev_obs_for_track: _Obs | None = None
        self.flow_from: tuple | None = None    # (segment, frame, gray, {pid: px}) of the last tracked frame
        self.stats = {"fallbacks": 0, "local_ba": 0, "full_ba": 0, "lost": 0, "sharp_turns": 0}
        self._ba_pool: ProcessPoolExecutor | None = None
        self._ba_pending: tuple[bundle.Problem, Future] | None = None   # the local BA solving in the background

    # -- public ---------------------------------------------------------------------
    # -- bridging a loss (a sharp turn: rotation without parallax) ------------------------
    def _start_bridge(self) -> None:
        """Dead reckoning from the last keyframe: the frame-to-frame rotation is still
        measurable without a map, the car keeps its speed in its own frame."""
        self._join_bundle()
        seg = self.seg
        if seg is None or len(self.last) < 2 or len(seg.smap.keyframes) < 2:
            self.bridge = None
            return
        kfs = seg.smap.keyframes
        kf = len(kfs) - 1
        P = kfs[kf].pose
        f2, p2 = self.last[-1]
        q2 = p2.compose(P.inverse())                                      # cam_from_anchor
        # The velocity over the keyframes of the last BRIDGE_SPEED_FRAMES (at least the
        # last two keyframes), in the anchor frame: the last two frame poses are the ones
        # tracking was failing on, and a speed from them put the next segment's scale off
        # by 5-9x on the small city (it sets the link scale).
        j = kf - 1
        while j > 0 and kfs[kf].frame - kfs[j].frame < BRIDGE_SPEED_FRAMES:
            j -= 1
        v = P.R @ (P.center - kfs[j].pose.center) / max(1, kfs[kf].frame - kfs[j].frame)
        seg.anchor_kf = kf
        self.bridge = {"seg": seg, "R": q2.R, "C": q2.center, "v_cam": q2.R @ v, "frame": f2, "poses": {}}

    def _bridge_step(self, obs: _Obs) -> None:
        br = self.bridge
        if br is None:
            return
        gap = obs.frame - br["frame"]
        if gap > self.cfg.bridge_max_frames:
            self.bridge = None
            return
        Rd = self._frame_rotation(self.prev_obs_for_track, obs)
        br["turning"] = Rd is None or _angle_deg(Rd) > self.cfg.sharp_turn_deg
        R = (np.eye(3) if Rd is None else Rd) @ br["R"]
        C = br["C"] + R.T @ br["v_cam"] * (obs.frame - br["last_frame"] if "last_frame" in br else gap)
        br.update(R=R, C=C, last_frame=obs.frame)
        pose = SE3(R, -R @ C)
        br["poses"][obs.frame] = pose
        if "linked" not in br:          # after the link the frames are the new segment's
            br["seg"].bridged.append((obs.frame, obs.time, pose))

    def _link(self, seg: Segment, frame_a: int, frame_b: int) -> None:
        """The new segment's first frames have bridged poses in the previous segment's
        anchor frame: that places the new map. Dead reckoning goes on for LINK_FRAMES
        frames more, so the scale comes from the distance from frame a to the new
        segment's last keyframe among them (`finalize.link_transform`), not from the one
        or two frames between its first two keyframes."""
        br = self.bridge
        if br is None or frame_a not in br["poses"] or frame_b not in br["poses"]:
            self.bridge = None
            return
        seg.link = {"prev": self.segments.index(br["seg"]), "poses": br["poses"]}
        # the bridged frames from a on belong to the new segment
        br["seg"].bridged = [x for x in br["seg"].bridged if x[0] < frame_a]
        br["linked"] = frame_a + LINK_FRAMES

    def feed(self, frame: int, time: float, gray: np.ndarray, bgr: np.ndarray) -> str:
        if self._flow_trackable(frame):
            status = self._flow_track(frame, time, gray, bgr)
            if status is not None:
                return status
        kp, desc = self.extract(gray)
        obs = _Obs(frame, time, kp, desc, _rgb_at(bgr, kp), gray)
        prev, self.prev_obs = self.prev_obs, obs
        self.prev_obs_for_track = prev
        if len(kp) < max(30, self.cfg.min_tracked // 2):
            return f"too few features ({len(kp)})"
        if self.seg is None:
            self._bridge_step(obs)
            if self.bridge is not None and self.bridge.get("turning"):
                # still inside the turn: a map started now would be a rotation-only sliver
                self.ref, self.pending = None, []
                return "sharp turn: bridged"
            return self._try_init(obs)
        return self._track(obs)

    def finish(self) -> list[Segment]:
        if self.seg is not None:
            self._close_segment()
        if self._ba_pool is not None:
            self._ba_pool.shutdown()
            self._ba_pool = None
        return self.segments

    @property
    def thr(self) -> float:
        # wide until self-calibration has had a few full adjustments
        loose = (self.seg is None or self.seg.full_bas < 3)
        return self.cfg.ransac_px * (3.0 if loose else 1.0)

    # -- init ---------------------------------------------------------------------------
    def _try_init(self, obs: _Obs) -> str:
        if self.ref is None:
            self.ref, self.pending = obs, []
            return "init: reference"
        a, b = features.ratio_match(self.ref.desc, obs.desc, ratio=0.8)
        res = twoview.initialize(self.K, self.ref.kp[a], obs.kp[b], ransac_px=self.thr,
                                 min_parallax_deg=self.cfg.init_min_parallax_deg,
                                 point_min_parallax_deg=self.cfg.triangulation_min_parallax_deg) if len(a) >= 50 else None
        if res is None:
            self.pending.append(obs)
            if len(self.pending) > 40:          # the reference is too old (or a rotation): move it on
                self.ref, self.pending = self.pending[-10], self.pending[-9:]
            return "init: waiting for parallax"
        pose_b, X, ok = res
        smap = SlamMap()
        self.seg = Segment(smap)
        self.focal_free = False           # observability is a property of each segment's geometry
        I = SE3(np.eye(3), np.zeros(3))
        k0 = self._new_kf(self.ref, I)
        k1 = self._new_kf(obs, pose_b)
        rows_a, rows_b = a[ok], b[ok]
        # scale: median depth 10 (any fixed number: monocular)
        s = 10.0 / np.median(X[ok][:, 2])
        smap.keyframes[k1].pose = SE3(pose_b.R, pose_b.t * s)
        smap.add_points(X[ok] * s, obs.desc[rows_b], obs.rgb[rows_b], k0, rows_a, k1, rows_b)
        bundle.adjust(smap, self.K, [0, 1], refine_focal=False, refine_pp=False, refine_dist=False,
                      outlier_px=2 * self.thr)
        self._record(self.ref, smap.keyframes[k0].pose, k0, True)
        pending, self.pending = self.pending, []
        for p in pending:                       # resect the frames skipped while waiting
            self._resect(p, smap.keyframes[k0].pose)
        self._record(obs, smap.keyframes[k1].pose, k1, True)
        self._link(self.seg, self.ref.frame, obs.frame)
        self.last = [(self.ref.frame, smap.keyframes[k0].pose), (obs.frame, smap.keyframes[k1].pose)]
        self.ref_kf_tracked = int(ok.sum())
        self.since_kf = 0
        self.ref = None
        log.info("segment %d initialized at frames %d-%d with %d points", len(self.segments),
                 smap.keyframes[k0].frame, obs.frame, int(ok.sum()))
        return "keyframe (init)"

    def _resect(self, obs: _Obs, guess: SE3) -> None:
        res = self._match_and_pose(obs, guess, self.cfg.search_window_px * 3)
        if res is not None:
            pose, pids, rows = res
            self._record(obs, pose, len(self.seg.smap.keyframes) - 1, False, pids, obs.kp[rows])

    # -- tracking -----------------------------------------------------------------------
    def _predict(self, frame: int) -> SE3:
        (_, p1), (f2, p2) = self.last[-2], self.last[-1]
        vel = p2.compose(p1.inverse())
        pred = p2
        for _ in range(max(1, min(frame - f2, 5))):
            pred = vel.compose(pred)
        return SE3(pred.R, pred.t)

    def _match_and_pose(self, obs: _Obs, guess: SE3, radius: float):
        smap = self.seg.smap
        nk = len(smap.keyframes)
        local = list(range(max(0, nk - 2 * self.b.local_window), nk))
        pids = smap.points_of(local)
        if len(pids) < 10 or len(obs.kp) < 10:
            return None
        tree = cKDTree(obs.kp)
        pose = guess
        for it, rad in enumerate((radius, max(4.0, radius / 3))):
            Xc = pose.apply(smap.xyz[pids])
            front = Xc[:, 2] > 1e-3
            proj = np.full((len(pids), 2), -1e9)
            proj[front] = self.K.project_cam(Xc[front])
            vis = self.K.in_image(proj, margin=-rad / 2) & front
            cand = np.flatnonzero(vis)
            q, k = features.window_match(proj[cand], smap.desc[pids[cand]], obs.kp, obs.desc, rad, tree=tree)
            q = cand[q]
            if len(q) < 12:
                return None
            X, px = smap.xyz[pids[q]], obs.kp[k]
            if it == 0:
                res = twoview.pnp_ransac(self.K, X, px, self.thr * 2, guess=pose)
                if res is None:
                    return None
                pose, inl = res
                if inl.sum() < 12:
                    return None
            pose, inl = twoview.refine_pose(self.K, X, px, pose, self.thr * 2)
        return pose, pids[q[inl]], k[inl]

    def _track(self, obs: _Obs) -> str:
        smap = self.seg.smap
        if self.bridge is not None and "linked" in self.bridge:
            if obs.frame <= self.bridge["linked"]:
                self._bridge_step(obs)
            else:
                self.bridge = None
        pred = self._predict(obs.frame)
        rot = self._rotation_prior(obs)
        if rot is not None and _angle_deg(rot.R @ self.last[-1][1].R.T) > self.cfg.sharp_turn_deg:
            # a corner taken at this rate is (almost) a pure rotation: the map ahead is
            # all new and PnP on the few old points underestimates the turn. Bridge it.
            self.stats["sharp_turns"] += 1
            self._start_bridge()
            self._close_segment()
            self._bridge_step(obs)
            self._try_init(obs)
            return "sharp turn: bridged"
        if rot is not None and _angle_deg(rot.R @ pred.R.T) > 2.0:
            pred = rot          # the frame-to-frame rotation disagrees with the constant velocity: a turn
        res = self._match_and_pose(obs, pred, self.cfg.search_window_px)
        if res is None or len(res[1]) < self.cfg.min_tracked:
            # a sharp turn breaks the constant velocity: predict the rotation from the
            # previous frame's matches instead (translation is small at video rate)
            if rot is not None:
                res_r = self._match_and_pose(obs, rot, 1.5 * self.cfg.search_window_px)
                if res_r is not None and (res is None or len(res_r[1]) > len(res[1])):
                    res = res_r
        if res is not None and not self._plausible(res[0], obs.frame):
            res = None
        fallback = res is None or len(res[1]) < self.cfg.min_tracked
        if fallback:
            res2 = self._relocalize(obs)
            if res2 is not None and not self._plausible(res2[0], obs.frame):
                res2 = None
            log.debug("frame %d: fallback, window %s, relocalization %s", obs.frame,
                      None if res is None else len(res[1]), None if res2 is None else len(res2[1]))
            if res2 is not None and (res is None or len(res2[1]) > len(res[1])):
                res = res2
            if res is None or len(res[1]) < max(15, self.cfg.min_tracked // 3):
                self.stats["lost"] += 1
                n = 0 if res is None else len(res[1])
                self._start_bridge()
                self._close_segment()
                self._bridge_step(obs)
                self._try_init(obs)
                return f"lost ({n} matches): new segment, bridged"
            self.stats["fallbacks"] += 1
        pose, pids, rows = res
        if self.cfg.flow_refine:
            pose, pids, rows = self._refine_by_flow(obs, pose, pids, rows)
            self.flow_from = (self.seg, obs.frame, obs.gray, dict(zip(pids.tolist(), obs.kp[rows].tolist())))
        smap.desc[pids] = obs.desc[rows]        # follow the appearance along the video
        self.since_kf += 1
        need_kf = (fallback or len(pids) < self.cfg.keyframe_min_ratio * self.ref_kf_tracked
                   or self.since_kf >= self.cfg.keyframe_max_gap)
        f_prev, p_prev = self.last[-1]
        if need_kf and self.since_kf >= self.cfg.keyframe_min_gap or fallback:
            if self._join_bundle():
                # the last keyframes' BA landed: this frame was posed on the map before it
                moved, inl = twoview.refine_pose(self.K, smap.xyz[pids], obs.kp[rows], pose, self.thr * 2)
                if inl.sum() >= max(15, self.cfg.min_tracked // 3):
                    p_prev = p_prev.compose(pose.inverse()).compose(moved)
                    pose = moved
            k = self._new_kf(obs, pose)
            smap.add_observations(k, pids, rows)
            self._triangulate(k)
            self._cull(k)
            self._bundle(k)
            # The BA moves the map (a full BA shifts its newest end by metres): the previous
            # frame keeps its motion to this one, or the velocity model predicts the next
            # frame that far off. On the medium city that left 80 matches for two frames
            # after the full BA at keyframe 343, a keyframe 9 steps ahead, and half the scale.
            p_prev = p_prev.compose(pose.inverse()).compose(smap.keyframes[k].pose)
            pose = smap.keyframes[k].pose
            self.ref_kf_tracked = int((smap.keyframes[k].pids >= 0).sum())
            self.since_kf = 0
            self._record(obs, pose, k, True)
            status = "keyframe"
        else:
            self._record(obs, pose, len(smap.keyframes) - 1, False, pids, obs.kp[rows])
            status = "tracked"
            join = self.b.local_join_frames
            if join and self._ba_pending is not None and self.since_kf >= join:
                # land the background BA a fixed number of frames after its keyframe: the
                # frames after it track on the refined map, as inline, and the tracking
                # state moves with the keyframe they hang on
                kf = smap.keyframes[-1]
                before = kf.pose
                self._join_bundle()
                moved = before.inverse().compose(kf.pose)
                p_prev, pose = p_prev.compose(moved), pose.compose(moved)
        self._advance(f_prev, p_prev, obs.frame, pose)
        return status

    def _advance(self, f_prev: int, p_prev: SE3, frame: int, pose: SE3) -> None:
        """The velocity model and the recent speed move on to this frame."""
        self.steps = (self.steps + [np.linalg.norm(pose.center - p_prev.center) / max(1, frame - f_prev)])[-PLAUSIBLE_STEPS:]
        self.last = [(f_prev, p_prev), (frame, pose)]

    def _flow_trackable(self, frame: int) -> bool:
        """A frame that cannot become a keyframe (fewer than `keyframe_min_gap` frames
        since the last), while nothing else is in flight: no dead reckoning, no
        background BA due before the next keyframe."""
        src = self.flow_from
        return (self.cfg.flow_track and self.seg is not None and self.bridge is None and src is not None
                and src[0] is self.seg and frame - src[1] <= 2 and len(self.last) == 2
                and self.since_kf + 1 < self.cfg.keyframe_min_gap
                and not (self.b.local_join_frames and self._ba_pending is not None))

    def _flow_track(self, frame: int, time: float, gray: np.ndarray, bgr: np.ndarray) -> str | None:
        """Pose a frame between keyframes on the previous frame's map points followed by
        optical flow alone, without detecting or matching features: the descriptor path
        ends on the same flow positions (`_refine_by_flow`), and it is most of a frame's
        time. None when the flow does not hold (a turn the velocity model misses, an
        occlusion): the frame then takes the descriptor path."""
        smap = self.seg.smap
        _, _, prev_gray, pos = self.flow_from
        pids = np.fromiter(pos, np.int64, len(pos))
        prev_px = np.array(list(pos.values()), np.float64).reshape(-1, 2)
        keep = smap.alive[pids]
        pids, prev_px = pids[keep], prev_px[keep]
        pred = self._predict(frame)
        pids, px = self._follow(pids, prev_px, pred, prev_gray, gray, self.cfg.search_window_px)
        if len(pids) < self.cfg.min_tracked:
            return None
        res = twoview.pnp_ransac(self.K, smap.xyz[pids], px, self.thr * 2, guess=pred)
        if res is None:
            return None
        pose, inl = twoview.refine_pose(self.K, smap.xyz[pids], px, res[0], self.thr * 2)
        if inl.sum() < self.cfg.min_tracked or not self._plausible(pose, frame):
            return None
        pids, px = pids[inl], px[inl]
        obs = _Obs(frame, time, px, smap.desc[pids], _rgb_at(bgr, px), gray)
        self.prev_obs_for_track, self.prev_obs = self.prev_obs, obs
        self.flow_from = (self.seg, frame, gray, dict(zip(pids.tolist(), px.tolist())))
        self.since_kf += 1
        self._record(obs, pose, len(smap.keyframes) - 1, False, pids, px)
        self._advance(*self.last[-1], frame, pose)
        self.stats["flow_tracked"] = self.stats.get("flow_tracked", 0) + 1
        return "tracked (flow)"

    def _refine_by_flow(self, obs: _Obs, pose: SE3, pids: np.ndarray, rows: np.ndarray):
        """The matched keypoints moved to where optical flow takes each point from its
        position in the previous tracked frame (`klt.refine`), then the pose refined
        again on them."""
        src = self.flow_from
        if src is None or src[0] is not self.seg or obs.frame - src[1] > 2:
            return pose, pids, rows
        pos = src[3]
        have = np.flatnonzero([p in pos for p in pids.tolist()])
        if len(have) < 10:
            return pose, pids, rows
        prev_px = np.array([pos[p] for p in pids[have].tolist()])
        px, ok = klt.refine(src[2], obs.gray, prev_px, obs.kp[rows[have]])
        obs.kp[rows[have[ok]]] = px[ok]
        self.stats["flow_refined"] = self.stats.get("flow_refined", 0) + int(ok.sum())
        before = (pose, pids, rows)
        if self.cfg.flow_extend:
            pids, rows = self._extend_by_flow(obs, pose, pids, rows, src)
        pose, inl = twoview.refine_pose(self.K, self.seg.smap.xyz[pids], obs.kp[rows], pose, self.thr * 2)
        if inl.sum() < max(15, self.cfg.min_tracked // 3):
            return before            # the flow made it worse: keep the descriptor matches' pose
        return pose, pids[inl], rows[inl]

    def _extend_by_flow(self, obs: _Obs, pose: SE3, pids: np.ndarray, rows: np.ndarray, src):
        """Points of the previous frame the detector lost here, followed by optical flow
        from their previous position (started at their projection): they become
        keypoints of this frame, so a track lasts as long as the flow holds, not as long
        as ORB re-detects the corner (median 4 keyframes)."""
        smap = self.seg.smap
        matched = set(pids.tolist())
        lost = np.array([p for p in src[3] if p not in matched and smap.alive[p]], np.int64)
        if len(lost) == 0:
            return pids, rows
        prev_px = np.array([src[3][p] for p in lost.tolist()], np.float64).reshape(-1, 2)
        lost, px = self._follow(lost, prev_px, pose, src[2], obs.gray, 2 * self.thr)
        n0 = len(obs.kp)
        obs.kp = np.vstack([obs.kp, px])
        obs.desc = np.vstack([obs.desc, smap.desc[lost]])
        obs.rgb = np.vstack([obs.rgb, smap.rgb[lost]])
        self.stats["flow_extended"] = self.stats.get("flow_extended", 0) + len(lost)
        return np.concatenate([pids, lost]), np.concatenate([rows, np.arange(n0, n0 + len(lost))])

    def _follow(self, pids: np.ndarray, prev_px: np.ndarray, pose: SE3, prev_gray: np.ndarray,
                gray: np.ndarray, max_shift_px: float) -> tuple[np.ndarray, np.ndarray]:
        """Map points followed by optical flow from their previous positions, started at
        their projection under `pose` and kept within `max_shift_px` of it: -> (pids, px)."""
        Xc = pose.apply(self.seg.smap.xyz[pids])
        front = Xc[:, 2] > 1e-3
        pids, prev_px, Xc = pids[front], prev_px[front], Xc[front]
        proj = self.K.project_cam(Xc)
        inside = self.K.in_image(proj, margin=8)     # the flow window must fit
        pids, prev_px, proj = pids[inside], prev_px[inside], proj[inside]
        px, ok = klt.refine(prev_gray, gray, prev_px, proj, max_shift_px=max_shift_px)
        ok &= self.K.in_image(px, margin=2)      # the flow may carry a point past the border
        return pids[ok], px[ok]

    def _frame_rotation(self, prev: _Obs | None, obs: _Obs) -> np.ndarray | None:
        """Rotation from the previous frame (cam_obs from cam_prev), on a quarter of the
        keypoints (the rotation needs few, the brute-force matching is quadratic)."""
        if prev is None:
            return None
        a, b = features.ratio_match(prev.desc[::4], obs.desc[::4], ratio=0.8)
        if len(a) < 20:
            return None
        # loose: the translation since the previous frame adds parallax to near points
        return twoview.rotation_ransac(self.K.unproject(prev.kp[::4][a]), self.K.unproject(obs.kp[::4][b]),
                                       6 * self.cfg.ransac_px / self.K.fx, iters=60)

    def _rotation_prior(self, obs: _Obs) -> SE3 | None:
        Rd = self._frame_rotation(self.prev_obs_for_track, obs)
        if Rd is None:
            return None
        p2 = self.last[-1][1]
        R = Rd @ p2.R
        return SE3(R, -R @ p2.center)

    def _plausible(self, pose: SE3, frame: int) -> bool:
        """A video frame cannot turn by more than MAX_TURN_DEG per frame nor jump far
        beyond the recent speed: a PnP solution that does is a wrong one."""
        (f1, p1), (f2, p2) = self.last[-2], self.last[-1]
        gap = max(1, frame - f2)
        dR = pose.R @ p2.R.T
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        step = np.linalg.norm(p2.center - p1.center) / max(1, f2 - f1)
        if len(self.steps) >= 3:
            # one keyframe pose moved by its local BA must not make the next frames implausible
            step = max(step, float(np.median(self.steps)))
        jump = np.linalg.norm(pose.center - p2.center)
        return ang <= MAX_TURN_DEG * gap and jump <= max(4 * step, 1e-9) * gap + 0.5 * step * gap

    def _relocalize(self, obs: _Obs):
        """Brute-force matching against the last keyframes' map points + PnP-RANSAC."""
        smap = self.seg.smap
        best = None
        for kf in smap.keyframes[-1:-4:-1]:
            rows = np.flatnonzero(kf.pids >= 0)
            rows = rows[smap.alive[kf.pids[rows]]]
            a, b = features.ratio_match(smap.desc[kf.pids[rows]], obs.desc, ratio=0.85)
            if len(a) < 15:
                continue
            pids = kf.pids[rows[a]]
            res = twoview.pnp_ransac(self.K, smap.xyz[pids], obs.kp[b], self.thr * 2)
            if res is None:
                continue
            pose, inl = twoview.refine_pose(self.K, smap.xyz[pids], obs.kp[b], res[0], self.thr * 2)
            if best is None or inl.sum() > len(best[1]):
                best = (pose, pids[inl], b[inl])
        return best

    # -- keyframes ------------------------------------------------------------------------
    def _new_kf(self, obs: _Obs, pose: SE3) -> int:
        return self.seg.smap.add_keyframe(Keyframe(obs.frame, pose, obs.kp, obs.desc,
                                                   np.full(len(obs.kp), -1, np.int64), obs.rgb))

    def _triangulate(self, k: int) -> int:
        smap = self.seg.smap
        cur = smap.keyframes[k]
        made = 0
        # widest baseline first: a keypoint goes to the first pair that triangulates it
        for j in [k - d for d in sorted(set(self.cfg.triangulation_keyframes), reverse=True) if k - d >= 0]:
            ref = smap.keyframes[j]
            ra = np.flatnonzero(ref.pids < 0)
            rb = np.flatnonzero(cur.pids < 0)
            if len(ra) < 8 or len(rb) < 8:
                continue
            qb, qa = features.epipolar_match(cur.desc[rb], ref.desc[ra], twoview.normalized(self.K, cur.kp[rb]),
                                             twoview.normalized(self.K, ref.kp[ra]),
                                             cur.pose.compose(ref.pose.inverse()), 2 * self.thr / self.K.fx)
            if len(qa) == 0:
                continue
            X, ok = twoview.triangulate(self.K, ref.pose, cur.pose, ref.kp[ra[qa]], cur.kp[rb[qb]],
                                        max_px=self.thr * 1.5, min_parallax_deg=self.cfg.triangulation_min_parallax_deg)
            if ok.sum():
                smap.add_points(X[ok], cur.desc[rb[qb[ok]]], cur.rgb[rb[qb[ok]]], j, ra[qa[ok]], k, rb[qb[ok]])
                made += int(ok.sum())
        return made

    def _cull(self, k: int) -> None:
        smap = self.seg.smap
        n = smap.n
        old = np.flatnonzero(smap.alive[:n] & (smap.first_kf[:n] <= k - 3) & (smap.first_kf[:n] >= k - 6))
        weak = [p for p in old.tolist() if len(smap.obs[p]) < 3]
        smap.kill(weak)

    def _bundle(self, k: int) -> None:
        smap, b = self.seg.smap, self.b
        nk = len(smap.keyframes)
        self.kfs_since_full += 1
        early = nk in (6, 10, 16, 24, 35, 50, 70)
        grown = nk >= b.full_growth * (nk - self.kfs_since_full)
        if early or (self.kfs_since_full >= b.full_every and grown):
            self._full(max_iterations=b.full_iterations)
            self.kfs_since_full = 0
        else:
            local = b.local_intrinsics and nk >= 10
            problem = bundle.prepare(smap, self.K, list(range(max(0, nk - b.local_window), nk)),
                                     refine_focal=local and b.refine_focal and self._focal_observable(),
                                     refine_pp=False, refine_dist=local and b.refine_distortion, loss=b.loss,
                                     loss_scale_px=b.loss_scale_px, max_iterations=b.local_iterations,
                                     outlier_px=2 * self.thr)
            self.stats["local_ba"] += 1
            if problem is None:
                return
            if b.local_in_background:
                if self._ba_pool is None:
                    # a process, not a thread: pycolmap's solve keeps the GIL on these
                    # problems, so a thread gained nothing; spawned, as the parent has
                    # threads (the memory monitor, Dask)
                    self._ba_pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
                self._ba_pending = (problem, self._ba_pool.submit(bundle.solve, problem))
            else:
                bundle.apply(smap, problem, bundle.solve(problem))

    def _join_bundle(self) -> bool:
        """Apply the local BA solving in the background, if any (at fixed points of the
        run: `local_join_frames` after its keyframe or the next keyframe, a full BA, the
        close of a segment)."""
        pending, self._ba_pending = self._ba_pending, None
        if pending is None:
            return False
        problem, fut = pending
        t = perf_counter()
        solution = fut.result()
        self.stats["local_ba_wait_s"] = round(self.stats.get("local_ba_wait_s", 0.0) + perf_counter() - t, 3)
        bundle.apply(self.seg.smap, problem, solution)
        return True

    def _focal_observable(self) -> bool:
        """Under forward translation the focal trades against the points' lateral
        spread; it is fixed by rotation, so wait until the keyframes have turned."""
        if self.focal_free:
            return True
        z = np.array([kf.pose.R[2] for kf in self.seg.smap.keyframes])     # viewing directions
        spread = np.degrees(np.arccos(np.clip(z @ z[0], -1, 1))).max()
        self.focal_free = spread >= self.b.focal_min_rotation_deg
        return self.focal_free

    def _full(self, max_iterations: int, final: bool = False) -> None:
        """Full BA. The principal point trades against the rotations under forward
        motion, so it is refined only by the final BA, which also frees p1 p2 (OPENCV)
        and holds the pixels square when fx and fy split."""
        self._join_bundle()
        b = self.b
        smap = self.seg.smap
        nk = len(smap.keyframes)
        calib = nk >= 8
        kw = dict(refine_focal=calib and b.refine_focal and self._focal_observable(),
                  refine_dist=calib and b.refine_distortion, loss=b.loss, loss_scale_px=b.loss_scale_px,
                  max_iterations=max_iterations, outlier_px=2 * self.thr)
        if final and self.seg.gps is not None and self.seg.gps.ok:
            kw.update(priors=self.seg.gps.priors, prior_sigma_m=b.gps_sigma_m)
        elif final and self.seg.height is not None and self.seg.height.ok:
            kw.update(priors=self.seg.height.priors,
                      prior_sigma_m=self.cfg.height_scale.prior_sigma * self.seg.height.h_ref)
        if final and calib and b.refine_principal_point and self._focal_observable():
            model = "OPENCV" if b.refine_distortion else "RADIAL"
            res = self._self_calibrating(self.K, refine_pp=True, model=model, **kw)
            if abs(res.K.fx - res.K.fy) >= 0.005 * res.K.fx:
                # The pixel aspect is a near-null direction under forward motion: on the small
                # city fx and fy went 0.65 % low and 0.25 % high at a cost 1e-5 below square
                # pixels. Square pixels at their mean, with p1 p2: -0.16 % against the truth
                # (the RADIAL model, kept here until 2026-12-22, gave its focal the tangential
                # terms' share: -0.9 %). The focal is fixed, so a few iterations settle the rest.
                f = 0.5 * (res.K.fx + res.K.fy)
                res = self._self_calibrating(replace(res.K, fx=f, fy=f), refine_pp=True, model=model,
                                             **dict(kw, refine_focal=False, max_iterations=max(5, max_iterations // 3)))
        else:
            res = self._self_calibrating(self.K, refine_pp=False, **kw)
        self.K = res.K
        self.seg.full_bas += 1
        self.stats["full_ba"] += 1
        log.debug("full BA %d keyframes: fx %.1f k1 %.3f, cost %.3g -> %.3g", nk, self.K.fx,
                  self.K.k1, res.initial_cost, res.final_cost)

    def _put_on_gps(self, seg: Segment) -> None:
        """Align the closing segment to the GPS track (gps_prior): its final BA then
        carries the fixes as priors."""
        smap = seg.smap
        time_of = {tr.frame: tr.time for tr in seg.tracks}
        times = np.array([time_of.get(kf.frame, np.nan) for kf in smap.keyframes])
        al, per = gps_prior.align(np.array([kf.pose.center for kf in smap.keyframes]),
                                  np.array([kf.pose.R for kf in smap.keyframes]), times, self.gps)
        seg.gps = al
        if not al.ok:
            log.warning("ground: segment of %d keyframes not put on the GPS track: %s", len(smap.keyframes),
                        al.reason)
            return
        self._move_segment(seg, per)
        log.info("ground: segment put on the GPS track (%s): %.2f m RMS after one similarity, %.2f m after "
                 "the drift warp", al.reason, al.rms_rigid_m, al.rms_warped_m)

    def _move_segment(self, seg: Segment, per: list) -> None:
        """Move a closing segment by per-keyframe similarities. A bridge already started
        from it is expressed in its anchor camera's frame, whose scale changes with it."""
        seg.tracks, seg.bridged = gps_prior.apply_to_map(seg.smap, per, seg.tracks, seg.bridged, seg.anchor_kf)
        br = self.bridge
        if br is not None and br["seg"] is seg and 0 <= seg.anchor_kf < len(per):
            s = per[seg.anchor_kf].s
            br["C"], br["v_cam"] = br["C"] * s, br["v_cam"] * s
            br["poses"] = {f: SE3(P.R, P.t * s) for f, P in br["poses"].items()}

    def _level_scale(self, seg: Segment) -> None:
        """Take the closing segment's scale drift out by the camera's height above the
        road (height_scale); its final BA then holds the keyframes there."""
        hc = self.cfg.height_scale
        smap = seg.smap
        pts = []
        for kf in smap.keyframes:
            p = kf.pids[kf.pids >= 0]
            pts.append(smap.xyz[p[smap.alive[p]]])
        hs, per = height_scale.estimate([kf.pose for kf in smap.keyframes], pts, window=hc.window_keyframes,
                                        camera_height_m=self.camera_height_m, min_coverage=hc.min_coverage)
        seg.height = hs
        if not hs.ok:
            log.info("ground: segment of %d keyframes keeps its scale drift: %s", len(smap.keyframes), hs.reason)
            return
        self._move_segment(seg, per)
        log.info("ground: scale levelled by the camera height (%s): scale %.3f-%.3f", hs.reason,
                 hs.scale.min(), hs.scale.max())

    def _self_calibrating(self, K: Intrinsics, *, outlier_px: float, **kw) -> bundle.BAResult:
        """Full BA with self-calibration. A lens model no lens has is never kept (radial
        scale at the image corner outside CORNER_SCALE: video cameras are barrel or
        mildly pincushion): the BA is redone with the intrinsics fixed. Under forward
        motion a radial warp about the focus of expansion trades against depth, and the
        small city's first 10 keyframes drove k1 to +1.1, then +24 (truth -0.26):
        tracking was lost 12 times."""
        smap = self.seg.smap
        nk = len(smap.keyframes)
        saved = smap.geometry()
        res = bundle.adjust(smap, K, list(range(nk)), outlier_px=None, **kw)
        if not plausible_lens(res.K):
            log.debug("self-calibration diverged (k1 %.2f k2 %.2f): intrinsics kept", res.K.k1, res.K.k2)
            smap.restore_geometry(saved)
            kw = dict(kw, refine_focal=False, refine_pp=False, refine_dist=False)
            res = bundle.adjust(smap, K, list(range(nk)), outlier_px=None, **kw)
        removed = bundle.remove_outliers(smap, res.K, smap.points_of(list(range(nk))).tolist(), outlier_px)
        return replace(res, removed=removed)

    # -- bookkeeping ------------------------------------------------------------------------
    def _record(self, obs: _Obs, pose: SE3, ref_kf: int, is_kf: bool, pids=None, px=None) -> None:
        kfp = self.seg.smap.keyframes[ref_kf].pose
        self.seg.tracks.append(FrameTrack(obs.frame, obs.time, pose, ref_kf, pose.compose(kfp.inverse()),
                                          np.zeros(0, int) if pids is None else pids,
                                          np.zeros((0, 2)) if px is None else px, is_kf))

    def _close_segment(self) -> None:
        self._join_bundle()
        seg = self.seg
        self.seg, self.ref, self.pending, self.last, self.steps = None, None, [], [], []
        self.flow_from = None
        if seg is None:
            return
        if len(seg.smap.keyframes) >= 3:
            self.seg = seg
            if self.cfg.height_scale.enabled:
                self._level_scale(seg)
            if self.gps is not None:
                self._put_on_gps(seg)
            self._full(max_iterations=self.b.final_iterations, final=True)
            self.seg = None
        self.segments.append(seg)

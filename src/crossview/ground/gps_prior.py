"""A GPS track as a weak prior on a segment's keyframes (`inputs/ground/gps.csv`).

Monocular tracking has no scale of its own and drifts in it: along the medium drive
the true/estimated step ratio goes from 1.15 to 1.58 (docs/ground.md). The fixes
are metres off each, but they do not drift. So, with a track, before the final
bundle adjustment of a segment:

1. the map is levelled from its cameras' horizontal x axes, then one similarity in
   the plane (least squares, again without the fixes beyond 3 sigma) takes the
   keyframe centres onto the fixes interpolated at the keyframe times;
2. the drift left over is taken out by a Sim2 that varies smoothly along the arc
   length (`geometry.path_warp`, the registration's warp), fitted to the same pairs:
   each keyframe gets the similarity of its arc length (heading and scale about
   its own centre, plus the shift), each map point the one of the keyframe that
   made it, so the map moves with its cameras instead of being torn from them;
3. the final BA (`bundle.adjust`) then holds every keyframe that has a fix near it
   to that fix (in plan; in height to where step 2 put it) by a position prior of
   `bundle.gps_sigma_m` with a robust loss, and the images decide the rest.

Step 2 only gives the BA a start near its answer; without it the 25 m of
accumulated drift must be undone by Levenberg-Marquardt through 600 keyframes.
The segment's frame is then metric and level: UTM (the track's zone) minus
`origin`. Pure functions; the caller reads the file.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.path_warp import arc_length, fit_smooth_warp
from crossview.geometry.transforms import SE3, Sim3, pose_under, rotation_from_axis_angle, umeyama_2d

MAX_FIX_GAP_S = 5.0          # a keyframe farther in time from its nearest fixes gets no prior
MIN_SPREAD_M = 10.0          # fixes spanning less than this sideways (a straight line) fix no rotation
WARP_SPACING_M = 50.0        # node spacing of the drift warp (the drift changes over hundreds of metres)
WARP_SMOOTHNESS = 30.0


@dataclass(frozen=True)
class GpsTrack:
    """Fixes in a local metric frame: UTM of `epsg` minus `origin`."""
    time_s: np.ndarray
    xyz: np.ndarray
    epsg: int
    origin: np.ndarray
    sigma_m: float

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions interpolated at t, valid mask): valid inside the track and with a fix
        within MAX_FIX_GAP_S on each side."""
        t = np.asarray(t, np.float64)
        pos = np.stack([np.interp(t, self.time_s, self.xyz[:, k]) for k in range(3)], axis=1)
        j = np.searchsorted(self.time_s, t)
        lo = self.time_s[np.clip(j - 1, 0, len(self.time_s) - 1)]
        hi = self.time_s[np.clip(j, 0, len(self.time_s) - 1)]
        ok = (t >= self.time_s[0]) & (t <= self.time_s[-1]) & (t - lo <= MAX_FIX_GAP_S) & (hi - t <= MAX_FIX_GAP_S)
        return pos, ok


def from_lonlat(time_s, lon, lat, alt, sigma_m: float) -> GpsTrack:
    from crossview.geometry.geodesy import lonlat_to_utm, utm_epsg

    time_s = np.asarray(time_s, np.float64)
    order = np.argsort(time_s, kind="stable")
    lon, lat = np.asarray(lon, np.float64)[order], np.asarray(lat, np.float64)[order]
    alt = np.zeros(len(lon)) if alt is None else np.asarray(alt, np.float64)[order]
    epsg = utm_epsg(float(np.median(lon)), float(np.median(lat)))
    e, n = lonlat_to_utm(lon, lat, epsg)
    xyz = np.stack([e, n, alt], axis=1)
    origin = np.round(xyz[0])
    return GpsTrack(time_s[order], xyz - origin, int(epsg), origin, float(sigma_m))


@dataclass
class Alignment:
    ok: bool
    reason: str
    priors: dict[int, np.ndarray]           # keyframe index -> prior position
    rms_rigid_m: float = float("nan")       # keyframes to fixes after the one similarity
    rms_warped_m: float = float("nan")      # ... after the drift warp


def level_rotation(rotations: np.ndarray) -> np.ndarray | None:
    """The rotation taking the map's up to +z, from keyframe rotations (n, 3, 3),
    cam_from_world. A vehicle camera hardly rolls, so its x axis is horizontal
    whatever its pitch or the road's slope: up is the direction all x axes are
    perpendicular to. None when the axes do not turn enough to fix it (a straight
    drive)."""
    X = rotations[:, 0, :]                       # camera x axes in the world
    _, sv, Vt = np.linalg.svd(X, full_matrices=False)
    if sv[1] / np.sqrt(len(X)) < np.sin(np.radians(10.0)):
        return None
    up = Vt[2]
    if up @ rotations[:, 1, :].mean(0) > 0:      # camera y points down
        up = -up
    v = np.cross(up, [0.0, 0.0, 1.0])
    sn = np.linalg.norm(v)
    if sn < 1e-12:
        return np.eye(3) if up[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return rotation_from_axis_angle(v / sn * np.arctan2(sn, up[2]))


def align(centres: np.ndarray, rotations: np.ndarray, times: np.ndarray, track: GpsTrack
          ) -> tuple[Alignment, list[Sim3]]:
    """Per keyframe (centres (n, 3) in the map frame, cam_from_world rotations (n, 3, 3),
    times (n,)) the Sim3 into the track's frame, and the priors. Not ok (and no
    transforms) when too few keyframes have a fix, the fixes lie on a line, or the
    drive never turns.

    The fixes' heights are the worst part of a GPS track (and the synthetic one's
    bias wanders 6 m): a similarity fitted to them tilted the small city 4 deg. So the
    map is levelled from its own cameras (`level_rotation`), only heading, scale and
    position come from the fixes (their heights give one offset), and the priors hold
    each keyframe at its fix in plan and at its own levelled height."""

    g, valid = track.at(times)
    idx = np.flatnonzero(valid)
    if len(idx) < 10:
        return Alignment(False, f"{len(idx)} keyframes within the GPS track's time span (need 10)", {}), []
    spread = np.linalg.svd(g[idx, :2] - g[idx, :2].mean(0), compute_uv=False) / np.sqrt(len(idx))
    if spread[1] < MIN_SPREAD_M / 2:
        return Alignment(False, f"the GPS fixes lie on a line ({spread[1]:.1f} m sideways spread): the track "
                                "fixes no rotation", {}), []
    R0 = level_rotation(rotations)
    if R0 is None:
        return Alignment(False, "the drive never turns: its cameras fix no vertical", {}), []
    lev = centres @ R0.T
    T = umeyama_2d(lev[idx, :2], g[idx, :2])
    res = np.linalg.norm(T.apply(lev[idx, :2]) - g[idx, :2], axis=1)
    keep = res <= max(3.0 * track.sigma_m, np.median(res) * 3.0)
    if keep.sum() >= 10:
        T = umeyama_2d(lev[idx[keep], :2], g[idx[keep], :2])
    dz = float(np.median(g[idx, 2] - T.s * lev[idx, 2]))
    S = T.to_sim3(dz).compose(Sim3(R0, np.zeros(3)))
    c1 = S.apply(centres)
    rms_rigid = float(np.sqrt(np.mean(np.sum((c1[idx, :2] - g[idx, :2]) ** 2, axis=1))))

    s = arc_length(c1[:, :2])
    origin = c1[idx, :2].mean(0)
    warp, _ = fit_smooth_warp(s[idx], origin, c1[idx, :2], g[idx, :2], np.arange(len(idx)), float(s[-1]),
                              spacing_m=WARP_SPACING_M, smoothness=WARP_SMOOTHNESS, inlier_m=track.sigma_m,
                              reject_m=4.0 * track.sigma_m)
    # heading and scale about the keyframe's own centre: its height keeps its level
    per = [w.to_sim3((1 - w.s) * c1[k, 2]).compose(S) for k, w in enumerate(warp.at(s))]
    c2 = np.array([T_k.apply(centres[k][None])[0] for k, T_k in enumerate(per)])
    rms_warped = float(np.sqrt(np.mean(np.sum((c2[idx, :2] - g[idx, :2]) ** 2, axis=1))))
    priors = {int(k): np.r_[g[k, :2], c2[k, 2]] for k in idx.tolist()}
    return Alignment(True, f"{len(idx)} keyframes with a fix", priors, rms_rigid, rms_warped), per


def apply_to_map(smap, per: list[Sim3], tracks, bridged, anchor_kf: int) -> tuple[list, list]:
    """Move a segment map (in place), its frame tracks and dead-reckoned poses by the
    per-keyframe similarities: a point with the keyframe that made it, a tracked frame
    with its reference keyframe. Returns the new (tracks, bridged)."""
    from dataclasses import replace

    n = smap.n
    kf_of = np.clip(smap.first_kf[:n], 0, len(per) - 1)
    for k in np.unique(kf_of).tolist():
        sel = np.flatnonzero(kf_of == k)
        smap.xyz[sel] = per[k].apply(smap.xyz[sel])
    for k, kf in enumerate(smap.keyframes):
        kf.pose = pose_under(kf.pose, per[k])
    # a pose relative to a keyframe's camera (or the anchor's) keeps its rotation; only
    # its length follows the scale
    new_tracks = [replace(tr, pose=pose_under(tr.pose, per[tr.ref_kf]),
                          rel=SE3(tr.rel.R, tr.rel.t * per[tr.ref_kf].s)) for tr in tracks]
    s = per[anchor_kf].s if 0 <= anchor_kf < len(per) else 1.0
    return new_tracks, [(frame, t, SE3(B.R, B.t * s)) for frame, t, B in bridged]

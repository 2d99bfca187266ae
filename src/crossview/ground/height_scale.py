"""Scale drift taken out with the camera's height above the road (vehicle video).

Monocular tracking has no scale of its own and drifts in it: along the medium drive
the true/estimated step ratio goes from 0.66 to 0.87 (docs/ground.md). A vehicle
camera rides at one height above the road, and that height, measured in map units
from the map points under the camera, drifts with the map: along the same drive
(height in map units) x (true scale) stays at 2.02 m (10th-90th percentile of single
keyframes 1.91-2.21 m) while the scale moves by 32 %. So, before the final bundle
adjustment of a segment:

1. per keyframe, the road plane under the camera: RANSAC over the map points the
   keyframe observes below its horizon and not far to the side, the plane's normal
   within `MAX_TILT_DEG` of the camera's down axis; its distance to the camera
   centre is the height in map units;
2. a running median over `window` keyframes (single planes are 5-10 % off);
3. keyframe k gets the scale s_k = h_ref / h_k: each keyframe-to-keyframe step of
   the path is scaled by the mean of its ends' scales (rotations kept), and each
   keyframe the similarity about its own centre that puts it there, each map point
   the one of the keyframe that made it (gps_prior.apply_to_map);
4. the final BA holds the keyframes at the new centres by a position prior, or it
   would pull the scale back along the weakly constrained drift mode.

h_ref is `camera_height_m` when given (the map becomes metric), else the median
height (the map keeps its unit). Heading drift is untouched: only loop closure or
GPS fixes it. Pure functions; no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from crossview.geometry.transforms import SE3, Sim3

MAX_TILT_DEG = 25.0        # road normal against the camera's down axis (pitch + road slope + roll)
MIN_BELOW_DEG = 2.0        # points at least this far below the optical axis (the road, not the facades)
MAX_SIDE = 3.0             # lateral offset at most this many times the depth below the camera
INLIER_REL = 0.04          # plane inliers: within this fraction of the plane's distance
MIN_INLIERS = 8
RANSAC_ITERS = 128


@dataclass(frozen=True)
class HeightScale:
    ok: bool
    reason: str
    heights: np.ndarray = field(default_factory=lambda: np.zeros(0))     # per keyframe, map units (NaN: no plane)
    scale: np.ndarray = field(default_factory=lambda: np.zeros(0))       # per keyframe s_k
    priors: dict = field(default_factory=dict)                           # keyframe -> corrected centre
    h_ref: float = float("nan")

    def summary(self) -> dict:
        if not self.ok:
            return {"ok": False, "reason": self.reason}
        return {"ok": True, "keyframes_with_plane": int(np.isfinite(self.heights).sum()),
                "keyframes": len(self.heights), "h_ref": self.h_ref,
                "scale_min": float(self.scale.min()), "scale_max": float(self.scale.max())}


def road_height(Y: np.ndarray, rng: np.random.Generator) -> tuple[float, int]:
    """Distance from the camera centre to the road plane through camera-frame points Y
    (n, 3; x right, y down, z forward), and its inlier count; NaN when no plane."""
    Y = Y[(Y[:, 2] > 0) & (Y[:, 1] > np.tan(np.radians(MIN_BELOW_DEG)) * Y[:, 2])]
    Y = Y[np.abs(Y[:, 0]) < MAX_SIDE * Y[:, 1]]
    if len(Y) < MIN_INLIERS:
        return float("nan"), 0
    tri = rng.integers(0, len(Y), (RANSAC_ITERS, 3))
    a, b, c = Y[tri[:, 0]], Y[tri[:, 1]], Y[tri[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    good = nn > 1e-12
    n, a = n[good] / nn[good, None], a[good]
    n *= np.sign(n[:, 1])[:, None]                          # the normal points down, like y
    good = n[:, 1] > np.cos(np.radians(MAX_TILT_DEG))
    if not good.any():
        return float("nan"), 0
    n, a = n[good], a[good]
    d = np.einsum("ij,ij->i", n, a)                         # plane n.Y = d, d > 0 below the camera
    ok = d > 0
    if not ok.any():
        return float("nan"), 0
    n, d = n[ok], d[ok]
    inl = np.abs(Y @ n.T - d) < INLIER_REL * d
    best = int(np.argmax(inl.sum(0)))
    sel = Y[inl[:, best]]
    if len(sel) < MIN_INLIERS:
        return float("nan"), 0
    c = sel.mean(0)
    nrm = np.linalg.svd(sel - c, full_matrices=False)[2][2]
    return float(abs(nrm @ c)), len(sel)


def keyframe_heights(poses: list[SE3], points_of_kf: list[np.ndarray], seed: int = 0) -> np.ndarray:
    """Per keyframe (cam_from_world pose, world points it observes) the road height."""
    rng = np.random.default_rng(seed)
    out = np.full(len(poses), np.nan)
    for k, (P, X) in enumerate(zip(poses, points_of_kf)):
        if len(X):
            out[k] = road_height(P.apply(X), rng)[0]
    return out


def running_median(h: np.ndarray, window: int) -> np.ndarray:
    """NaN-aware centred running median (the window shrinks at the ends)."""
    half = window // 2
    out = np.full(len(h), np.nan)
    for k in range(len(h)):
        w = h[max(0, k - half):k + half + 1]
        w = w[np.isfinite(w)]
        if len(w) >= max(3, window // 4):
            out[k] = np.median(w)
    ok = np.isfinite(out)
    if ok.any() and not ok.all():
        idx = np.flatnonzero(ok)
        out[~ok] = np.interp(np.flatnonzero(~ok), idx, out[idx])
    return out


def estimate(poses: list[SE3], points_of_kf: list[np.ndarray], *, window: int, camera_height_m: float | None,
             min_coverage: float) -> tuple[HeightScale, list[Sim3]]:
    """The per-keyframe similarities that level the map's scale, and the priors."""
    nk = len(poses)
    if nk < window:
        return HeightScale(False, f"{nk} keyframes (the height window needs {window})"), []
    h = keyframe_heights(poses, points_of_kf)
    cover = float(np.isfinite(h).mean())
    if cover < min_coverage:
        return HeightScale(False, f"a road plane under {cover:.0%} of the keyframes (need {min_coverage:.0%})",
                           h), []
    hs = running_median(h, window)
    h_ref = float(camera_height_m) if camera_height_m else float(np.median(hs))
    s = h_ref / hs
    C = np.array([P.center for P in poses])
    steps = np.diff(C, axis=0) * (0.5 * (s[1:] + s[:-1]))[:, None]
    C2 = np.vstack([C[:1] * s[0], C[:1] * s[0] + np.cumsum(steps, axis=0)])
    per = [Sim3(np.eye(3), C2[k] - s[k] * C[k], float(s[k])) for k in range(nk)]
    priors = {k: C2[k] for k in range(nk)}
    return HeightScale(True, f"road plane under {cover:.0%} of the keyframes", h, s, priors, h_ref), per

"""Plan corrections of the registered cameras from the road they filmed, matched
against the satellite orthophoto.

The building-boundary and ICP answers are held in plan by walls, and the satellite
DSM's walls are fattened over the street by a metre or more. The road surface is the
part of the satellite model that is right to a decimetre (flat, seen by every view)
and its markings, kerbs and patches are visible in both the frames and the
orthophoto. So each frame's road in front of the camera is projected onto the
orthophoto's grid (an inverse perspective mapping on the plane `camera_height_m`
below the camera, the height the ground stage levelled the map by), the projections
of a stretch of the drive are averaged into one mosaic, and the mosaic's shift that
correlates best with the orthophoto (normalised cross-correlation, so the video's
exposure and the satellite's gain do not matter) is that stretch's plan error.
Per-stretch shifts become a smooth per-frame correction along the path, weighted by
how sharply each correlation peak constrains each direction: a straight road fixes
the position across itself, a crossing or a bend along it too. Stretches without a
clear peak leave the registration as it was.

Pure functions over arrays; the stage reads the frames and the orthophoto.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3


@dataclass(frozen=True)
class RoadParams:
    camera_height_m: float = 2.0
    near_m: float = 3.0              # closer, the bonnet and the blur of the wide-angle edge
    far_m: float = 12.0              # farther, a pixel covers more than an orthophoto cell along the road
    half_width_m: float = 6.0
    max_above_road_m: float = 2.0    # DSM cells higher than this above the road plane are not road
    window_m: float = 60.0
    step_m: float = 30.0
    search_m: float = 4.0
    min_cells: int = 2000
    min_ncc: float = 0.3
    blend_sigma_m: float = 40.0
    prior_weight: float = 0.05       # pulls the correction to zero where no window constrains it


# A window's shift is good to about this much: the spread of the window shifts against
# the truth on the medium bench (0.3-0.5 m, mostly along straight roads).
WINDOW_SIGMA_M = 0.4


def prior_weight(answer_sigma_m: float) -> float:
    """`RoadParams.prior_weight` for an answer expected to be good to answer_sigma_m
    in plan: the ratio of the two variances."""
    return (WINDOW_SIGMA_M / answer_sigma_m) ** 2


@dataclass(frozen=True)
class WindowMatch:
    s_m: float                       # arc length of the window's centre
    shift_en: np.ndarray             # (2,) metres the cameras move (east, north)
    info: np.ndarray                 # (2, 2) information of the shift, per m^2
    ncc: float
    cells: int


@dataclass(frozen=True)
class RoadMatch:
    correction_en: np.ndarray        # (n_frames, 2) metres added to every camera (east, north)
    windows: list[WindowMatch]       # the accepted windows
    tried: int


def road_samples(gray: np.ndarray, K: Intrinsics, cam_from_world: SE3, ortho_transform, ortho_shape,
                 dsm_at, p: RoadParams) -> tuple[np.ndarray, np.ndarray]:
    """Flat ortho-grid cell indices and the frame's (exposure-normalised) grey value there,
    for the road cells in front of the camera. `dsm_at(e, n)` gives the satellite heights
    (NaN outside), used only to leave out buildings and trees."""
    import cv2

    C = cam_from_world.center
    fwd = cam_from_world.R[2]                   # the optical axis in the world frame
    f2 = fwd[:2] / max(np.linalg.norm(fwd[:2]), 1e-9)
    a, e0, f0 = ortho_transform.a, ortho_transform.c, ortho_transform.f
    H, W = ortho_shape
    reach = np.hypot(p.far_m, p.half_width_m)
    c0 = max(int((C[0] - reach - e0) / a), 0)
    c1 = min(int((C[0] + reach - e0) / a) + 1, W)
    r0 = max(int((C[1] + reach - f0) / ortho_transform.e), 0)
    r1 = min(int((C[1] - reach - f0) / ortho_transform.e) + 1, H)
    if c1 <= c0 or r1 <= r0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    E = e0 + a * (cc.ravel() + 0.5)
    N = f0 + ortho_transform.e * (rr.ravel() + 0.5)
    dx, dy = E - C[0], N - C[1]
    along = dx * f2[0] + dy * f2[1]
    across = -dx * f2[1] + dy * f2[0]
    keep = (along >= p.near_m) & (along <= p.far_m) & (np.abs(across) <= p.half_width_m)
    h = C[2] - p.camera_height_m
    z = dsm_at(E[keep], N[keep])
    ok = np.flatnonzero(keep)[~(z > h + p.max_above_road_m)]
    X = np.c_[E[ok], N[ok], np.full(len(ok), h)]
    Xc = cam_from_world.apply(X)
    front = Xc[:, 2] > 0.5
    px = K.project_cam(Xc[front])
    inside = K.in_image(px, 2.0)
    ok = ok[front][inside]
    px = px[inside].astype(np.float32)
    if len(ok) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    v = cv2.remap(gray, px[:, :1], px[:, 1:], cv2.INTER_LINEAR).ravel()
    m = float(np.median(v))
    if m <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    flat = (rr.ravel()[ok] * W + cc.ravel()[ok]).astype(np.int64)
    return flat, (v / m).astype(np.float32)


def _ncc_surface(mosaic: np.ndarray, valid: np.ndarray, ortho: np.ndarray, r0: int, c0: int, radius: int
                 ) -> np.ndarray:
    """NCC of the mosaic (placed at r0, c0) against the orthophoto moved by every (dr, dc)
    within radius; NaN where the overlap is too small."""
    H, W = ortho.shape
    S = np.full((2 * radius + 1, 2 * radius + 1), np.nan)
    m = mosaic[valid]
    ys, xs = np.nonzero(valid)
    for i, dr in enumerate(range(-radius, radius + 1)):
        for j, dc in enumerate(range(-radius, radius + 1)):
            r = ys + r0 + dr
            c = xs + c0 + dc
            inb = (r >= 0) & (r < H) & (c >= 0) & (c < W)
            o = np.full(len(m), np.nan)
            o[inb] = ortho[r[inb], c[inb]]
            ok = np.isfinite(o)
            if ok.sum() < 0.5 * len(m):
                continue
            a = m[ok] - m[ok].mean()
            b = o[ok] - o[ok].mean()
            den = np.sqrt((a * a).sum() * (b * b).sum())
            S[i, j] = (a * b).sum() / den if den > 0 else np.nan
    return S


def _peak(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Sub-cell peak (dr, dc) of a correlation surface by a quadratic fit over its 3x3
    neighbourhood, the fit's Hessian (negated: information per cell^2) and the peak value;
    None for a peak on the border or a surface curved down in no direction."""
    if not np.isfinite(S).any():
        return None
    R = S.shape[0] // 2
    # along a ridge many shifts tie: the one nearest no shift stands for them
    ii, jj = np.nonzero(S >= np.nanmax(S) - 0.01)
    k = int(np.argmin((ii - R) ** 2 + (jj - R) ** 2))
    i, j = int(ii[k]), int(jj[k])
    if i in (0, S.shape[0] - 1) or j in (0, S.shape[1] - 1):
        return None
    nb = S[i - 1:i + 2, j - 1:j + 2]
    if not np.isfinite(nb).all():
        return None
    yy, xx = np.mgrid[-1:2, -1:2]
    A = np.c_[np.ones(9), yy.ravel(), xx.ravel(), yy.ravel() ** 2, xx.ravel() * yy.ravel(), xx.ravel() ** 2]
    c = np.linalg.lstsq(A, nb.ravel(), rcond=None)[0]
    Hs = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
    # a straight road is a ridge: curved across it, flat (or noisy) along it. The
    # along-ridge curvature is clipped at zero, so that direction carries no information
    w, V = np.linalg.eigh(-Hs)
    if w.max() <= 0:
        return None
    w = np.clip(w, 0.0, None)
    info = (V * w) @ V.T
    inv_w = np.where(w > 1e-3 * w.max(), 1.0 / np.maximum(w, 1e-12), 0.0)
    off = (V * inv_w) @ V.T @ c[1:3]             # the maximum of c0 + g.x - x.info.x / 2
    off = np.clip(off, -1.0, 1.0)
    return np.array([i - R + off[0], j - R + off[1]]), info, float(np.nanmax(S))


def match_window(flat: np.ndarray, vals: np.ndarray, ortho: np.ndarray, ortho_transform, s_m: float,
                 p: RoadParams) -> WindowMatch | None:
    """One stretch's mosaic against the orthophoto."""
    H, W = ortho.shape
    if len(flat) == 0:
        return None
    u, inv = np.unique(flat, return_inverse=True)
    if len(u) < p.min_cells:
        return None
    mean = np.bincount(inv, weights=vals) / np.bincount(inv)
    rows, cols = u // W, u % W
    r0, c0 = rows.min(), cols.min()
    mosaic = np.full((rows.max() - r0 + 1, cols.max() - c0 + 1), np.nan)
    mosaic[rows - r0, cols - c0] = mean
    valid = np.isfinite(mosaic)
    cell = abs(ortho_transform.a)
    radius = max(1, int(np.ceil(p.search_m / cell)))
    S = _ncc_surface(mosaic, valid, ortho, int(r0), int(c0), radius)
    pk = _peak(S)
    if pk is None or pk[2] < p.min_ncc:
        return None
    (dr, dc), info_rc, ncc = pk
    # ortho (r + dr, c + dc) shows what the mosaic put at (r, c): the cameras move by that
    shift = np.array([dc * ortho_transform.a, dr * ortho_transform.e])
    J = np.diag([1.0 / ortho_transform.a, 1.0 / ortho_transform.e])  # d(dc, dr) / d(east, north)
    info_cr = info_rc[::-1, ::-1]
    info_en = J.T @ info_cr @ J * len(u) / 1000.0
    return WindowMatch(s_m, shift, info_en, ncc, int(len(u)))


def blend_corrections(s_frames: np.ndarray, windows: list[WindowMatch], p: RoadParams) -> np.ndarray:
    """(n, 2) per-frame plan correction: the information-weighted, Gaussian-blended window
    shifts, with a prior of zero shift (the registration as it was) of weight
    `prior_weight` times the mean window information."""
    n = len(s_frames)
    if not windows:
        return np.zeros((n, 2))
    s_w = np.array([w.s_m for w in windows])
    A = np.stack([w.info for w in windows])
    b = np.einsum("kij,kj->ki", A, np.stack([w.shift_en for w in windows]))
    prior = p.prior_weight * np.trace(A.mean(axis=0)) / 2 * np.eye(2)
    k = np.exp(-0.5 * ((s_frames[:, None] - s_w[None]) / p.blend_sigma_m) ** 2)   # (n, K)
    Asum = np.einsum("nk,kij->nij", k, A) + prior
    bsum = k @ b
    return np.linalg.solve(Asum, bsum[..., None])[..., 0]


def windows_along(s: np.ndarray, p: RoadParams) -> list[tuple[float, np.ndarray]]:
    """(centre arc length, frame indices) of the overlapping stretches of the path."""
    if len(s) == 0 or s[-1] - s[0] < 1e-6:
        return []
    length = s[-1] - s[0]
    if length <= p.window_m:
        return [(float(s[0] + length / 2), np.arange(len(s)))]
    out = []
    for a in np.arange(s[0], s[-1] - p.window_m / 2, p.step_m):
        sel = np.flatnonzero((s >= a) & (s < a + p.window_m))
        if len(sel):
            out.append((float(a + p.window_m / 2), sel))
    return out


def _one_pass(frames, cams_cw: list[SE3], K: Intrinsics, ortho: np.ndarray, ortho_transform, dsm_at,
              p: RoadParams) -> RoadMatch:
    from crossview.geometry.path_warp import arc_length

    s = arc_length(np.array([c.center[:2] for c in cams_cw]))
    wins = windows_along(s, p)
    row_win: dict[int, list[int]] = {}
    for k, (_, sel) in enumerate(wins):
        for r in sel.tolist():
            row_win.setdefault(r, []).append(k)
    flats: list[list[np.ndarray]] = [[] for _ in wins]
    vals: list[list[np.ndarray]] = [[] for _ in wins]
    for row, gray in frames:
        ks = row_win.get(row, [])
        if not ks:
            continue
        f, v = road_samples(gray, K, cams_cw[row], ortho_transform, ortho.shape, dsm_at, p)
        for k in ks:
            flats[k].append(f)
            vals[k].append(v)
    accepted = []
    for k, (s_k, _) in enumerate(wins):     # a window's samples are a few MB: all kept to the end
        f = np.concatenate(flats[k]) if flats[k] else np.zeros(0, np.int64)
        v = np.concatenate(vals[k]) if vals[k] else np.zeros(0, np.float32)
        w = match_window(f, v, ortho, ortho_transform, s_k, p)
        if w is not None:
            accepted.append(w)
    return RoadMatch(blend_corrections(s, accepted, p), accepted, len(wins))


def moved(cams_cw: list[SE3], correction_en: np.ndarray) -> list[SE3]:
    """cam_from_world poses with their centres moved by (east, north)."""
    return [SE3(c.R, c.t - c.R @ np.array([d[0], d[1], 0.0])) for c, d in zip(cams_cw, correction_en)]


def match_road(frames, cams_cw: list[SE3], K: Intrinsics, ortho: np.ndarray, ortho_transform, dsm_at,
               passes: list[RoadParams]) -> RoadMatch:
    """frames(): a fresh iterator of (trajectory row, grey float32 image) in row order (any
    subset of the rows); cams_cw: every row's cam_from_world in the orthophoto's CRS
    (registered); passes: one RoadParams per pass, each on the poses the previous one
    corrected (a long first window finds a large error, a shorter second one follows
    how it changes along the path: the mosaic of a stretch whose error varies is blurred).
    Returns the summed per-row plan correction, the last pass's windows and the count
    of windows tried over all passes."""
    total = np.zeros((len(cams_cw), 2))
    tried = 0
    last: list[WindowMatch] = []
    for p in passes:
        r = _one_pass(frames(), moved(cams_cw, total), K, ortho, ortho_transform, dsm_at, p)
        total += r.correction_en
        tried += r.tried
        last = r.windows
    return RoadMatch(total, last, tried)

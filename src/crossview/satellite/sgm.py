"""Hierarchical semi-global matching of a rectified pair (seed 3.1, its refs [24, 25]).

Coarse to fine (like tSGM / s2p's hierarchical SGM): the coarsest pyramid level
searches the whole [d_min, d_max]; every finer level searches, per pixel, only
the min..max of the doubled coarser disparity in a small neighbourhood +- a
margin, so the evaluated volume is a small fraction of W * H * D. Each level:
census cost (Hamming), 8 or 16 SGM paths with P1 / edge-adapted P2,
winner-take-all, subpixel fit, left-right check from the same summed volume,
speckle removal.

Convention: left pixel (x, y) matches right pixel (x + d, y).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from crossview.config import SgmConfig
from crossview.satellite.census import census_cost, census_layout, census_transform
from crossview.satellite.sgm_kernels import DIRS_8, DIRS_16, VEC, aggregate, lr_check, winner_take_all


@dataclass
class MatchResult:
    disparity: np.ndarray  # float32 (H, W) on the left image, NaN where invalid
    cost: np.ndarray  # float32 (H, W) winner margin per path (lower = less sure), NaN where invalid
    evaluations: int  # (pixel, disparity) cost evaluations over all levels
    seconds: float


def normalise(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Robust 1..99 percentile stretch to 0..255 float32; masked pixels get the
    median so they do not ring through the pyramid filters."""
    img = np.asarray(img, np.float32)
    vals = img[::4, ::4][mask[::4, ::4]]  # a sixteenth of the pixels is plenty for percentiles
    if vals.size < 64:
        vals = img[mask]
    if vals.size == 0:
        return np.zeros_like(img)
    lo, med, hi = np.percentile(vals, [1, 50, 99])
    scale = 255.0 / max(hi - lo, 1e-6)
    out = np.clip((img - lo) * scale, 0, 255).astype(np.float32)
    out[~mask] = np.float32((med - lo) * scale)
    return out


def _down_mask(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    m = np.zeros((h + h % 2, w + w % 2), bool)
    m[:h, :w] = mask
    return m[0::2, 0::2] & m[1::2, 0::2] & m[0::2, 1::2] & m[1::2, 1::2]


def _allowed(w: int, d_lo: int, d_hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-column disparity bounds keeping x + d inside the right image."""
    x = np.arange(w)
    return np.maximum(d_lo, -x), np.minimum(d_hi, w - 1 - x)


def _layout(lo: np.ndarray, hi: np.ndarray, mask: np.ndarray, d_lo: int, d_hi: int, vec: int):
    """Clip [lo, hi] to the allowed range, round widths up to a multiple of `vec`
    (the SIMD chunk of the kernels; the extra disparities are evaluated and
    counted) keeping the range inside the allowed one where it fits, and lay
    the ranges out flat."""
    h, w = mask.shape
    a, b = _allowed(w, d_lo, d_hi)
    lo = np.clip(lo, a, b)
    hi = np.clip(hi, a, b)
    width = (hi - lo + vec) // vec * vec
    lo = np.maximum(np.minimum(lo, b - width + 1), a)
    ok = mask & (b >= a)[None, :]
    width = np.where(ok, width, 0).astype(np.int32)
    lo = lo.astype(np.int32)
    flat = width.ravel().astype(np.int64)
    start = (np.cumsum(flat) - flat).reshape(h, w)
    return lo, width, start


def _ranges_from_coarse(dc: np.ndarray, shape, margin: float, radius: int):
    """Per-pixel [lo, hi] at the finer level from the coarse disparity (NaN invalid):
    min / max over a (2 radius + 1)^2 coarse neighbourhood, doubled, +- margin.
    Pixels with no valid coarse neighbour fall back to a 4x wider neighbourhood,
    then to None (= full range)."""
    big = np.float32(1e9)
    valid = np.isfinite(dc)
    mn = np.where(valid, dc, big).astype(np.float32)
    mx = np.where(valid, dc, -big).astype(np.float32)
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    mn1 = cv2.erode(mn, k)
    mx1 = cv2.dilate(mx, k)
    k4 = np.ones((8 * radius + 1, 8 * radius + 1), np.uint8)
    far = mn1 > big / 2
    if far.any():
        mn1 = np.where(far, cv2.erode(mn, k4), mn1)
        mx1 = np.where(far, cv2.dilate(mx, k4), mx1)
    h, w = shape
    mn1 = np.repeat(np.repeat(mn1, 2, 0), 2, 1)[:h, :w]
    mx1 = np.repeat(np.repeat(mx1, 2, 0), 2, 1)[:h, :w]
    none = mn1 > big / 2
    lo = np.floor(2 * mn1 - margin)
    hi = np.ceil(2 * mx1 + margin)
    lo[none] = -(2**30)
    hi[none] = 2**30
    return lo.astype(np.int32), hi.astype(np.int32)


def _remove_speckles(disp: np.ndarray, max_size: int, max_diff: float) -> None:
    """OpenCV's connected-component speckle filter on a 1/16 px fixed-point copy."""
    if max_size <= 0:
        return
    bad = -(2**15)
    fixed = np.where(np.isfinite(disp), np.round(np.clip(disp, -2000, 2000) * 16), bad).astype(np.int16)
    cv2.filterSpeckles(fixed, bad, max_size, int(round(max_diff * 16)))
    disp[fixed == bad] = np.nan


def _match_level(left, right, mask_l, mask_r, lo, width, start, d_lo, d_hi, cfg: SgmConfig):
    r, stride, bits = census_layout(cfg.census_window)
    if cfg.census_smooth_px > 0:
        # sensor noise flips census bits in weak texture; a slight blur keeps them stable
        sl = cv2.GaussianBlur(left, (0, 0), cfg.census_smooth_px)
        sr = cv2.GaussianBlur(right, (0, 0), cfg.census_smooth_px)
    else:
        sl, sr = left, right
    code_l = census_transform(sl, r, stride)
    code_r = census_transform(sr, r, stride)
    cost = census_cost(code_l, code_r, mask_r, lo, width, start, d_lo, d_hi, bits)
    dirs = DIRS_8 if cfg.paths == 8 else DIRS_16
    npaths = 2 * len(dirs)
    # the summed volume is uint16: P2 is capped so 16 paths of (cost + P2) cannot overflow
    p2 = min(max(int(round(cfg.p2)), int(round(cfg.p1)) + 1), 65535 // npaths - bits - 1)
    p1 = max(1, min(int(round(cfg.p1)), p2 - 1))
    total = np.zeros(cost.size, np.uint16)
    guide = np.clip(left + 0.5, 0, 255).astype(np.uint8)
    aggregate(cost, lo, width, start, guide, dirs, p1, p2, float(cfg.p2_gamma), total)
    disp, dint, margin, disp_r = winner_take_all(
        total, lo, width, start, mask_r, d_lo, d_hi, cfg.subpixel, cfg.subpixel_method == "equiangular"
    )
    lr_check(disp, dint, disp_r, cfg.lr_max_diff_px)
    margin /= npaths
    return disp, margin, int(cost.size)


_warm = False


def _warm_up(cfg: SgmConfig) -> None:
    """Load / compile the numba kernels once per process on a tiny pair, so a
    tile's `seconds` measure matching, not the ~1 s JIT cache load."""
    global _warm
    if not _warm:
        _warm = True
        a = np.random.default_rng(0).random((64, 64)).astype(np.float32)
        match(a, np.roll(a, 2, axis=1), -4.0, 4.0, cfg)


def match(left: np.ndarray, right: np.ndarray, d_min: float, d_max: float, cfg: SgmConfig,
          left_mask: np.ndarray | None = None, right_mask: np.ndarray | None = None) -> MatchResult:
    """Hierarchical SGM disparity of the left image; see the module docstring."""
    _warm_up(cfg)
    t0 = time.perf_counter()
    left = np.asarray(left, np.float32)
    right = np.asarray(right, np.float32)
    if left.shape != right.shape or left.ndim != 2:
        raise ValueError(f"left/right must be equal-shape 2-D images, got {left.shape} and {right.shape}")
    if not d_min < d_max:
        raise ValueError(f"need d_min < d_max, got {d_min}, {d_max}")
    ml = np.ones(left.shape, bool) if left_mask is None else np.asarray(left_mask, bool)
    mr = np.ones(right.shape, bool) if right_mask is None else np.asarray(right_mask, bool)
    ml = ml & np.isfinite(left)
    mr = mr & np.isfinite(right)
    pl = [normalise(np.nan_to_num(left), ml)]
    pr = [normalise(np.nan_to_num(right), mr)]
    masks_l, masks_r = [ml], [mr]
    # no pyramid level smaller than 32 px
    levels = 1
    while levels < cfg.pyramid_levels and min(pl[-1].shape) >= 64:
        pl.append(cv2.pyrDown(pl[-1]))
        pr.append(cv2.pyrDown(pr[-1]))
        masks_l.append(_down_mask(masks_l[-1]))
        masks_r.append(_down_mask(masks_r[-1]))
        levels += 1
    evaluations = 0
    disp = None
    for lev in range(levels - 1, -1, -1):
        s = 2**lev
        d_lo = int(np.floor(d_min / s))
        d_hi = int(np.ceil(d_max / s))
        shape = pl[lev].shape
        if disp is None:
            lo = np.full(shape, d_lo, np.int32)
            hi = np.full(shape, d_hi, np.int32)
        else:
            lo, hi = _ranges_from_coarse(disp, shape, cfg.level_margin_px, 1)
            np.clip(lo, d_lo, d_hi, out=lo)
            np.clip(hi, d_lo, d_hi, out=hi)
        lo, width, start = _layout(lo, hi, masks_l[lev], d_lo, d_hi, VEC)
        if width.sum() == 0:
            disp = np.full(shape, np.nan, np.float32)
            margin = disp.copy()
            continue
        disp, margin, n = _match_level(
            pl[lev], pr[lev], masks_l[lev], masks_r[lev], lo, width, start, d_lo, d_hi, cfg
        )
        evaluations += n
        _remove_speckles(disp, max(4, cfg.speckle_size_px // (s * s)), cfg.speckle_diff_px)
    if cfg.lr_check == "independent":
        back = match(right, left, -d_max, -d_min, cfg.model_copy(update={"lr_check": "volume"}), mr, ml)
        evaluations += back.evaluations
        cross_check(disp, back.disparity, cfg.lr_max_diff_px)
    margin[~np.isfinite(disp)] = np.nan
    return MatchResult(disparity=disp.astype(np.float32), cost=margin.astype(np.float32),
                       evaluations=evaluations, seconds=time.perf_counter() - t0)


def cross_check(disp: np.ndarray, disp_right: np.ndarray, max_diff: float) -> None:
    """Invalidate (in place) the left disparities d whose right pixel x + d, matched on
    its own with the right image as reference, does not come back within max_diff.
    Unlike the check from one summed volume, the right image's matching has its own
    aggregation, so an occluded band the left matching filled with the roof's
    disparity rarely comes back (measured on the medium city's best pair: 61 % of the
    points over 3 m too high removed, 9 % of those within 1 m)."""
    W = disp.shape[1]
    yy, xx = np.nonzero(np.isfinite(disp))
    xr = np.rint(xx + disp[yy, xx]).astype(np.int64)
    inside = (xr >= 0) & (xr < W)
    back = np.full(len(yy), np.nan, np.float32)
    back[inside] = disp_right[yy[inside], xr[inside]]
    bad = ~(np.abs(disp[yy, xx] + back) <= max_diff)
    disp[yy[bad], xx[bad]] = np.nan

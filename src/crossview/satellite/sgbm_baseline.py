"""Baseline dense matcher: OpenCV StereoSGBM in MODE_HH (full 8-path SGM).

Same inputs and outputs as `sgm.match`. OpenCV's convention is x_right = x_left - d_cv
with 1/16 px fixed point, ours x_right = x_left + d, so the searched range
[d_min, d_max] becomes d_cv in [-d_max, -d_min] (numDisparities rounded up to a
multiple of 16) and d = -d_cv / 16. Masks are not an OpenCV concept: masked pixels
are filled with mid-grey and their disparities (or matches landing on masked right
pixels) dropped afterwards.
"""
from __future__ import annotations

import math
import time

import cv2
import numpy as np

from crossview.config import SgmConfig
from crossview.satellite.sgm import MatchResult, normalise

BLOCK_SIZE = 5


def _to_u8(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.round(normalise(np.nan_to_num(np.asarray(img, np.float32)), mask)).astype(np.uint8)


def match_sgbm(left, right, d_min, d_max, cfg: SgmConfig, left_mask=None, right_mask=None) -> MatchResult:
    t0 = time.perf_counter()
    left = np.asarray(left, np.float32)
    right = np.asarray(right, np.float32)
    ml = (np.ones(left.shape, bool) if left_mask is None else np.asarray(left_mask, bool)) & np.isfinite(left)
    mr = (np.ones(right.shape, bool) if right_mask is None else np.asarray(right_mask, bool)) & np.isfinite(right)
    min_disp = int(math.floor(-d_max))
    num = int(math.ceil((-d_min - min_disp + 1) / 16.0)) * 16
    cn = 1
    sgbm = cv2.StereoSGBM_create(
        minDisparity=min_disp,
        numDisparities=num,
        blockSize=BLOCK_SIZE,
        P1=8 * cn * BLOCK_SIZE**2,
        P2=32 * cn * BLOCK_SIZE**2,
        disp12MaxDiff=max(1, int(math.ceil(cfg.lr_max_diff_px))),
        preFilterCap=63,
        uniquenessRatio=5,
        speckleWindowSize=cfg.speckle_size_px,
        speckleRange=max(1, int(math.ceil(cfg.speckle_diff_px))),
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    l8, r8 = _to_u8(left, ml), _to_u8(right, mr)
    # OpenCV refuses images narrower than minDisparity + numDisparities + block / 2:
    # pad on the right (coordinates unchanged) and crop the result
    pad = max(0, min_disp + num + BLOCK_SIZE // 2 + 1 - left.shape[1])
    if pad:
        l8 = cv2.copyMakeBorder(l8, 0, 0, 0, pad, cv2.BORDER_CONSTANT, value=128)
        r8 = cv2.copyMakeBorder(r8, 0, 0, 0, pad, cv2.BORDER_CONSTANT, value=128)
    raw = sgbm.compute(l8, r8)[:, :left.shape[1]]
    invalid = raw < min_disp * 16
    disp = (-raw.astype(np.float32) / 16.0).astype(np.float32)
    disp[invalid | ~ml] = np.nan
    h, w = disp.shape
    ys, xs = np.nonzero(np.isfinite(disp))
    xr = np.round(xs + disp[ys, xs]).astype(np.int64)
    out = (xr < 0) | (xr >= w)
    bad = out.copy()
    bad[~out] = ~mr[ys[~out], xr[~out]]
    disp[ys[bad], xs[bad]] = np.nan
    # OpenCV exposes no per-pixel cost; 1 = "valid" keeps the MatchResult contract
    cost = np.where(np.isfinite(disp), 1.0, np.nan).astype(np.float32)
    return MatchResult(disparity=disp, cost=cost, evaluations=int(h * w * num),
                       seconds=time.perf_counter() - t0)

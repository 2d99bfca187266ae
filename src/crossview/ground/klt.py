"""Sub-pixel refinement of tracked keypoints by pyramidal Lucas-Kanade (OpenCV).

A map point matched by descriptor gets the position the detector found in this
frame, with fresh noise every frame: independent ~1 px errors along a track, and
two-view points carrying that noise in their depth shrink the estimated motion
(errors in variables). Following the point from its position in the previous
frame by optical flow keeps one offset along the whole track instead (a slightly
different surface point, consistent in every view)."""
from __future__ import annotations

import cv2
import numpy as np

_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)


def refine(prev_gray: np.ndarray, gray: np.ndarray, prev_px: np.ndarray, px: np.ndarray, *, window: int = 11,
           levels: int = 2, max_fb_px: float = 0.3, max_shift_px: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Positions in `gray` of the points at `prev_px` in `prev_gray`, started at `px`
    (a matched keypoint or a projection): -> (refined (n, 2), ok mask). A point is
    kept when the flow tracked back lands within `max_fb_px` of where it started and
    the refined position lies within `max_shift_px` of `px` (the same feature)."""
    n = len(prev_px)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    p0 = np.asarray(prev_px, np.float32).reshape(-1, 1, 2)
    p1 = np.asarray(px, np.float32).reshape(-1, 1, 2).copy()
    kw = dict(winSize=(window, window), maxLevel=levels, criteria=_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, p1, **kw)
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, p0.copy(), **kw)
    p1, back = p1.reshape(-1, 2).astype(np.float64), back.reshape(-1, 2)
    ok = ((st.ravel() == 1) & (st_b.ravel() == 1)
          & (np.linalg.norm(back - p0.reshape(-1, 2), axis=1) < max_fb_px)
          & (np.linalg.norm(p1 - np.asarray(px, np.float64), axis=1) < max_shift_px))
    return p1, ok

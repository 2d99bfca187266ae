"""Relative orientation of the views the dense pairs use (seed 3.1).

SIFT tie points are matched over the selected pairs (plus the pairs chaining their
images, so every image is tied to the others), tracked across images, refined to
sub-pixel on the full-depth images, and one joint bias correction per image is
estimated with them (`rpc_adjust.estimate_bias`). The triangulated tie points also
give the scene's height range, which bounds the disparity search.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from crossview.geometry.rpc import RPCModel
from crossview.satellite.rpc_adjust import BiasCorrection, estimate_bias, triangulate
from crossview.satellite.tiepoints import tie_points, to_uint8


@dataclass(frozen=True)
class Orientation:
    rpcs: list[RPCModel]                 # bias-corrected, one per image
    correction: BiasCorrection
    pair_ties: dict[tuple[int, int], int]
    heights: np.ndarray                  # triangulated tie-point heights (inliers)
    lonlat: np.ndarray                   # (n, 2) of the same points


def orient(images: list[np.ndarray], rpcs: list[RPCModel], pairs: list[tuple[int, int]], *,
           model: str = "shift", max_features: int = 4000) -> Orientation:
    match_pairs = sorted(set(pairs) | set(combinations(range(len(images)), 2)) if len(images) <= 4 else set(pairs))
    obs = tie_points([to_uint8(im) for im in images], max_features=max_features, pairs=match_pairs, raw=images)
    seen = np.all(np.isfinite(obs), axis=-1)
    pair_ties = {p: int((seen[p[0]] & seen[p[1]]).sum()) for p in pairs}
    bc = estimate_bias(rpcs, obs, model=model)
    corrected = bc.apply(rpcs)
    t = triangulate(corrected, obs)
    ok = (t.n_views >= 2) & (t.residual_px < 1.0)
    return Orientation(corrected, bc, pair_ties, t.h[ok], np.c_[t.lon[ok], t.lat[ok]])


def height_range(heights: np.ndarray, fallback: tuple[float, float], margin_m: float = 10.0,
                 margin_frac: float = 0.2) -> tuple[float, float]:
    """Robust range of the tie points, widened: roofs and courtyards without tie points
    must still fall inside the disparity search."""
    if heights.size < 20:
        return fallback
    lo, hi = np.percentile(heights, [1.0, 99.0])
    pad = max(margin_m, margin_frac * (hi - lo))
    return float(lo - pad), float(hi + pad)

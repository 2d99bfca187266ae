"""Fusion of the co-registered pair DSMs into one DSM.

`median_fusion` is the baseline (s2p / Facciolo et al.): per cell, the median of
the pairs that have a height there.

`adaptive_fusion` is the ortho-guided adaptive depth fusion of the seed (its refs 4
and 21): a cell's height is decided not only by the pairs' heights at that cell but
also by those of its neighbours that look like it in the orthophoto — neighbours
of similar colour most likely lie on the same surface (a roof, a road), those of
different colour across an edge do not. Per cell p the candidates are every pair's
height at every q of a (2r+1)^2 window, weighted

    w = exp(-|I(p) - I(q)|^2 / (2 color_sigma^2)) * exp(-|p - q|^2 / (2 (r/2)^2)),

the height is the weighted median of the candidates (robust to the pairs that are
wrong at p: occlusions, shadows, fattened edges), polished by the weighted mean of
the candidates within 2 height_sigma of it. A cell is kept when at least
`min_support` different pairs measured it within height_sigma of that height (the
median's rule: neighbours vote for the height, not for the cell's existence). Cells no
pair measured stay nodata here: filling them from similar-looking neighbours was
measured to add more error (occlusions and shadows next to buildings) than cells. The
stage fills the enclosed ones afterwards from the lowest surface around them
(`inpaint.py`), and keeps the mask.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange


def median_fusion(stack: np.ndarray, min_support: int = 2) -> np.ndarray:
    """stack (K, H, W) with NaN holes -> (H, W) float32."""
    stack = np.asarray(stack, np.float32)
    n = np.isfinite(stack).sum(axis=0)
    # A sort along the few pairs (NaN sorts last) and the middle one or two of the n
    # finite values: np.nanmedian's values, 8x faster (it goes through masked arrays).
    srt = np.sort(stack, axis=0)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(srt, (n // 2)[None], axis=0)[0]
    med = (lo + hi) / np.float32(2)                  # NaN where no pair measured the cell
    med[n < min(min_support, stack.shape[0])] = np.nan
    return med


@njit(cache=True, parallel=True)
def _adaptive(stack, guide, r, inv2c, inv2s, hsig, min_support):
    K, H, W = stack.shape
    C = guide.shape[0]
    out = np.full((H, W), np.nan, np.float32)
    support = np.zeros((H, W), np.int8)
    nmax = K * (2 * r + 1) ** 2
    for i in prange(H):
        hv = np.empty(nmax)
        wv = np.empty(nmax)
        kv = np.empty(nmax, np.int64)
        cv = np.empty(nmax, np.bool_)
        for j in range(W):
            n = 0
            for di in range(-r, r + 1):
                ii = i + di
                if ii < 0 or ii >= H:
                    continue
                for dj in range(-r, r + 1):
                    jj = j + dj
                    if jj < 0 or jj >= W:
                        continue
                    dc = 0.0
                    for c in range(C):
                        t = guide[c, i, j] - guide[c, ii, jj]
                        dc += t * t
                    w = np.exp(-dc * inv2c - (di * di + dj * dj) * inv2s)
                    if w < 1e-4:
                        continue
                    for k in range(K):
                        h = stack[k, ii, jj]
                        if np.isfinite(h):
                            hv[n] = h
                            wv[n] = w
                            kv[n] = k
                            cv[n] = di == 0 and dj == 0
                            n += 1
            own = False
            for k in range(K):
                if np.isfinite(stack[k, i, j]):
                    own = True
            if n == 0 or not own:
                continue
            order = np.argsort(hv[:n])
            half = 0.5 * wv[:n].sum()
            acc = 0.0
            med = hv[order[n - 1]]
            for m in range(n):
                acc += wv[order[m]]
                if acc >= half:
                    med = hv[order[m]]
                    break
            sw = 0.0
            sh = 0.0
            seen = np.zeros(K, np.bool_)
            for m in range(n):
                dh = hv[m] - med
                if abs(dh) < 2.0 * hsig:
                    sw += wv[m]
                    sh += wv[m] * hv[m]
                if abs(dh) < hsig and cv[m]:
                    seen[kv[m]] = True
            s = 0
            for k in range(K):
                if seen[k]:
                    s += 1
            support[i, j] = s
            if s >= min_support and sw > 0:
                out[i, j] = sh / sw
    return out, support


def adaptive_fusion(stack: np.ndarray, guide: np.ndarray, *, window_px: int = 5, color_sigma: float = 12.0,
                    height_sigma_m: float = 1.0, min_support: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """stack (K, H, W) pair DSMs (NaN holes), guide (C, H, W) or (H, W) ortho in the
    units of color_sigma -> (fused DSM float32, number of agreeing pairs int8)."""
    g = np.asarray(guide, np.float32)
    if g.ndim == 2:
        g = g[None]
    g = np.where(np.isfinite(g), g, 0.0).astype(np.float32)
    r = max(0, window_px // 2)
    s = max(r / 2.0, 0.5)
    return _adaptive(np.ascontiguousarray(stack, np.float32), np.ascontiguousarray(g), r,
                     1.0 / (2 * color_sigma ** 2), 1.0 / (2 * s * s), float(height_sigma_m),
                     min(min_support, stack.shape[0]))

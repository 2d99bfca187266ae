"""Multi-view photo-consistency of the pair DSMs' candidate heights.

Where the co-registered pair DSMs disagree at a cell (one pair fattened a roof over
the street, another matched a shadow wrongly), the images decide: a small
horizontal patch of cells is placed at each candidate height and projected into
every view; at the right height the views show the same texture (high normalised
cross-correlation between the views, whatever their gains), at a wrong one each
view shows something else. Candidates are first clustered (heights within
`height_sigma`), each cluster scored by the mean of the better half of its view
pairs' NCCs (the other half may be occluded), and the pairs outside the winning
cluster are removed at that cell before fusion. Near a height step (the median
DSM's range over a small window exceeds 2 height_sigma) every pair may carry the
same fattened edge, so the window's lowest and highest heights are scored as well
and replace the pairs' heights when clearly more consistent.

Over a fusion tile a satellite view is an affine camera to a few hundredths of a
pixel (the same approximation the rectification uses), fitted through the
bias-corrected RPC; the fit residual is reported.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from crossview.geometry.geodesy import utm_to_lonlat
from crossview.geometry.rpc import RPCModel
from crossview.satellite.grid import Grid


def affine_camera(rpc: RPCModel, grid: Grid, rows: tuple[int, int], cols: tuple[int, int],
                  h: tuple[float, float]) -> tuple[np.ndarray, float]:
    """(2x4 P with [col, row] = P @ [E, N, h, 1], RMS fit residual px) over a block of cells."""
    r = np.linspace(rows[0], rows[1], 7)
    c = np.linspace(cols[0], cols[1], 7)
    C, R, Hh = np.meshgrid(c, r, np.linspace(h[0], h[1], 5))
    E, N = grid.transform @ (C.ravel(), R.ravel())
    lon, lat = utm_to_lonlat(np.asarray(E), np.asarray(N), grid.epsg)
    px = np.stack(rpc.project(lon, lat, Hh.ravel()), axis=1)
    A = np.c_[E, N, Hh.ravel(), np.ones(E.size)]
    P, *_ = np.linalg.lstsq(A, px, rcond=None)
    res = float(np.sqrt(np.mean(np.sum((A @ P - px) ** 2, axis=1))))
    return P.T, res


@njit(cache=True)
def _bilinear(img, v, x, y):
    H, W = img.shape[1], img.shape[2]
    if not (x >= 0 and y >= 0 and x < W - 1 and y < H - 1):
        return np.nan
    x0 = int(x)
    y0 = int(y)
    fx = x - x0
    fy = y - y0
    return ((1 - fx) * (1 - fy) * img[v, y0, x0] + fx * (1 - fy) * img[v, y0, x0 + 1]
            + (1 - fx) * fy * img[v, y0 + 1, x0] + fx * fy * img[v, y0 + 1, x0 + 1])


@njit(cache=True)
def _score(images, P, e0, n0, gsd, h, r):
    """Mean NCC of the better half of the view pairs for a (2r+1)^2 patch at height h."""
    V = images.shape[0]
    m = (2 * r + 1) ** 2
    s = np.empty((V, m))
    ok = np.zeros(V, np.bool_)
    for v in range(V):
        good = True
        k = 0
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                e = e0 + dj * gsd
                n = n0 - di * gsd
                x = P[v, 0, 0] * e + P[v, 0, 1] * n + P[v, 0, 2] * h + P[v, 0, 3]
                y = P[v, 1, 0] * e + P[v, 1, 1] * n + P[v, 1, 2] * h + P[v, 1, 3]
                val = _bilinear(images, v, x, y)
                if not np.isfinite(val):
                    good = False
                    break
                s[v, k] = val
                k += 1
            if not good:
                break
        if good:
            mu = s[v].mean()
            sd = np.sqrt(((s[v] - mu) ** 2).mean())
            if sd > 1e-3:
                s[v] = (s[v] - mu) / sd
                ok[v] = True
    nccs = np.empty(V * (V - 1) // 2)
    q = 0
    for a in range(V):
        if not ok[a]:
            continue
        for b in range(a + 1, V):
            if ok[b]:
                nccs[q] = (s[a] * s[b]).mean()
                q += 1
    if q == 0:
        return -1.0
    srt = np.sort(nccs[:q])[::-1]
    keep = max(1, (q + 1) // 2)
    return srt[:keep].mean()


@njit(cache=True, parallel=True)
def _reject(stack, low, high, images, P, x0, y0, gsd, hsig, r, min_score, margin):
    K, H, W = stack.shape
    out = stack.copy()
    decided = np.zeros((H, W), np.int8)
    for i in prange(H):
        hv = np.empty(K)
        for j in range(W):
            n = 0
            for k in range(K):
                if np.isfinite(stack[k, i, j]):
                    hv[n] = stack[k, i, j]
                    n += 1
            if n == 0:
                continue
            srt = np.sort(hv[:n])
            edge = high[i, j] - low[i, j] > 2 * hsig
            if n >= 2 and srt[n - 1] - srt[0] <= 2 * hsig and not edge:
                continue                                   # the pairs agree, far from any step
            e0 = x0 + (j + 0.5) * gsd
            n0 = y0 - (i + 0.5) * gsd
            best = -2.0
            best_lo = 0.0
            best_hi = 0.0
            start = 0
            for m in range(1, n + 1):
                if m == n or srt[m] - srt[m - 1] > hsig:
                    h = srt[(start + m - 1) // 2]
                    sc = _score(images, P, e0, n0, gsd, h, r) + 0.05 * (m - start)
                    if sc > best:
                        best = sc
                        best_lo = srt[start]
                        best_hi = srt[m - 1]
                    start = m
            decided[i, j] = 1
            # next to a height step every pair may have fattened the upper side onto the
            # lower one: the neighbourhood's low and high surfaces are hypotheses too
            alt = np.nan
            if edge:
                for h in (low[i, j], high[i, j]):
                    if h < best_lo - hsig or h > best_hi + hsig:
                        sc = _score(images, P, e0, n0, gsd, h, r)
                        if sc > best + margin:
                            best = sc
                            alt = h
            for k in range(K):
                z = stack[k, i, j]
                if not np.isfinite(z):
                    continue
                if np.isfinite(alt):
                    out[k, i, j] = alt
                elif z < best_lo - 1e-6 or z > best_hi + 1e-6 or best < min_score:
                    out[k, i, j] = np.nan
    return out, decided


def reject_inconsistent(stack: np.ndarray, grid: Grid, images: list[np.ndarray], rpcs: list[RPCModel],
                        height_range: tuple[float, float], *, height_sigma_m: float = 1.0, patch: int = 2,
                        min_score: float = 0.2, block: int = 512, edge_radius: int = 3,
                        alt_margin: float = 0.05) -> tuple[np.ndarray, dict]:
    """The stack with, at every cell where the pairs disagree, only the most
    photo-consistent cluster of heights left (and nothing where even that scores
    below min_score)."""
    Hmax = max(im.shape[0] for im in images)
    Wmax = max(im.shape[1] for im in images)
    pack = np.full((len(images), Hmax, Wmax), np.nan, np.float32)
    for v, im in enumerate(images):
        pack[v, :im.shape[0], :im.shape[1]] = im
    from scipy.ndimage import maximum_filter, minimum_filter

    from crossview.satellite.fusion import median_fusion

    med = median_fusion(stack, 1)
    size = 2 * edge_radius + 1
    low = minimum_filter(np.where(np.isfinite(med), med, np.inf), size).astype(np.float32)
    high = maximum_filter(np.where(np.isfinite(med), med, -np.inf), size).astype(np.float32)
    low[~np.isfinite(low)] = np.nan
    high[~np.isfinite(high)] = np.nan
    out = np.empty_like(stack)
    decided = 0
    worst = 0.0
    t = grid.transform
    for r0 in range(0, grid.height, block):
        for c0 in range(0, grid.width, block):
            r1, c1 = min(r0 + block, grid.height), min(c0 + block, grid.width)
            cams = [affine_camera(rpc, grid, (r0, r1), (c0, c1), height_range) for rpc in rpcs]
            worst = max(worst, max(c[1] for c in cams))
            P = np.stack([c[0] for c in cams])
            x0, y0 = t @ (c0, r0)
            sub = np.ascontiguousarray(stack[:, r0:r1, c0:c1], np.float32)
            sub, dec = _reject(sub, low[r0:r1, c0:c1], high[r0:r1, c0:c1], pack, P, x0, y0,
                               float(t.a), height_sigma_m, patch, min_score, alt_margin)
            out[:, r0:r1, c0:c1] = sub
            decided += int(dec.sum())
    return out, {"cells_decided": decided, "affine_camera_residual_px": worst}

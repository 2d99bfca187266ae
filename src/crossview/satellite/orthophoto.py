"""True orthophoto from a DSM: every cell coloured from a view that sees it.

A cell is occluded in a view when the DSM rises above the ray from the cell to the
satellite; over a city-sized area a satellite's rays are parallel, so the test
marches the DSM along one direction per view (horizontal displacement per metre of
height, measured through the RPC in UTM) one cell at a time. Each cell takes the
most nadir view that sees it (least relief displacement, sharpest), the next one
where that is occluded; cells no view sees are nodata.

Multispectral bands are sampled where the PAN pixel of the cell lands, mapped into
the MS image by the affine that relates the two RPCs of one acquisition (so the
PAN's bias correction carries over), then pan-sharpened by the ratio method
(MS * PAN / PAN blurred to the MS resolution), which keeps band ratios — NDVI is the
same as from the unsharpened bands.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from crossview.geometry.geodesy import lonlat_to_utm, utm_to_lonlat
from crossview.geometry.rpc import RPCModel
from crossview.satellite.grid import Grid


@dataclass(frozen=True)
class OrthoView:
    pan: np.ndarray                 # (rows, cols) float32
    rpc: RPCModel                   # bias-corrected PAN RPC
    ms: np.ndarray | None = None    # (bands, rows/f, cols/f) float32
    pan_to_ms: np.ndarray | None = None   # 2x3 affine: PAN pixel -> MS pixel
    ms_factor: float = 1.0


def rise_direction(rpc: RPCModel, grid: Grid, h: float) -> np.ndarray:
    """(dE, dN) a ground point's image-equivalent position moves per metre of height:
    towards the satellite, tan(zenith) long."""
    col, row = rpc.project(*utm_to_lonlat(*(grid.transform @ (grid.width / 2, grid.height / 2)), grid.epsg), h)
    lon, lat = rpc.localize(np.array([col, col]), np.array([row, row]), np.array([h, h + 10.0]))
    e, n = lonlat_to_utm(lon, lat, grid.epsg)
    return np.array([(e[1] - e[0]) / 10.0, (n[1] - n[0]) / 10.0])


@njit(cache=True, parallel=True)
def _occluded(dsm, step_cols, step_rows, dz, zmax, tol):
    H, W = dsm.shape
    out = np.zeros((H, W), np.bool_)
    for i in prange(H):
        for j in range(W):
            z = dsm[i, j]
            if not np.isfinite(z):
                continue
            k = 1
            while True:
                ray = z + k * dz
                if ray > zmax:
                    break
                r = int(round(i + k * step_rows))
                c = int(round(j + k * step_cols))
                if r < 0 or r >= H or c < 0 or c >= W:
                    break
                if dsm[r, c] > ray + tol:
                    out[i, j] = True
                    break
                k += 1
    return out


def occlusion_mask(dsm: np.ndarray, grid: Grid, rise: np.ndarray, tol_m: float = 0.5) -> np.ndarray:
    """Cells of `dsm` hidden from a view whose rays rise along `rise` (dE, dN per m)."""
    tan = float(np.hypot(*rise))
    z = np.where(np.isfinite(dsm), dsm, -np.inf).astype(np.float32)
    if tan < 1e-6:
        return np.zeros(dsm.shape, bool)
    dz = grid.gsd / tan                                    # height gained per one-cell step
    step_cols = rise[0] / tan
    step_rows = -rise[1] / tan
    return _occluded(z, step_cols, step_rows, dz, float(np.nanmax(dsm)), tol_m)


_REMAP_WIDTH, _REMAP_ROWS = 4096, 16384


def _sample(img: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear samples at float32 (col, row) of any shape; NaN outside the image."""
    inside = (col >= 0) & (row >= 0) & (col <= img.shape[1] - 1) & (row <= img.shape[0] - 1)
    # remap wants maps under 32767 on a side: the samples go in rows of _REMAP_WIDTH,
    # at most _REMAP_ROWS rows per call.
    n = col.size
    rows = max(1, -(-n // _REMAP_WIDTH))
    maps = np.full((2, rows * _REMAP_WIDTH), -1.0, np.float32)
    maps[0, :n], maps[1, :n] = col.ravel(), row.ravel()
    mc, mr = maps.reshape(2, rows, _REMAP_WIDTH)
    src = np.asarray(img, np.float32)
    v = np.concatenate([cv2.remap(src, mc[s:s + _REMAP_ROWS], mr[s:s + _REMAP_ROWS], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
                        for s in range(0, rows, _REMAP_ROWS)]).ravel()
    v = v[:n].reshape(col.shape)
    v[~inside] = np.nan
    return v


def true_ortho(dsm: np.ndarray, grid: Grid, views: list[OrthoView], order: list[int]
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(PAN ortho float32, MS ortho (bands, H, W) float32 or None, index of the view used, -1 none).

    Each view projects only the cells still uncoloured that it sees: after the most
    nadir view that is a small fraction, so the RPC work is about one projection of
    the grid rather than one per view.
    """
    pan = np.full(dsm.size, np.nan, np.float32)
    nb = next((v.ms.shape[0] for v in views if v.ms is not None), 0)
    ms = np.full((nb, dsm.size), np.nan, np.float32) if nb else None
    used = np.full(dsm.size, -1, np.int16)
    z = dsm.ravel()
    cells = np.flatnonzero(np.isfinite(z))
    lon, lat = utm_to_lonlat(*grid.centres_of(*np.divmod(cells, grid.width)), grid.epsg)
    todo = np.ones(cells.size, bool)
    hmed = float(np.median(z[cells])) if cells.size else 0.0
    for vi in order:
        v = views[vi]
        if not todo.any():
            break
        hidden = occlusion_mask(dsm, grid, rise_direction(v.rpc, grid, hmed)).ravel()
        k = np.flatnonzero(todo & ~hidden[cells])
        c, r = v.rpc.project(lon[k], lat[k], z[cells[k]])
        col, row = c.astype(np.float32), r.astype(np.float32)
        val = _sample(v.pan, col, row)
        ok = np.isfinite(val)
        k, col, row = k[ok], col[ok], row[ok]
        pan[cells[k]] = val[ok]
        used[cells[k]] = vi
        todo[k] = False
        if ms is not None and v.ms is not None and v.pan_to_ms is not None:
            A = v.pan_to_ms
            mc = (A[0, 0] * col + A[0, 1] * row + A[0, 2]).astype(np.float32)
            mr = (A[1, 0] * col + A[1, 1] * row + A[1, 2]).astype(np.float32)
            for b in range(nb):
                ms[b, cells[k]] = _sample(v.ms[b], mc, mr)
    return pan.reshape(dsm.shape), None if ms is None else ms.reshape(nb, *dsm.shape), used.reshape(dsm.shape)


def pan_to_ms_affine(pan_rpc: RPCModel, ms_rpc: RPCModel, h: float) -> np.ndarray:
    """2x3 affine from PAN to MS pixels of one acquisition, fitted through both RPCs."""
    u = np.linspace(-0.8, 0.8, 9)
    L, P, H = np.meshgrid(u, u, [-0.5, 0.0, 0.5])
    lon = pan_rpc.lon_off + L.ravel() * pan_rpc.lon_scale
    lat = pan_rpc.lat_off + P.ravel() * pan_rpc.lat_scale
    hh = h + H.ravel() * pan_rpc.height_scale * 0.5
    pc, pr = pan_rpc.with_bias().project(lon, lat, hh)
    mc, mr = ms_rpc.project(lon, lat, hh)
    sol, *_ = np.linalg.lstsq(np.c_[pc, pr, np.ones_like(pc)], np.c_[mc, mr], rcond=None)
    return sol.T


def pansharpen(pan: np.ndarray, ms: np.ndarray, factor: float) -> np.ndarray:
    """Ratio pan-sharpening: each band times PAN over PAN blurred to the MS resolution."""
    ok = np.isfinite(pan)
    p = np.where(ok, pan, 0.0).astype(np.float32)
    sigma = max(factor / 2.0, 0.5)
    num = cv2.GaussianBlur(p, (0, 0), sigma)
    den = cv2.GaussianBlur(ok.astype(np.float32), (0, 0), sigma)
    low = num / np.maximum(den, 1e-6)
    ratio = np.where(ok & (low > 1e-3), pan / np.maximum(low, 1e-3), 1.0)
    return (ms * np.clip(ratio, 0.2, 5.0)[None]).astype(np.float32)


def ndvi(red: np.ndarray, nir: np.ndarray) -> np.ndarray:
    s = red + nir
    with np.errstate(all="ignore"):
        return np.where(np.isfinite(s) & (s > 0), (nir - red) / s, np.nan).astype(np.float32)

"""Reading the images and writing the satellite stage's products (all I/O lives here)."""
from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from crossview.geometry.geodesy import lonlat_to_utm, utm_epsg
from crossview.geometry.rpc import RPCModel
from crossview.io.atomic import write_json
from crossview.io.pointcloud import SOURCE_SATELLITE, PointCloud, write_las
from crossview.io.raster import Raster, read_raster, write_png_quicklook, write_raster
from crossview.satellite.grid import Grid
from crossview.satellite.inventory import View
from crossview.satellite.orthophoto import OrthoView, ndvi, pan_to_ms_affine, pansharpen, true_ortho


def read_pan(v: View) -> np.ndarray:
    r = read_raster(v.pan.path)
    data = r.data.astype(np.float32)
    return data if data.ndim == 2 else data.mean(axis=0)


def read_ms(v: View) -> np.ndarray | None:
    return None if v.ms is None else read_raster(v.ms.path).data.astype(np.float32)


def rpc_height_range(rpc: RPCModel) -> tuple[float, float]:
    return rpc.height_off - rpc.height_scale, rpc.height_off + rpc.height_scale


def output_grid(views: list[View], pairs, gsd: float | None) -> Grid:
    """UTM grid over the union of the pairs' common footprints, at the images' GSD by default."""
    c = views[pairs[0].left].pan.footprint_lonlat.mean(axis=0)
    epsg = utm_epsg(float(c[0]), float(c[1]))

    def utm_poly(v: View) -> Polygon:
        e, n = lonlat_to_utm(v.pan.footprint_lonlat[:, 0], v.pan.footprint_lonlat[:, 1], epsg)
        return Polygon(np.c_[e, n]).buffer(0)

    area = unary_union([utm_poly(views[p.left]).intersection(utm_poly(views[p.right])) for p in pairs])
    xmin, ymin, xmax, ymax = area.bounds
    if gsd is None:
        gsd = float(np.median([views[i].pan.gsd_m for p in pairs for i in (p.left, p.right)]))
        gsd = round(gsd * 20) / 20 or gsd                     # 0.05 m steps: products of one site stack
    return Grid.covering(xmin, ymin, xmax, ymax, gsd, epsg)


def _crs(grid: Grid) -> str:
    return f"EPSG:{grid.epsg}"


def write_dsm(path, grid: Grid, dsm: np.ndarray, tags: dict[str, str] | None = None) -> None:
    write_raster(path, Raster(dsm.astype(np.float32), grid.transform, _crs(grid), float("nan"), ("height",),
                              tags or {}))
    write_png_quicklook(path.with_suffix(".png"), dsm, cmap="terrain")


def write_mask(path, grid: Grid, mask: np.ndarray) -> None:
    write_raster(path, Raster(mask.astype(np.uint8), grid.transform, _crs(grid), None, ("filled",)))


def _gray(values: np.ndarray) -> np.ndarray:
    ok = np.isfinite(values)
    if not ok.any():
        return np.zeros((len(values), 3), np.uint8)
    lo, hi = np.percentile(values[ok], [1, 99])
    g = np.clip((values - lo) / max(hi - lo, 1e-6) * 255, 0, 255)
    return np.repeat(np.nan_to_num(g)[:, None], 3, axis=1).astype(np.uint8)


def write_pair(ws, k: int, grid: Grid, dsm: np.ndarray, parts: list) -> None:
    folder = ws.satellite(f"pair_{k:02d}")
    folder.mkdir(parents=True, exist_ok=True)
    write_dsm(folder / "dsm.tif", grid, dsm)
    if parts:
        xyz = np.concatenate([p[0] for p in parts])
        inten = np.concatenate([p[1] for p in parts])
        write_las(folder / "cloud.las", PointCloud(xyz, _gray(inten), None,
                                                   np.full(len(xyz), SOURCE_SATELLITE, np.uint8)),
                  crs_wkt=_crs(grid))


def ortho_views(views: list[View], rpcs: dict[int, RPCModel], images: list[np.ndarray]
                ) -> tuple[list[OrthoView], list[int]]:
    """The oriented views (MS read once) and their preference order, most nadir first."""
    idx = sorted(rpcs)
    out = []
    for i in idx:
        v = views[i]
        ms = read_ms(v)
        A = pan_to_ms_affine(rpcs[i], v.ms.rpc, rpcs[i].height_off) if ms is not None else None
        out.append(OrthoView(images[i], rpcs[i], ms, A, v.pan.width / v.ms.width if ms is not None else 1.0))
    order = sorted(range(len(idx)), key=lambda j: views[idx[j]].pan.off_nadir_deg)
    return out, order


def _orthos(sources: tuple[list[OrthoView], list[int]], grid: Grid, dsm: np.ndarray):
    ov, order = sources
    pan, ms, _ = true_ortho(dsm, grid, ov, order)
    if ms is not None:
        factor = float(np.median([v.ms_factor for v in ov if v.ms is not None]))
        ms = pansharpen(pan, ms, factor)
    return pan, ms


def fusion_guide(sources, grid: Grid, dsm: np.ndarray) -> np.ndarray:
    """The orthophoto the adaptive fusion compares neighbours in (from the median DSM)."""
    pan, ms = _orthos(sources, grid, dsm)
    g = ms[:3] if ms is not None and ms.shape[0] >= 3 else pan[None]
    return np.where(np.isfinite(g), g, 0.0).astype(np.float32)


def _u16(a: np.ndarray) -> np.ndarray:
    return np.clip(np.nan_to_num(a, nan=0.0), 0, 65535).round().astype(np.uint16)


def write_orthos(ws, views, rpcs, sources, grid: Grid, dsm: np.ndarray) -> np.ndarray:
    """pan_ortho.tif, ortho.tif (R, G, B, NIR when MS exists, else PAN), ndvi.tif; returns 8-bit RGB (3, H, W)."""
    pan, ms = _orthos(sources, grid, dsm)
    crs = _crs(grid)
    write_raster(ws.satellite("pan_ortho.tif"), Raster(_u16(pan), grid.transform, crs, 0, ("PAN",)))
    if ms is not None:
        names = _band_names(views, rpcs, ms.shape[0])
        write_raster(ws.satellite("ortho.tif"), Raster(_u16(ms), grid.transform, crs, 0, names))
        if "R" in names and "NIR" in names:
            nd = ndvi(ms[names.index("R")], ms[names.index("NIR")])
            write_raster(ws.satellite("ndvi.tif"), Raster(nd, grid.transform, crs, float("nan"), ("ndvi",)))
            write_png_quicklook(ws.satellite("ndvi.png"), nd, -1, 1, "RdYlGn")
        rgb = ms[[names.index(c) for c in ("R", "G", "B")]] if all(c in names for c in "RGB") else ms[:3]
    else:
        write_raster(ws.satellite("ortho.tif"), Raster(_u16(pan), grid.transform, crs, 0, ("PAN",)))
        rgb = np.stack([pan] * 3)
    ok = np.isfinite(rgb).all(axis=0)
    lo, hi = (np.percentile(rgb[:, ok], [1, 99.5]) if ok.any() else (0, 1))
    rgb8 = np.clip((np.nan_to_num(rgb) - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    write_png_quicklook(ws.satellite("ortho.png"), np.where(ok[None], rgb8, 0).astype(np.uint8), 0, 255)
    return rgb8


def _band_names(views, rpcs, n: int) -> tuple[str, ...]:
    import rasterio

    v = next(views[i] for i in sorted(rpcs) if views[i].ms is not None)
    with rasterio.open(v.ms.path) as src:
        desc = tuple((d or "").upper() for d in src.descriptions)
    if all(desc) and len(desc) == n:
        return desc
    return ("R", "G", "B", "NIR")[:n] if n in (3, 4) else tuple(f"B{i + 1}" for i in range(n))


def write_cloud(path, grid: Grid, dsm: np.ndarray, rgb8: np.ndarray) -> int:
    """The satellite cloud registration and meshing read: one point per DSM cell, ortho-coloured."""
    x, y = grid.cell_centres()
    ok = np.isfinite(dsm)
    xyz = np.c_[x[ok], y[ok], dsm[ok].astype(np.float64)]
    rgb = rgb8[:, ok].T
    write_las(path, PointCloud(xyz, rgb, None, np.full(len(xyz), SOURCE_SATELLITE, np.uint8)), crs_wkt=_crs(grid))
    return int(ok.sum())


def write_pairs_json(ws, inv, sel, pairs, o, ties, shifts, tile_log, gsd: float) -> None:
    names = [v.name for v in inv.views]
    rows = []
    for k, p in enumerate(pairs):
        s = shifts[k]
        row = {"id": f"pair_{k:02d}", **p.row(sel.geometry),
               "overlap": round(sel.overlap.get((p.left, p.right), 0.0), 3),
               "tie_points": ties.get((p.left, p.right)),
               "coregistration": None if s is None else {
                   "dx_m": round(s.dx_cells * gsd, 3), "dy_m": round(-s.dy_cells * gsd, 3), "dz_m": round(s.dz_m, 3),
                   "mad_m": round(s.cost_m, 3), "cells": s.overlap},
               "seconds": round(sum(sum(t["seconds"].values()) for t in tile_log if t["pair"] == k), 2)}
        rows.append(row)
    write_json(ws.satellite("pairs.json"), {
        "images": names, "dropped_images": inv.dropped, "dropped_pairs": sel.dropped,
        "ranking": [p.row(sel.geometry) for p in sel.ranked],
        "selected": rows, "tie_pairs": [[names[a], names[b]] for a, b in sel.tie_pairs],
        "bias_correction": {names[i]: {"A": o.correction.A[j].round(6).tolist(),
                                       "b_px": o.correction.b[j].round(4).tolist()}
                            for j, i in enumerate(sorted({i for p in sel.tie_pairs for i in p}))},
        "tie_residual_before_px": round(o.correction.residual_before_px, 4),
        "tie_residual_after_px": round(o.correction.residual_after_px, 4),
    })

"""`crossview satellite WS`: multi-view satellite stereo (seed 3.1, Figure 2).

inputs/satellite/*.tif (+ RPC) -> satellite/: pairs.json, pair_NN/{dsm.tif, cloud.las},
dsm_median.tif (the median-fusion baseline), dsm.tif (adaptive fusion), pan_ortho.tif,
ortho.tif (R, G, B, NIR pan-sharpened when MS exists), ndvi.tif, cloud.las, quicklooks.

Order: inventory -> pair ranking -> relative orientation (tie points + bias) ->
per pair x tile: rectify, match, triangulate, rasterise (executor tasks) ->
co-registration to the best pair -> median fusion -> ortho guide -> adaptive fusion ->
true orthophoto, NDVI, cloud.
"""
from __future__ import annotations

import numpy as np

from crossview.errors import InputError
from crossview.satellite import products
from crossview.satellite.consistency import reject_inconsistent
from crossview.satellite.coregister import apply_shift, estimate_shift
from crossview.satellite.fusion import adaptive_fusion, median_fusion
from crossview.satellite.grid import tiles
from crossview.io.raster import FILL_MASK_TAG, FILLED_CELLS_TAG
from crossview.satellite.inpaint import fill_from_lowest
from crossview.inputs import inspect_satellite_images
from crossview.satellite.inventory import build_inventory
from crossview.satellite.orientation import height_range, orient
from crossview.satellite.pair_tile import PairTileTask, run_pair_tile
from crossview.satellite.selection import select_pairs


def run(ctx) -> None:
    ws, cfg, rep, log = ctx.ws, ctx.cfg.satellite, ctx.report, ctx.log
    paths = ws.satellite_images()
    if not paths:
        raise InputError("no satellite images (*.tif, *.ntf, *.jp2)", ws.satellite_inputs)
    with rep.phase("inventory"):
        infos, dropped = inspect_satellite_images(paths, ctx.executor)
        inv = build_inventory(infos, dropped)
        for name, why in inv.dropped.items():
            log.warning("satellite: dropped %s: %s", name, why)
        if len(inv.views) < 2:
            raise InputError(f"fewer than two usable images ({len(inv.views)}; dropped: "
                             + "; ".join(f"{k}: {v}" for k, v in inv.dropped.items()) + ")", ws.satellite_inputs)
        images = [products.read_pan(v) for v in inv.views]
    with rep.phase("pair_ranking"):
        sel = select_pairs(inv.views, cfg.pairs)
        for why in sel.dropped:
            log.warning("satellite: %s", why)
        if not sel.pairs:
            raise InputError("no usable stereo pair: " + "; ".join(sel.dropped), ws.satellite_inputs)
    with rep.phase("relative_orientation"):
        used = sorted({i for p in sel.tie_pairs for i in p})
        o = orient([images[i] for i in used], [inv.views[i].pan.rpc for i in used],
                   [(used.index(a), used.index(b)) for a, b in sel.tie_pairs], model=cfg.rpc_bias,
                   max_features=cfg.tie_points_max)
        rpcs = {i: o.rpcs[used.index(i)] for i in used}
        ties = {(a, b): o.pair_ties.get((used.index(a), used.index(b)), 0) for a, b in sel.tie_pairs}
        pairs = []
        for p in sel.pairs:
            n = ties[p.left, p.right]
            if n < 10:
                sel.dropped.append(f"pair {inv.views[p.left].name}-{inv.views[p.right].name}: "
                                   f"{n} tie points, not enough to orient it")
                log.warning("satellite: %s", sel.dropped[-1])
            else:
                pairs.append(p)
        if not pairs:
            raise InputError("no usable stereo pair: " + "; ".join(sel.dropped), ws.satellite_inputs)
        log.info("satellite: tie-point residual %.3f -> %.3f px (%d inliers)", o.correction.residual_before_px,
                 o.correction.residual_after_px, o.correction.n_inliers)
    grid = products.output_grid(inv.views, pairs, cfg.gsd_m)
    hr = cfg.height_range_m or height_range(o.heights, products.rpc_height_range(inv.views[pairs[0].left].pan.rpc))
    tl = tiles(grid, cfg.sgm.tile_size_px, cfg.sgm.tile_overlap_px)
    tasks = [PairTileTask(k, inv.views[p.left].pan.path, inv.views[p.right].pan.path, rpcs[p.left], rpcs[p.right],
                          grid, t, hr, cfg.sgm) for k, p in enumerate(pairs) for t in tl]
    with rep.phase("dense_matching"):
        pair_dsm = [np.full(grid.shape, np.nan, np.float32) for _ in pairs]
        clouds: list[list] = [[] for _ in pairs]
        tile_log = []
        for res in ctx.executor.imap(run_pair_tile, tasks, desc="pair tiles", unit="tile"):
            r0, r1, c0, c1 = tl[res.tile].core
            pair_dsm[res.pair][r0:r1, c0:c1] = res.dsm
            clouds[res.pair].append((res.xyz, res.intensity))
            tile_log.append({"pair": res.pair, "tile": res.tile, **res.counts,
                             "seconds": {k: round(v, 3) for k, v in res.seconds.items()}})
    with rep.phase("pair_products"):
        for k, p in enumerate(pairs):
            products.write_pair(ws, k, grid, pair_dsm[k], clouds[k])
        clouds.clear()
    with rep.phase("coregistration"):
        shifts = [None]
        radius = int(np.ceil(cfg.coregister_search_m / grid.gsd))
        for k in range(1, len(pairs)):
            s = estimate_shift(pair_dsm[0], pair_dsm[k], radius)
            shifts.append(s)
            pair_dsm[k] = apply_shift(pair_dsm[k], s.dx_cells, s.dy_cells, s.dz_m)
        stack = np.stack(pair_dsm)
    with rep.phase("fusion"):
        sources = products.ortho_views(inv.views, rpcs, images)       # read once: guide and final ortho
        med = median_fusion(stack, cfg.fusion.min_support)
        products.write_dsm(ws.satellite("dsm_median.tif"), grid, med)
        if cfg.fusion.method == "adaptive":
            f = cfg.fusion
            if f.photo_consistency:
                stack, info = reject_inconsistent(stack, grid, [images[i] for i in used], [rpcs[i] for i in used],
                                                  hr, height_sigma_m=f.height_sigma_m, min_score=f.min_ncc,
                                                  edge_radius=f.edge_radius_cells)
                rep.counts.update(info)
            guide = products.fusion_guide(sources, grid, median_fusion(stack, 1))
            dsm, _ = adaptive_fusion(stack, guide, window_px=f.window_px, color_sigma=f.color_sigma,
                                     height_sigma_m=f.height_sigma_m, min_support=f.min_support)
        else:
            dsm = med
        measured, filled, tags = dsm, None, {}
        mask_path = ws.satellite("dsm_fill_mask.tif")
        mask_path.unlink(missing_ok=True)                      # a mask from an earlier run
        if cfg.fusion.fill_holes:
            dsm, filled = fill_from_lowest(dsm, grid.gsd, max_distance_m=cfg.fusion.fill_max_distance_m)
            rep.counts.update(dsm_cells_filled=int(filled.sum()))
            log.info("satellite: %.1f %% of the DSM's cells measured, %.1f %% filled from the surface around them",
                     100 * np.isfinite(measured).mean(), 100 * filled.mean())
            # the DSM names its mask: a reader that needs the measured cells fails loudly without it
            tags = {FILLED_CELLS_TAG: str(int(filled.sum())), FILL_MASK_TAG: mask_path.name}
        products.write_dsm(ws.satellite("dsm.tif"), grid, dsm, tags)
        if filled is not None:
            products.write_mask(mask_path, grid, filled)
    with rep.phase("orthophoto"):
        # over the measured heights only: with colours placed by the filled cells' guessed
        # heights the registration's road match ended at 1.38 m instead of 1.23 m (medium)
        ortho = products.write_orthos(ws, inv.views, rpcs, sources, grid, measured)
    with rep.phase("cloud"):
        n_cloud = products.write_cloud(ws.satellite("cloud.las"), grid, measured, ortho)   # measured cells only
    rep.counts.update(images=len(inv.views), dropped=len(inv.dropped), pairs=len(pairs), tiles=len(tl),
                      tie_points=o.correction.n_inliers, cloud_points=n_cloud,
                      dsm_cells_valid=int(np.isfinite(dsm).sum()), dsm_cells_measured=int(np.isfinite(measured).sum()),
                      dsm_cells=int(dsm.size),
                      disparity_evaluations=int(sum(t["evaluations"] for t in tile_log)))
    rep.extra.update(tie_residual_before_px=o.correction.residual_before_px,
                     tie_residual_after_px=o.correction.residual_after_px, height_range_m=list(hr),
                     tiles=tile_log, grid={"epsg": grid.epsg, "transform": list(grid.transform)[:6],
                                           "width": grid.width, "height": grid.height})
    products.write_pairs_json(ws, inv, sel, pairs, o, ties, shifts, tile_log, grid.gsd)

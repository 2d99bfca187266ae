"""Which stereo pairs to match (seed 3.1: the top pairs by the matchability model)
and which pairs tie the images together for the relative orientation."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon

from crossview.config import PairRankingConfig
from crossview.satellite.inventory import View
from crossview.satellite.pairs import PairScore, ViewGeometry, rank_pairs


@dataclass
class Selection:
    geometry: list[ViewGeometry]
    ranked: list[PairScore]                      # every pair with a positive score
    pairs: list[PairScore]                       # the top-k that overlap
    tie_pairs: list[tuple[int, int]]             # pairs matched for tie points
    overlap: dict[tuple[int, int], float] = field(default_factory=dict)
    dropped: list[str] = field(default_factory=list)


def view_geometry(v: View) -> ViewGeometry:
    a = v.pan.acquisition
    return ViewGeometry(v.name, v.pan.off_nadir_deg, v.pan.view_azimuth_deg, a.sun_elevation_deg,
                        a.sun_azimuth_deg, a.acquired.timestamp() / 86400.0 if a.acquired else None)


def footprint(v: View) -> Polygon:
    return Polygon(v.pan.footprint_lonlat).buffer(0)


def overlap_ratio(a: View, b: View) -> float:
    pa, pb = footprint(a), footprint(b)
    small = min(pa.area, pb.area)
    return float(pa.intersection(pb).area / small) if small > 0 else 0.0


def _components(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    lab = np.arange(n)
    for _ in range(n):
        for a, b in edges:
            m = min(lab[a], lab[b])
            lab[lab == lab[a]] = m
            lab[lab == lab[b]] = m
    return lab


def select_pairs(views: list[View], cfg: PairRankingConfig, min_overlap: float = 0.2) -> Selection:
    geo = [view_geometry(v) for v in views]
    ranked = rank_pairs(geo, cfg)
    sel = Selection(geo, ranked, [], [])
    for p in ranked:
        ov = overlap_ratio(views[p.left], views[p.right])
        sel.overlap[p.left, p.right] = ov
        if ov < min_overlap:
            sel.dropped.append(f"pair {geo[p.left].name}-{geo[p.right].name}: footprints overlap {ov:.0%}")
            continue
        if len(sel.pairs) < cfg.top_k:
            sel.pairs.append(p)
    if not ranked:
        sel.dropped.append("no pair within the intersection-angle / off-nadir limits")
    edges = [(p.left, p.right) for p in sel.pairs]
    # tie the matched pairs' images into one block, so their corrections share a gauge
    imgs = sorted({i for e in edges for i in e})
    lab = _components(len(views), edges)
    for p in ranked:
        if len({lab[i] for i in imgs}) <= 1:
            break
        if lab[p.left] != lab[p.right] and p.left in imgs and p.right in imgs \
                and sel.overlap.get((p.left, p.right), 0) >= min_overlap:
            edges.append((p.left, p.right))
            lab = _components(len(views), edges)
    sel.tie_pairs = edges
    return sel

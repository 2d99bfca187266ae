"""Stereo pair enumeration and ranking (seed 3.1, after its ref [23]).

Every pair of images is scored from metadata and RPC geometry:

    score = f_angle(intersection angle) * exp(-sun difference / sigma_sun)
            * exp(-time difference / sigma_time) * f_nadir(max off-nadir)

f_angle is 0 outside [min, max] intersection angle and peaks at `best` (a small
angle matches easily but triangulates badly; a large one the reverse);
f_nadir = cos(off-nadir)^2 penalises oblique, occlusion-heavy views and is 0 past
the configured limit. Sun and time differences stand for radiometric change
(shadows, vegetation, construction). Pairs are returned best first; the
top-k feed dense matching.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from crossview.config import PairRankingConfig


@dataclass(frozen=True)
class ViewGeometry:
    name: str
    off_nadir_deg: float
    view_azimuth_deg: float
    sun_elevation_deg: float | None
    sun_azimuth_deg: float | None
    acquired_days: float | None        # days since an epoch


@dataclass(frozen=True)
class PairScore:
    left: int
    right: int
    intersection_deg: float
    sun_difference_deg: float | None
    time_difference_days: float | None
    max_off_nadir_deg: float
    score: float

    def row(self, views: list[ViewGeometry]) -> dict:
        return {"left": views[self.left].name, "right": views[self.right].name,
                "intersection_angle_deg": round(self.intersection_deg, 2),
                "sun_difference_deg": None if self.sun_difference_deg is None else round(self.sun_difference_deg, 2),
                "time_difference_days": None if self.time_difference_days is None else
                round(self.time_difference_days, 1),
                "max_off_nadir_deg": round(self.max_off_nadir_deg, 2), "score": round(self.score, 4)}


def _unit(zenith_deg: float, azimuth_deg: float) -> np.ndarray:
    z, a = np.radians(zenith_deg), np.radians(azimuth_deg)
    return np.array([np.sin(z) * np.sin(a), np.sin(z) * np.cos(a), np.cos(z)])


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v, -1.0, 1.0))))


def angle_score(angle: float, cfg: PairRankingConfig) -> float:
    if angle < cfg.min_intersection_deg or angle > cfg.max_intersection_deg:
        return 0.0
    if angle <= cfg.best_intersection_deg:
        lo = cfg.min_intersection_deg
        return float(np.sin(0.5 * np.pi * (angle - lo) / max(cfg.best_intersection_deg - lo, 1e-9)) ** 2 * 0.9 + 0.1)
    hi = cfg.max_intersection_deg
    return float(np.cos(0.5 * np.pi * (angle - cfg.best_intersection_deg) / max(hi - cfg.best_intersection_deg, 1e-9))
                 ** 2 * 0.9 + 0.1)


def score_pair(a: ViewGeometry, b: ViewGeometry, cfg: PairRankingConfig, ia: int = 0, ib: int = 1) -> PairScore:
    inter = angle_between(_unit(a.off_nadir_deg, a.view_azimuth_deg), _unit(b.off_nadir_deg, b.view_azimuth_deg))
    sun = None
    if None not in (a.sun_elevation_deg, a.sun_azimuth_deg, b.sun_elevation_deg, b.sun_azimuth_deg):
        sun = angle_between(_unit(90 - a.sun_elevation_deg, a.sun_azimuth_deg),
                            _unit(90 - b.sun_elevation_deg, b.sun_azimuth_deg))
    dt = None if a.acquired_days is None or b.acquired_days is None else abs(a.acquired_days - b.acquired_days)
    nadir = max(a.off_nadir_deg, b.off_nadir_deg)
    s = angle_score(inter, cfg)
    s *= np.exp(-(sun or 0.0) / cfg.sun_angle_sigma_deg)
    s *= np.exp(-(dt or 0.0) / cfg.time_sigma_days)
    s *= np.cos(np.radians(nadir)) ** 2 if nadir <= cfg.max_off_nadir_deg else 0.0
    return PairScore(ia, ib, inter, sun, dt, nadir, float(s))


def rank_pairs(views: list[ViewGeometry], cfg: PairRankingConfig) -> list[PairScore]:
    """All pairs with a positive score, best first (ties: the lower image indices first)."""
    scored = [score_pair(views[i], views[j], cfg, i, j) for i, j in combinations(range(len(views)), 2)]
    return sorted((p for p in scored if p.score > 0), key=lambda p: (-p.score, p.left, p.right))

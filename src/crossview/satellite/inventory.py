"""The satellite inputs: which files are usable, which PAN goes with which MS.

A single-band image is a panchromatic view (the one dense matching uses); an image
with three or more bands is multispectral and joins the PAN of the same acquisition
(same name with PAN/MS swapped, else the same acquisition time). A file that cannot
be used (unreadable, no RPC, RPC that does not fit it, band count unlike the other
MS images) is dropped with its reason; the stage goes on with the others.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from crossview.inputs import SatelliteImageInfo


@dataclass(frozen=True)
class View:
    name: str
    pan: SatelliteImageInfo
    ms: SatelliteImageInfo | None = None


@dataclass
class Inventory:
    views: list[View]
    dropped: dict[str, str] = field(default_factory=dict)     # file name -> why


def _key(path: Path) -> str:
    stem = re.sub(r"(?i)(^|[_\-.])(pan|p|ms|mul|m)($|[_\-.])", r"\1\3", path.stem)
    return stem.strip("_-.") or path.stem


def build_inventory(infos: list[SatelliteImageInfo], dropped: dict[str, str]) -> Inventory:
    pans = [i for i in infos if i.bands == 1]
    mss = [i for i in infos if i.bands >= 3]
    for i in infos:
        if i.bands == 2:
            dropped[i.path.name] = "2 bands: neither a panchromatic nor a multispectral image"
    if mss:
        counts = {}
        for m in mss:
            counts[m.bands] = counts.get(m.bands, 0) + 1
        common = max(counts, key=counts.get)
        for m in [m for m in mss if m.bands != common]:
            dropped[m.path.name] = f"{m.bands} bands where the other multispectral images have {common}"
        mss = [m for m in mss if m.bands == common]
    if not pans and mss:
        # multispectral only: match on the band average (the PAN stand-in is made at read time)
        pans, mss = mss, []
    views = []
    used_ms: set[Path] = set()
    for p in pans:
        ms = next((m for m in mss if _key(m.path) == _key(p.path) and m.path not in used_ms), None)
        if ms is None and p.acquisition.acquired is not None:
            ms = next((m for m in mss if m.acquisition.acquired == p.acquisition.acquired
                       and m.path not in used_ms), None)
        if ms is not None:
            used_ms.add(ms.path)
        views.append(View(_key(p.path) or p.path.stem, p, ms))
    for m in mss:
        if m.path not in used_ms:
            dropped[m.path.name] = "multispectral image without a panchromatic image of the same acquisition"
    return Inventory(views, dropped)

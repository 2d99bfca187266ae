"""The output grid (UTM, north up, the configured GSD) and its ground tiles.

Tiles are the unit of dense work (s2p's design): each is matched, triangulated and
rasterised on its own; the overlap gives the matcher context at the tile border and
is dropped when the tile's cells are pasted into the pair DSM, so there are no seams.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from affine import Affine

from crossview.io.raster import grid_for_bounds


@dataclass(frozen=True)
class Grid:
    transform: Affine
    width: int
    height: int
    epsg: int

    @classmethod
    def covering(cls, xmin: float, ymin: float, xmax: float, ymax: float, gsd: float, epsg: int) -> "Grid":
        t, w, h = grid_for_bounds(xmin, ymin, xmax, ymax, gsd)
        return cls(t, w, h, epsg)

    @property
    def gsd(self) -> float:
        return float(self.transform.a)

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def cell_centres(self, r0: int = 0, r1: int | None = None, c0: int = 0, c1: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        r1 = self.height if r1 is None else r1
        c1 = self.width if c1 is None else c1
        cols, rows = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
        return self.centres_of(rows, cols)

    def centres_of(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map (x, y) of the centres of the cells at integer (rows, cols)."""
        x, y = self.transform @ (np.asarray(cols) + 0.5, np.asarray(rows) + 0.5)
        return np.asarray(x), np.asarray(y)

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of map points; outside the grid gives -1."""
        c, r = ~self.transform @ (np.asarray(x), np.asarray(y))
        c = np.floor(c).astype(np.int64)
        r = np.floor(r).astype(np.int64)
        bad = (c < 0) | (r < 0) | (c >= self.width) | (r >= self.height)
        c[bad] = -1
        r[bad] = -1
        return r, c


@dataclass(frozen=True)
class Tile:
    index: int
    core: tuple[int, int, int, int]     # (r0, r1, c0, c1) cells this tile owns
    outer: tuple[int, int, int, int]    # the core plus the overlap, clipped to the grid

    def bounds(self, grid: Grid, outer: bool = True) -> tuple[float, float, float, float]:
        r0, r1, c0, c1 = self.outer if outer else self.core
        x0, y0 = grid.transform @ (c0, r1)
        x1, y1 = grid.transform @ (c1, r0)
        return float(x0), float(y0), float(x1), float(y1)


def tiles(grid: Grid, size: int, overlap: int) -> list[Tile]:
    """Near-equal tiles of at most `size` cells a side covering the grid."""
    def cuts(n: int) -> list[tuple[int, int]]:
        k = max(1, int(np.ceil(n / size)))
        edges = np.linspace(0, n, k + 1).round().astype(int)
        return list(zip(edges[:-1], edges[1:]))

    out = []
    for r0, r1 in cuts(grid.height):
        for c0, c1 in cuts(grid.width):
            outer = (max(r0 - overlap, 0), min(r1 + overlap, grid.height),
                     max(c0 - overlap, 0), min(c1 + overlap, grid.width))
            out.append(Tile(len(out), (r0, r1, c0, c1), outer))
    return out

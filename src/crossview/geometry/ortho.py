"""The orthophoto as a camera: parallel projection straight down (seed 3.4.2).

The raster is described by its GDAL geotransform (a rasterio `Affine`) in map
coordinates, where pixel (0, 0) is the top-left pixel's *corner*:

    X = a * col + b * row + c,    Y = d * col + e * row + f.

crossview pixels have the top-left pixel's *centre* at (0, 0), i.e.
col_gdal = col + 0.5; `_centre_affine` makes that shift, the only place here
that knows about it. The camera works in a local metric frame (x east, y north,
z up) equal to the map coordinates minus `origin_xy`, which keeps the numbers
small enough that float64 stays exact to well below a millimetre.

Depth is measured down from a fixed plane z = z_top above the scene, so that
"smaller depth = seen first", as for a perspective camera, and z-buffers work
unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from rasterio.transform import Affine

from crossview.geometry.pinhole import in_bounds

DEFAULT_Z_TOP = 10_000.0  # metres above the local origin: above any building


def _points(x: np.ndarray, dim: int) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.shape[-1] != dim:
        raise ValueError(f"points must have shape (n, {dim}), got {x.shape}")
    return x.reshape(-1, dim)


@dataclass(frozen=True)
class OrthoCamera:
    transform: Affine  # GDAL geotransform in map coordinates (pixel corner convention)
    width: int
    height: int
    origin_xy: tuple[float, float] = (0.0, 0.0)
    z_top: float = DEFAULT_Z_TOP
    _A: np.ndarray = field(init=False, repr=False, compare=False)
    _t: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if not isinstance(self.transform, Affine):
            raise TypeError("transform must be a rasterio Affine (use from_raster_grid for a GDAL tuple)")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v}")
            object.__setattr__(self, name, int(v))
        object.__setattr__(self, "origin_xy", (float(self.origin_xy[0]), float(self.origin_xy[1])))
        object.__setattr__(self, "z_top", float(self.z_top))
        A, t = self._centre_affine()
        if abs(np.linalg.det(A)) < 1e-300:
            raise ValueError(f"geotransform is singular: {tuple(self.transform)[:6]}")
        object.__setattr__(self, "_A", A)
        object.__setattr__(self, "_t", t)

    def _centre_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, t) with local xy = A @ (col, row) + t for crossview (pixel-centre) coordinates."""
        T = self.transform
        A = np.array([[T.a, T.b], [T.d, T.e]], np.float64)
        # Pixel centre (0, 0) is GDAL's (0.5, 0.5); the origin is subtracted before
        # adding the half-pixel so large map offsets do not swamp it.
        t = np.array([(T.c - self.origin_xy[0]) + 0.5 * (T.a + T.b),
                      (T.f - self.origin_xy[1]) + 0.5 * (T.d + T.e)])
        return A, t

    @classmethod
    def from_raster_grid(cls, transform, width: int, height: int, origin_xy=(0.0, 0.0),
                         z_top: float = DEFAULT_Z_TOP) -> "OrthoCamera":
        """From a raster's grid: `transform` a rasterio Affine, or the 6 numbers of
        GDAL's GetGeoTransform (c, a, b, f, d, e) in that order."""
        if not isinstance(transform, Affine):
            transform = Affine.from_gdal(*(float(v) for v in transform))
        return cls(transform, width, height, tuple(origin_xy), z_top)

    # -- geometry -----------------------------------------------------------------------
    @property
    def view_direction(self) -> np.ndarray:
        return np.array([0.0, 0.0, -1.0])

    @property
    def gsd(self) -> float:
        """Ground sampling distance in metres: the side of a square pixel (the
        geometric mean of the two sides when pixels are not square)."""
        return float(np.sqrt(abs(np.linalg.det(self._A))))

    @property
    def footprint(self) -> np.ndarray:
        """Local xy (4, 2) of the raster's outer corners, clockwise from top-left."""
        w, h = self.width - 0.5, self.height - 0.5
        return self.unproject(np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]]), 0.0)[:, :2]

    def project(self, Xw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local points (n, 3) -> (pixels (n, 2), depth z_top - z (n,))."""
        Xw = _points(Xw, 3)
        px = np.linalg.solve(self._A, (Xw[:, :2] - self._t).T).T
        return px, self.z_top - Xw[:, 2]

    def unproject(self, px: np.ndarray, z) -> np.ndarray:
        """Pixels (n, 2) and heights (scalar or (n,)) -> local points (n, 3)."""
        px = _points(px, 2)
        xy = px @ self._A.T + self._t
        zz = np.broadcast_to(np.asarray(z, np.float64).reshape(-1), (len(px),))
        return np.column_stack([xy, zz])

    def in_image(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        return in_bounds(px, self.width, self.height, margin)

    def upsampled(self, factor: float) -> "OrthoCamera":
        """Same footprint, `factor` times more pixels per side (rounded).

        The grid is rescaled about the raster's corner, so the footprint stays
        exactly the same; with rounding the per-axis scale is W'/W, H'/H.
        """
        if not factor > 0:
            raise ValueError(f"upsampling factor must be positive, got {factor}")
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        T = self.transform @ Affine.scale(self.width / w, self.height / h)
        return OrthoCamera(T, w, h, self.origin_xy, self.z_top)

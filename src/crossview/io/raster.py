"""The one raster reader/writer: GeoTIFF in, Cloud-Optimized GeoTIFF out, PNG quicklooks.

Pixel convention. GDAL geotransforms (and `Raster.transform`) put the top-left
*corner* of the top-left pixel at (col, row) = (0, 0). Everywhere else crossview
puts that pixel's *centre* at (0, 0) (see `crossview.geometry`). So
`Raster.colrow_of` returns GDAL's fractional pixel minus 0.5, and `Raster.xy_of`
takes crossview pixels and returns cell-centre map coordinates.

COG and RPC. GDAL's COG driver only does CreateCopy, so `write_raster` writes a
plain tiled GTiff next to the target first and translates it with
`rasterio.shutil.copy(..., driver="COG")`. The COG driver (GDAL 3.10 checked)
carries the RPC metadata domain across into the TIFF RPCCoefficientTag, so
`rasterio.open(out).rpcs` gives the model back and no .RPB sidecar is written;
no GTiff fallback is needed. The writer re-opens the result to confirm it, so a
GDAL that dropped them fails loudly instead of leaving an image without a camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import rasterio
import rasterio.shutil as rio_shutil
from affine import Affine
from rasterio.errors import RasterioError
from rasterio.transform import array_bounds
from rasterio.windows import Window

from crossview.errors import InputError
from crossview.geometry.rpc import RPCModel
from crossview.io.atomic import atomic_path

_BLOCK = 512
# GDAL re-derives this from the geotransform on every write (and already shifted
# the transform for 'Point' files on read), so carrying it in `tags` only misleads.
_GDAL_OWNED_TAGS = ("AREA_OR_POINT",)


@dataclass(frozen=True)
class Raster:
    """A georeferenced grid. `data` is (bands, rows, cols) or (rows, cols) for one band.

    Frozen so the georeferencing can't drift from the data by field reassignment;
    the array itself stays writable (use `dataclasses.replace` for new data).
    """

    data: np.ndarray
    transform: Affine
    crs: str | None = None
    nodata: float | None = None
    band_names: tuple[str, ...] | None = None
    tags: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        data = np.asarray(self.data)
        if data.ndim not in (2, 3):
            raise ValueError(f"raster data must be (rows, cols) or (bands, rows, cols), got {data.shape}")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "transform", Affine(*tuple(self.transform)[:6]))
        if self.nodata is not None:
            object.__setattr__(self, "nodata", float(self.nodata))
        if self.band_names is not None:
            names = tuple(str(n) for n in self.band_names)
            if len(names) != self.count:
                raise ValueError(f"{len(names)} band names for {self.count} bands")
            object.__setattr__(self, "band_names", names)
        object.__setattr__(self, "tags", {str(k): str(v) for k, v in self.tags.items()})

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the grid, whatever the number of bands."""
        return int(self.data.shape[-2]), int(self.data.shape[-1])

    @property
    def count(self) -> int:
        return 1 if self.data.ndim == 2 else int(self.data.shape[0])

    @property
    def bands(self) -> np.ndarray:
        """The data as (bands, rows, cols), a view."""
        return self.data[None] if self.data.ndim == 2 else self.data

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the outer cell edges."""
        rows, cols = self.shape
        return tuple(float(v) for v in array_bounds(rows, cols, self.transform))  # type: ignore[return-value]

    def xy_of(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        """Map coordinates of cell centres at crossview pixel (col, row) (centre of top-left = 0, 0)."""
        t = self.transform
        c = np.asarray(col, np.float64) + 0.5
        r = np.asarray(row, np.float64) + 0.5
        return t.a * c + t.b * r + t.c, t.d * c + t.e * r + t.f

    def colrow_of(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Fractional crossview pixel of map (x, y): GDAL's corner-based pixel minus 0.5."""
        inv = ~self.transform
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        return inv.a * x + inv.b * y + inv.c - 0.5, inv.d * x + inv.e * y + inv.f - 0.5

    def valid_mask(self) -> np.ndarray:
        """(rows, cols) bool: False where every band is nodata or non-finite (GDAL's dataset mask rule)."""
        return _valid(self.bands, self.nodata).any(axis=0)


def _valid(bands: np.ndarray, nodata: float | None) -> np.ndarray:
    ok = np.ones(bands.shape, bool)
    if np.issubdtype(bands.dtype, np.floating):
        ok &= np.isfinite(bands)
    if nodata is not None and not math.isnan(nodata):
        ok &= bands != nodata
    return ok


def grid_for_bounds(xmin: float, ymin: float, xmax: float, ymax: float, gsd: float) -> tuple[Affine, int, int]:
    """North-up grid covering the bounds, edges snapped to multiples of gsd: (transform, width, height).

    Snapping to a global lattice makes rasters of overlapping areas share cells,
    so tiles and products at the same gsd stack without resampling.
    """
    if not gsd > 0:
        raise ValueError(f"gsd must be positive, got {gsd}")
    if xmax < xmin or ymax < ymin:
        raise ValueError(f"empty bounds ({xmin}, {ymin}, {xmax}, {ymax})")
    # The epsilon keeps a bound that already sits on the lattice from gaining a
    # cell through floating-point noise in the division.
    eps = 1e-9
    x0 = math.floor(xmin / gsd + eps) * gsd
    y0 = math.floor(ymin / gsd + eps) * gsd
    x1 = math.ceil(xmax / gsd - eps) * gsd
    y1 = math.ceil(ymax / gsd - eps) * gsd
    width = max(1, int(round((x1 - x0) / gsd)))
    height = max(1, int(round((y1 - y0) / gsd)))
    return Affine(gsd, 0.0, x0, 0.0, -gsd, y0 + height * gsd), width, height


# -- writing ---------------------------------------------------------------------------
def cell_index(xyz: np.ndarray, transform, shape: tuple[int, int]) -> np.ndarray:
    """Flat index (row * W + col) of the grid cell under each map point (x, y in the
    first two columns), -1 off the grid."""
    inv = ~transform
    col = np.floor(inv.a * xyz[:, 0] + inv.b * xyz[:, 1] + inv.c).astype(np.int64)
    row = np.floor(inv.d * xyz[:, 0] + inv.e * xyz[:, 1] + inv.f).astype(np.int64)
    ok = (col >= 0) & (row >= 0) & (col < shape[1]) & (row < shape[0])
    return np.where(ok, row * shape[1] + col, -1)


def highest_per_cell(xyz: np.ndarray, transform, shape: tuple[int, int]) -> np.ndarray:
    """Rasterise a cloud (map coordinates) to its highest point per cell: a first-return DSM."""
    cell = cell_index(xyz, transform, shape)
    ok = cell >= 0
    out = np.full(shape[0] * shape[1], -np.inf)
    np.maximum.at(out, cell[ok], xyz[ok, 2])
    out[~np.isfinite(out)] = np.nan
    return out.reshape(shape)


def _gtiff_profile(raster: Raster, data: np.ndarray) -> dict:
    rows, cols = raster.shape
    return dict(driver="GTiff", width=cols, height=rows, count=data.shape[0], dtype=data.dtype,
                crs=raster.crs, transform=raster.transform, nodata=raster.nodata,
                tiled=True, blockxsize=_BLOCK, blockysize=_BLOCK, BIGTIFF="IF_SAFER")


def _write_gtiff(path: Path, raster: Raster, data: np.ndarray, rpc: RPCModel | None, **creation) -> None:
    with rasterio.open(path, "w", **_gtiff_profile(raster, data), **creation) as dst:
        dst.write(data)
        if raster.band_names:
            for i, name in enumerate(raster.band_names, start=1):
                dst.set_band_description(i, name)
        if raster.tags:
            dst.update_tags(**raster.tags)
        if rpc is not None:
            dst.update_tags(ns="RPC", **rpc.to_dict())


def _compression(compress: str | None, dtype: np.dtype) -> dict:
    c = (compress or "none").upper()
    opts = {"COMPRESS": c}
    if c in ("DEFLATE", "LZW", "ZSTD"):
        # Differencing before deflate/LZW/ZSTD is what makes smooth DSMs and imagery
        # compress: 2 (horizontal) for integers, 3 (floating point) for floats.
        opts["PREDICTOR"] = "3" if np.issubdtype(dtype, np.floating) else "2"
    if c != "NONE":
        # Blocks compressed on every core; GDAL still writes them in order (same bytes).
        opts["NUM_THREADS"] = "ALL_CPUS"
    return opts


def write_raster(path: str | Path, raster: Raster, *, cog: bool = True, compress: str | None = "deflate",
                 rpc: RPCModel | None = None, overviews: bool = True, resampling: str = "average") -> Path:
    """Write a GeoTIFF atomically: a COG by default, else a tiled GTiff (with internal overviews).

    CRS, nodata, band descriptions, default-domain tags and optional RPC metadata
    are stored inside the TIFF. `resampling` is the overview kernel: 'average'
    suits imagery and DSMs (it skips nodata), 'nearest' suits labels and masks.
    """
    path = Path(path)
    data = raster.bands
    if data.dtype == bool:
        data = data.astype(np.uint8)
    with atomic_path(path) as tmp:
        if cog:
            # Same folder as the target so a huge intermediate lands on the same disk.
            staging = tmp.with_name(tmp.stem + ".staging" + tmp.suffix)
            try:
                _write_gtiff(staging, raster, data, rpc)
                rio_shutil.copy(staging, tmp, driver="COG", BLOCKSIZE=str(_BLOCK), BIGTIFF="IF_SAFER",
                                OVERVIEWS="AUTO" if overviews else "NONE", RESAMPLING=resampling.upper(),
                                **_compression(compress, data.dtype))
            finally:
                for p in (staging, staging.with_name(staging.name + ".aux.xml")):
                    p.unlink(missing_ok=True)
        else:
            _write_gtiff(tmp, raster, data, rpc, **_compression(compress, data.dtype))
            if overviews:
                _build_overviews(tmp, resampling)
        if rpc is not None:
            with rasterio.open(tmp) as check:
                if check.rpcs is None:
                    raise RuntimeError(f"GDAL {rasterio.__gdal_version__} dropped the RPC tags writing {path}")
    return path


def _build_overviews(path: Path, resampling: str) -> None:
    from rasterio.enums import Resampling

    with rasterio.open(path, "r+") as dst:
        # The COG driver's OVERVIEWS=AUTO rule, so both paths give the same pyramid:
        # halve until a level fits in one block.
        factors, f = [], 2
        while math.ceil(max(dst.width, dst.height) / (f // 2)) > _BLOCK:
            factors.append(f)
            f *= 2
        if factors:
            dst.build_overviews(factors, Resampling[resampling.lower()])


# -- reading ---------------------------------------------------------------------------
def _not_readable(path: Path, why: str) -> InputError:
    return InputError(f"not a readable raster ({why})", path)


def _check_file(path: Path) -> None:
    if not path.exists():
        raise _not_readable(path, "no such file")
    if path.is_dir():
        raise _not_readable(path, "it is a folder")
    if path.stat().st_size == 0:
        raise _not_readable(path, "empty file")


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def read_raster(path: str | Path, bands: int | Sequence[int] | None = None,
                window: Window | tuple[int, int, int, int] | None = None) -> Raster:
    """Read a raster. `bands` are 1-based like GDAL's; an int gives (rows, cols) data,
    a sequence (bands, rows, cols); None reads all bands, (rows, cols) if there is one.
    `window` is a rasterio Window or GDAL-cell (col0, row0, cols, rows), clipped to the file.
    """
    return _read(Path(path), bands, window, boundless=False)


# A DSM with filled holes says so in its tags, and names the mask of the filled cells.
FILLED_CELLS_TAG = "CROSSVIEW_FILLED_CELLS"
FILL_MASK_TAG = "CROSSVIEW_FILL_MASK"


def read_heights(path: str | Path, without: str | Path | None = None) -> tuple[np.ndarray, Raster]:
    """(first band as float64 with NaN for nodata, the raster). Cells set in the mask
    raster `without` (same grid) are NaN too: a DSM's measured cells, its filled ones
    left out. A DSM whose tags say it has filled cells needs that mask."""
    r = read_raster(path, bands=1)
    z = np.asarray(r.data, np.float64).copy()
    if r.nodata is not None and np.isfinite(r.nodata):
        z[z == r.nodata] = np.nan
    if without is None:
        return z, r
    if not Path(without).exists():
        if int(r.tags.get(FILLED_CELLS_TAG, "0")) > 0:
            raise InputError(f"the DSM has {r.tags[FILLED_CELLS_TAG]} filled cells but their mask is missing "
                             "(rerun the satellite stage)", without)
        return z, r
    m = read_raster(without, bands=1)
    if m.shape != r.shape or m.transform != r.transform:
        raise InputError(f"mask grid {m.shape} differs from the DSM's {r.shape}", without)
    if m.crs and r.crs and m.crs != r.crs:
        raise InputError(f"mask CRS {m.crs} differs from the DSM's {r.crs}", without)
    z[np.asarray(m.data) != 0] = np.nan
    return z, r


def read_window(path: str | Path, col0: int, row0: int, cols: int, rows: int) -> Raster:
    """Exactly (rows x cols) cells starting at GDAL cell (col0, row0), all bands.

    Cells outside the file come back as nodata (0 when the file has none), so
    tiled processing near the edges gets the shape it asked for.
    """
    return _read(Path(path), None, Window(col0, row0, cols, rows), boundless=True)


def _read(path: Path, bands, window, *, boundless: bool) -> Raster:
    _check_file(path)
    if window is not None and not isinstance(window, Window):
        window = Window(*window)
    try:
        with rasterio.open(path) as src:
            if bands is None:
                idx: int | list[int] = 1 if src.count == 1 else list(range(1, src.count + 1))
            elif isinstance(bands, (int, np.integer)):
                idx = int(bands)
            else:
                idx = [int(b) for b in bands]
            picked = [idx] if isinstance(idx, int) else idx
            for b in picked:
                if not 1 <= b <= src.count:
                    raise ValueError(f"band {b} out of range 1..{src.count} in {path}")
            transform = src.transform
            if window is None:
                data = src.read(idx)
            else:
                want = window.round_offsets().round_lengths()
                inside = _clip(want, src.width, src.height)
                data = src.read(idx, window=inside) if inside is not None else None
                if boundless:
                    data = _paste(data, want, inside, len(picked), src.dtypes[0], src.nodata, isinstance(idx, int))
                    transform = src.transform @ Affine.translation(want.col_off, want.row_off)
                elif data is None:
                    raise ValueError(f"window {want} lies outside {path}")
                else:
                    transform = src.transform @ Affine.translation(inside.col_off, inside.row_off)
            descs = [src.descriptions[b - 1] for b in picked]
            names = tuple(d or "" for d in descs) if any(descs) else None
            tags = {k: v for k, v in src.tags().items() if k not in _GDAL_OWNED_TAGS}
            crs, nodata = _crs_string(src.crs), src.nodata
    except RasterioError as e:
        raise _not_readable(path, _first_line(e)) from e
    return Raster(data, transform, crs, nodata, names, tags)


def _clip(w: Window, width: int, height: int) -> Window | None:
    c0, r0 = max(int(w.col_off), 0), max(int(w.row_off), 0)
    c1, r1 = min(int(w.col_off + w.width), width), min(int(w.row_off + w.height), height)
    return Window(c0, r0, c1 - c0, r1 - r0) if c1 > c0 and r1 > r0 else None


def _paste(data, want: Window, inside: Window | None, count: int, dtype, nodata, single: bool) -> np.ndarray:
    out = np.full((count, int(want.height), int(want.width)), nodata if nodata is not None else 0, dtype=dtype)
    if inside is not None:
        r, c = int(inside.row_off - want.row_off), int(inside.col_off - want.col_off)
        out[:, r:r + int(inside.height), c:c + int(inside.width)] = data[None] if single else data
    return out[0] if single else out


def _crs_string(crs) -> str | None:
    if crs is None:
        return None
    # Only exact EPSG matches become 'EPSG:n'; anything else keeps its full WKT.
    epsg = crs.to_epsg(confidence_threshold=100)
    return f"EPSG:{epsg}" if epsg is not None else crs.to_wkt()


# -- quicklooks --------------------------------------------------------------------------
# A preview, not the product: a large city's full-resolution PNGs took minutes to encode.
QUICKLOOK_MAX_SIDE = 4096

def _stretch(band: np.ndarray, ok: np.ndarray, vmin: float | None, vmax: float | None) -> np.ndarray:
    vals = band[ok].astype(np.float64)
    lo = vmin if vmin is not None else (np.percentile(vals, 2) if vals.size else 0.0)
    hi = vmax if vmax is not None else (np.percentile(vals, 98) if vals.size else 1.0)
    b = np.where(ok, band, lo).astype(np.float64)
    if hi <= lo:
        return (b > lo).astype(np.float64)
    return np.clip((b - lo) / (hi - lo), 0.0, 1.0)


def write_png_quicklook(path: str | Path, array: np.ndarray | Raster, vmin: float | None = None,
                        vmax: float | None = None, cmap: str | None = None, *,
                        nodata: float | None = None, max_side: int | None = QUICKLOOK_MAX_SIDE) -> Path:
    """RGBA PNG preview: one band through a matplotlib colormap (default 'gray'), or three
    bands (bands-first, as in `Raster`) as RGB. Stretch 2%-98% of valid values unless
    vmin/vmax are given; nodata, NaN and masked cells are transparent. Rasters longer
    than `max_side` are decimated by a whole step to fit (None: full resolution).
    """
    from PIL import Image

    if isinstance(array, Raster):
        nodata = array.nodata if nodata is None else nodata
        array = array.data
    mask = np.ma.getmaskarray(array) if np.ma.isMaskedArray(array) else None
    a = np.ma.getdata(array)
    a = a[None] if a.ndim == 2 else a
    if a.ndim != 3 or a.shape[0] not in (1, 3):
        raise ValueError(f"quicklook needs (rows, cols) or (3, rows, cols), got {np.shape(array)}")
    step = 1 if max_side is None else max(1, -(-max(a.shape[1:]) // max_side))
    if step > 1:
        a = a[:, ::step, ::step]
        if mask is not None:
            mask = mask[..., ::step, ::step]
    ok = _valid(a, nodata)
    if mask is not None:
        ok &= ~(mask if mask.ndim == 3 else mask[None])
    alpha = ok.any(axis=0)
    if a.shape[0] == 1:
        import matplotlib

        rgba = matplotlib.colormaps[cmap or "gray"](_stretch(a[0], ok[0], vmin, vmax))
        rgba = np.round(rgba * 255).astype(np.uint8)
    else:
        rgb = np.stack([_stretch(a[i], ok[i], vmin, vmax) for i in range(3)], axis=-1)
        rgba = np.concatenate([np.round(rgb * 255).astype(np.uint8),
                               np.full(alpha.shape + (1,), 255, np.uint8)], axis=-1)
    rgba[..., 3] = np.where(alpha, 255, 0)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(rgba).save(tmp, format="PNG")
    return path

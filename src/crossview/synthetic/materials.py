"""Materials of the synthetic city: ids per triangle, and the reflectance (R, G, B, NIR)
at any surface point.

The texture is procedural and evaluated where a ray lands, so it has no resolution:
gradient noise from ~5 cm to ~10 m, plus the man-made structure a matcher locks on
to (windows on a storey grid, bricks, paving slabs, roof tiles, lane markings). The
grids repeat as real ones do, but nothing on them is a copy: every window, slab,
brick and tile draws its own state from a hash of its integer cell, the noise has
no lattice period, and its octaves are rotated against each other, so stereo and
SfM cannot succeed by matching one repeated tile to the wrong copy.

Spectra are plausible rather than measured: vegetation is dark in the visible and
bright in NIR (NDVI > 0.5), everything built has NIR close to red (NDVI < 0.15).
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from crossview.synthetic.scene import seed_for

if TYPE_CHECKING:
    from crossview.synthetic.city import CityModel

# -- ids -------------------------------------------------------------------------------

GROUND, FACADE, ROOF_FLAT, ROOF_PITCHED, ROOF_OBJECT, TREE_CROWN, TREE_TRUNK = range(7)
MATERIAL_NAMES = ("ground", "facade", "roof_flat", "roof_pitched", "roof_object", "tree_crown", "tree_trunk")

# Ordered by precedence: where street strips overlap, the ground takes the largest.
GRASS, SIDEWALK, ROAD, ROAD_MARKING = range(4)
GROUND_CLASS_NAMES = ("grass", "sidewalk", "road", "road_marking")

PLASTER, BRICK, CONCRETE, CURTAIN_WALL = range(4)
GRAVEL, MEMBRANE, TILES, SLATE, METAL = range(5)

Colour = tuple[float, float, float, float]


@dataclass(frozen=True)
class FacadeParams:
    """How one building's walls look. Colours are (R, G, B, NIR) reflectance."""

    style: int
    colour: Colour
    window_spacing_m: float        # centre to centre along the wall
    window_width_m: float
    window_height_m: float
    sill_m: float                  # window bottom above the storey floor
    window_colour: Colour
    frame_colour: Colour
    frame_m: float
    lit_fraction: float
    blind_fraction: float
    shopfront: bool                # ground storey of display windows under a sign band
    shop_colour: Colour


@dataclass(frozen=True)
class RoofParams:
    finish: int
    colour: Colour
    pattern_m: float               # membrane strip, tile width or metal seam spacing


def _built(r: float, g: float, b: float, nir_over_red: float = 1.08) -> Colour:
    """A man-made colour: NIR tied to red keeps NDVI well under 0.15."""
    return (r, g, b, min(0.98, r * nir_over_red + 0.01))


def _jitter(rng: np.random.Generator, c: Colour, brightness: float = 0.12, hue: float = 0.04) -> Colour:
    k = rng.uniform(1 - brightness, 1 + brightness)
    r, g, b = (float(np.clip(v * k * rng.uniform(1 - hue, 1 + hue), 0.0, 0.95)) for v in c[:3])
    return _built(r, g, b, (c[3] - 0.01) / c[0] if c[0] > 0.02 else 1.08)


_PLASTER = ((0.62, 0.60, 0.55), (0.56, 0.50, 0.40), (0.50, 0.38, 0.24), (0.40, 0.40, 0.39),
            (0.58, 0.48, 0.44), (0.66, 0.66, 0.64), (0.45, 0.47, 0.42))
_BRICK = ((0.33, 0.16, 0.11), (0.40, 0.24, 0.15), (0.28, 0.20, 0.17), (0.46, 0.36, 0.26))
_CONCRETE = ((0.36, 0.35, 0.33), (0.44, 0.43, 0.40), (0.30, 0.30, 0.30))
_CURTAIN_GLASS = ((0.10, 0.13, 0.15), (0.08, 0.10, 0.09), (0.14, 0.15, 0.17), (0.12, 0.11, 0.09))
_FRAMES = ((0.70, 0.70, 0.68), (0.12, 0.12, 0.12), (0.35, 0.24, 0.16), (0.45, 0.46, 0.47))
_SHOP = ((0.55, 0.10, 0.08), (0.10, 0.22, 0.45), (0.60, 0.45, 0.08), (0.08, 0.30, 0.12),
         (0.70, 0.70, 0.68), (0.15, 0.15, 0.16))
_ROOF_FLAT = {GRAVEL: ((0.36, 0.35, 0.33), (0.46, 0.44, 0.40), (0.28, 0.28, 0.27)),
              MEMBRANE: ((0.10, 0.10, 0.11), (0.62, 0.63, 0.63), (0.22, 0.22, 0.23))}
_ROOF_PITCHED = {TILES: ((0.38, 0.18, 0.11), (0.30, 0.14, 0.10), (0.42, 0.26, 0.16)),
                 SLATE: ((0.13, 0.13, 0.14), (0.20, 0.20, 0.22)),
                 METAL: ((0.30, 0.31, 0.32), (0.22, 0.12, 0.10), (0.16, 0.18, 0.22))}


def _pick(rng: np.random.Generator, palette) -> Colour:
    return _built(*palette[int(rng.integers(len(palette)))])


def random_facade(rng: np.random.Generator, storeys: int, storey_height_m: float, tower: bool) -> FacadeParams:
    """Facade parameters drawn for one building (the caller's rng keeps it reproducible)."""
    if tower and rng.random() < 0.7:
        style = CURTAIN_WALL
    else:
        style = int(rng.choice([PLASTER, BRICK, CONCRETE], p=[0.55, 0.25, 0.20]))
    palette = {PLASTER: _PLASTER, BRICK: _BRICK, CONCRETE: _CONCRETE, CURTAIN_WALL: _CONCRETE}[style]
    colour = _jitter(rng, _pick(rng, palette))
    frame = _jitter(rng, _pick(rng, _FRAMES), 0.08)
    if style == CURTAIN_WALL:
        spacing = float(rng.uniform(1.3, 1.8))
        width = spacing - float(rng.uniform(0.06, 0.12))
        sill = float(rng.uniform(0.3, 0.6))
        height = storey_height_m - sill - float(rng.uniform(0.3, 0.5))
        glass = _jitter(rng, _pick(rng, _CURTAIN_GLASS), 0.1)
        frame_m, lit, blind = 0.05, 0.03, 0.10
    else:
        spacing = float(rng.uniform(2.4, 4.2))
        width = float(rng.uniform(0.35, 0.6)) * spacing
        sill = float(rng.uniform(0.75, 1.0))
        height = float(np.clip(rng.uniform(1.2, 1.8), 0.8, storey_height_m - sill - 0.35))
        glass = _built(*(float(rng.uniform(0.04, 0.08)) * np.array([1.0, 1.08, 1.18])), 0.95)
        frame_m = float(rng.uniform(0.05, 0.10))
        lit, blind = float(rng.uniform(0.02, 0.1)), float(rng.uniform(0.15, 0.45))
    shopfront = bool(storeys >= 3 and rng.random() < (0.6 if tower else 0.35))
    return FacadeParams(style, colour, spacing, width, height, sill, glass, frame, frame_m, lit, blind,
                        shopfront, _pick(rng, _SHOP))


def random_roof(rng: np.random.Generator, pitched: bool) -> RoofParams:
    if pitched:
        finish = int(rng.choice([TILES, SLATE, METAL], p=[0.6, 0.25, 0.15]))
        palette = _ROOF_PITCHED[finish]
        pattern = {TILES: rng.uniform(0.25, 0.33), SLATE: rng.uniform(0.22, 0.3), METAL: rng.uniform(0.45, 0.6)}
    else:
        finish = int(rng.choice([GRAVEL, MEMBRANE], p=[0.55, 0.45]))
        palette = _ROOF_FLAT[finish]
        pattern = {GRAVEL: 1.0, MEMBRANE: rng.uniform(0.9, 2.0)}
    return RoofParams(finish, _jitter(rng, _pick(rng, palette), 0.1, 0.03), float(pattern[finish]))


def ndvi(reflectance: np.ndarray) -> np.ndarray:
    r, nir = reflectance[..., 0].astype(np.float64), reflectance[..., 3].astype(np.float64)
    return (nir - r) / np.maximum(nir + r, 1e-9)


# -- noise -----------------------------------------------------------------------------

_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)
_PX = np.uint64(0x8CB92BA72F3D8DD7)
_PY = np.uint64(0xD6E8FEB86659FD93)
_PZ = np.uint64(0xA0761D6478BD642F)
_S11, _S27, _S30, _S31, _S32 = (np.uint64(s) for s in (11, 27, 30, 31, 32))
_LOW32 = np.uint64(0xFFFFFFFF)
_TO_UNIT = 1.0 / 9007199254740992.0        # 2**-53
_TO_PM1 = 1.0 / 2147483648.0               # 2**-31

# Every octave is rotated by the golden angle against the previous and shifted, so
# the lattices of the octaves never line up (no grid-aligned artefacts).
_OCT = 24
_COS = np.cos(np.arange(_OCT) * 2.399963229728653)
_SIN = np.sin(np.arange(_OCT) * 2.399963229728653)
_OFF = np.random.default_rng(seed_for("materials", "octave-offsets")).uniform(0, 1000, (3, _OCT))
# standard deviation of one octave of `_gnoise2` / `_gnoise3` (measured), to normalise the sums
_GN2_STD = 0.1762
_GN3_STD = 0.1909


@njit(cache=True, inline="always")
def _mix(h):
    h = (h ^ (h >> _S30)) * _M2
    h = (h ^ (h >> _S27)) * _M3
    return h ^ (h >> _S31)


@njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):
    return _mix((np.uint64(ix) * _PX) ^ (np.uint64(iy) * _PY) ^ (np.uint64(iz) * _PZ) ^ seed)


@njit(cache=True, inline="always")
def _unit(h):
    return float(h >> _S11) * _TO_UNIT


@njit(cache=True, inline="always")
def _rand(ix, iy, iz, seed):
    """Uniform [0, 1) for one integer cell: the per-window / per-slab / per-tile draw."""
    return _unit(_hash(ix, iy, iz, seed))


@njit(cache=True, inline="always")
def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


@njit(cache=True, inline="always")
def _g2(h, dx, dy):
    return (float(h & _LOW32) * _TO_PM1 - 1.0) * dx + (float(h >> _S32) * _TO_PM1 - 1.0) * dy


@njit(cache=True)
def _gnoise2(x, y, seed):
    fx = math.floor(x)
    fy = math.floor(y)
    ix = np.int64(fx)
    iy = np.int64(fy)
    tx = x - fx
    ty = y - fy
    n00 = _g2(_hash(ix, iy, 0, seed), tx, ty)
    n10 = _g2(_hash(ix + 1, iy, 0, seed), tx - 1.0, ty)
    n01 = _g2(_hash(ix, iy + 1, 0, seed), tx, ty - 1.0)
    n11 = _g2(_hash(ix + 1, iy + 1, 0, seed), tx - 1.0, ty - 1.0)
    u = _fade(tx)
    a = n00 + u * (n10 - n00)
    b = n01 + u * (n11 - n01)
    return a + _fade(ty) * (b - a)


@njit(cache=True, inline="always")
def _g3(h, dx, dy, dz):
    gx = float(h & np.uint64(0x1FFFFF)) * (2.0 / 2097151.0) - 1.0
    gy = float((h >> np.uint64(21)) & np.uint64(0x1FFFFF)) * (2.0 / 2097151.0) - 1.0
    gz = float(h >> np.uint64(42)) * (2.0 / 4194303.0) - 1.0
    return gx * dx + gy * dy + gz * dz


@njit(cache=True, inline="always")
def _gnoise3_layer(ix, iy, iz, seed, tx, ty, dz, u, v):
    n00 = _g3(_hash(ix, iy, iz, seed), tx, ty, dz)
    n10 = _g3(_hash(ix + 1, iy, iz, seed), tx - 1.0, ty, dz)
    n01 = _g3(_hash(ix, iy + 1, iz, seed), tx, ty - 1.0, dz)
    n11 = _g3(_hash(ix + 1, iy + 1, iz, seed), tx - 1.0, ty - 1.0, dz)
    a = n00 + u * (n10 - n00)
    b = n01 + u * (n11 - n01)
    return a + v * (b - a)


@njit(cache=True)
def _gnoise3(x, y, z, seed):
    fx = math.floor(x)
    fy = math.floor(y)
    fz = math.floor(z)
    ix = np.int64(fx)
    iy = np.int64(fy)
    iz = np.int64(fz)
    tx = x - fx
    ty = y - fy
    tz = z - fz
    u = _fade(tx)
    v = _fade(ty)
    c0 = _gnoise3_layer(ix, iy, iz, seed, tx, ty, tz, u, v)
    c1 = _gnoise3_layer(ix, iy, iz + 1, seed, tx, ty, tz - 1.0, u, v)
    return c0 + _fade(tz) * (c1 - c0)


@njit(cache=True)
def _fbm2(x, y, seed, lam_max, lam_min, detail, gain):
    """Octaves of wavelength lam_max, lam_max/2, ... >= lam_min; standard deviation ~1/3.

    Octaves shorter than `detail` are left out but still counted in the
    normalisation, so coarser sampling sees the local mean, not a rescaled texture.
    """
    total = 0.0
    norm = 0.0
    amp = 1.0
    lam = lam_max
    k = 0
    while lam >= lam_min * 0.999 and k < _OCT:
        if lam >= detail:
            c = _COS[k]
            s = _SIN[k]
            xr = (c * x - s * y) / lam + _OFF[0, k]
            yr = (s * x + c * y) / lam + _OFF[1, k]
            total += amp * _gnoise2(xr, yr, seed + np.uint64(k))
        norm += amp * amp
        amp *= gain
        lam *= 0.5
        k += 1
    return total / (math.sqrt(norm) * _GN2_STD * 3.0)


@njit(cache=True)
def _fbm3(x, y, z, seed, lam_max, lam_min, detail, gain):
    total = 0.0
    norm = 0.0
    amp = 1.0
    lam = lam_max
    k = 0
    while lam >= lam_min * 0.999 and k < _OCT:
        if lam >= detail:
            c = _COS[k]
            s = _SIN[k]
            xr = (c * x - s * y) / lam + _OFF[0, k]
            yr = (s * x + c * y) / lam + _OFF[1, k]
            total += amp * _gnoise3(xr, yr, z / lam + _OFF[2, k], seed + np.uint64(k))
        norm += amp * amp
        amp *= gain
        lam *= 0.5
        k += 1
    return total / (math.sqrt(norm) * _GN3_STD * 3.0)


def noise2(x: np.ndarray, y: np.ndarray, seed: int, lam_max: float = 10.0, lam_min: float = 0.05,
           gain: float = 0.6) -> np.ndarray:
    """Multi-octave gradient noise at points (vectorised; std ~1/3, mostly in [-1, 1])."""
    x = np.ascontiguousarray(x, np.float64).ravel()
    y = np.ascontiguousarray(y, np.float64).ravel()
    return _noise2_many(x, y, np.uint64(seed & 0xFFFFFFFFFFFFFFFF), float(lam_max), float(lam_min), float(gain))


@njit(cache=True)
def _noise2_many(x, y, seed, lam_max, lam_min, gain):
    out = np.empty(x.size)
    for i in range(x.size):
        out[i] = _fbm2(x[i], y[i], seed, lam_max, lam_min, 0.0, gain)
    return out


# -- per-model tables ------------------------------------------------------------------

# columns of the building table
(_B_BASE, _B_STOREY, _B_NSTOREY, _B_STYLE, _B_COL, _B_SPACING, _B_WW, _B_WH, _B_SILL, _B_WIN, _B_FRAME,
 _B_FRAME_M, _B_LIT, _B_BLIND, _B_SHOP, _B_SHOPCOL, _B_ROOF, _B_ROOFCOL, _B_PATTERN, _B_COS, _B_SIN,
 _B_E0, _B_E1, _B_KEY) = (0, 1, 2, 3, 4, 8, 9, 10, 11, 12, 16, 20, 21, 22, 23, 24, 28, 29, 33, 34, 35, 36, 37, 38)
_B_NCOL = 39


@dataclass(frozen=True, eq=False)
class _Tables:
    ids: np.ndarray            # (nb,) int64 sorted building ids
    b: np.ndarray              # (nb, _B_NCOL) float64
    edges: np.ndarray          # (ne, 4) x0, y0, x1, y1; outward normal (dy, -dx) / length
    tree_ids: np.ndarray       # (nt,) int64 sorted
    trees: np.ndarray          # (nt, 4) red tint, green tint, nir tint, brightness
    seed: np.uint64
    slab_m: float
    street_cos: float
    street_sin: float


_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _building_row(b, e0: int, e1: int) -> np.ndarray:
    """One row of the building table, in the column order of the _B_* indices."""
    f, r = b.facade, b.roof_material
    row = np.array([b.base_z, b.storey_height, b.storeys, f.style, *f.colour,
                    f.window_spacing_m, f.window_width_m, f.window_height_m, f.sill_m,
                    *f.window_colour, *f.frame_colour, f.frame_m, f.lit_fraction, f.blind_fraction,
                    float(f.shopfront), *f.shop_colour, r.finish, *r.colour, r.pattern_m,
                    math.cos(b.orientation), math.sin(b.orientation), e0, e1, b.id % 1_000_003], np.float64)
    assert len(row) == _B_NCOL
    return row


def _building_rows(buildings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sorted ids, table rows, footprint edges) of the buildings."""
    buildings = sorted(buildings, key=lambda b: b.id)
    rows, edges = [], []
    n_edges = 0
    for b in buildings:
        rings = [np.asarray(b.footprint.exterior.coords)] + [np.asarray(h.coords) for h in b.footprint.interiors]
        e = np.concatenate([np.c_[ring[:-1, :2], ring[1:, :2]] for ring in rings])
        rows.append(_building_row(b, n_edges, n_edges + len(e)))
        edges.append(e)
        n_edges += len(e)
    ids = np.array([b.id for b in buildings], np.int64)
    table = np.array(rows).reshape(-1, _B_NCOL)
    e = np.concatenate(edges) if edges else np.zeros((0, 4))
    return ids, table, np.ascontiguousarray(e, np.float64)


def _tables(model: CityModel) -> _Tables:
    t = _TABLES.get(model)
    if t is not None:
        return t
    ids, rows, edges = _building_rows(model.buildings)
    trees = sorted(model.trees, key=lambda tr: tr.id)
    tree_ids = np.array([tr.id for tr in trees], np.int64)
    tt = np.array([[tr.tint[0], tr.tint[1], tr.tint[2], tr.tint[3]] for tr in trees], np.float64).reshape(-1, 4)
    rng = np.random.default_rng(seed_for(model.seed, "materials"))
    rot = model.streets.rotation
    t = _Tables(ids, rows, edges, tree_ids, tt, np.uint64(seed_for(model.seed, "texture")),
                float(rng.uniform(0.4, 0.8)), math.cos(rot), math.sin(rot))
    _TABLES[model] = t
    return t


# -- albedo ----------------------------------------------------------------------------

def albedo(model: CityModel, points: np.ndarray, normals: np.ndarray, face_material: np.ndarray,
           face_object: np.ndarray, *, min_feature_m: float = 0.0) -> np.ndarray:
    """Reflectance (n, 4) float32 in [0, 1] for R, G, B, NIR at surface points.

    `normals` are the unit normals of the triangles hit (either side); `face_material`
    and `face_object` are the model's per-triangle arrays indexed by those triangles.
    `min_feature_m`: detail finer than this (noise octaves, bricks, joints, slats) is
    replaced by its mean, for a renderer whose pixel footprint is that large and
    does not supersample (it would alias otherwise).
    """
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    n = np.ascontiguousarray(normals, np.float64).reshape(-1, 3)
    mat = np.ascontiguousarray(face_material, np.uint8).ravel()
    obj = np.ascontiguousarray(face_object, np.int64).ravel()
    if not (len(p) == len(n) == len(mat) == len(obj)):
        raise ValueError(f"points, normals, face_material and face_object differ in length: "
                         f"{len(p)}, {len(n)}, {len(mat)}, {len(obj)}")
    t = _tables(model)
    cls = np.zeros(len(p), np.uint8)
    g = np.flatnonzero(mat == GROUND)
    if g.size:
        cls[g] = model.ground_class(p[g, 0], p[g, 1])
    out = np.empty((len(p), 4), np.float32)
    _albedo_kernel(p, n, mat, obj, cls, t.ids, t.b, t.edges, t.tree_ids, t.trees, t.seed, t.slab_m,
                   t.street_cos, t.street_sin, float(min_feature_m), out)
    return out


@njit(cache=True, inline="always")
def _set(out, i, r, g, b, nir, k):
    out[i, 0] = min(max(r * k, 0.0), 1.0)
    out[i, 1] = min(max(g * k, 0.0), 1.0)
    out[i, 2] = min(max(b * k, 0.0), 1.0)
    out[i, 3] = min(max(nir * k, 0.0), 1.0)


@njit(cache=True, inline="always")
def _lerp4(c, a0, a1, a2, a3, b0, b1, b2, b3, t):
    c[0] = a0 + (b0 - a0) * t
    c[1] = a1 + (b1 - a1) * t
    c[2] = a2 + (b2 - a2) * t
    c[3] = a3 + (b3 - a3) * t


@njit(cache=True)
def _ground(c, cls, x, y, seed, slab, cs, sn, detail):
    """Fills c (4,) with the ground colour; returns the brightness factor."""
    if cls == ROAD or cls == ROAD_MARKING:
        # aggregate grain strongest at the finest scale, gentle wear at metres
        k = 1.0 + 0.6 * _fbm2(x, y, seed + np.uint64(11), 0.2, 0.05, detail, 1.0) \
            + 0.3 * _fbm2(x, y, seed + np.uint64(12), 12.0, 0.4, detail, 0.6)
        # resurfaced patches: darker, with the crisp edges corners are found on
        if _fbm2(x, y, seed + np.uint64(13), 16.0, 2.0, detail, 0.5) > 0.5:
            k *= 0.8
        c[0], c[1], c[2], c[3] = 0.090, 0.088, 0.083, 0.100
        if cls == ROAD_MARKING:
            wear = _fbm2(x, y, seed + np.uint64(14), 2.0, 0.1, detail, 0.7)
            t = min(max((wear - 0.3) * 4.0, 0.0), 1.0) * 0.8
            f = 0.9 + 0.3 * _fbm2(x, y, seed + np.uint64(15), 0.4, 0.05, detail, 0.7)
            paint = 0.66 * f / k
            _lerp4(c, paint, paint, 0.97 * paint, 0.95 * paint, c[0], c[1], c[2], c[3], t)
        return k
    if cls == SIDEWALK:
        u = cs * x + sn * y
        v = -sn * x + cs * y
        iu = math.floor(u / slab)
        iv = math.floor(v / slab)
        k = 0.88 + 0.24 * _rand(np.int64(iu), np.int64(iv), 7, seed)
        if detail < 0.02:
            du = u - iu * slab
            dv = v - iv * slab
            if du < 0.012 or dv < 0.012:
                k *= 0.6
        else:
            k *= 1.0 - 0.4 * 0.024 / slab
        k *= 1.0 + 0.3 * _fbm2(x, y, seed + np.uint64(21), 0.6, 0.05, detail, 0.7)
        s = _fbm2(x, y, seed + np.uint64(22), 6.0, 0.5, detail, 0.6)
        if s > 0.3:
            k *= 1.0 - 0.5 * min(s - 0.3, 0.4)
        c[0], c[1], c[2], c[3] = 0.30, 0.29, 0.27, 0.32
        return k
    k = 1.0 + 0.6 * _fbm2(x, y, seed + np.uint64(31), 0.5, 0.05, detail, 0.8)
    dry = min(max(0.5 + 1.5 * _fbm2(x, y, seed + np.uint64(32), 14.0, 1.5, detail, 0.6), 0.0), 1.0)
    dry = dry * dry * 0.75
    _lerp4(c, 0.050, 0.095, 0.040, 0.42, 0.12, 0.12, 0.075, 0.31, dry)
    return k


@njit(cache=True)
def _wall_coords(edges, e0, e1, px, py, nx, ny):
    """(wall index, position along it, its length) of the footprint edge a facade point is on."""
    best = -1
    bu = 0.0
    bl = 0.0
    bd = 0.3
    for e in range(e0, e1):
        x0 = edges[e, 0]
        y0 = edges[e, 1]
        dx = edges[e, 2] - x0
        dy = edges[e, 3] - y0
        ln = math.sqrt(dx * dx + dy * dy)
        if ln < 1e-9:
            continue
        ox = dy / ln
        oy = -dx / ln
        if abs(ox * nx + oy * ny) < 0.9:
            continue
        d = abs((px - x0) * ox + (py - y0) * oy)
        if d < bd:
            s = ((px - x0) * dx + (py - y0) * dy) / ln
            if -0.3 <= s <= ln + 0.3:
                best = e
                bd = d
                bu = s
                bl = ln
    return best, bu, bl


@njit(cache=True)
def _shopfront(c, row, u, vr, wall, bseed, k):
    """Ground storey of shops: a dark plinth, display windows in frames, a sign band."""
    sh = row[_B_STOREY]
    fm = row[_B_FRAME_M]
    shop_w = 2.0 * row[_B_SPACING] + 1.0
    si = math.floor(u / shop_w)
    us = u - si * shop_w
    hs = _rand(np.int64(si), 0, wall, bseed + np.uint64(3))
    if vr < 0.35:
        c[0], c[1], c[2], c[3] = 0.20, 0.20, 0.21, 0.22
        return k
    if vr > sh - 0.25:
        return k
    if vr > sh - 0.9:
        if hs < 0.7:
            q = 0.8 + 0.4 * hs
            c[0], c[1], c[2], c[3] = (row[_B_SHOPCOL] * q, row[_B_SHOPCOL + 1] * q, row[_B_SHOPCOL + 2] * q,
                                      row[_B_SHOPCOL + 3] * q)
            return 1.0
        return k
    pane = 1.2 + 0.8 * hs
    pu = us - math.floor(us / pane) * pane
    if pu < fm * 1.5 or us < 0.3:
        c[0], c[1], c[2], c[3] = row[_B_FRAME], row[_B_FRAME + 1], row[_B_FRAME + 2], row[_B_FRAME + 3]
        return 1.0
    # display windows: glass over a lit interior, a brightness per pane
    q = _rand(np.int64(math.floor(us / pane)), np.int64(si), wall, bseed + np.uint64(4))
    g = 0.07 + 0.18 * q + 0.05 * (vr / sh)
    c[0], c[1], c[2], c[3] = g * 1.05, g, g * 0.9, g * 0.95
    return 1.0


@njit(cache=True)
def _wall_texture(c, row, u, v, wall, bseed, detail):
    """The bare wall (plaster, brick, concrete panels) with grime; returns the brightness."""
    sh = row[_B_STOREY]
    style = np.int64(row[_B_STYLE])
    c[0], c[1], c[2], c[3] = row[_B_COL], row[_B_COL + 1], row[_B_COL + 2], row[_B_COL + 3]
    k = (1.0 + 0.2 * _fbm2(u, v, bseed, 8.0, 0.5, detail, 0.6)) \
        * (1.0 + 0.25 * _fbm2(u, v, bseed + np.uint64(9), 0.4, 0.05, detail, 0.9))
    # rain streaks: noise stretched down the wall
    streak = _fbm2(u * 3.0, v * 0.25, bseed + np.uint64(1), 4.0, 0.5, detail, 0.6)
    if streak > 0.0:
        k *= 1.0 - 0.45 * min(streak, 0.6)
    if style == BRICK:
        if detail < 0.03:
            row_i = math.floor(v / 0.075)
            shift = 0.12 * (np.int64(row_i) & 1)
            col_i = math.floor((u + shift) / 0.24)
            if v - row_i * 0.075 < 0.011 or u + shift - col_i * 0.24 < 0.011:
                c[0], c[1], c[2], c[3] = 0.46, 0.44, 0.41, 0.48
            else:
                k *= 0.82 + 0.36 * _rand(np.int64(col_i), np.int64(row_i), wall, bseed)
        else:
            # bricks and mortar below the sampling scale: their area-weighted mean
            c[0], c[1], c[2], c[3] = (0.85 * c[0] + 0.069, 0.85 * c[1] + 0.066, 0.85 * c[2] + 0.062,
                                      0.85 * c[3] + 0.072)
    elif style == CONCRETE:
        iu = math.floor(u / 3.0)
        iv = math.floor(v / sh)
        k *= 0.92 + 0.16 * _rand(np.int64(iu), np.int64(iv), wall, bseed + np.uint64(2))
        if detail < 0.02 and (u - iu * 3.0 < 0.02 or v - iv * sh < 0.02):
            k *= 0.55
    return k


@njit(cache=True)
def _window(c, row, u, ln, vr, r, wall, bseed, detail, k):
    """Windows on the storey grid, centred on the wall, each with its own state.
    Returns the brightness; leaves the wall colour in c between windows."""
    style = np.int64(row[_B_STYLE])
    sp = row[_B_SPACING]
    ww = row[_B_WW]
    wh = row[_B_WH]
    fm = row[_B_FRAME_M]
    if ln > 0.0:
        nwin = np.int64(math.floor((ln - 1.2) / sp))
        if nwin < 1 and ln > ww + 0.6:
            nwin = 1
        start = 0.5 * (ln - nwin * sp)
    else:
        nwin = np.int64(1) << 40
        start = -float(np.int64(1) << 39) * sp
    ci = np.int64(math.floor((u - start) / sp))
    if ci < 0 or ci >= nwin:
        return k
    uc = u - start - (ci + 0.5) * sp
    vc = vr - row[_B_SILL] - 0.5 * wh
    if abs(uc) > 0.5 * ww or abs(vc) > 0.5 * wh:
        if style != CURTAIN_WALL and abs(uc) < 0.5 * ww + 0.06 and -0.5 * wh - 0.07 < vc < -0.5 * wh:
            c[0], c[1], c[2], c[3] = 0.55, 0.54, 0.51, 0.57      # stone sill
        return k
    mullion = ww > 1.3 and style != CURTAIN_WALL and abs(uc) < 0.5 * fm
    if abs(uc) > 0.5 * ww - fm or abs(vc) > 0.5 * wh - fm or mullion:
        c[0], c[1], c[2], c[3] = row[_B_FRAME], row[_B_FRAME + 1], row[_B_FRAME + 2], row[_B_FRAME + 3]
        return 0.95 + 0.1 * _rand(ci, r, wall, bseed + np.uint64(5))
    q = _rand(ci, r, wall, bseed + np.uint64(6))
    q2 = _rand(ci, r, wall, bseed + np.uint64(7))
    if q < row[_B_LIT]:
        c[0], c[1], c[2], c[3] = 0.62, 0.55, 0.38, 0.50
        return 0.7 + 0.3 * q2
    if q < row[_B_LIT] + row[_B_BLIND]:
        level = 0.5 * wh - (0.15 + 0.8 * q2) * wh
        if vc > level:
            b = 0.35 + 0.3 * _rand(ci, r, wall, bseed + np.uint64(8))
            if detail < 0.02 and (vc - level) - math.floor((vc - level) / 0.04) * 0.04 < 0.006:
                b *= 0.7                                        # slats
            c[0], c[1], c[2], c[3] = b * 1.02, b, b * 0.92, b * 1.05
            return 1.0
    c[0], c[1], c[2], c[3] = row[_B_WIN], row[_B_WIN + 1], row[_B_WIN + 2], row[_B_WIN + 3]
    # glass mirrors the sky above and the street below: brighter to the top, a tint per pane
    return (0.7 + 0.6 * q2) * (1.0 + 0.5 * (vc / wh + 0.5)) * (1.0 + 0.08 * _fbm2(u, vr, bseed, 2.0, 0.25, detail,
                                                                                   0.6))


@njit(cache=True)
def _facade(c, row, edges, px, py, pz, nx, ny, seed, detail):
    wall, u, ln = _wall_coords(edges, np.int64(row[_B_E0]), np.int64(row[_B_E1]), px, py, nx, ny)
    if wall < 0:
        # off every footprint edge (a caller's point not on a wall): world-aligned texture
        ln = 0.0
        u = -ny * px + nx * py
    bseed = seed ^ np.uint64(np.int64(row[_B_KEY]) * 2654435761)
    v = pz - row[_B_BASE]
    k = _wall_texture(c, row, u, v, wall, bseed, detail)
    if v < 0.0:
        return k * 0.55                                         # below ground: soil-stained
    sh = row[_B_STOREY]
    if v >= np.int64(row[_B_NSTOREY]) * sh:
        return k                                                # parapet or gable: no windows
    r = np.int64(math.floor(v / sh))
    vr = v - r * sh
    if r == 0 and row[_B_SHOP] > 0.5:
        return _shopfront(c, row, u, vr, wall, bseed, k)
    return _window(c, row, u, ln, vr, r, wall, bseed, detail, k)


@njit(cache=True)
def _roof(c, row, mat, px, py, pz, seed, detail):
    key = np.int64(row[_B_KEY])
    bseed = seed ^ np.uint64(key * 2246822519)
    c[0], c[1], c[2], c[3] = row[_B_ROOFCOL], row[_B_ROOFCOL + 1], row[_B_ROOFCOL + 2], row[_B_ROOFCOL + 3]
    finish = np.int64(row[_B_ROOF])
    cs = row[_B_COS]
    sn = row[_B_SIN]
    u = cs * px + sn * py
    w = -sn * px + cs * py
    pat = row[_B_PATTERN]
    k = 1.0
    if mat == ROOF_OBJECT:
        g = 0.34 + 0.16 * _rand(key, 0, 0, seed)
        c[0], c[1], c[2], c[3] = g, g, g * 1.03, g * 1.05
        k = 1.0 + 0.35 * _fbm2(px + pz, py - pz, bseed + np.uint64(9), 2.0, 0.05, detail, 0.7)
    elif finish == GRAVEL:
        k = 1.0 + 0.9 * _fbm2(px, py, bseed, 0.4, 0.05, detail, 0.85) + 0.3 * _fbm2(px, py, bseed + np.uint64(1),
                                                                                  10.0, 0.8, detail, 0.6)
    elif finish == MEMBRANE:
        k = 1.0 + 0.25 * _fbm2(px, py, bseed, 6.0, 0.05, detail, 0.7)
        iw = math.floor(w / pat)
        k *= 0.95 + 0.1 * _rand(np.int64(iw), 0, 1, bseed)
        if detail < 0.03 and w - iw * pat < 0.05:
            k *= 1.2
    elif finish == METAL:
        k = 1.0 + 0.15 * _fbm2(px, py, bseed, 6.0, 0.1, detail, 0.6)
        if detail < 0.03 and u - math.floor(u / pat) * pat < 0.035:
            k *= 1.3
    else:
        rh = 0.18 if finish == TILES else 0.12
        ir = math.floor(pz / rh)
        shift = 0.5 * pat * (np.int64(ir) & 1)
        ic = math.floor((u + shift) / pat)
        k = 0.85 + 0.3 * _rand(np.int64(ic), np.int64(ir), 2, bseed)
        if detail < rh * 0.5:
            k *= 0.72 + 0.28 * ((pz - ir * rh) / rh)
        else:
            k *= 0.86
        k *= 1.0 + 0.2 * _fbm2(px, py, bseed + np.uint64(3), 3.0, 0.1, detail, 0.6)
    # water stains and dirt: darker, a little browner (no green: NDVI stays low)
    s = _fbm2(px, py, bseed + np.uint64(2), 10.0, 0.6, detail, 0.6)
    if s > 0.2:
        t = min((s - 0.2) * 2.5, 1.0)
        k *= 1.0 - 0.35 * t
        c[2] *= 1.0 - 0.15 * t
    return k


@njit(cache=True)
def _albedo_kernel(p, n, mat, obj, cls, ids, brows, edges, tree_ids, trees, seed, slab, cs, sn, detail, out):
    c = np.empty(4)
    nb = ids.size
    nt = tree_ids.size
    for i in range(p.shape[0]):
        m = mat[i]
        x = p[i, 0]
        y = p[i, 1]
        z = p[i, 2]
        if m == GROUND:
            k = _ground(c, cls[i], x, y, seed, slab, cs, sn, detail)
        elif m == TREE_CROWN or m == TREE_TRUNK:
            j = np.searchsorted(tree_ids, obj[i])
            tr, tg, tn, tb = 1.0, 1.0, 1.0, 1.0
            if j < nt and tree_ids[j] == obj[i]:
                tr, tg, tn, tb = trees[j, 0], trees[j, 1], trees[j, 2], trees[j, 3]
            if m == TREE_CROWN:
                c[0], c[1], c[2], c[3] = 0.040 * tr, 0.075 * tg, 0.034, 0.52 * tn
                f = _fbm3(x, y, z, seed + np.uint64(41), 2.5, 0.05, detail, 0.75)
                k = tb * max(0.3, 1.0 + 1.2 * f)
            else:
                c[0], c[1], c[2], c[3] = 0.13, 0.11, 0.085, 0.21
                k = 1.0 + 0.5 * _fbm3(x * 2.0, y * 2.0, z * 0.3, seed + np.uint64(42), 1.0, 0.05, detail, 0.7)
        else:
            j = np.searchsorted(ids, obj[i])
            if j >= nb or ids[j] != obj[i]:
                c[0], c[1], c[2], c[3] = 0.3, 0.3, 0.3, 0.31
                k = 1.0
            elif m == FACADE:
                k = _facade(c, brows[j], edges, x, y, z, n[i, 0], n[i, 1], seed, detail)
            else:
                k = _roof(c, brows[j], m, x, y, z, seed, detail)
        _set(out, i, c[0], c[1], c[2], c[3], k)

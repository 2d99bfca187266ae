"""The synthetic city: streets, terrain, buildings and trees, as a layout and as one
triangle mesh with a material and an object id per triangle.

Determinism and tiles. The street network is global but cheap (a few hundred
lines even for the large city) and always built whole from (seed, "streets").
Everything inside a city block (kind, parcels, buildings, their looks, trees) is
drawn from its own rng seeded by (seed, "block", k, l) and depends only on the
street network, so `build_city(spec, seed, bounds)` builds the blocks that touch
`bounds` and gets exactly the buildings the full city has there.

Geometry that later stages rely on: façades are exactly vertical (walls are quads
between a footprint ring and the same ring lifted); a building stands on the lowest
terrain point under its footprint and its walls reach WALL_DEPTH_M below it, so no
ray from above can slip between a wall and the ground; the terrain mesh covers the
whole extent, so every vertical ray inside it hits something.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import shapely
from numba import njit
from shapely import affinity
from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient

from crossview.synthetic import materials as M
from crossview.synthetic.scene import CitySpec, seed_for

BUILDING_IDS_PER_BLOCK = 1000
TREE_ID_OFFSET = 1_000_000_000          # face_object >= this: a tree
TREE_IDS_PER_BLOCK = 10_000
WALL_DEPTH_M = 1.0
PARAPET_THICKNESS_M = 0.3
# makes `terrain_amplitude_m` the median peak-to-peak relief of a square one
# `terrain_wavelength_m` on a side (measured over 80 seeds, 3-5 octaves)
_TERRAIN_SCALE = 0.775


def _rng(seed: int, *key) -> np.random.Generator:
    return np.random.default_rng(seed_for(seed, *key))


# -- terrain ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Terrain:
    """A smooth heightfield: octaves of gradient noise (C2, so slopes are continuous)."""

    seed: int
    amplitude_m: float
    wavelength_m: float
    octaves: int

    def height(self, x, y) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        if self.amplitude_m == 0:
            return np.zeros(x.shape)
        lam_min = self.wavelength_m / 2 ** (self.octaves - 1)
        z = M.noise2(x, y, seed_for(self.seed, "terrain"), self.wavelength_m, lam_min, 0.5)
        return (z * (self.amplitude_m * _TERRAIN_SCALE)).reshape(x.shape)

    __call__ = height


# -- streets ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class StreetGraph:
    """Street centrelines clipped to the city extent: a connected graph.

    `widths` are full widths (both sidewalks included); the carriageway is
    `widths - 2 * sidewalk_m`. `rotation` is the grid's turn (radians, counter-clockwise).
    """

    nodes: np.ndarray          # (n, 2) float64
    edges: np.ndarray          # (m, 2) int64
    widths: np.ndarray         # (m,) float64
    sidewalk_m: float
    rotation: float

    @property
    def lengths(self) -> np.ndarray:
        return np.linalg.norm(self.nodes[self.edges[:, 1]] - self.nodes[self.edges[:, 0]], axis=1)

    @property
    def edge_list(self) -> list[tuple[int, int, float]]:
        return [(int(i), int(j), float(w)) for (i, j), w in zip(self.edges, self.widths)]

    def neighbours(self) -> list[list[int]]:
        adj: list[list[int]] = [[] for _ in range(len(self.nodes))]
        for i, j in self.edges:
            adj[i].append(int(j))
            adj[j].append(int(i))
        return adj

    def components(self) -> np.ndarray:
        """Connected-component label per node."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        n = len(self.nodes)
        g = coo_matrix((np.ones(len(self.edges)), (self.edges[:, 0], self.edges[:, 1])), shape=(n, n))
        return connected_components(g, directed=False)[1]

    def is_connected(self) -> bool:
        return len(self.nodes) > 0 and int(self.components().max()) == 0


@dataclass(frozen=True, eq=False)
class _Lattice:
    """The unclipped jittered grid: node (k, l) is where line k of the first family
    (roughly constant u) crosses line l of the second. Cell (k, l) lies between
    nodes (k, l) and (k + 1, l + 1)."""

    rotation: float
    nodes: np.ndarray          # (nu, nv, 2)
    width_u: np.ndarray        # (nu,) width of line k (its edges join (k, l)-(k, l+1))
    width_v: np.ndarray        # (nv,) width of line l (its edges join (k, l)-(k+1, l))
    removed: frozenset         # {("u", k, l), ("v", k, l)}
    owner: dict                # cell -> the cell whose block it belongs to

    @property
    def cell_shape(self) -> tuple[int, int]:
        return self.nodes.shape[0] - 1, self.nodes.shape[1] - 1

    def block_index(self, cell: tuple[int, int]) -> int:
        return cell[0] * self.cell_shape[1] + cell[1]

    def cell_quad(self, cell: tuple[int, int]) -> Polygon:
        k, l = cell
        n = self.nodes
        return Polygon([n[k, l], n[k + 1, l], n[k + 1, l + 1], n[k, l + 1]])


def _line_positions(rng: np.random.Generator, lo: float, hi: float, spec: CitySpec) -> tuple[np.ndarray, np.ndarray]:
    """Centreline offsets of parallel streets covering [lo, hi] with a block on each side."""
    wmin, wmax = spec.street_width_m
    widths = np.linspace(wmin, wmax, 5)
    p = np.array([0.2, 0.3, 0.25, 0.15, 0.1])
    bmin, bmax = spec.block_size_m
    w = [float(rng.choice(widths, p=p))]
    pos = [lo - rng.uniform(0.2, 0.8) * bmin]
    while pos[-1] < hi + 1.0:
        w.append(float(rng.choice(widths, p=p)))
        depth = rng.triangular(bmin, bmin + 0.35 * (bmax - bmin), bmax)
        pos.append(pos[-1] + w[-2] / 2 + depth + w[-1] / 2)
    return np.array(pos), np.array(w)


def _street_lattice(spec: CitySpec, seed: int) -> _Lattice:
    rng = _rng(seed, "streets")
    rot = math.radians(rng.uniform(-1, 1) * spec.grid_rotation_deg)
    c, s = math.cos(rot), math.sin(rot)
    xmin, ymin, xmax, ymax = spec.extent
    corners = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
    uv = corners @ np.array([[c, -s], [s, c]])          # world -> grid frame: R^T p
    pu, wu = _line_positions(rng, uv[:, 0].min(), uv[:, 0].max(), spec)
    pv, wv = _line_positions(rng, uv[:, 1].min(), uv[:, 1].max(), spec)
    # a small per-line skew, capped so that neighbouring lines converge by at most
    # a fifth of the smallest block over the whole city
    span = float(np.ptp(uv[:, 0]) + np.ptp(uv[:, 1]))
    max_slope = min(math.tan(math.radians(spec.street_skew_deg)), 0.2 * spec.block_size_m[0] / span)
    su = rng.uniform(-1, 1, len(pu)) * max_slope
    sv = rng.uniform(-1, 1, len(pv)) * max_slope
    uc, vc = float(uv[:, 0].mean()), float(uv[:, 1].mean())
    # u = pu_k + su_k (v - vc) and v = pv_l + sv_l (u - uc), solved for (u, v)
    PU, PV = np.meshgrid(pu, pv, indexing="ij")
    SU, SV = np.meshgrid(su, sv, indexing="ij")
    u = (PU + SU * (PV - vc - SV * uc)) / (1 - SU * SV)
    v = PV + SV * (u - uc)
    jit = rng.uniform(-1, 1, (*u.shape, 2)) * spec.street_jitter_m
    nodes = np.stack([c * u - s * v, s * u + c * v], axis=-1) + jit
    removed, owner = _omit_streets(rng, nodes.shape[0] - 1, nodes.shape[1] - 1, spec.street_omit_fraction)
    return _Lattice(rot, nodes, wu, wv, frozenset(removed), owner)


def _omit_streets(rng: np.random.Generator, nku: int, nkv: int, fraction: float) -> tuple[set, dict]:
    """Interior street segments to drop, each merging two cells into one block.

    A cell takes part in at most one merge: then the detour around either merged
    cell is intact and the network stays connected.
    """
    cand = [("u", k, l) for k in range(1, nku) for l in range(nkv)] + \
           [("v", k, l) for k in range(nku) for l in range(1, nkv)]
    used: set = set()
    removed: set = set()
    owner = {(k, l): (k, l) for k in range(nku) for l in range(nkv)}
    for i in rng.permutation(len(cand)):
        e = cand[i]
        keep = rng.random() >= fraction
        if keep:
            continue
        kind, k, l = e
        a, b = ((k - 1, l), (k, l)) if kind == "u" else ((k, l - 1), (k, l))
        if a in used or b in used:
            continue
        used.update((a, b))
        removed.add(e)
        owner[a] = owner[b] = min(a, b)
    return removed, owner


def _lattice_edges(lat: _Lattice) -> list[tuple[tuple, tuple, float]]:
    nu, nv = lat.nodes.shape[:2]
    out = []
    for k in range(nu):
        for l in range(nv - 1):
            if ("u", k, l) not in lat.removed:
                out.append(((k, l), (k, l + 1), float(lat.width_u[k])))
    for l in range(nv):
        for k in range(nu - 1):
            if ("v", k, l) not in lat.removed:
                out.append(((k, l), (k + 1, l), float(lat.width_v[l])))
    return out


def _clip_segment(p0: np.ndarray, p1: np.ndarray, ext) -> tuple[float, float] | None:
    """Liang-Barsky: the parameter interval of p0 + t (p1 - p0) inside the rectangle."""
    xmin, ymin, xmax, ymax = ext
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for pk, qk in ((-d[0], p0[0] - xmin), (d[0], xmax - p0[0]), (-d[1], p0[1] - ymin), (d[1], ymax - p0[1])):
        if abs(pk) < 1e-12:
            if qk < 0:
                return None
            continue
        r = qk / pk
        if pk < 0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 > t1:
            return None
    return (t0, t1) if t1 - t0 > 1e-9 else None


def _street_graph(lat: _Lattice, extent, sidewalk_m: float) -> StreetGraph:
    """Lattice edges clipped to the extent; the largest connected piece is kept
    (clipping can leave a stub alone across a corner of the extent)."""
    ids: dict = {}
    nodes: list = []
    edges, widths = [], []

    def node(key, xy):
        if key not in ids:
            ids[key] = len(nodes)
            nodes.append(xy)
        return ids[key]

    for a, b, w in _lattice_edges(lat):
        p0, p1 = lat.nodes[a], lat.nodes[b]
        t = _clip_segment(p0, p1, extent)
        if t is None:
            continue
        ka = a if t[0] == 0.0 else ("cut", a, b)
        kb = b if t[1] == 1.0 else ("cut", b, a)
        i = node(ka, p0 + t[0] * (p1 - p0))
        j = node(kb, p0 + t[1] * (p1 - p0))
        edges.append((i, j))
        widths.append(w)
    g = StreetGraph(np.array(nodes, np.float64).reshape(-1, 2), np.array(edges, np.int64).reshape(-1, 2),
                    np.array(widths, np.float64), sidewalk_m, lat.rotation)
    if not len(g.edges):
        raise ValueError("the street grid does not reach into the city extent")
    comp = g.components()
    keep_node = comp == np.bincount(comp).argmax()
    keep_edge = keep_node[g.edges[:, 0]]
    new_index = np.cumsum(keep_node) - 1
    return StreetGraph(g.nodes[keep_node], new_index[g.edges[keep_edge]], g.widths[keep_edge], sidewalk_m,
                       lat.rotation)


def street_graph_path(model: CityLayout, length_m: float, rng: np.random.Generator) -> np.ndarray:
    """A drive of about `length_m` along street centrelines: (N, 2) polyline through
    intersections, never turning back, going straight on at about 60 % of the
    crossings that allow it. Dead ends at the city edge are never entered."""
    g = model.streets
    adj = g.neighbours()
    core = _two_core(adj)
    core_edges = [e for e, (i, j) in enumerate(g.edges) if core[i] and core[j]]
    if not core_edges:
        raise ValueError("the street network has no loop to drive")
    e = core_edges[int(rng.integers(len(core_edges)))]
    prev, cur = (int(v) for v in (g.edges[e] if rng.random() < 0.5 else g.edges[e][::-1]))
    path = [g.nodes[prev], g.nodes[cur]]
    total = float(np.linalg.norm(path[1] - path[0]))
    while total < length_m:
        heading = g.nodes[cur] - g.nodes[prev]
        options = [n for n in adj[cur] if n != prev and core[n]]
        if not options:
            break
        turn = [abs(_angle_between(heading, g.nodes[n] - g.nodes[cur])) for n in options]
        straight = int(np.argmin(turn))
        others = [n for i, n in enumerate(options) if i != straight]
        if turn[straight] < math.radians(30) and (not others or rng.random() < 0.6):
            nxt = options[straight]
        elif others and turn[straight] < math.radians(30):
            nxt = others[int(rng.integers(len(others)))]
        else:
            nxt = options[int(rng.integers(len(options)))]
        prev, cur = cur, nxt
        path.append(g.nodes[cur])
        total += float(np.linalg.norm(path[-1] - path[-2]))
    pts = np.array(path)
    over = total - length_m
    if over > 0:
        seg = pts[-1] - pts[-2]
        ln = float(np.linalg.norm(seg))
        pts[-1] = pts[-2] + seg * (ln - over) / ln
    return pts


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])


def _two_core(adj: list[list[int]]) -> np.ndarray:
    """Nodes left after repeatedly removing dead ends."""
    deg = np.array([len(a) for a in adj])
    alive = np.ones(len(adj), bool)
    stack = [i for i, d in enumerate(deg) if d < 2]
    while stack:
        i = stack.pop()
        if not alive[i]:
            continue
        alive[i] = False
        for j in adj[i]:
            if alive[j]:
                deg[j] -= 1
                if deg[j] < 2:
                    stack.append(j)
    return alive


# -- ground classes --------------------------------------------------------------------

# columns of the per-street table the ground classifier reads
_S_AX, _S_AY, _S_BX, _S_BY, _S_UX, _S_UY, _S_LEN, _S_HW, _S_HC, _S_KIND, _S_TRIM0, _S_TRIM1, _S_ZEB0, \
    _S_ZEB1, _S_PHASE = range(15)
_S_NCOL = 15
_BUCKET_M = 10.0


@dataclass(frozen=True, eq=False)
class _StreetIndex:
    x0: float
    y0: float
    ncx: int
    ncy: int
    start: np.ndarray          # (ncx * ncy + 1,) CSR offsets into `items`
    items: np.ndarray          # street indices per bucket
    table: np.ndarray          # (m, _S_NCOL)


def _street_table(g: StreetGraph, seed: int) -> np.ndarray:
    """Per street: geometry, half widths and where its markings stop short of a crossing."""
    rng = _rng(seed, "markings")
    a, b = g.nodes[g.edges[:, 0]], g.nodes[g.edges[:, 1]]
    d = b - a
    ln = np.linalg.norm(d, axis=1)
    u = d / ln[:, None]
    hw = g.widths / 2
    hc = hw - g.sidewalk_m
    t = np.zeros((len(g.edges), _S_NCOL))
    t[:, _S_AX:_S_AY + 1], t[:, _S_BX:_S_BY + 1] = a, b
    t[:, _S_UX:_S_UY + 1], t[:, _S_LEN], t[:, _S_HW], t[:, _S_HC] = u, ln, hw, hc
    cw = 2 * hc
    t[:, _S_KIND] = np.where(cw < 6.0, 0, np.where(cw < 10.0, 1, 2))
    t[:, _S_PHASE] = rng.uniform(0, 9.0, len(g.edges))
    at_node: list[list[tuple[int, int]]] = [[] for _ in range(len(g.nodes))]
    for e, (i, j) in enumerate(g.edges):
        at_node[i].append((e, 0))
        at_node[j].append((e, 1))
    zebra = rng.random((len(g.edges), 2)) < 0.5
    for e, (i, j) in enumerate(g.edges):
        for end, node in ((0, i), (1, j)):
            dir_e = u[e] if end == 0 else -u[e]
            trim = 0.0
            for f, fend in at_node[node]:
                if f == e:
                    continue
                dir_f = u[f] if fend == 0 else -u[f]
                sin = abs(dir_e[0] * dir_f[1] - dir_e[1] * dir_f[0])
                if sin > 0.6:
                    trim = max(trim, hc[f] / sin)
            t[e, _S_TRIM0 + end] = trim
            t[e, _S_ZEB0 + end] = float(trim > 0 and len(at_node[node]) >= 3 and zebra[e, end])
    return t


def _street_index(g: StreetGraph, seed: int, extent) -> _StreetIndex:
    table = _street_table(g, seed)
    reach = float(table[:, _S_HW].max()) + 1.0
    x0, y0 = extent[0] - reach, extent[1] - reach
    ncx = int(math.ceil((extent[2] - extent[0] + 2 * reach) / _BUCKET_M))
    ncy = int(math.ceil((extent[3] - extent[1] + 2 * reach) / _BUCKET_M))
    cells, owners = [], []
    for e, row in enumerate(table):
        r = row[_S_HW] + 0.05
        lo_x = min(row[_S_AX], row[_S_BX]) - r
        hi_x = max(row[_S_AX], row[_S_BX]) + r
        lo_y = min(row[_S_AY], row[_S_BY]) - r
        hi_y = max(row[_S_AY], row[_S_BY]) + r
        ix = np.arange(max(0, int((lo_x - x0) // _BUCKET_M)), min(ncx, int((hi_x - x0) // _BUCKET_M) + 1))
        iy = np.arange(max(0, int((lo_y - y0) // _BUCKET_M)), min(ncy, int((hi_y - y0) // _BUCKET_M) + 1))
        if not (ix.size and iy.size):
            continue
        # keep only buckets the strip actually reaches: distance from bucket centre
        # to the centreline below half the bucket diagonal plus the half width
        cx, cy = np.meshgrid(x0 + (ix + 0.5) * _BUCKET_M, y0 + (iy + 0.5) * _BUCKET_M, indexing="ij")
        dist = _point_segment_distance(np.c_[cx.ravel(), cy.ravel()], row[_S_AX:_S_AY + 1], row[_S_BX:_S_BY + 1])
        ok = dist <= r + _BUCKET_M * 0.7072
        bx, by = np.meshgrid(ix, iy, indexing="ij")
        flat = (by.ravel() * ncx + bx.ravel())[ok]
        cells.append(flat)
        owners.append(np.full(flat.size, e, np.int64))
    cells = np.concatenate(cells)
    owners = np.concatenate(owners)
    order = np.argsort(cells, kind="stable")
    start = np.searchsorted(cells[order], np.arange(ncx * ncy + 1))
    return _StreetIndex(x0, y0, ncx, ncy, start.astype(np.int64), owners[order], np.ascontiguousarray(table))


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((p - a) @ d) / max(float(d @ d), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


@njit(cache=True)
def _marked(row, s, dp):
    """Is the carriageway point (s along the street, dp across it) painted?"""
    hc = row[_S_HC]
    ln = row[_S_LEN]
    a = abs(dp)
    t0 = row[_S_TRIM0]
    t1 = row[_S_TRIM1]
    z0 = row[_S_ZEB0] > 0.5
    z1 = row[_S_ZEB1] > 0.5
    if a < hc - 0.3:
        if (z0 and t0 + 0.5 <= s <= t0 + 3.5) or (z1 and ln - t1 - 3.5 <= s <= ln - t1 - 0.5):
            q = dp + hc
            return q - math.floor(q) < 0.5
    lo = t0 + (4.0 if z0 else 0.5)
    hi = ln - t1 - (4.0 if z1 else 0.5)
    if s < lo or s > hi:
        return False
    kind = row[_S_KIND]
    if kind < 0.5:
        return False
    if hc - 0.45 <= a <= hc - 0.3:
        return True
    q = s + row[_S_PHASE]
    dash = q - math.floor(q / 9.0) * 9.0 < 3.0
    if kind < 1.5:
        return a < 0.075 and dash
    if 0.1 <= a <= 0.22:
        return True
    return abs(a - 0.5 * hc) < 0.075 and dash


@njit(cache=True)
def _classify(x, y, x0, y0, ncx, ncy, start, items, table, out):
    for i in range(x.size):
        px = x[i]
        py = y[i]
        best = 0
        cx = math.floor((px - x0) / _BUCKET_M)
        cy = math.floor((py - y0) / _BUCKET_M)
        if 0 <= cx < ncx and 0 <= cy < ncy:
            b = np.int64(cy) * ncx + np.int64(cx)
            for q in range(start[b], start[b + 1]):
                row = table[items[q]]
                dx = px - row[_S_AX]
                dy = py - row[_S_AY]
                s = dx * row[_S_UX] + dy * row[_S_UY]
                dp = dy * row[_S_UX] - dx * row[_S_UY]
                if s < 0.0:
                    d = math.sqrt(dx * dx + dy * dy)
                elif s > row[_S_LEN]:
                    ex = px - row[_S_BX]
                    ey = py - row[_S_BY]
                    d = math.sqrt(ex * ex + ey * ey)
                else:
                    d = abs(dp)
                if d >= row[_S_HW]:
                    continue
                if d >= row[_S_HC]:
                    c = 1
                elif 0.0 <= s <= row[_S_LEN] and _marked(row, s, dp):
                    c = 3
                else:
                    c = 2
                if c > best:
                    best = c
                    if best == 3:
                        break
        out[i] = best


# -- layout records --------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Block:
    index: int                           # flat index of its (first) cell: k * cells_v + l
    cell: tuple[int, int]
    cells: tuple[tuple[int, int], ...]   # two when a street between them was omitted
    cell_polygon: Polygon                # between street centrelines, within the extent
    polygon: Polygon                     # ground between the street edges (sidewalks excluded)
    kind: str                            # "park" | "low" | "mid" | "high"
    orientation: float                   # radians, the direction of its first side


@dataclass(frozen=True, eq=False)
class Building:
    id: int
    block: int
    footprint: Polygon                   # exterior counter-clockwise, courtyards clockwise
    shape: str                           # "rect" | "L" | "courtyard"
    base_z: float                        # lowest terrain under the footprint
    eave_z: float                        # flat roof surface, or the eaves of a gable roof
    roof_z: float                        # highest roof surface: the ridge, or eave_z when flat
    roof_type: str                       # "flat" | "gable"
    storeys: int
    storey_height: float
    orientation: float                   # radians; a gable's ridge runs along it
    parapet_height: float                # 0 when none
    rooftop_objects: tuple[tuple[Polygon, float], ...]   # (footprint, height above eave_z)
    facade: M.FacadeParams
    roof_material: M.RoofParams

    @property
    def height(self) -> float:
        """Roof height above the base (ridge for gables; parapets and rooftop boxes excluded)."""
        return self.roof_z - self.base_z

    @property
    def roof(self) -> str:
        return self.roof_type

    @property
    def top_z(self) -> float:
        tops = [self.roof_z, self.eave_z + self.parapet_height]
        tops += [self.eave_z + h for _, h in self.rooftop_objects]
        return max(tops)


@dataclass(frozen=True, eq=False)
class Tree:
    id: int
    block: int
    x: float
    y: float
    ground_z: float
    trunk_height: float                  # ground to the crown's bottom
    trunk_radius: float
    crown_radius: float                  # horizontal semi-axis
    crown_height: float                  # vertical semi-axis
    kind: str                            # "park" | "yard" | "street"
    tint: tuple[float, float, float, float]   # red, green, nir and brightness factors of the foliage

    @property
    def crown_z(self) -> float:
        return self.ground_z + self.trunk_height + self.crown_height


@dataclass(frozen=True, eq=False)
class CityLayout:
    """Everything but the mesh: streets, blocks, buildings, trees, terrain."""

    spec: CitySpec
    seed: int
    extent: tuple[float, float, float, float]
    bounds: tuple[float, float, float, float] | None
    terrain: Terrain
    streets: StreetGraph
    blocks: list[Block]
    buildings: list[Building]
    trees: list[Tree]

    def terrain_height(self, x, y) -> np.ndarray:
        return self.terrain.height(x, y)

    @cached_property
    def _street_index(self) -> _StreetIndex:
        return _street_index(self.streets, self.seed, self.extent)

    def ground_class(self, x, y) -> np.ndarray:
        """GRASS / SIDEWALK / ROAD / ROAD_MARKING (materials.py) per ground point (uint8)."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        shape = x.shape
        xf, yf = np.ascontiguousarray(x).ravel(), np.ascontiguousarray(y).ravel()
        out = np.empty(xf.size, np.uint8)
        s = self._street_index
        _classify(xf, yf, s.x0, s.y0, s.ncx, s.ncy, s.start, s.items, s.table, out)
        return out.reshape(shape)


@dataclass(frozen=True, eq=False)
class CityModel(CityLayout):
    """The layout plus its mesh. Per triangle: a material (materials.py) and an object
    id: the building id (roof objects included), the tree id (>= TREE_ID_OFFSET), or
    -1 for the terrain."""

    vertices: np.ndarray                 # (n, 3) float64
    faces: np.ndarray                    # (m, 3) int64
    face_material: np.ndarray            # (m,) uint8
    face_object: np.ndarray              # (m,) int32

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


# -- blocks ----------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Streets:
    """The global street geometry every block is cut from."""

    graph: StreetGraph
    lines: np.ndarray          # (m,) shapely LineStrings
    tree: shapely.STRtree

    @classmethod
    def of(cls, g: StreetGraph) -> _Streets:
        lines = shapely.linestrings(np.stack([g.nodes[g.edges[:, 0]], g.nodes[g.edges[:, 1]]], axis=1))
        return cls(g, lines, shapely.STRtree(lines))

    def near(self, geom) -> np.ndarray:
        return np.sort(self.tree.query(geom))


def _largest_polygon(geom) -> Polygon | None:
    polys = [g for g in getattr(geom, "geoms", [geom]) if isinstance(g, Polygon) and not g.is_empty]
    if not polys:
        return None
    return max(polys, key=lambda g: g.area)


def _block_groups(lat: _Lattice) -> dict[tuple[int, int], list[tuple[int, int]]]:
    groups: dict = {}
    for cell in sorted(lat.owner):
        groups.setdefault(lat.owner[cell], []).append(cell)
    return groups


def _block_kind(spec: CitySpec, rng: np.random.Generator, polygon: Polygon, downtown: np.ndarray) -> str:
    park = rng.random() < spec.park_fraction
    level = rng.normal(0.0, 0.12)
    if polygon.area < 400.0:
        return "park"
    c = polygon.centroid
    r = math.hypot(c.x - downtown[0], c.y - downtown[1])
    # the core is always built up, so every city has its towers
    if r < 0.4 * spec.downtown_radius_m:
        return "high"
    if park:
        return "park"
    level += max(0.0, 1.0 - r / spec.downtown_radius_m)
    return "high" if level > 0.5 else "mid" if level > 0.15 else "low"


def _make_block(spec: CitySpec, lat: _Lattice, streets: _Streets, cells: list, ext_box: Polygon,
                rng: np.random.Generator, downtown: np.ndarray) -> Block | None:
    cell_poly = _largest_polygon(shapely.union_all([lat.cell_quad(c) for c in cells]).intersection(ext_box))
    if cell_poly is None or cell_poly.area < 1.0:
        return None
    g = streets.graph
    near = streets.near(cell_poly.buffer(1.0))
    strips = shapely.union_all(shapely.buffer(streets.lines[near], g.widths[near] / 2, quad_segs=8))
    poly = _largest_polygon(cell_poly.difference(strips))
    if poly is None or poly.area < 20.0:
        return None
    k, l = cells[0]
    d = lat.nodes[k + 1, l] - lat.nodes[k, l]
    return Block(lat.block_index(cells[0]), cells[0], tuple(cells), cell_poly, orient(poly, 1.0),
                 _block_kind(spec, rng, poly, downtown), math.atan2(d[1], d[0]))


# -- buildings -------------------------------------------------------------------------

# parcel side (m), extra half gap between neighbours (m), share of parcels left as yards
_DENSITY = {"low": ((16.0, 26.0), (0.0, 2.0), 0.12),
            "mid": ((20.0, 34.0), (0.0, 1.0), 0.06),
            "high": ((26.0, 48.0), (0.0, 1.5), 0.06)}


def _subdivide(poly: Polygon, target: float, rng: np.random.Generator, depth: int = 0) -> list[Polygon]:
    """Cut a parcel of about `target` (+-20 %) off the longer side until none exceeds ~1.25 `target`."""
    x0, y0, x1, y1 = poly.bounds
    w, h = x1 - x0, y1 - y0
    side = max(w, h)
    if side <= target * rng.uniform(1.1, 1.4) or depth >= 24:
        return [poly]
    n = max(2, int(round(side / target)))
    frac = rng.uniform(0.8, 1.2) / n
    if w >= h:
        cut = x0 + w * frac
        halves = (shapely.clip_by_rect(poly, x0 - 1, y0 - 1, cut, y1 + 1),
                  shapely.clip_by_rect(poly, cut, y0 - 1, x1 + 1, y1 + 1))
    else:
        cut = y0 + h * frac
        halves = (shapely.clip_by_rect(poly, x0 - 1, y0 - 1, x1 + 1, cut),
                  shapely.clip_by_rect(poly, x0 - 1, cut, x1 + 1, y1 + 1))
    out = []
    for half in halves:
        for part in getattr(half, "geoms", [half]):
            if isinstance(part, Polygon) and part.area > 1.0:
                out += _subdivide(part, target, rng, depth + 1)
    return out


def _inscribed_rect(region: Polygon) -> tuple[float, float, float, float] | None:
    """A large axis-aligned rectangle inside a nearly rectangular convex region:
    the bounds shrunk evenly until inside, then each side pushed back out."""
    x0, y0, x1, y1 = region.bounds
    half = min(x1 - x0, y1 - y0) / 2

    def inside(r):
        return r[0] < r[2] and r[1] < r[3] and region.contains(box(*r))

    lo, hi = 0.0, half
    if not inside((x0 + hi * 0.999, y0 + hi * 0.999, x1 - hi * 0.999, y1 - hi * 0.999)):
        return None
    for _ in range(14):
        mid = (lo + hi) / 2
        if inside((x0 + mid, y0 + mid, x1 - mid, y1 - mid)):
            hi = mid
        else:
            lo = mid
    r = [x0 + hi, y0 + hi, x1 - hi, y1 - hi]
    for side, sign in ((0, -1), (1, -1), (2, 1), (3, 1)):
        a, b = 0.0, hi
        for _ in range(8):
            m = (a + b) / 2
            t = list(r)
            t[side] += sign * m
            if inside(t):
                a = m
            else:
                b = m
        r[side] += sign * a
    return tuple(r)


def _l_shape(x: float, y: float, w: float, h: float, rng: np.random.Generator) -> Polygon:
    a = min(w * rng.uniform(0.35, 0.6), w - 6.0)
    b = min(h * rng.uniform(0.35, 0.6), h - 6.0)
    p = Polygon([(x, y), (x + w, y), (x + w, y + h - b), (x + w - a, y + h - b), (x + w - a, y + h), (x, y + h)])
    corner = int(rng.integers(4))
    fx, fy = (1, 1) if corner == 0 else (-1, 1) if corner == 1 else (-1, -1) if corner == 2 else (1, -1)
    return affinity.scale(p, fx, fy, origin=(x + w / 2, y + h / 2))


def _courtyard(x: float, y: float, w: float, h: float, rng: np.random.Generator) -> Polygon:
    t = min(rng.uniform(7.0, 10.0), (min(w, h) - 6.0) / 2)
    hole = [(x + t, y + t), (x + t, y + h - t), (x + w - t, y + h - t), (x + w - t, y + t)]
    return Polygon([(x, y), (x + w, y), (x + w, y + h), (x, y + h)], [hole])


def _storeys(rng: np.random.Generator, kind: str, area: float, spec: CitySpec) -> int:
    if kind == "low":
        s = rng.choice([1, 2, 3, 4], p=[0.25, 0.45, 0.22, 0.08])
    elif kind == "mid":
        s = rng.integers(3, 9)
    else:
        tower = area > 350.0 and rng.random() < 0.35
        s = rng.integers(12, 21) if tower else rng.integers(5, 13)
    return int(np.clip(s, *spec.storeys))


def _min_terrain(poly: Polygon, terrain: Terrain, step: float) -> float:
    pts = []
    for ring in [poly.exterior, *poly.interiors]:
        n = max(8, int(math.ceil(ring.length / 1.0)))
        pts.append(shapely.get_coordinates(ring))
        pts.append(shapely.get_coordinates(shapely.line_interpolate_point(ring, np.linspace(0, ring.length, n))))
    x0, y0, x1, y1 = poly.bounds
    gx, gy = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    inside = shapely.contains_xy(poly, gx, gy)
    pts.append(np.c_[gx[inside], gy[inside]])
    p = np.concatenate(pts)
    return float(terrain.height(p[:, 0], p[:, 1]).min())


def _rooftop_objects(rng: np.random.Generator, roof: Polygon, orientation: float, tower: bool,
                     spec: CitySpec) -> tuple[tuple[Polygon, float], ...]:
    if roof.is_empty or roof.area < 100.0 or rng.random() >= spec.rooftop_object_fraction:
        return ()
    shapely.prepare(roof)
    x0, y0, x1, y1 = roof.bounds
    out: list[tuple[Polygon, float]] = []
    for i in range(int(rng.integers(1, 4))):
        big = tower and i == 0
        sx, sy = rng.uniform(4.0, 9.0, 2) if big else rng.uniform(2.0, 6.0, 2)
        h = rng.uniform(3.0, 4.5) if big else rng.uniform(1.5, 3.5)
        centres = np.c_[rng.uniform(x0, x1, 10), rng.uniform(y0, y1, 10)]
        base = affinity.rotate(box(-sx / 2, -sy / 2, sx / 2, sy / 2), orientation, origin=(0, 0), use_radians=True)
        for cx, cy in centres:
            cand = affinity.translate(base, cx, cy)
            if roof.contains(cand) and all(cand.distance(o) >= 1.0 for o, _ in out):
                out.append((orient(cand, 1.0), float(h)))
                break
    return tuple(out)


def _plan(spec: CitySpec, kind: str, rng: np.random.Generator, w: float, h: float) -> tuple[str, int, bool]:
    """(shape, storeys, gable) for a building in a free rectangle w x h."""
    storeys = _storeys(rng, kind, w * h, spec)
    shape = "rect"
    if min(w, h) >= 22.0 and kind != "low" and rng.random() < spec.courtyard_fraction:
        shape = "courtyard"
        storeys = int(np.clip(storeys, 3, 8))
    elif min(w, h) >= 14.0 and rng.random() < spec.l_shape_fraction:
        shape = "L"
    p_gable = {"low": min(1.0, 1.6 * spec.pitched_roof_fraction), "mid": 0.5 * spec.pitched_roof_fraction,
               "high": 0.0}[kind]
    gable = shape == "rect" and storeys <= 4 and rng.random() < p_gable
    return shape, storeys, gable


def _local_footprint(shape: str, gable: bool, rect, rng: np.random.Generator) -> Polygon:
    """The footprint inside the free rectangle, in the block frame, before its skew."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    fill = (0.65, 1.0) if shape == "rect" else (0.85, 1.0)
    fw, fh = w * rng.uniform(*fill), h * rng.uniform(*fill)
    # a gable over a deep plan would make an absurdly tall roof
    short_cap = rng.uniform(8.0, 16.0)
    if gable and min(fw, fh) > short_cap:
        fw, fh = (short_cap, fh) if fw < fh else (fw, short_cap)
    fw, fh = max(fw, 6.0), max(fh, 6.0)
    px, py = x0 + rng.uniform(0, w - fw), y0 + rng.uniform(0, h - fh)
    if shape == "L":
        return _l_shape(px, py, fw, fh, rng)
    if shape == "courtyard":
        return _courtyard(px, py, fw, fh, rng)
    return box(px, py, px + fw, py + fh)


def _skewed_into(local: Polygon, region: Polygon, skew: float) -> tuple[Polygon, float] | None:
    """The footprint turned by `skew`, shrunk until it fits the region (else unturned)."""
    c = local.envelope.centroid
    fp = affinity.rotate(local, skew, origin=c, use_radians=True)
    for _ in range(12):
        if region.contains(fp):
            return fp, skew
        fp = affinity.scale(fp, 0.96, 0.96, origin=c)
    return (local, 0.0) if region.contains(local) else None


def _make_building(spec: CitySpec, block: Block, rng: np.random.Generator, region: Polygon,
                   origin: tuple[float, float], terrain: Terrain, bid: int) -> Building | None:
    """One building inside `region` (block frame: x along the block's first side)."""
    shapely.prepare(region)
    rect = _inscribed_rect(region)
    if rect is None or min(rect[2] - rect[0], rect[3] - rect[1]) < 6.0:
        return None
    shape, storeys, gable = _plan(spec, block.kind, rng, rect[2] - rect[0], rect[3] - rect[1])
    local = _local_footprint(shape, gable, rect, rng)
    fitted = _skewed_into(local, region, math.radians(rng.uniform(-1, 1) * spec.building_skew_deg))
    if fitted is None:
        return None
    footprint = orient(affinity.rotate(fitted[0], block.orientation, origin=origin, use_radians=True), 1.0)
    orientation = block.orientation + fitted[1]
    storey_h = float(rng.uniform(*spec.storey_height_m))
    base = _min_terrain(footprint, terrain, spec.terrain_step_m)
    eave = base + storeys * storey_h
    facade = M.random_facade(rng, storeys, storey_h, storeys >= 10)
    roof = M.random_roof(rng, gable)
    if gable:
        ridge_axis, short = _long_axis(footprint)
        ridge = eave + short / 2 * math.tan(math.radians(rng.uniform(25.0, 40.0)))
        return Building(bid, block.index, footprint, shape, base, eave, ridge, "gable", storeys, storey_h,
                        ridge_axis, 0.0, (), facade, roof)
    parapet = float(rng.uniform(0.4, 1.2)) if storeys >= 2 and rng.random() < spec.parapet_fraction else 0.0
    inner = footprint.buffer(-(PARAPET_THICKNESS_M + 1.0 if parapet else 1.0), join_style="mitre")
    objects = _rooftop_objects(rng, _largest_polygon(inner) or Polygon(), orientation, storeys >= 10, spec)
    return Building(bid, block.index, footprint, shape, base, eave, eave, "flat", storeys, storey_h,
                    orientation, parapet, objects, facade, roof)


def _long_axis(rect: Polygon) -> tuple[float, float]:
    """(direction of the longer side, length of the shorter side) of a rectangle."""
    c = np.asarray(rect.exterior.coords)[:4]
    e0, e1 = c[1] - c[0], c[2] - c[1]
    l0, l1 = float(np.hypot(*e0)), float(np.hypot(*e1))
    d = e0 if l0 >= l1 else e1
    return math.atan2(d[1], d[0]), min(l0, l1)


def _block_buildings(spec: CitySpec, block: Block, rng: np.random.Generator, terrain: Terrain) -> list[Building]:
    if block.kind == "park":
        return []
    parcel_range, gap_range, drop = _DENSITY[block.kind]
    setback = rng.uniform(*spec.setback_m)
    target = rng.uniform(*parcel_range)
    c = block.polygon.centroid
    origin = (c.x, c.y)
    local = affinity.rotate(block.polygon, -block.orientation, origin=origin, use_radians=True)
    buildable = local.buffer(-setback, join_style="mitre")
    parcels = []
    for part in getattr(buildable, "geoms", [buildable]):
        if isinstance(part, Polygon) and part.area > 36.0:
            parcels += _subdivide(part, target, rng)
    out: list[Building] = []
    for parcel in parcels:
        yard = rng.random() < drop
        half_gap = spec.building_spacing_m / 2 + rng.uniform(*gap_range)
        if yard:
            continue
        region = _largest_polygon(parcel.buffer(-half_gap, join_style="mitre"))
        if region is None or region.area < 36.0:
            continue
        b = _make_building(spec, block, rng, region, origin, terrain,
                           block.index * BUILDING_IDS_PER_BLOCK + len(out))
        if b is not None:
            out.append(b)
        if len(out) >= BUILDING_IDS_PER_BLOCK:
            break
    return out


# -- trees -----------------------------------------------------------------------------

@dataclass(frozen=True)
class _Site:
    """A candidate tree, its random properties drawn whether or not it is planted,
    so the rng sequence does not depend on which candidates survive."""

    x: float
    y: float
    kind: str
    radius: float              # already capped by the clearance at this site
    trunk_height: float
    crown_ratio: float
    tint: tuple[float, float, float, float]


def _sites(rng: np.random.Generator, pts: np.ndarray, kind: str, lo: float, hi: float,
           r_max: np.ndarray) -> list[_Site]:
    n = len(pts)
    radius = np.minimum(rng.uniform(lo, hi, n), r_max)
    trunk = rng.uniform(1.8, 3.2, n) + (1.0 if kind == "street" else 0.0)  # street trees clear the traffic
    ratio = rng.uniform(0.8, 1.3, n)
    tint = np.c_[rng.uniform(0.8, 1.4, n), rng.uniform(0.85, 1.25, n), rng.uniform(0.85, 1.15, n),
                 rng.uniform(0.8, 1.15, n)]
    return [_Site(float(pts[i, 0]), float(pts[i, 1]), kind, float(radius[i]), float(trunk[i]), float(ratio[i]),
                  tuple(float(v) for v in tint[i])) for i in range(n)]


def _street_clearance(p: np.ndarray, g: StreetGraph, near: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: min distance to a carriageway edge (negative inside one) and
    whether it lies on some sidewalk."""
    if not near.size:
        return np.full(len(p), np.inf), np.zeros(len(p), bool)
    a, b = g.nodes[g.edges[near, 0]], g.nodes[g.edges[near, 1]]
    d = np.stack([_point_segment_distance(p, a[i], b[i]) for i in range(len(near))], axis=1)
    hw = g.widths[near] / 2
    hc = hw - g.sidewalk_m
    return (d - hc).min(axis=1), (d < hw).any(axis=1)


def _distance_to(geom, pts: np.ndarray) -> np.ndarray:
    return shapely.distance(geom, shapely.points(pts)) if geom is not None else np.full(len(pts), np.inf)


def _street_sites(spec: CitySpec, block: Block, rng: np.random.Generator, built, streets: _Streets,
                  ext_box: Polygon) -> list[_Site]:
    """Rows of trees in the middle of the sidewalk along some of the block's sides."""
    lo, hi = spec.crown_radius_m
    near = streets.near(block.cell_polygon.buffer(1.0))
    ring = np.asarray(block.polygon.exterior.coords)
    out: list[_Site] = []
    for p0, p1 in zip(ring[:-1], ring[1:]):
        d = p1 - p0
        ln = float(np.hypot(*d))
        if ln < 15.0:
            continue
        planted = rng.random() < spec.street_tree_fraction
        spacing = rng.uniform(*spec.street_tree_spacing_m)
        if not planted or ext_box.exterior.distance(shapely.Point((p0 + p1) / 2)) < 1.0:
            continue
        n = int((ln - 10.0) // spacing) + 1
        offs = 5.0 + (ln - 10.0 - (n - 1) * spacing) / 2 + np.arange(n) * spacing
        pts = p0 + np.outer(offs / ln, d) + np.array([d[1], -d[0]]) / ln * (spec.sidewalk_m / 2)
        sites = _sites(rng, pts, "street", lo, min(hi, 4.0), _distance_to(built, pts) - 0.5)
        clear, on_walk = _street_clearance(pts, streets.graph, near)
        inside = shapely.contains_xy(ext_box.buffer(-1.0), pts[:, 0], pts[:, 1])
        out += [s for s, ok in zip(sites, (clear >= 0.4) & on_walk & inside) if ok]
    return out


def _scattered_sites(spec: CitySpec, block: Block, rng: np.random.Generator, buildings: list[Building],
                     built) -> tuple[list[_Site], int]:
    """Candidates for park or yard trees, and how many of them to plant."""
    lo, hi = spec.crown_radius_m
    density = spec.tree_density_per_ha / 1e4 * (1.0 if block.kind == "park" else spec.yard_tree_factor)
    free_area = block.polygon.area - sum(b.footprint.area for b in buildings)
    quota = int(rng.poisson(max(density * free_area, 0.0)))
    m = 8 * quota + 8
    x0, y0, x1, y1 = block.polygon.bounds
    pts = np.c_[rng.uniform(x0, x1, m), rng.uniform(y0, y1, m)]
    # crowns may overhang the sidewalk but not reach a neighbouring block's walls
    r_max = np.minimum(_distance_to(built, pts) - 0.5, _distance_to(block.polygon.exterior, pts) + 1.5)
    sites = _sites(rng, pts, "park" if block.kind == "park" else "yard", lo, hi, r_max)
    inside = shapely.contains_xy(block.polygon.buffer(-1.0), pts[:, 0], pts[:, 1])
    return [s for s, ok in zip(sites, inside) if ok], quota


def _plant(sites: list[_Site], quota: int, trees: list[Tree], block: Block, terrain: Terrain,
           min_radius: float) -> list[Tree]:
    """Trees at the sites, in order, that keep their crowns mostly apart (up to `quota`)."""
    out: list[Tree] = []
    for s in sites:
        if len(out) >= quota or len(trees) + len(out) >= TREE_IDS_PER_BLOCK:
            break
        if s.radius < min_radius:
            continue
        if any(math.hypot(t.x - s.x, t.y - s.y) < 0.8 * (s.radius + t.crown_radius) for t in trees + out):
            continue
        out.append(Tree(TREE_ID_OFFSET + block.index * TREE_IDS_PER_BLOCK + len(trees) + len(out), block.index,
                        s.x, s.y, float(terrain.height(s.x, s.y)), s.trunk_height + 0.25 * s.radius,
                        0.1 + 0.035 * s.radius, s.radius, s.radius * s.crown_ratio, s.kind, s.tint))
    return out


def _block_trees(spec: CitySpec, block: Block, rng: np.random.Generator, buildings: list[Building],
                 terrain: Terrain, streets: _Streets, ext_box: Polygon) -> list[Tree]:
    built = shapely.union_all([b.footprint for b in buildings]) if buildings else None
    lo = spec.crown_radius_m[0]
    trees = _plant(_street_sites(spec, block, rng, built, streets, ext_box), TREE_IDS_PER_BLOCK, [], block,
                   terrain, lo)
    sites, quota = _scattered_sites(spec, block, rng, buildings, built)
    return trees + _plant(sites, quota, trees, block, terrain, lo)


# -- layout ----------------------------------------------------------------------------

def _check_bounds(bounds) -> tuple[float, float, float, float] | None:
    if bounds is None:
        return None
    b = tuple(float(v) for v in bounds)
    if len(b) != 4 or not (b[0] < b[2] and b[1] < b[3]):
        raise ValueError(f"bounds must be (xmin, ymin, xmax, ymax) with min < max, got {bounds}")
    return b


def city_layout(spec: CitySpec, seed: int, bounds=None) -> CityLayout:
    """Streets, blocks, buildings and trees without the mesh (cheap: no triangulation).

    With `bounds` (xmin, ymin, xmax, ymax), only the blocks whose cells touch it are
    built, each exactly as in the full city.
    """
    bounds = _check_bounds(bounds)
    seed = int(seed)
    extent = spec.extent
    ext_box = box(*extent)
    terrain = Terrain(seed, spec.terrain_amplitude_m, spec.terrain_wavelength_m, spec.terrain_octaves)
    lat = _street_lattice(spec, seed)
    n_cells = lat.cell_shape[0] * lat.cell_shape[1]
    if TREE_ID_OFFSET + n_cells * TREE_IDS_PER_BLOCK > np.iinfo(np.int32).max:
        raise ValueError(f"{n_cells} blocks are too many for int32 object ids; use tiles of a smaller city")
    graph = _street_graph(lat, extent, spec.sidewalk_m)
    streets = _Streets.of(graph)
    downtown = _rng(seed, "downtown").uniform(-0.1, 0.1, 2) * np.asarray(spec.extent_m)
    want = box(*bounds) if bounds is not None else None
    blocks, buildings, trees = [], [], []
    for rep, cells in _block_groups(lat).items():
        if want is not None and not any(lat.cell_quad(c).intersects(want) for c in cells):
            continue
        rng = _rng(seed, "block", *rep)
        block = _make_block(spec, lat, streets, cells, ext_box, rng, downtown)
        if block is None or (want is not None and not block.cell_polygon.intersects(want)):
            continue
        bs = _block_buildings(spec, block, rng, terrain)
        blocks.append(block)
        buildings += bs
        trees += _block_trees(spec, block, rng, bs, terrain, streets, ext_box)
    return CityLayout(spec, seed, extent, bounds, terrain, graph, blocks, buildings, trees)


# -- mesh ------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Part:
    vertices: np.ndarray       # (n, 3)
    faces: np.ndarray          # (m, 3), indices into `vertices`
    material: int
    obj: int


def _concat(parts: list[_Part]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    parts = [p for p in parts if len(p.faces)]
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    v = np.concatenate([p.vertices for p in parts])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    mat = np.concatenate([np.full(len(p.faces), p.material, np.uint8) for p in parts])
    obj = np.concatenate([np.full(len(p.faces), p.obj, np.int32) for p in parts])
    return np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64), mat, obj


def _ring(coords) -> np.ndarray:
    return np.asarray(coords, np.float64)[:-1, :2]


def _walls(ring: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical quads on each ring edge; the normal (dy, -dx) faces right of travel,
    i.e. outwards for a counter-clockwise ring. Bottom and top corners share x, y
    exactly, so the normals have an exact zero z component."""
    n = len(ring)
    a, b = ring, np.roll(ring, -1, axis=0)
    v = np.concatenate([np.c_[a, np.full(n, z0)], np.c_[b, np.full(n, z0)],
                        np.c_[b, np.full(n, z1)], np.c_[a, np.full(n, z1)]])
    i = np.arange(n)
    f = np.concatenate([np.c_[i, n + i, 2 * n + i], np.c_[i, 2 * n + i, 3 * n + i]])
    return v, f


def _cap(poly: Polygon, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The polygon (holes included) triangulated by earcut, facing up."""
    import trimesh

    v2, f = trimesh.creation.triangulate_polygon(poly, engine="earcut")
    v2 = np.asarray(v2, np.float64)
    f = np.asarray(f, np.int64).reshape(-1, 3)
    e1, e2 = v2[f[:, 1]] - v2[f[:, 0]], v2[f[:, 2]] - v2[f[:, 0]]
    down = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    f[down] = f[down][:, ::-1]
    return np.c_[v2, np.full(len(v2), z)], f


def _flat_building_mesh(b: Building) -> list[_Part]:
    fp = b.footprint
    bottom = b.base_z - WALL_DEPTH_M
    top = b.eave_z + b.parapet_height
    # the outer walls run up to the parapet's top: one vertical face, no seam at the roof
    parts = [_Part(*_walls(_ring(r.coords), bottom, top), M.FACADE, b.id) for r in [fp.exterior, *fp.interiors]]
    roof = fp
    if b.parapet_height > 0:
        roof = orient(_largest_polygon(fp.buffer(-PARAPET_THICKNESS_M, join_style="mitre")), 1.0)
        band = fp.difference(roof)
        parts += [_Part(*_cap(p, top), M.ROOF_OBJECT, b.id) for p in getattr(band, "geoms", [band])
                  if isinstance(p, Polygon) and p.area > 0]
        # the inner faces look onto the roof: the inset's rings, reversed
        parts += [_Part(*_walls(_ring(r.coords)[::-1], b.eave_z, top), M.ROOF_OBJECT, b.id)
                  for r in [roof.exterior, *roof.interiors]]
    parts.append(_Part(*_cap(roof, b.eave_z), M.ROOF_FLAT, b.id))
    for poly, h in b.rooftop_objects:
        parts.append(_Part(*_walls(_ring(poly.exterior.coords), b.eave_z, b.eave_z + h), M.ROOF_OBJECT, b.id))
        parts.append(_Part(*_cap(poly, b.eave_z + h), M.ROOF_OBJECT, b.id))
    return parts


def _gable_building_mesh(b: Building) -> list[_Part]:
    c = _ring(b.footprint.exterior.coords)
    if np.hypot(*(c[1] - c[0])) < np.hypot(*(c[2] - c[1])):
        c = np.roll(c, -1, axis=0)
    # c0 -> c1 and c2 -> c3 are the long (eave) sides; gables rise over c1 -> c2 and c3 -> c0
    eave, ridge = b.eave_z, b.roof_z
    r1, r0 = np.r_[(c[1] + c[2]) / 2, ridge], np.r_[(c[3] + c[0]) / 2, ridge]
    e = [np.r_[p, eave] for p in c]
    return [_Part(*_walls(c, b.base_z - WALL_DEPTH_M, eave), M.FACADE, b.id),
            _Part(np.array([e[1], e[2], r1, e[3], e[0], r0]), np.array([[0, 1, 2], [3, 4, 5]]), M.FACADE, b.id),
            _Part(np.array([e[0], e[1], r1, r0, e[2], e[3]]), np.array([[0, 1, 2], [0, 2, 3], [4, 5, 3], [4, 3, 2]]),
                  M.ROOF_PITCHED, b.id)]


_HEX = np.c_[np.cos(np.arange(6) * math.pi / 3), np.sin(np.arange(6) * math.pi / 3)]


@lru_cache(maxsize=1)
def _unit_crown() -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=1)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _tree_mesh(t: Tree, seed: int) -> list[_Part]:
    uv, uf = _unit_crown()
    # radial jitter only, inwards: the crown stays star-shaped (no folded triangles)
    # and within its nominal radius, which the layout kept clear of walls
    k = _rng(seed, "tree-shape", t.id).uniform(0.78, 1.0, len(uv))[:, None]
    centre = np.array([t.x, t.y, t.crown_z])
    crown = centre + uv * k * np.array([t.crown_radius, t.crown_radius, t.crown_height])
    ring = np.array([t.x, t.y]) + _HEX * t.trunk_radius
    top = t.ground_z + t.trunk_height + 0.5 * t.crown_height
    return [_Part(crown, uf, M.TREE_CROWN, t.id), _Part(*_walls(ring, t.ground_z - 0.3, top), M.TREE_TRUNK, t.id)]


def _terrain_axis(lo: float, hi: float, step: float, rlo: float, rhi: float) -> np.ndarray:
    """Grid coordinates of the global terrain lattice covering [rlo, rhi]: the same
    nodes whichever tile asks."""
    n = max(1, int(round((hi - lo) / step)))
    d = (hi - lo) / n
    i0 = int(np.clip(math.floor((rlo - lo) / d + 1e-9), 0, n))
    i1 = int(np.clip(math.ceil((rhi - lo) / d - 1e-9), 0, n))
    i1 = max(i1, min(n, i0 + 1))
    i0 = min(i0, i1 - 1)
    return lo + np.arange(i0, i1 + 1) * d


def _terrain_mesh(lay: CityLayout) -> _Part:
    xmin, ymin, xmax, ymax = lay.extent
    if lay.bounds is None:
        region = lay.extent
    else:
        r = np.array([lay.bounds] + [b.cell_polygon.bounds for b in lay.blocks])
        region = (max(xmin, r[:, 0].min()), max(ymin, r[:, 1].min()), min(xmax, r[:, 2].max()),
                  min(ymax, r[:, 3].max()))
    step = lay.spec.terrain_step_m
    xs = _terrain_axis(xmin, xmax, step, region[0], region[2])
    ys = _terrain_axis(ymin, ymax, step, region[1], region[3])
    X, Y = np.meshgrid(xs, ys)
    v = np.c_[X.ravel(), Y.ravel(), lay.terrain.height(X, Y).ravel()]
    nx = len(xs)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(len(ys) - 1))
    a = (j * nx + i).ravel()
    f = np.concatenate([np.c_[a, a + 1, a + nx + 1], np.c_[a, a + nx + 1, a + nx]])
    return _Part(v, f, M.GROUND, -1)


def city_mesh(lay: CityLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, face_material, face_object) of a layout."""
    parts = [_terrain_mesh(lay)]
    for b in lay.buildings:
        parts += _gable_building_mesh(b) if b.roof_type == "gable" else _flat_building_mesh(b)
    for t in lay.trees:
        parts += _tree_mesh(t, lay.seed)
    return _concat(parts)


def build_city(spec: CitySpec, seed: int, bounds=None) -> CityModel:
    """The synthetic city for (spec, seed), or the blocks of it touching `bounds`."""
    lay = city_layout(spec, seed, bounds)
    v, f, mat, obj = city_mesh(lay)
    return CityModel(lay.spec, lay.seed, lay.extent, lay.bounds, lay.terrain, lay.streets, lay.blocks,
                     lay.buildings, lay.trees, v, f, mat, obj)

"""The synthetic city: determinism, tiles, geometry the later stages rely on, spectra."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from crossview.synthetic import materials as M
from crossview.synthetic.city import TREE_ID_OFFSET, Terrain, build_city, city_layout, street_graph_path
from crossview.synthetic.scene import CitySpec, seed_for

SEED = 3


@pytest.fixture(scope="module")
def spec() -> CitySpec:
    return CitySpec.preset("small")


@pytest.fixture(scope="module")
def city(spec):
    return build_city(spec, SEED)


def _face_normals(city, faces: np.ndarray) -> np.ndarray:
    tri = city.vertices[city.faces[faces]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _sample_inside(poly, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = poly.bounds
    p = np.c_[rng.uniform(x0, x1, 20 * n), rng.uniform(y0, y1, 20 * n)]
    return p[shapely.contains_xy(poly, p[:, 0], p[:, 1])][:n]


def _street_strips(city, extra: float = 0.0):
    g = city.streets
    lines = shapely.linestrings(np.stack([g.nodes[g.edges[:, 0]], g.nodes[g.edges[:, 1]]], axis=1))
    return shapely.buffer(lines, g.widths / 2 + extra)


def test_seed_for_is_stable_and_key_sensitive():
    # a fixed value: seeds must not change between processes, runs or Python versions
    assert seed_for(1, "block", 2, 3) == seed_for(1, "block", 2, 3) == CitySpec.seed_for(1, "block", 2, 3)
    assert seed_for(1, "block", 2, 3) == 0xE265331924A98819
    assert len({seed_for(1, "block", 2, 3), seed_for(1, "block", 3, 2), seed_for(2, "block", 2, 3),
                seed_for(1, "blocks", 2, 3)}) == 4


def test_presets_have_the_documented_sizes():
    sizes = {n: CitySpec.preset(n).extent_m for n in ("small", "medium", "large")}
    assert sizes == {"small": (180.0, 180.0), "medium": (500.0, 500.0), "large": (2000.0, 2000.0)}
    with pytest.raises(ValueError):
        CitySpec.preset("huge")
    with pytest.raises(ValueError):
        CitySpec(street_width_m=(4.0, 6.0))


def test_same_seed_same_city_other_seed_other_city(spec, city):
    again = build_city(spec, SEED)
    for name in ("vertices", "faces", "face_material", "face_object"):
        np.testing.assert_array_equal(getattr(city, name), getattr(again, name))
    assert [b.footprint.wkb for b in city.buildings] == [b.footprint.wkb for b in again.buildings]
    other = city_layout(spec, SEED + 1)
    assert not np.array_equal(other.streets.nodes, city.streets.nodes)
    assert [b.footprint.wkb for b in other.buildings] != [b.footprint.wkb for b in city.buildings]


def test_mesh_arrays_are_consistent(city):
    m = len(city.faces)
    assert city.vertices.dtype == np.float64 and city.faces.dtype == np.int64
    assert city.face_material.shape == (m,) and city.face_material.dtype == np.uint8
    assert city.face_object.shape == (m,) and city.face_object.dtype == np.int32
    assert city.faces.min() >= 0 and city.faces.max() < len(city.vertices)
    ids = {b.id for b in city.buildings} | {t.id for t in city.trees} | {-1}
    assert set(np.unique(city.face_object).tolist()) <= ids
    assert set(np.unique(city.face_material).tolist()) >= {M.GROUND, M.FACADE, M.ROOF_FLAT, M.TREE_CROWN,
                                                           M.TREE_TRUNK}
    assert len(city.to_trimesh().faces) == m


def test_buildings_keep_apart_from_each_other_and_from_streets(spec, city):
    fps = [b.footprint for b in city.buildings]
    assert len(fps) >= 10 and all(f.is_valid for f in fps)
    tree = shapely.STRtree(fps)
    for i, f in enumerate(fps):
        for j in tree.query(f.buffer(spec.building_spacing_m - 1e-6), predicate="intersects"):
            assert j == i, f"buildings {city.buildings[i].id} and {city.buildings[j].id} closer than the spacing"
    # the setback is measured from the street edge (full width, sidewalks included)
    strips = shapely.union_all(_street_strips(city, spec.setback_m[0] - 1e-6))
    assert not any(f.intersects(strips) for f in fps)
    ext = shapely.box(*city.extent)
    assert all(ext.contains(f) for f in fps)
    # and the painted ground agrees: inside footprints the ground is never street
    pts = np.concatenate([_sample_inside(f, 50, 1) for f in fps])
    assert (city.ground_class(pts[:, 0], pts[:, 1]) == M.GRASS).all()


def test_facades_are_exactly_vertical_and_face_outwards(city):
    walls = np.flatnonzero(city.face_material == M.FACADE)
    n = _face_normals(city, walls)
    assert np.abs(n[:, 2]).max() < 1e-6
    by_id = {b.id: b for b in city.buildings}
    centre = city.vertices[city.faces[walls]].mean(axis=1)
    out = centre[:, :2] + 0.05 * n[:, :2]
    inside = [by_id[o].footprint.contains(shapely.Point(p)) for o, p in zip(city.face_object[walls], out)]
    assert not any(inside)
    roofs = np.flatnonzero(np.isin(city.face_material, [M.ROOF_FLAT, M.ROOF_PITCHED]))
    assert (_face_normals(city, roofs)[:, 2] > 0.5).all()


def test_building_records_are_consistent(city):
    assert {b.shape for b in city.buildings} <= {"rect", "L", "courtyard"}
    assert {b.roof_type for b in city.buildings} <= {"flat", "gable"}
    for b in city.buildings:
        assert b.roof_type == "flat" or b.shape == "rect"
        assert b.storeys * b.storey_height == pytest.approx(b.eave_z - b.base_z)
        assert b.height >= b.eave_z - b.base_z > 0


def test_buildings_stand_on_their_lowest_ground(city):
    for b in city.buildings:
        ring = b.footprint.exterior
        edge = shapely.get_coordinates(shapely.line_interpolate_point(ring, np.arange(0, ring.length, 0.25)))
        pts = np.concatenate([shapely.get_coordinates(ring), edge, _sample_inside(b.footprint, 400, b.id)])
        z = city.terrain_height(pts[:, 0], pts[:, 1])
        # sampled at 1-2 m, the minimum is found to within the terrain's curvature
        assert abs(z.min() - b.base_z) < 0.05
        assert (z >= b.base_z - 0.05).all()


def test_street_graph_is_connected_and_drivable(city):
    g = city.streets
    assert g.is_connected()
    assert len(g.edges) == len(g.edge_list) and (g.widths >= 10.0).all() and (g.widths <= 18.0).all()
    # the grid is turned and jittered: streets are not all axis-parallel
    d = g.nodes[g.edges[:, 1]] - g.nodes[g.edges[:, 0]]
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 90
    assert np.minimum(ang, 90 - ang).min() > 0.1 or abs(math.degrees(g.rotation)) > 0.5
    nodes = {tuple(p) for p in g.nodes}
    for k in range(3):
        path = street_graph_path(city, 260.0, np.random.default_rng(k))
        seg = np.diff(path, axis=0)
        assert np.linalg.norm(seg, axis=1).sum() == pytest.approx(260.0, abs=1e-6)
        assert all(tuple(p) in nodes for p in path[:-1])
        u = seg / np.linalg.norm(seg, axis=1, keepdims=True)
        assert (np.einsum("ij,ij->i", u[:-1], u[1:]) > -0.5).all(), "a U-turn"
    same = street_graph_path(city, 200.0, np.random.default_rng(5))
    np.testing.assert_array_equal(same, street_graph_path(city, 200.0, np.random.default_rng(5)))


def test_ground_classes_follow_the_streets(city):
    g = city.streets
    a, b = g.nodes[g.edges[:, 0]], g.nodes[g.edges[:, 1]]
    u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    left = np.c_[-u[:, 1], u[:, 0]]
    t = np.linspace(0.3, 0.7, 9)[:, None, None]
    on_lane = a + t * (b - a) + left * 1.5
    cls = city.ground_class(on_lane[..., 0], on_lane[..., 1])
    assert np.isin(cls, [M.ROAD, M.ROAD_MARKING]).all()
    walk = a + t * (b - a) + left * (g.widths[:, None] / 2 - g.sidewalk_m / 2)
    assert (city.ground_class(walk[..., 0], walk[..., 1]) >= M.SIDEWALK).all()
    rng = np.random.default_rng(0)
    pts = rng.uniform(city.extent[0], city.extent[2], (200_000, 2))
    cls = city.ground_class(pts[:, 0], pts[:, 1])
    share = np.bincount(cls, minlength=4) / len(cls)
    assert share[M.GRASS] > 0.4 and share[M.ROAD] > 0.1 and share[M.SIDEWALK] > 0.03
    assert 0.002 < share[M.ROAD_MARKING] < 0.05
    # off every street strip the ground is grass (0.1 m: shapely's polygonal round caps)
    far = shapely.distance(shapely.union_all(_street_strips(city)), shapely.points(pts[:5000])) > 0.1
    assert (cls[:5000][far] == M.GRASS).all()


def test_trees_stay_off_buildings_and_carriageways(city):
    assert len(city.trees) >= 20
    kinds = {t.kind for t in city.trees}
    assert "street" in kinds and kinds & {"park", "yard"}
    assert all(t.id >= TREE_ID_OFFSET for t in city.trees)
    built = shapely.union_all([b.footprint for b in city.buildings])
    xy = np.array([[t.x, t.y] for t in city.trees])
    r = np.array([t.crown_radius for t in city.trees])
    assert (shapely.distance(built, shapely.points(xy)) > r).all()
    assert (r >= 2.0).all() and (r <= 5.0).all()
    assert not np.isin(city.ground_class(xy[:, 0], xy[:, 1]), [M.ROAD, M.ROAD_MARKING]).any()


def test_a_tile_is_the_matching_part_of_the_full_city(spec, city):
    bounds = (-20.0, -60.0, 50.0, 10.0)
    tile = build_city(spec, SEED, bounds=bounds)
    full_blocks = {b.index for b in city.blocks}
    tile_blocks = {b.index for b in tile.blocks}
    assert tile_blocks < full_blocks and tile_blocks
    want = shapely.box(*bounds)
    assert tile_blocks == {b.index for b in city.blocks if b.cell_polygon.intersects(want)}
    full_b = [b for b in city.buildings if b.block in tile_blocks]
    assert [b.id for b in tile.buildings] == [b.id for b in full_b]
    for a, b in zip(tile.buildings, full_b):
        assert a.footprint.equals_exact(b.footprint, 0.0)
        assert (a.base_z, a.eave_z, a.roof_z, a.storeys, a.facade, a.roof_material) == \
               (b.base_z, b.eave_z, b.roof_z, b.storeys, b.facade, b.roof_material)
    full_t = [t for t in city.trees if t.block in tile_blocks]
    assert [(t.id, t.x, t.y, t.crown_radius) for t in tile.trees] == \
           [(t.id, t.x, t.y, t.crown_radius) for t in full_t]
    # the tile's mesh: the same building triangles, terrain at least over the bounds
    for bid in (full_b[0].id, full_b[-1].id):
        np.testing.assert_array_equal(np.sort(tile.vertices[tile.faces[tile.face_object == bid]], axis=None),
                                      np.sort(city.vertices[city.faces[city.face_object == bid]], axis=None))
    ground = tile.vertices[np.unique(tile.faces[tile.face_material == M.GROUND])]
    assert ground[:, 0].min() <= bounds[0] and ground[:, 0].max() >= bounds[2]
    assert ground[:, 1].min() <= bounds[1] and ground[:, 1].max() >= bounds[3]


def test_vertical_rays_hit_the_city_everywhere_and_roofs_are_closed(city):
    mesh = city.to_trimesh()
    xmin, ymin, xmax, ymax = city.extent
    X, Y = np.meshgrid(np.arange(xmin + 0.5, xmax, 1.0), np.arange(ymin + 0.5, ymax, 1.0))
    o = np.c_[X.ravel(), Y.ravel(), np.full(X.size, city.vertices[:, 2].max() + 10)]
    d = np.tile([0.0, 0.0, -1.0], (len(o), 1))
    tri = mesh.ray.intersects_first(o, d)
    assert (tri >= 0).all()
    # inside a footprint, away from its walls, a ray from above stops on that building
    for b in city.buildings:
        inner = b.footprint.buffer(-0.5)
        pts = _sample_inside(inner, 30, b.id)
        oo = np.c_[pts, np.full(len(pts), b.top_z + 5)]
        hit = mesh.ray.intersects_first(oo, np.tile([0.0, 0.0, -1.0], (len(oo), 1)))
        assert (city.face_object[hit] == b.id).all()
        assert np.isin(city.face_material[hit], [M.ROOF_FLAT, M.ROOF_PITCHED, M.ROOF_OBJECT]).all()


def test_reflectance_ranges_and_ndvi(city):
    rng = np.random.default_rng(1)
    faces = np.arange(len(city.faces))
    tri = city.vertices[city.faces]
    w = rng.dirichlet([1, 1, 1], len(faces))
    pts = np.einsum("ij,ijk->ik", w, tri)
    nrm = _face_normals(city, faces)
    refl = M.albedo(city, pts, nrm, city.face_material, city.face_object)
    assert refl.dtype == np.float32 and refl.shape == (len(faces), 4)
    assert refl.min() >= 0 and refl.max() <= 1
    v = M.ndvi(refl)
    mat = city.face_material
    assert (v[mat == M.TREE_CROWN] > 0.5).all()
    for m in (M.FACADE, M.ROOF_FLAT, M.ROOF_PITCHED, M.ROOF_OBJECT):
        assert (v[mat == m] < 0.15).all(), M.MATERIAL_NAMES[m]
    # the ground at road points: dense samples on the carriageways
    g = city.streets
    a, b = g.nodes[g.edges[:, 0]], g.nodes[g.edges[:, 1]]
    p = (a + rng.uniform(0.2, 0.8, (len(a), 1)) * (b - a)).repeat(50, axis=0) + rng.normal(0, 1.0, (50 * len(a), 2))
    p3 = np.c_[p, city.terrain_height(p[:, 0], p[:, 1])]
    n = len(p3)
    refl = M.albedo(city, p3, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros(n, np.uint8), np.full(n, -1))
    cls = city.ground_class(p[:, 0], p[:, 1])
    road = np.isin(cls, [M.ROAD, M.ROAD_MARKING])
    assert road.mean() > 0.8 and (M.ndvi(refl[road]) < 0.15).all()
    assert refl[cls == M.ROAD, :3].mean() < 0.15 < refl[cls == M.ROAD_MARKING, :3].mean()
    # texture at several scales: neighbouring points 5 cm apart differ, and so do 10 m apart
    along = np.c_[np.arange(2000) * 0.05, np.zeros(2000)] + p[0]
    a1 = M.albedo(city, np.c_[along, np.zeros(2000)], np.tile([0.0, 0.0, 1.0], (2000, 1)),
                  np.zeros(2000, np.uint8), np.full(2000, -1))[:, 1]
    assert np.abs(np.diff(a1)).mean() > 0.002
    assert a1.std() > 0.005


def test_albedo_is_deterministic_and_coarse_detail_keeps_the_mean(city):
    sel = np.flatnonzero(city.face_material != M.GROUND)[:5000]
    pts = city.vertices[city.faces[sel]].mean(axis=1)
    nrm = _face_normals(city, sel)
    a = M.albedo(city, pts, nrm, city.face_material[sel], city.face_object[sel])
    b = M.albedo(city, pts, nrm, city.face_material[sel], city.face_object[sel])
    np.testing.assert_array_equal(a, b)
    c = M.albedo(city, pts, nrm, city.face_material[sel], city.face_object[sel], min_feature_m=0.5)
    assert abs(float(a.mean()) - float(c.mean())) < 0.03


def test_terrain_is_smooth_and_not_flat():
    spec = CitySpec.preset("medium")
    terrain = Terrain(SEED, spec.terrain_amplitude_m, spec.terrain_wavelength_m, spec.terrain_octaves)
    xs = np.arange(-250, 250, 2.0)
    X, Y = np.meshgrid(xs, xs)
    z = terrain(X, Y)
    assert 4.0 <= np.ptp(z) <= 14.0
    slope = np.hypot(*np.gradient(z, 2.0))
    assert slope.max() < 0.15
    curv = np.abs(np.diff(z, 2, axis=1))
    assert curv.max() < 0.05           # second differences over 2 m: no steps, no spikes


def test_medium_heights_span_low_rise_to_towers():
    lay = city_layout(CitySpec.preset("medium"), SEED)
    storeys = np.array([b.storeys for b in lay.buildings])
    assert len(storeys) > 150
    assert storeys.min() == 1 and storeys.max() >= 10
    assert np.median(storeys) <= 4
    assert 0 < (storeys >= 10).mean() < 0.15
    assert {b.shape for b in lay.buildings} == {"rect", "L", "courtyard"}
    assert {b.roof_type for b in lay.buildings} == {"flat", "gable"}
    assert any(b.parapet_height > 0 for b in lay.buildings) and any(b.rooftop_objects for b in lay.buildings)
    assert {b.kind for b in lay.blocks} >= {"park", "low", "mid"}
    assert lay.streets.is_connected()

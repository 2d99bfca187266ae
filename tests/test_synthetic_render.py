"""Renderer, satellite view geometry, solar position and the drive, on hand-made scenes."""
from datetime import datetime, timezone

import numpy as np
import pytest
import trimesh

from crossview.geometry.geodesy import LocalFrame
from crossview.synthetic.drive import drive_along
from crossview.synthetic.render import Lighting, RayCaster, shade, sun_direction
from crossview.synthetic.satellite_views import fit_view_rpc, look_at_camera, solar_position, view_projection


def _box_on_ground():
    ground = trimesh.creation.box(extents=(100, 100, 1))
    ground.apply_translation([0, 0, -0.5])
    tower = trimesh.creation.box(extents=(10, 10, 20))
    tower.apply_translation([0, 0, 10])
    m = trimesh.util.concatenate([ground, tower])
    return RayCaster(m.vertices, m.faces)


def test_heights_from_above_is_a_first_return_dsm():
    rc = _box_on_ground()
    z = rc.heights_from_above(np.array([0.0, 20.0, 200.0]), np.array([0.0, 0.0, 0.0]))
    assert z[0] == pytest.approx(20.0) and z[1] == pytest.approx(0.0) and np.isnan(z[2])


def test_rays_with_nan_miss_without_visiting_the_scene():
    # a tiled ground: Embree's cost of a NaN ray grows with the faces it visits
    g = np.linspace(-50, 50, 101)
    xx, yy = np.meshgrid(g, g)
    v = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    k = (np.arange(100)[:, None] * 101 + np.arange(100)[None, :]).ravel()
    f = np.r_[np.c_[k, k + 1, k + 102], np.c_[k, k + 102, k + 101]]
    tower = trimesh.creation.box(extents=(10, 10, 20))
    tower.apply_translation([0, 0, 10])
    rc = RayCaster(np.r_[v, tower.vertices], np.r_[f, tower.faces + len(v)])
    n = 30000
    o = np.tile([0.0, 0.0, 50.0], (n, 1))
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    o[1::2] = np.nan            # every other ray: a miss upstream, as in a truth disparity map
    import time

    t = time.perf_counter()
    h = rc.cast(o, d)
    occ = rc.occluded(o, d)
    assert time.perf_counter() - t < 1.0        # Embree alone: about 5 s for the NaN rays
    assert h.hit[0::2].all() and not h.hit[1::2].any() and np.isnan(h.points[1::2]).all()
    assert h.points[0, 2] == pytest.approx(20.0) and occ[0::2].all() and not occ[1::2].any()


def test_cast_shadow_falls_away_from_the_sun():
    rc = _box_on_ground()
    light = Lighting(sun_direction(45.0, 90.0), 1.0, 0.2)     # sun in the east, 45 deg up
    x = np.array([-10.0, 10.0, -30.0])                          # west of the tower: in shadow until 20 m
    o = np.stack([x, np.zeros(3), np.full(3, 50.0)], axis=1)
    h = rc.cast(o, np.tile([0, 0, -1.0], (3, 1)))
    rad = shade(rc, h, lambda p, n, t: np.ones((len(p), 1)), light, 1)[:, 0]
    sky = 0.2 * 1.0
    assert rad[0] == pytest.approx(sky, abs=1e-6)               # shadowed: sky light only
    assert rad[1] == pytest.approx(sky + np.cos(np.radians(45)), abs=1e-6)
    assert rad[2] == pytest.approx(rad[1], abs=1e-6)            # beyond the shadow's length


def test_solar_position_known_values():
    # Columbus OH, 2020-06-20 17:40 UTC is close to solar noon: elevation ~ 73.5, azimuth ~ 180
    el, az = solar_position(datetime(2020, 6, 20, 17, 40, tzinfo=timezone.utc), 40.0, -83.0)
    assert el == pytest.approx(73.5, abs=1.0) and az == pytest.approx(180, abs=8)
    el_w, _ = solar_position(datetime(2020, 12, 21, 17, 30, tzinfo=timezone.utc), 40.0, -83.0)
    assert el_w == pytest.approx(26.6, abs=1.0)


def test_far_camera_geometry_and_rpc_fit():
    corners = np.array([[x, y, z] for x in (-100, 100) for y in (-100, 100) for z in (0, 40)], float)
    frame = LocalFrame.around(-83.0, 40.0, 200.0, round_to=1.0)
    conv = frame.grid_convergence_deg()
    assert conv == pytest.approx(-2.0 * np.sin(np.radians(40.0)) * -1, abs=0.1)   # west of zone 17's meridian
    cam = look_at_camera(np.array([0, 0, 20.0]), 20.0, 135.0 + conv, 5.0, 0.4, corners)
    K = cam.intrinsics
    assert K.width % 4 == 0 and K.height % 4 == 0
    px, depth = cam.project(corners)
    assert np.all(K.in_image(px)) and np.all(depth > 5e5)
    # GSD at the target
    p0, _ = cam.project(np.array([[0, 0, 20.0], [1.0, 0, 20.0]]))
    assert np.linalg.norm(p0[1] - p0[0]) == pytest.approx(1 / 0.4, rel=0.05)
    # a higher point moves away from the satellite azimuth... as RPC view angles say
    from crossview.synthetic.satellite_views import SatelliteView

    v = SatelliteView("v", cam, datetime(2020, 1, 1, tzinfo=timezone.utc), 30, 160, 20.0, 135.0, 0.4,
                      np.array([3.0, -2.0]), 1.0, 0.03, conv)
    rpc, err = fit_view_rpc(v, frame, (-100, -100, 100, 100, 0, 40))
    assert err < 0.01
    zen, az = rpc.view_direction((K.width - 1) / 2, (K.height - 1) / 2)
    assert zen == pytest.approx(20.0, abs=0.5) and az == pytest.approx(135.0, abs=1.0)
    # the carried RPC has the bias; the true projection does not
    lon, lat, h = frame.local_to_lonlath(np.array([[10.0, 5.0, 12.0]]))
    c_true, r_true = view_projection(v, frame, with_bias=False)(lon, lat, h)
    c, r = rpc.project(lon, lat, h)
    assert c - c_true == pytest.approx(3.0, abs=0.01) and r - r_true == pytest.approx(-2.0, abs=0.01)


def test_drive_keeps_right_lane_speed_and_height():
    line = np.array([[0, 0], [100, 0], [100, 80]], float)
    d = drive_along(line, lambda x, y: 0.01 * x, np.random.default_rng(0), fps=30, speed_mps=9.0,
                    camera_height_m=2.0, lane_offset_m=2.5)
    c = d.centers
    v = np.linalg.norm(np.diff(c, axis=0), axis=1) * 30
    assert v.max() < 9.3 and np.median(v) > 6
    assert np.allclose(c[:, 2], 0.01 * c[:, 0] + 2.0)
    early = c[(c[:, 0] > 10) & (c[:, 0] < 60)]
    assert np.allclose(early[:, 1], -2.5, atol=0.1)             # right of an eastward drive is south
    fwd = d.poses[10].R[2]                                      # camera z in world
    assert fwd[0] > 0.99 and fwd[2] < 0                         # forward, slightly down
    assert d.length_m == pytest.approx(180, rel=0.08)


def test_large_tiles_render_the_same_city():
    """`large` is rendered tile by tile: two different tiles see the same surface where they overlap."""
    from crossview.synthetic.world import TILE_M, world_for

    a = world_for("large", 0, (0.0, 0.0, 10.0, 10.0))
    b = world_for("large", 0, (-TILE_M + 1, -TILE_M + 1, 10.0, 10.0))
    assert len(a.city.faces) < len(b.city.faces)
    xs, ys = np.meshgrid(np.arange(5.0, TILE_M - 5, 1.7), np.arange(5.0, TILE_M - 5, 1.7))
    za = a.caster.heights_from_above(xs, ys)
    zb = b.caster.heights_from_above(xs, ys)
    assert np.isfinite(za).all() and np.allclose(za, zb, atol=1e-6)


def test_exterior_faces_drop_what_no_one_can_see():
    from crossview.synthetic.render import exterior_faces

    ground = trimesh.creation.box(extents=(100, 100, 1))
    ground.apply_translation([0, 0, -0.5])
    house = trimesh.creation.box(extents=(10, 10, 6))       # walls go 1 m into the ground
    house.apply_translation([0, 0, 2.0])
    inner = trimesh.creation.box(extents=(2, 2, 2))         # sealed inside the house
    inner.apply_translation([0, 0, 2.0])
    m = trimesh.util.concatenate([ground, house, inner])
    rc = RayCaster(m.vertices, m.faces)
    keep = exterior_faces(rc)
    c = m.triangles_center
    n = rc.face_normals
    assert not keep[len(ground.faces) + len(house.faces):].any()            # the sealed box
    top_of_ground = (np.abs(c[:, 2]) < 1e-6) & (n[:, 2] > 0.99)
    under_house = top_of_ground & (np.abs(c[:, 0]) < 5) & (np.abs(c[:, 1]) < 5)
    assert not keep[under_house].any() and keep[top_of_ground & ~under_house].mean() > 0.9
    roof = (np.abs(c[:, 2] - 5.0) < 1e-6) & (n[:, 2] > 0.99)
    walls = (np.abs(n[:, 2]) < 1e-6) & (np.abs(c[:, 0]) <= 5.01) & (np.abs(c[:, 1]) <= 5.01) & (c[:, 2] > 0)
    idx = np.arange(len(c))
    house_faces = (idx >= len(ground.faces)) & (idx < len(ground.faces) + len(house.faces))
    assert keep[roof].all() and keep[walls & house_faces].all()

"""Known-answer tests of the visibility meshing (crossview.mesh)."""
from __future__ import annotations

import numpy as np
import pytest

from crossview.errors import InputError
from crossview.mesh.delaunay import tetrahedralize
from crossview.mesh.prepare import RayPoints, highest_per_cell, merge_close_points, prepare_points
from crossview.mesh.raywalk import _bary, walk_cells
from crossview.mesh.reconstruct import MeshParams, mesh_points


def _box(n, size, rng):
    """Points on the surface of [0, size]^3 and their outward normals."""
    face = rng.integers(0, 6, n)
    axis, side = face // 2, (face % 2) * size
    p = rng.uniform(0, size, (n, 3))
    nrm = np.zeros((n, 3))
    p[np.arange(n), axis] = side
    nrm[np.arange(n), axis] = np.where(side > 0, 1.0, -1.0)
    return p, nrm


def _seen_by(p, nrm, cams, rng, k=5):
    lists = []
    for i in range(len(p)):
        d = cams - p[i]
        vis = np.flatnonzero(d @ nrm[i] > 0.3 * np.linalg.norm(d, axis=1))
        lists.append(rng.permutation(vis)[:k])
    off = np.concatenate([[0], np.cumsum([len(v) for v in lists])]).astype(np.int64)
    return off, np.concatenate(lists).astype(np.int32)


def test_box_seen_from_around_is_recovered_closed():
    import trimesh

    rng = np.random.default_rng(1)
    size = 4.0
    p, nrm = _box(4000, size, rng)
    p += rng.normal(0, 0.005, p.shape)
    d = rng.normal(size=(40, 3))
    cams = size / 2 + 10 * d / np.linalg.norm(d, axis=1, keepdims=True)
    off, ids = _seen_by(p, nrm, cams, rng)
    pts = RayPoints(p, np.ones(len(p), np.uint8), off, ids, np.zeros(len(p), bool))
    tm = mesh_points(pts, cams, MeshParams(sigma=0.05, min_component_faces=10, max_edge_factor=100), 0.06)
    m = trimesh.Trimesh(tm.vertices, tm.faces, process=False)
    # Within a few cm of the true box: every vertex, and the enclosed volume.
    dist = np.min(np.abs(np.concatenate([tm.vertices, size - tm.vertices], axis=1)), axis=1)
    assert dist.max() < 0.03
    assert abs(m.volume - size ** 3) / size ** 3 < 0.02
    # Closed up to a few edges, and oriented outwards (positive volume).
    edges = np.sort(m.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 1).mean() < 0.005 and counts.max() == 2
    assert m.volume > 0


def test_vertical_rays_reproduce_a_height_field():
    rng = np.random.default_rng(2)
    x, y = np.meshgrid(np.arange(0, 20, 0.5), np.arange(0, 20, 0.5))
    f = lambda x, y: 2 + 0.5 * np.sin(x / 3) + 0.3 * np.cos(y / 4)  # noqa: E731
    xyz = np.column_stack([x.ravel(), y.ravel(), f(x, y).ravel()])
    xyz[:, 2] += rng.normal(0, 0.01, len(xyz))
    n = len(xyz)
    pts, _ = prepare_points(xyz, np.zeros(n, np.uint8), np.zeros(n + 1, np.int64), np.zeros(0, np.int32),
                            0.05, 0.5)
    assert pts.vertical.all()
    tm = mesh_points(pts, np.zeros((0, 3)), MeshParams(sigma=0.1), 0.5)
    c = tm.vertices[tm.faces].mean(axis=1)
    assert np.abs(c[:, 2] - f(c[:, 0], c[:, 1])).max() < 0.1
    # One sheet over the whole grid: about two triangles per grid cell, normals up.
    assert len(tm.faces) > 0.9 * 2 * 39 * 39
    v = tm.vertices[tm.faces]
    nz = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 2]
    assert (nz > 0).all()


def test_ray_walk_visits_the_tetrahedra_the_segment_crosses():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (60, 3))
    tri = tetrahedralize(pts)
    a = np.array([-0.3, 0.5, 0.5])
    end = int(np.argmax(pts[:, 0]))
    b = tri.points[end]
    start = int(tri.locate(a[None])[0])
    cells, ts = walk_cells(tri.points, tri.tets, tri.neighbors, start, a, b, end, 1000)
    assert cells[0] == start and end in tri.tets[cells[-1]]
    for c0, c1 in zip(cells[:-1], cells[1:]):
        assert c1 in tri.neighbors[c0]
    # The middle of each visited stretch of the segment is inside the visited cell.
    lam = np.empty(4)
    t_prev = 0.0
    for c, t in zip(cells, ts):
        _bary(tri.points, tri.tets[c], a + 0.5 * (t_prev + t) * (b - a), lam)
        assert (lam >= -1e-9).all()
        t_prev = t
    # And the walk agrees with brute force: every cell the segment crosses, no more.
    samples = a + np.linspace(0, 1, 4001)[:-1, None] * (b - a)
    crossed = set(tri.locate(samples).tolist())
    assert crossed <= set(cells.tolist()) | {-1}


def test_merge_keeps_union_of_cameras_and_never_mixes_sources():
    xyz = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0.01, 0], [5, 5, 5.0]])
    src = np.array([1, 1, 0, 1], np.uint8)
    off = np.array([0, 1, 3, 3, 4])
    ids = np.array([0, 1, 2, 0], np.int32)
    pts, stats = prepare_points(xyz, src, off, ids, 0.05, 1.0)
    assert stats["merged"] == 3
    g = np.flatnonzero((pts.source == 1) & (pts.xyz[:, 0] < 1))[0]
    assert sorted(pts.vis_ids[pts.vis_offsets[g]:pts.vis_offsets[g + 1]].tolist()) == [0, 1, 2]
    _, cluster = merge_close_points(xyz, src, 0.05)
    assert cluster[2] != cluster[0]
    top = highest_per_cell(np.array([[0.1, 0.1], [0.2, 0.2], [1.5, 0.1]]), np.array([1.0, 3.0, 0.0]), 1.0)
    assert top.tolist() == [1, 2]


def test_bad_inputs_give_input_errors():
    empty = RayPoints(np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(1, np.int64), np.zeros(0, np.int32),
                      np.zeros(0, bool))
    with pytest.raises(InputError, match="no point"):
        mesh_points(empty, np.zeros((0, 3)), MeshParams(), 1.0)
    flat = np.column_stack([np.random.default_rng(0).uniform(0, 10, (50, 2)), np.zeros(50)])
    with pytest.raises(InputError, match="coplanar"):
        tetrahedralize(flat)
    # Ground points no camera saw, and no satellite points: nothing casts a ray.
    n = 20
    pts, stats = prepare_points(np.random.default_rng(1).uniform(0, 1, (n, 3)), np.ones(n, np.uint8),
                                np.zeros(n + 1, np.int64), np.zeros(0, np.int32), 0.0, 1.0)
    assert stats["dropped_ground_without_views"] == n
    with pytest.raises(InputError):
        mesh_points(pts, np.zeros((0, 3)), MeshParams(), 1.0)


def test_satellite_only_block_is_solid_with_its_walls():
    # A DSM of a 10 m block on flat ground, seen only from above: the cut closes the
    # block with walls from the roof edge down to the street, and the long-edge
    # cleanup must keep those long, steep faces (with wall_max_nz = 0 none survive).
    rng = np.random.default_rng(3)
    x, y = np.meshgrid(np.arange(0.25, 30, 0.5), np.arange(0.25, 30, 0.5))
    block = (np.abs(x - 15) < 5) & (np.abs(y - 15) < 5)
    z = np.where(block, 10.0, 0.0) + rng.normal(0, 0.02, x.shape)
    xyz = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    n = len(xyz)
    pts, _ = prepare_points(xyz, np.zeros(n, np.uint8), np.zeros(n + 1, np.int64), np.zeros(0, np.int32),
                            0.05, 0.5)
    tm = mesh_points(pts, np.zeros((0, 3)), MeshParams(sigma=0.1, min_component_faces=10), 0.5)
    v = tm.vertices[tm.faces]
    c = v.mean(axis=1)
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    steep = (np.abs(nrm[:, 2]) < 0.3) & (c[:, 2] > 2) & (c[:, 2] < 8)
    # Wall faces at mid height lie within a grid cell of the block's sides, on all four.
    assert steep.sum() > 4 * 20
    side = np.minimum(np.abs(np.abs(c[steep, 0] - 15) - 5), np.abs(np.abs(c[steep, 1] - 15) - 5))
    assert side.max() < 0.6
    for axis in (0, 1):
        for sgn in (-1, 1):
            assert ((sgn * (c[steep, axis] - 15) > 4.5) & (np.abs(c[steep, 1 - axis] - 15) < 5)).sum() > 10
    # No sheet under the roof: nothing between the street and the roof inside the block.
    inner = (np.abs(c[:, 0] - 15) < 4) & (np.abs(c[:, 1] - 15) < 4)
    assert np.abs(c[inner, 2] - 10).max() < 0.5


def test_long_edge_filter_keeps_steep_walls_only():
    from crossview.mesh.cleanup import drop_long_edges

    # Many short faces set the median; one tall steep face (a wall) and one long
    # slanted one (a bridge over a gap) exceed the limit.
    k = 50
    v = [[2 * i + dx, dy, 0] for i in range(k) for dx, dy in ((0, 0), (1, 0), (0, 1))]
    v += [[0.3, 0, 10], [8, 0, 6], [8, 1, 6]]
    f = [[3 * i, 3 * i + 1, 3 * i + 2] for i in range(k)] + [[0, 1, 3 * k], [0, 3 * k + 1, 3 * k + 2]]
    v, f = np.array(v, float), np.array(f)
    kept = drop_long_edges(v, f, 4.0, wall_max_nz=0.1)
    assert len(kept) == k + 1 and (kept[-1] == [0, 1, 3 * k]).all()
    assert len(drop_long_edges(v, f, 4.0, wall_max_nz=0.0)) == k


def test_ray_evidence_is_the_same_bits_for_any_thread_count():
    # a local run and a Dask worker run the walk with different thread counts
    from crossview.mesh.raywalk import accumulate_rays

    rng = np.random.default_rng(7)
    pts = rng.uniform(0, 1, (400, 3))
    tri = tetrahedralize(pts)
    n = 3000
    ends = rng.integers(0, 400, n).astype(np.int64)
    origins = rng.uniform(0.01, 0.99, (n, 3))
    origins[:, 2] = 0.99
    starts = tri.locate(origins, np.zeros(n, np.int64)).astype(np.int64)
    w = rng.uniform(1, 40, n)
    sig = rng.uniform(0.01, 0.1, n)
    out = [accumulate_rays(tri.points, tri.tets, tri.neighbors, starts, origins, ends, w, sig, 5000, k)
           for k in (1, 2, 3, 7)]
    assert out[0][0].sum() > 0
    for o in out[1:]:
        assert np.array_equal(o[0], out[0][0]) and np.array_equal(o[1], out[0][1])

"""Tile planning: each tile gets exactly the points of its padded core, in linear time."""
import time

import numpy as np

from crossview.mesh.pointstore import load_subset, save_points
from crossview.mesh.prepare import RayPoints
from crossview.mesh.reconstruct import MeshParams
from crossview.mesh.tiles import _in_box, plan_tiles, tile_point_ids, tile_tasks


def _points(n, extent, rng):
    xyz = np.column_stack([rng.uniform(0, extent, n), rng.uniform(0, extent * 0.6, n), rng.uniform(0, 20, n)])
    counts = rng.integers(0, 3, n)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    ids = rng.integers(0, 50, offsets[-1]).astype(np.int32)
    return RayPoints(xyz, np.zeros(n, np.uint8), offsets, ids, np.zeros(n, bool))


def test_tiles_hold_the_points_of_their_padded_cores_with_their_views(tmp_path):
    rng = np.random.default_rng(3)
    pts = _points(20_000, 400.0, rng)
    size, overlap = 70.0, 25.0
    save_points(pts, tmp_path)
    xy = pts.xyz[:, :2]
    tasks = tile_tasks(xy, tmp_path, np.zeros((50, 3)), MeshParams(), 1.0, size, overlap)
    tiles = plan_tiles(xy.min(axis=0), xy.max(axis=0), size)
    assert [t.tile for t in tasks] == tiles
    for task in tasks:
        expect = np.flatnonzero(_in_box(xy, task.tile.core_lo, task.tile.core_hi, overlap))
        np.testing.assert_array_equal(task.point_ids, expect)
        got = load_subset(task.store, task.point_ids)
        assert type(got.xyz) is np.ndarray           # a plain copy, not a view into the file
        np.testing.assert_array_equal(got.xyz, pts.xyz[expect])
        np.testing.assert_array_equal(got.source, pts.source[expect])
        for k in (0, len(expect) // 2, len(expect) - 1):
            g = expect[k]
            np.testing.assert_array_equal(got.vis_ids[got.vis_offsets[k]:got.vis_offsets[k + 1]],
                                          pts.vis_ids[pts.vis_offsets[g]:pts.vis_offsets[g + 1]])
    # Every point lies in exactly one core.
    owned = sum(int(_in_box(xy[t.point_ids], t.tile.core_lo, t.tile.core_hi, 0.0).sum()) for t in tasks)
    assert owned == len(pts)


def test_planning_cost_does_not_grow_with_the_number_of_tiles():
    rng = np.random.default_rng(4)
    pts = _points(400_000, 2000.0, rng)

    def cost(size):
        t0 = time.process_time()
        n = len(tile_point_ids(pts.xyz[:, :2], size, 5.0))
        return time.process_time() - t0, n

    few, n_few = cost(1000.0)
    many, n_many = cost(50.0)
    assert n_many >= 16 * n_few
    # Scanning every point per tile (the old planner) made the 16x more tiles cost ~10x.
    assert many < 4 * few + 0.2


def _grid_faces(n, offset=0):
    """Two triangles per cell of an n x n vertex grid (an edge-connected sheet)."""
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel() + offset
    b, c, d = a + 1, a + n, a + n + 1
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def test_small_components_go_and_big_ones_stay_whole():
    from crossview.mesh.cleanup import drop_small_components

    big = _grid_faces(12)                         # 242 faces
    small = _grid_faces(3, offset=1000)           # 8 faces
    corner = np.array([[2000, 2001, 2002], [2001, 2002, 2003], [2000, 2004, 2005]])  # 2 + 1 (vertex-only touch)
    f = np.concatenate([small, big, corner])
    kept = drop_small_components(f, 9)
    np.testing.assert_array_equal(kept, big)
    np.testing.assert_array_equal(drop_small_components(f, 2), np.concatenate([small, big, corner[:2]]))


def test_stitch_keeps_the_first_copy_of_faces_both_tiles_made():
    from crossview.mesh.reconstruct import TileMesh
    from crossview.mesh.tiles import stitch

    rng = np.random.default_rng(0)
    n = 30
    xyz = np.c_[np.repeat(np.arange(n), n), np.tile(np.arange(n), n), rng.normal(0, 0.01, n * n)].astype(float)
    pts = RayPoints(xyz, np.zeros(n * n, np.uint8), np.zeros(n * n + 1, np.int64), np.zeros(0, np.int32),
                    np.zeros(n * n, bool))
    faces = _grid_faces(n)
    a, b = faces[:900], faces[800:]
    b = b.copy()
    b[:100] = b[:100][:, [1, 2, 0]]               # the shared faces in another vertex order
    parts = [TileMesh(np.zeros((0, 3)), a, np.zeros(0, np.int64)), TileMesh(np.zeros((0, 3)), b, np.zeros(0, np.int64))]
    params = MeshParams(max_edge_factor=np.inf, min_component_faces=0, smoothing_iterations=0)
    v, f, used, counts = stitch(pts.xyz, parts, params)
    assert counts["cut"] == len(faces)
    np.testing.assert_array_equal(used[f], faces)   # tile a's copies, in the tiles' order


def test_merge_numbers_clusters_like_a_row_unique_of_the_voxel_keys(monkeypatch):
    from crossview.mesh import prepare

    rng = np.random.default_rng(7)
    xyz = np.c_[rng.uniform(0, 50, 30000), rng.uniform(0, 40, 30000), rng.uniform(0, 5, 30000)]
    group = rng.integers(0, 2, 30000).astype(np.uint8)
    merged, cluster = prepare.merge_close_points(xyz, group, 0.5)
    key = np.c_[np.floor((xyz - xyz.min(axis=0)) / 0.5).astype(np.int64), group]
    _, want = np.unique(key, axis=0, return_inverse=True)
    np.testing.assert_array_equal(cluster, want.ravel())
    # keys too wide for one integer take the row unique itself
    monkeypatch.setattr(prepare, "_MAX_KEY_BITS", 0)
    np.testing.assert_array_equal(prepare.merge_close_points(xyz, group, 0.5)[1], want.ravel())
    assert np.allclose(merged[cluster[0]], xyz[cluster == cluster[0]].mean(axis=0))


def _brute_counts(f):
    count = {}
    for tri in f:
        for p, q in ((0, 1), (1, 2), (2, 0)):
            e = (min(tri[p], tri[q]), max(tri[p], tri[q]))
            count[e] = count.get(e, 0) + 1
    return count


def test_faces_on_edges_of_more_than_two_faces_go_until_none_is_left():
    from crossview.mesh.cleanup import corner_edge_keys, drop_nonmanifold

    sheet = _grid_faces(8)
    fin = np.array([[0, 1, 500], [0, 1, 501], [500, 501, 502]])     # a fin on sheet edge 0-1, and its neighbour
    f = np.concatenate([sheet, fin]).astype(np.int32)
    key = corner_edge_keys(f)
    brute = _brute_counts(f)
    lo, hi = np.minimum(f, np.roll(f, -1, axis=1)), np.maximum(f, np.roll(f, -1, axis=1))
    for (a, b), k in zip(zip(lo.ravel(), hi.ravel()), key):
        assert (key == k).sum() == brute[(a, b)]                 # one key per undirected edge
    kept = drop_nonmanifold(f)
    counts = _brute_counts(kept)
    assert max(counts.values()) <= 2
    # Exactly the four faces on edge 0-1 go; the sheet's other faces and the fin's third face stay.
    on_01 = [i for i, t in enumerate(f) if {0, 1} <= set(t.tolist())]
    np.testing.assert_array_equal(kept, np.delete(f, on_01, axis=0))


def test_components_match_a_brute_force_flood_fill():
    from crossview.mesh.cleanup import drop_small_components

    rng = np.random.default_rng(5)
    f = rng.integers(0, 300, (400, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    # Flood fill over faces sharing an edge.
    edges = [{frozenset((t[0], t[1])), frozenset((t[1], t[2])), frozenset((t[2], t[0]))} for t in f]
    label = -np.ones(len(f), int)
    for s in range(len(f)):
        if label[s] >= 0:
            continue
        label[s], stack = s, [s]
        while stack:
            i = stack.pop()
            for j in range(len(f)):
                if label[j] < 0 and edges[i] & edges[j]:
                    label[j] = s
                    stack.append(j)
    size = np.bincount(label, minlength=len(f))[label]
    for m in (2, 3, 5):
        np.testing.assert_array_equal(drop_small_components(f, m), f[size >= m])

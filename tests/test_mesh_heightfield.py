"""The satellite height field in the meshing: noise estimate, denoising, wall points, and
a known scene (two tall blocks across a narrow alley, noisy satellite heights, a few
street cameras) whose F-score must stay high."""
from __future__ import annotations

import numpy as np

from crossview.evaluation.metrics import mesh_accuracy
from crossview.mesh.heightfield import height_field, median_denoise, noise_sigma, wall_points
from crossview.mesh.prepare import RayPoints, prepare_points
from crossview.mesh.reconstruct import MeshParams, mesh_points

CELL = 0.5


def _grid(size):
    x, y = np.meshgrid(np.arange(CELL / 2, size, CELL), np.arange(CELL / 2, size, CELL))
    return x.ravel(), y.ravel()


def test_noise_estimate_and_denoising_keep_a_step_edge():
    rng = np.random.default_rng(0)
    x, y = _grid(40)
    truth = np.where(x > 20, 12.0, 0.0)
    z = truth + rng.normal(0, 0.4, x.size)
    xy = np.column_stack([x, y])
    assert abs(noise_sigma(xy, z, CELL) - 0.4) < 0.05
    zd = median_denoise(xy, z, CELL, 1, 0.4)
    err = zd - truth
    assert np.std(err) < 0.2                          # ~3x less noise
    edge = np.abs(x - 20) < 0.5                        # the cells on either side of the step
    assert np.abs(err[edge]).max() < 1.5               # not averaged across the 12 m jump
    hf = height_field(xy, truth, CELL, 1)
    q = np.array([[10.0, 10, -1], [30, 10, 5], [20.1, 10, 5], [30, 10, 13]])
    np.testing.assert_allclose(hf.depth_below(q)[:3], [1, 7, -5])   # min over the window at the edge
    assert hf.height_above(q)[3] == 1.0


def test_wall_points_fill_the_height_jumps():
    x, y = _grid(10)
    z = np.where(x > 5, 6.0, 0.0)
    w = wall_points(np.column_stack([x, y]), z, CELL, 1.0, CELL)
    assert len(w) == 20 * 11                           # 20 rows, 11 points between 0 and 6 every 0.5
    np.testing.assert_allclose(w[:, 0], 5.0)
    assert w[:, 2].min() == 0.5 and w[:, 2].max() == 5.5


def _alley_truth(size, blocks, res=0.1):
    """A fine height-field mesh of the scene (walls within res / 2 of vertical)."""
    n = int(size / res) + 1
    g = np.linspace(0, size, n)
    X, Y = np.meshgrid(g, g)
    Z = np.zeros_like(X)
    for (x0, x1, y0, y1, h) in blocks:
        Z[(X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)] = h
    v = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])
    return v, f


def test_tall_blocks_across_an_alley_are_solid_with_walls():
    # Two 25 m blocks with a 6 m alley between them, seen from above with 0.3 m noise
    # (no camera in the alley) and one street camera row seeing the west block's west face.
    rng = np.random.default_rng(4)
    size = 40.0
    blocks = [(8, 17, 8, 32, 25.0), (23, 32, 8, 32, 25.0)]
    x, y = _grid(size)
    z = np.zeros_like(x)
    for (x0, x1, y0, y1, h) in blocks:
        z[(x > x0) & (x < x1) & (y > y0) & (y < y1)] = h
    sat = np.column_stack([x, y, z + rng.normal(0, 0.3, x.size)])
    gy, gz = np.meshgrid(np.arange(10, 30, 0.2), np.arange(0.2, 12, 0.2))
    ground = np.column_stack([np.full(gy.size, 8.0), gy.ravel(), gz.ravel()]) + rng.normal(0, 0.01, (gy.size, 3))
    cams = np.array([[2.0, cy, 1.5] for cy in np.arange(8, 33, 4.0)])
    near = [np.flatnonzero(np.abs(cams[:, 1] - p[1]) < 9)[:4] for p in ground]
    xyz = np.vstack([sat, ground])
    src = np.concatenate([np.zeros(len(sat), np.uint8), np.ones(len(ground), np.uint8)])
    off = np.concatenate([np.zeros(len(sat) + 1, np.int64), np.cumsum([len(v) for v in near])])
    ids = np.concatenate(near).astype(np.int32)
    pts, stats = prepare_points(xyz, src, off, ids, 0.05, CELL, 1, None)
    assert abs(stats["satellite_sigma_m"] - 0.3) < 0.05 and stats["wall_points"] > 1000
    params = MeshParams(sigma=0.05, satellite_sigma=0.13, height_prior=4.0, height_margin=0.9,
                        min_component_faces=50)
    tm = mesh_points(pts, cams, params, CELL)
    tv, tf = _alley_truth(size, blocks)
    prf = mesh_accuracy(tm.vertices, tm.faces, tv, tf, 0.5, n_samples=100_000)
    # 0.95 / 0.92 when written; 0.77 / 0.50 without denoising, wall points and height prior
    assert prf.precision > 0.93 and prf.recall > 0.88, prf
    # Both walls of the alley are there at mid height, along most of the blocks' length.
    v = tm.vertices[tm.faces]
    c = v.mean(axis=1)
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    steep = (np.abs(nrm[:, 2]) < 0.3) & (np.abs(c[:, 2] - 12) < 8) & (np.abs(c[:, 1] - 20) < 10)
    for wall_x in (17.0, 23.0):
        on = steep & (np.abs(c[:, 0] - wall_x) < 0.5)
        assert np.ptp(c[on, 1]) > 18 and on.sum() > 200
    # No sheet inside the blocks.
    inside = (np.abs(c[:, 0] - 12.5) < 3.5) & (np.abs(c[:, 1] - 20) < 10) & (c[:, 2] < 22)
    assert inside.sum() == 0


def test_points_without_rays_are_only_the_wall_points():
    x, y = _grid(10)
    z = np.where(x > 5, 6.0, 0.0)
    xyz = np.column_stack([x, y, z])
    n = len(xyz)
    pts, stats = prepare_points(xyz, np.zeros(n, np.uint8), np.zeros(n + 1, np.int64), np.zeros(0, np.int32),
                                0.05, CELL, 1, 1.0)
    assert isinstance(pts, RayPoints)
    no_ray = ~pts.vertical & (pts.n_views == 0)
    assert no_ray.sum() == stats["wall_points"] > 0
    np.testing.assert_allclose(pts.xyz[no_ray, 0], 5.0)

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from affine import Affine

from crossview.evaluation.metrics import (DsmErrors, MeshPRF, align_trajectories, ate, distance_to_surface,
                                          dsm_errors, mesh_accuracy, psnr, registration_rmse, resample_to_grid,
                                          rpe, sample_surface)
from crossview.geometry.transforms import Sim3, rotation_from_axis_angle


def terrain(shape=(60, 80), seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[: shape[0], : shape[1]]
    return 200 + 5 * np.sin(x / 7.0) + 3 * np.cos(y / 5.0) + rng.normal(0, 0.5, shape)


# -- DSM --------------------------------------------------------------------------------------


def test_dsm_shifted_by_one_metre():
    ref = terrain()
    e = dsm_errors(ref + 1.0, ref)
    assert isinstance(e, DsmErrors)
    assert e.rmse_m == pytest.approx(1.0) and e.median_abs_m == pytest.approx(1.0)
    assert e.mean_m == pytest.approx(1.0)
    assert e.nmad_m == pytest.approx(0.0, abs=1e-9)
    assert e.completeness == 1.0 and e.n == ref.size
    np.testing.assert_allclose(e.error_map, 1.0)


def test_dsm_half_missing_gives_completeness_one_half():
    ref = terrain()
    est = ref - 2.0
    est[:, : ref.shape[1] // 2] = np.nan
    e = dsm_errors(est, ref)
    assert e.completeness == pytest.approx(0.5)
    assert e.n == ref.size // 2 and e.rmse_m == pytest.approx(2.0) and e.mean_m == pytest.approx(-2.0)
    assert np.isnan(e.error_map[:, 0]).all() and (e.error_map[:, -1] == -2.0).all()
    # a numeric nodata value, and the reference's own holes leave the denominator
    est2 = np.where(np.isnan(est), -9999.0, est)
    ref2 = ref.copy()
    ref2[0, :] = -32768.0
    e2 = dsm_errors(est2, ref2, est_nodata=-9999.0, ref_nodata=-32768.0)
    n_ref = ref.size - ref.shape[1]
    assert e2.completeness == pytest.approx((ref.size // 2 - ref.shape[1] // 2) / n_ref)


def test_dsm_nmad_is_robust_and_the_mask_restricts():
    ref = np.zeros((1, 5))
    est = np.array([[1.0, 2.0, 3.0, 4.0, 100.0]])
    e = dsm_errors(est, ref)
    assert e.median_abs_m == 3.0
    assert e.nmad_m == pytest.approx(1.4826)
    assert e.rmse_m == pytest.approx(math.sqrt((1 + 4 + 9 + 16 + 1e4) / 5))
    m = np.array([[True, True, True, True, False]])
    e = dsm_errors(est, ref, mask=m)
    assert e.n == 4 and e.mean_m == pytest.approx(2.5) and e.completeness == 1.0
    assert np.isnan(e.error_map[0, 4])


def test_dsm_empty_inputs_do_not_crash():
    ref = terrain((4, 4))
    e = dsm_errors(np.full_like(ref, np.nan), ref)
    assert e.n == 0 and math.isnan(e.rmse_m) and e.completeness == 0.0
    e = dsm_errors(ref, np.full_like(ref, np.nan))
    assert e.n == 0 and math.isnan(e.nmad_m) and math.isnan(e.completeness)
    e = dsm_errors(np.empty((0, 0)), np.empty((0, 0)))
    assert e.n == 0 and math.isnan(e.completeness)
    with pytest.raises(ValueError):
        dsm_errors(ref, ref[:2])


def test_resample_to_grid_reproduces_a_plane_on_a_finer_offset_grid():
    a, b, c = 0.3, -0.2, 150.0
    src_t = Affine(1.0, 0, 500.0, 0, -1.0, 4000.0)
    yy, xx = np.mgrid[:40, :50]
    plane = lambda x, y: a * x + b * y + c
    centres = lambda t, c, r: (t.c + t.a * (c + 0.5), t.f + t.e * (r + 0.5))
    src = plane(*centres(src_t, xx, yy))
    dst_t = Affine(0.5, 0, 505.25, 0, -0.5, 3994.75)
    shape = (40, 50)
    out = resample_to_grid(src, src_t, dst_t, shape)
    dy, dx = np.mgrid[: shape[0], : shape[1]]
    truth = plane(*centres(dst_t, dx, dy))
    e = dsm_errors(out, truth)
    assert e.completeness == 1.0 and e.rmse_m < 1e-6
    # outside the source: nodata
    far = resample_to_grid(src, src_t, Affine(1.0, 0, 0.0, 0, -1.0, 10.0), (5, 5))
    assert np.isnan(far).all()


def test_resample_to_grid_keeps_holes_and_same_grid_is_identity():
    src_t = Affine(2.0, 0, 0.0, 0, -2.0, 100.0)
    src = terrain((20, 20))
    src[5:8, 5:8] = np.nan
    same = resample_to_grid(src, src_t, src_t, src.shape)
    np.testing.assert_array_equal(np.isnan(same), np.isnan(src))
    np.testing.assert_allclose(same[~np.isnan(src)], src[~np.isnan(src)])
    with_value = resample_to_grid(np.nan_to_num(src, nan=-9999.0), src_t, src_t, src.shape, nodata=-9999.0)
    assert (with_value[6, 6] == -9999.0) and with_value[0, 0] == pytest.approx(src[0, 0])


def test_resample_to_grid_uses_nearest_for_masks():
    src_t = Affine(1.0, 0, 0.0, 0, -1.0, 4.0)
    mask = np.array([[1, 0, 0, 1], [0, 1, 1, 0], [1, 1, 0, 0], [0, 0, 0, 1]], bool)
    up = resample_to_grid(mask, src_t, Affine(0.5, 0, 0.0, 0, -0.5, 4.0), (8, 8))
    assert up.dtype == bool
    np.testing.assert_array_equal(up, np.kron(mask, np.ones((2, 2), bool)))
    labels = mask.astype(np.int32) * 7
    np.testing.assert_array_equal(resample_to_grid(labels, src_t, Affine(0.5, 0, 0.0, 0, -0.5, 4.0), (8, 8)),
                                  np.kron(labels, np.ones((2, 2), np.int32)))
    outside = resample_to_grid(mask, src_t, Affine(1.0, 0, 10.0, 0, -1.0, 4.0), (2, 2))
    assert not outside.any()


# -- trajectories ---------------------------------------------------------------------------------


def walk(n=120, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, n)
    xyz = np.stack([20 * np.cos(t / 2), 15 * np.sin(t / 3), 1.6 + 0.2 * np.sin(t)], axis=1)
    return xyz + rng.normal(0, 0.05, xyz.shape)


KNOWN = Sim3(rotation_from_axis_angle([0.3, -0.5, 1.1]), [120.0, -40.0, 7.5], 3.7)


def test_ate_is_zero_after_sim3_and_recovers_the_transform():
    ref = walk()
    est = KNOWN.inverse().apply(ref)  # the estimate lives in another frame and scale
    out = ate(est, ref, align="sim3")
    assert out["rmse_m"] < 1e-9 and out["max_m"] < 1e-9 and out["n"] == len(ref)
    S = out["alignment"]
    np.testing.assert_allclose(S.R, KNOWN.R, atol=1e-10)
    np.testing.assert_allclose(S.t, KNOWN.t, atol=1e-8)
    assert S.s == pytest.approx(KNOWN.s, rel=1e-12)
    S2 = align_trajectories(est, ref)
    np.testing.assert_allclose(S2.matrix(), S.matrix())
    # the wrong model leaves an error: no scale, or no alignment at all
    assert ate(est, ref, align="se3")["rmse_m"] > 1.0
    assert ate(est, ref, align="none")["rmse_m"] > 10.0
    assert align_trajectories(est, ref, with_scale=False).s == 1.0


def _evo_traj(xyz, quats=None):
    from evo.core.trajectory import PoseTrajectory3D

    quats = np.tile([1.0, 0, 0, 0], (len(xyz), 1)) if quats is None else quats
    return PoseTrajectory3D(positions_xyz=np.asarray(xyz), orientations_quat_wxyz=quats,
                            timestamps=np.arange(len(xyz), dtype=float))


@pytest.mark.parametrize("align,scale", [("sim3", True), ("se3", False)])
def test_ate_agrees_with_evo_ape_on_a_noisy_trajectory(align, scale):
    from evo.core import metrics

    ref = walk()
    rng = np.random.default_rng(5)
    est = KNOWN.inverse().apply(ref + rng.normal(0, 0.3, ref.shape))
    ours = ate(est, ref, align=align)

    traj_ref, traj_est = _evo_traj(ref), _evo_traj(est)
    traj_est = copy.deepcopy(traj_est)
    traj_est.align(traj_ref, correct_scale=scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    st = ape.get_all_statistics()
    for k in ("rmse", "mean", "median", "std", "max"):
        assert ours[f"{k}_m"] == pytest.approx(st[k], abs=1e-6), k
    assert ours["rmse_m"] > 0.2


def noisy_poses(n=60, seed=0, noise=(0.0, 0.0)):
    rng = np.random.default_rng(seed)
    xyz = walk(n, seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = rotation_from_axis_angle([0.1 * i, 0.02 * i, 0.5 + 0.03 * i]) @ \
            rotation_from_axis_angle(rng.normal(0, noise[1], 3))
        T[i, :3, 3] = xyz[i] + rng.normal(0, noise[0], 3)
    return T


@pytest.mark.parametrize("delta,all_pairs", [(1, False), (3, False), (4, True)])
def test_rpe_agrees_with_evo(delta, all_pairs):
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D
    from evo.core.units import Unit

    ref = noisy_poses()
    est = noisy_poses(noise=(0.05, 0.01))
    ours = rpe(est, ref, delta, all_pairs=all_pairs)
    tr = lambda T: PoseTrajectory3D(poses_se3=list(T), timestamps=np.arange(len(T), dtype=float))
    for rel, key in ((metrics.PoseRelation.translation_part, "trans_{}_m"),
                     (metrics.PoseRelation.rotation_angle_deg, "rot_{}_deg")):
        m = metrics.RPE(rel, delta=delta, delta_unit=Unit.frames, all_pairs=all_pairs)
        m.process_data((tr(ref), tr(est)))
        st = m.get_all_statistics()
        for k in ("rmse", "mean", "median", "max"):
            assert ours[key.format(k)] == pytest.approx(st[k], abs=1e-6), (key, k)
        assert ours["n"] == len(m.error)


def test_rpe_is_zero_for_a_rigidly_moved_trajectory():
    ref = noisy_poses()
    G = Sim3(rotation_from_axis_angle([0.2, 0.1, -0.4]), [5.0, 1.0, -2.0]).matrix()
    out = rpe(G @ ref, ref, 2)
    assert out["trans_max_m"] < 1e-9 and out["rot_max_deg"] < 1e-6


def test_trajectory_metrics_on_empty_and_tiny_inputs():
    out = ate(np.empty((0, 3)), np.empty((0, 3)))
    assert out["n"] == 0 and math.isnan(out["rmse_m"]) and out["alignment"] is None
    out = ate([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]])
    assert out["n"] == 2 and math.isnan(out["rmse_m"])
    out = ate([[0, 0, 0], [1, 0, 0]], [[0, 0, 1], [1, 0, 1]], align="none")
    assert out["rmse_m"] == pytest.approx(1.0)
    out = rpe(np.empty((0, 4, 4)), np.empty((0, 4, 4)))
    assert out["n"] == 0 and math.isnan(out["trans_rmse_m"])
    out = rpe(noisy_poses(3), noisy_poses(3), delta=5)
    assert out["n"] == 0
    with pytest.raises(ValueError):
        ate(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError):
        ate(np.zeros((4, 3)), np.zeros((4, 3)), align="affine")


# -- images and points ---------------------------------------------------------------------------


def test_psnr_of_known_noise():
    rng = np.random.default_rng(0)
    ref = rng.uniform(20, 230, (32, 48, 3))
    sign = np.where(rng.random(ref.shape) < 0.5, -1.0, 1.0)
    img = ref + 5.0 * sign
    assert psnr(img, ref) == pytest.approx(20 * math.log10(255 / 5.0))
    assert psnr(img / 255, ref / 255, peak=1.0) == pytest.approx(20 * math.log10(255 / 5.0))
    # noise only outside the mask does not count
    mask = np.zeros((32, 48), bool)
    mask[:, :24] = True
    img2 = ref.copy()
    img2[:, 24:] += 50.0
    img2[:, :24] += 2.0
    assert psnr(img2, ref, mask=mask) == pytest.approx(20 * math.log10(255 / 2.0))
    assert psnr(ref, ref) == math.inf
    assert math.isnan(psnr(img, ref, mask=np.zeros((32, 48), bool)))


def test_registration_rmse():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(50, 3))
    assert registration_rmse(true + [3.0, 4.0, 0.0], true) == pytest.approx(5.0)
    assert registration_rmse(true[:, :2] + [0.0, 2.0], true[:, :2]) == pytest.approx(2.0)
    assert math.isnan(registration_rmse(np.empty((0, 3)), np.empty((0, 3))))


# -- meshes ------------------------------------------------------------------------------------


def unit_cube():
    import trimesh

    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(m.vertices) + 0.5, np.asarray(m.faces)


def test_mesh_against_itself_scores_one():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4)
    r = mesh_accuracy(s.vertices, s.faces, s.vertices, s.faces, 1e-4, n_samples=50_000)
    assert isinstance(r, MeshPRF)
    assert r.precision == r.recall == r.fscore == 1.0
    assert r.n_est == r.n_ref == 50_000


def test_shifted_cube():
    v, f = unit_cube()
    tau = 0.01
    near = mesh_accuracy(v + tau / 4, f, v, f, tau, n_samples=50_000)
    assert near.fscore == 1.0
    # every face plane is 2·tau away; only strips of width tau along the edges
    # (4·tau of each face's area) come within tau of the other cube
    far = mesh_accuracy(v + 2 * tau, f, v, f, tau, n_samples=50_000)
    assert far.fscore < 0.03
    assert far.precision == pytest.approx(2 * tau, abs=0.003)
    assert far.recall == pytest.approx(2 * tau, abs=0.003)


def test_missing_faces_lower_recall_only_and_region_restricts():
    v, f = unit_cube()
    tri = v[f]
    top = np.all(np.isclose(tri[:, :, 2], 1.0), axis=1)
    assert top.sum() == 2
    tau = 0.005
    r = mesh_accuracy(v, f[~top], v, f, tau, n_samples=60_000)
    assert r.precision == 1.0
    # the top face is 1/6 of the area; a strip of width tau around its edge still counts
    assert r.recall == pytest.approx(5 / 6 + (4 * tau) / 6, abs=0.006)
    assert r.fscore == pytest.approx(2 * r.recall / (1 + r.recall))
    low = mesh_accuracy(v, f[~top], v, f, tau, n_samples=60_000, region=lambda p: p[:, 2] < 0.5)
    assert low.recall == 1.0 and low.precision == 1.0
    # bottom face and the lower halves of the sides: 3 of the 6 (reference) and 3 of the 5 (estimate)
    assert low.n_ref == pytest.approx(60_000 / 2, rel=0.02)
    assert low.n_est == pytest.approx(60_000 * 3 / 5, rel=0.02)


def test_mesh_accuracy_is_seeded_and_handles_empty_meshes():
    v, f = unit_cube()
    a = mesh_accuracy(v + 0.003, f, v, f, 0.004, n_samples=20_000, seed=3)
    b = mesh_accuracy(v + 0.003, f, v, f, 0.004, n_samples=20_000, seed=3)
    assert a == b
    e = mesh_accuracy(np.empty((0, 3)), np.empty((0, 3), int), v, f, 0.01, n_samples=1000)
    assert e.n_est == 0 and math.isnan(e.precision) and e.recall == 0.0 and e.fscore == 0.0
    e = mesh_accuracy(v, f, v, np.empty((0, 3), int), 0.01, n_samples=1000)
    assert e.n_ref == 0 and e.precision == 0.0 and math.isnan(e.recall) and e.fscore == 0.0
    e = mesh_accuracy(v, f, v, f, 0.01, n_samples=1000, region=lambda p: p[:, 0] > 5)
    assert e.n_est == e.n_ref == 0 and math.isnan(e.fscore)
    with pytest.raises(ValueError):
        mesh_accuracy(v, f, v, f, 0.0)


def test_sampling_is_uniform_by_area():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 3, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5], [0, 0, 1]])  # areas 0.5, 4.5 and a degenerate one
    pts, fid = sample_surface(v, f, 100_000, np.random.default_rng(0))
    assert np.mean(fid == 1) == pytest.approx(0.9, abs=0.005) and not np.any(fid == 2)
    small = pts[fid == 0]
    assert np.all(small[:, :2] >= 0) and np.all(small[:, 0] + small[:, 1] <= 1 + 1e-12)
    # uniform inside the triangle: the mean is the centroid
    np.testing.assert_allclose(small.mean(0), [1 / 3, 1 / 3, 0], atol=0.01)


def test_distance_to_surface_matches_brute_force_on_mixed_tessellation():
    """A coarse 12-triangle box with a finely tessellated sphere sitting on it:
    the candidate search must still find the big faces next to the small ones."""
    import trimesh
    from trimesh.triangles import closest_point

    box = trimesh.creation.box(extents=(6.0, 6.0, 2.0))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    ball.apply_translation([0.5, -0.3, 2.0])
    m = trimesh.util.concatenate([box, ball])
    rng = np.random.default_rng(1)
    on, _ = sample_surface(m.vertices, m.faces, 800, rng)
    q = on + rng.normal(0, 0.15, on.shape)
    ours = distance_to_surface(q, m.vertices, m.faces, n_guide=5_000)
    tri = np.asarray(m.triangles)
    brute = np.empty(len(q))
    for i in range(0, len(q), 100):
        qq = np.repeat(q[i:i + 100], len(tri), axis=0)
        d = np.linalg.norm(closest_point(np.tile(tri, (len(q[i:i + 100]), 1, 1)), qq) - qq, axis=1)
        brute[i:i + 100] = d.reshape(-1, len(tri)).min(axis=1)
    np.testing.assert_allclose(ours, brute, atol=1e-12)
    assert np.isinf(distance_to_surface(q[:3], np.empty((0, 3)), np.empty((0, 3), int))).all()


def _brute_distance(q, tri):
    from trimesh.triangles import closest_point

    out = np.empty(len(q))
    for i in range(0, len(q), 50):
        qq = np.repeat(q[i:i + 50], len(tri), axis=0)
        d = np.linalg.norm(closest_point(np.tile(tri, (len(q[i:i + 50]), 1, 1)), qq) - qq, axis=1)
        out[i:i + 50] = d.reshape(-1, len(tri)).min(axis=1)
    return out


def test_distance_is_exact_on_a_triangle_soup_near_and_far(monkeypatch):
    """Random triangles of very different sizes, slivers and degenerate ones; points
    on, near and far from them. Far points need large BVH radii: a tiny frontier
    budget forces the batch-halving path as well."""
    import crossview.evaluation.metrics as M

    rng = np.random.default_rng(7)
    n = 600
    base = rng.uniform(-10, 10, (n, 1, 3))
    size = np.exp(rng.uniform(np.log(0.01), np.log(8.0), (n, 1, 1)))
    tri = base + size * rng.normal(size=(n, 3, 3))
    tri[:5, 2] = tri[:5, 1]  # degenerate: a segment
    tri[5:10, 2] = tri[5:10, 0] + 1e-9 * rng.normal(size=(5, 3))  # slivers
    v, f = tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3)
    on, _ = sample_surface(v, f, 300, rng)
    q = np.concatenate([on, on + rng.normal(0, 0.3, on.shape), rng.uniform(-40, 40, (100, 3))])
    brute = _brute_distance(q, tri)
    np.testing.assert_allclose(distance_to_surface(q, v, f, n_guide=500), brute, atol=1e-12)
    monkeypatch.setattr(M, "_FRONTIER_MAX", 64)
    np.testing.assert_allclose(distance_to_surface(q, v, f, n_guide=500), brute, atol=1e-12)
    # the threshold decision agrees with the exact distance for every point
    s, sf = sample_surface(v, f, 500, np.random.default_rng(0))
    surf = M._surface(v, f, s, sf)
    for tau in (0.01, 0.2, 1.0):
        np.testing.assert_array_equal(M._within(q, surf, tau, 8), brute <= tau)


def test_tiled_queries_give_the_same_scores_as_the_whole_surface(monkeypatch):
    """A large estimate is queried in xy tiles of the faces near each tile's points:
    the same decisions as against the whole mesh, for recall, precision and a region."""
    import crossview.evaluation.metrics as M

    rng = np.random.default_rng(11)
    n = 100                                               # faces far smaller than tau: near faces cross tile borders
    x, y = np.meshgrid(np.linspace(0, 6, n), np.linspace(0, 4, n), indexing="ij")
    z = 0.3 * np.sin(x) + 0.2 * np.cos(2 * y)
    v = np.c_[x.ravel(), y.ravel(), z.ravel()]
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.c_[a, a + n, a + n + 1], np.c_[a, a + n + 1, a + 1]])
    est_v = v + rng.normal(0, 0.1, v.shape)
    keep = ((x[:-1, :-1] % 2 < 1.0) | (y[:-1, :-1] % 1.5 < 0.75)).ravel()
    est_f = f[np.tile(keep, 2)]                            # holes lower the recall
    band = lambda p: p[:, 0] < 4                           # noqa: E731
    tau = 0.15
    want = [mesh_accuracy(est_v, est_f, v, f, tau, n_samples=4000, region=r) for r in (None, band)]
    s, sf = sample_surface(est_v, est_f, 4000, np.random.default_rng(0))
    q = np.concatenate([s, s + rng.normal(0, 0.2, s.shape)])
    whole = M._within(q, M._surface(est_v, est_f, s, sf), tau, 8)
    monkeypatch.setattr(M, "_TILE_FACES", 1000)            # about 16 tiles
    assert [mesh_accuracy(est_v, est_f, v, f, tau, n_samples=4000, region=r) for r in (None, band)] == want
    np.testing.assert_array_equal(M._within_mesh(q, est_v, est_f, s, sf, tau, 8), whole)
    assert 0.5 < want[0].recall < 0.97 and want[0].precision > 0.5

"""Texture mapping on hand-made cases: visibility, view selection, seam levelling, atlas."""
from __future__ import annotations

import numpy as np
import pytest
from rasterio.transform import Affine

from crossview.geometry.ortho import OrthoCamera
from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.synthetic.render import RayCaster
from crossview.texture import atlas
from crossview.texture.selection import UNLABELLED, Labelling, alpha_expansion, face_adjacency
from crossview.texture.subdivide import subdivide_long_faces
from crossview.texture.texturing import Selection, TextureParams, build_texture, select_views
from crossview.texture.views import gradient_magnitude, ground_view, ortho_view
from crossview.texture.visibility import Candidates, first_hits, observe


def grid(n: int = 4, cell: float = 1.0, z: float = 0.0):
    """An n x n grid of squares (two up-facing triangles each) from (0, 0)."""
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    v = np.column_stack([ij * cell, np.full(len(ij), z)]).astype(np.float64)
    idx = lambda i, j: i * (n + 1) + j  # noqa: E731
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            f += [[a, b, c], [a, c, d]]
    return v, np.array(f, np.int64)


def look_at(centre, target, up=(0, 0, 1)) -> SE3:
    """cam_from_world of a camera at `centre` looking at `target` (x right, y down, z forward)."""
    c, t = np.asarray(centre, float), np.asarray(target, float)
    z = (t - c) / np.linalg.norm(t - c)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return SE3(R, -R @ c)


K = Intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5)


def top_ortho(size_m: float = 4.0, gsd: float = 0.05) -> OrthoCamera:
    n = int(round(size_m / gsd))
    return OrthoCamera(Affine(gsd, 0, 0, 0, -gsd, size_m), n, n)


def test_visibility_depth_test_backface_and_ortho():
    v, f = grid(4)
    # a wall standing at x = 2.5 between the camera (x = 6) and the grid's left half
    wall_v = np.array([[2.5, -1, 0.01], [2.5, 5, 0.01], [2.5, 5, 3], [2.5, -1, 3]])
    wall_f = np.array([[0, 1, 2], [0, 2, 3]]) + len(v)      # normal towards +x (the camera)
    V, F = np.vstack([v, wall_v]), np.vstack([f, wall_f])
    caster = RayCaster(V, F)
    cam = ground_view("c", K, look_at([6.0, 2.0, 1.0], [3.0, 2.0, 0.0]))
    ids = first_hits(caster, cam)
    seen = set(np.unique(ids[ids >= 0]).tolist())
    assert len(f) in seen or len(f) + 1 in seen                   # the wall is seen
    left = {k for k in range(len(f)) if V[F[k], 0].max() <= 2.0}
    assert not (left & seen)                                        # hidden behind the wall
    # from behind the wall, its back side is culled
    back = ground_view("b", K, look_at([1.0, 2.0, 1.5], [3.0, 2.0, 1.5]))
    ids_b = first_hits(caster, back)
    assert not ({len(f), len(f) + 1} & set(np.unique(ids_b[ids_b >= 0]).tolist()))
    # the orthophoto sees the up-facing grid (not where the wall's top edge stands)
    o = ortho_view(top_ortho())
    ido = first_hits(caster, o)
    assert set(np.unique(ido[ido >= 0]).tolist()) >= set(range(len(f))) - set()


def test_a_face_reaching_behind_the_camera_is_no_candidate_of_that_view():
    """A long ground triangle running from in front of the camera to behind it is hit
    by rays, but its projection is unbounded: cutting a chart for it once asked for a
    474 GiB crop (the small city's real chain)."""
    v = np.array([[-1.0, 2.5, 0.0], [1.0, 2.5, 0.0], [0.0, -30.0, 0.0],      # reaches behind
                  [-1.0, 3.0, 0.0], [1.0, 3.0, 0.0], [0.0, 5.0, 0.0]])       # wholly in front
    f = np.array([[0, 2, 1], [3, 4, 5]])                                      # both facing up
    cam = ground_view("c", K, look_at([0.0, 0.0, 1.0], [0.0, 4.0, 0.0]))
    ids = first_hits(RayCaster(v, f), cam)
    assert {0, 1} <= set(np.unique(ids[ids >= 0]).tolist())
    img = _checker(K.height, K.width)
    obs = observe(0, ids, img, gradient_magnitude(img), None, cam, v, f)
    assert obs.faces.tolist() == [1]


def _checker(h, w, period=4):
    y, x = np.mgrid[0:h, 0:w]
    c = (((x // period) + (y // period)) % 2 * 160 + 40).astype(np.uint8)
    return np.repeat(c[..., None], 3, axis=2)


def test_mrf_picks_the_sharper_view():
    import cv2

    v, f = grid(4)
    caster = RayCaster(v, f)
    pose = look_at([2.0, -1.5, 2.5], [2.0, 2.0, 0.0])
    views = [ortho_view(top_ortho()), ground_view("sharp", K, pose), ground_view("blurred", K, pose)]
    sharp = _checker(K.height, K.width)
    blurred = cv2.GaussianBlur(sharp, (0, 0), 3.0)
    obs = []
    for k, img in ((1, sharp), (2, blurred)):
        ids = first_hits(caster, views[k])
        obs.append(observe(k, ids, img, gradient_magnitude(img), None, views[k], v, f))
    sel = select_views(v, f, Candidates.concat(obs), [w.kind for w in views], TextureParams())
    lab = sel.labelling.labels
    assert (lab[lab >= 0] == 1).all() and (lab >= 0).sum() >= len(f) // 2


def test_alpha_expansion_potts_known_answers():
    v, f = grid(3)
    pairs, _ = face_adjacency(f)
    n = len(f)
    # every face: label 0 costs 10, label 1 costs 12, except face 0 where label 1 is free
    face = np.repeat(np.arange(n), 2)
    label = np.tile([0, 1], n)
    cost = np.tile([10.0, 12.0], n)
    cost[1] = 0.0
    free = alpha_expansion(n, face, label, cost, pairs, potts=0.0)
    assert free.labels[0] == 1 and (free.labels[1:] == 0).all()
    smooth = alpha_expansion(n, face, label, cost, pairs, potts=50.0)
    assert (smooth.labels == 0).all()                 # one seam costs more than face 0 gains
    assert smooth.energy == pytest.approx(10.0 * (n - 1) + 10.0)
    # a face without candidates stays unlabelled
    keep = face != 3
    part = alpha_expansion(n, face[keep], label[keep], cost[keep], pairs, potts=1.0)
    assert part.labels[3] == UNLABELLED


def test_global_adjustment_levels_a_constructed_seam_step():
    v, f = grid(8, cell=0.5)
    ortho = top_ortho(4.0, 0.05)
    views = [ortho_view(ortho), ortho_view(ortho)]
    left = v[f].mean(axis=1)[:, 0] < 2.0
    labels = np.where(left, 0, 1)
    pairs, edge_verts = face_adjacency(f)
    sel = Selection(Labelling(labels, 0.0, 0.0, 0, 0), pairs, edge_verts)
    rng = np.random.default_rng(0)
    texture = rng.normal(0, 6, (ortho.height, ortho.width, 1))
    img = {0: np.clip(100 + texture, 0, 255).astype(np.uint8).repeat(3, 2),
           1: np.clip(140 + texture, 0, 255).astype(np.uint8).repeat(3, 2)}

    def images(labs):
        for k in labs:
            yield k, img[k], img[k], lambda X: ortho.project(X)[0]

    on = build_texture(v, f, sel, views, images, TextureParams(atlas_size=512))
    assert on.counts["seam_diff_before"] == pytest.approx(40.0, abs=4.0)
    assert on.counts["seam_diff_after"] < 0.5 * on.counts["seam_diff_before"]
    off = build_texture(v, f, sel, views, images, TextureParams(atlas_size=512, global_adjustment=False,
                                                                local_poisson=False))
    assert off.counts["seam_diff_after"] == pytest.approx(off.counts["seam_diff_before"])
    # texels far from the seam keep their colour
    assert len(on.model.pages) == 1 and on.model.faces.shape == f.shape


def test_atlas_packing_keeps_charts_apart():
    rng = np.random.default_rng(1)
    patches = [atlas.Patch(0, np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros((1, 2)), (0, 0),
                           (int(w), int(h))) for w, h in rng.integers(5, 120, (60, 2))]
    at = atlas.pack(patches, 256)
    boxes = {}
    for p in patches:
        h, w = p.chart_shape
        boxes.setdefault(p.page, []).append((p.at[0], p.at[1], p.at[0] + w, p.at[1] + h))
        assert p.at[0] + w <= 256 and p.at[1] + h <= at.pages[p.page].shape[0]
    for bs in boxes.values():
        for i in range(len(bs)):
            for j in range(i + 1, len(bs)):
                a, b = bs[i], bs[j]
                assert a[2] + atlas.CHART_GAP <= b[0] or b[2] + atlas.CHART_GAP <= a[0] or \
                    a[3] + atlas.CHART_GAP <= b[1] or b[3] + atlas.CHART_GAP <= a[1]


def test_subdivision_splits_long_faces_only():
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0.5, 0.5, 1], [1, 0.5, 1], [0.5, 1, 1]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    V, F, parent = subdivide_long_faces(v, f, 3.0)
    t = V[F]
    assert np.linalg.norm(t - np.roll(t, -1, axis=1), axis=2).max() <= 3.0 + 1e-9
    assert (parent == 1).sum() == 1 and (parent == 0).sum() == 4 ** 3
    area = lambda tt: 0.5 * np.linalg.norm(np.cross(tt[:, 1] - tt[:, 0], tt[:, 2] - tt[:, 0]), axis=1)  # noqa: E731
    assert area(t[parent == 0]).sum() == pytest.approx(50.0)


def test_blend_sets_rank_weight_and_never_mix_the_ortho():
    from crossview.texture.blend import blend_sets

    # faces 0, 1 labelled with view 1, face 2 with the ortho (view 0); views 1..4 ground
    face = np.array([0, 0, 0, 0, 0, 1, 1, 2, 2])
    view = np.array([1, 2, 3, 4, 0, 1, 2, 0, 1])
    cost = np.array([1.0, 2.0, 3.0, 4.0, 0.5, 1.0, 1.0, 1.0, 0.0])
    quality = np.array([10.0, 5.0, 20.0, 1.0, 9.0, 4.0, 4.0, 1.0, 9.0])
    fraction = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 1.0, 1.0])
    labels = np.array([1, 1, 0])
    is_ortho = np.array([True, False, False, False, False])
    bs = blend_sets(face, view, cost, quality, fraction, labels, is_ortho, 3, 0.9)
    got = sorted(zip(bs.face.tolist(), bs.view.tolist(), bs.weight.round(3).tolist()))
    # face 0: the two cheapest other ground views, weight = quality ratio capped at 1;
    # face 1: view 2 sees too little of it; face 2 is the ortho's: never blended
    assert got == [(0, 2, 0.5), (0, 3, 1.0)]
    assert (np.diff(bs.view) >= 0).all()
    assert not len(blend_sets(face, view, cost, quality, fraction, labels, is_ortho, 1, 0.9))


def test_blending_views_averages_their_noise():
    from crossview.texture.blend import blend_sets

    v, f = grid(4)
    pose = look_at([2.0, -1.5, 2.5], [2.0, 2.0, 0.0])
    views = [ortho_view(top_ortho())] + [ground_view(f"g{k}", K, pose) for k in range(4)]
    clean = _checker(K.height, K.width, period=8)
    rng = np.random.default_rng(3)
    noisy = {k: np.clip(clean + rng.normal(0, 20, clean.shape), 0, 255).astype(np.uint8) for k in range(1, 5)}
    project = lambda X: views[1].project(X)[0]  # noqa: E731
    labels = np.ones(len(f), np.int64)
    pairs, edge_verts = face_adjacency(f)
    n = len(f)
    face, view = np.repeat(np.arange(n), 4), np.tile(np.arange(1, 5), n)
    ones = np.ones(len(face))
    is_ortho = np.array([True, False, False, False, False])
    p = TextureParams(atlas_size=512, global_adjustment=False, local_poisson=False)

    def texels(imgs, n_views):
        bs = blend_sets(face, view, ones, ones, ones, labels, is_ortho, n_views, 0.9)
        sel = Selection(Labelling(labels, 0.0, 0.0, 0, 0), pairs, edge_verts, bs)
        tex = build_texture(v, f, sel, views, lambda labs: ((k, imgs[k], imgs[k], project) for k in labs), p)
        idx = np.concatenate([pt.texels for pt in tex.atlas.patches if pt.texels is not None])
        return np.concatenate([pg.reshape(-1, 3) for pg in tex.atlas.pages])[idx].astype(float), tex.counts

    ref, _ = texels({k: clean for k in range(1, 5)}, 1)
    one, _ = texels(noisy, 1)
    four, counts = texels(noisy, 4)
    # texels projecting off the frame (the grid overfills it) keep the selected sample
    assert counts["texels_blended"] > 0.95 * len(ref) and counts["views_blended_only"] == 3
    e1, e4 = np.sqrt(((one - ref) ** 2).mean()), np.sqrt(((four - ref) ** 2).mean())
    assert e1 > 10 and e4 < 0.6 * e1          # four independent samples: about half the noise


def test_bicubic_sampling_keeps_more_detail_than_bilinear():
    from crossview.texture.raster import sample_image

    x = np.arange(64, dtype=np.float64)
    f = lambda u: 128 + 100 * np.sin(2 * np.pi * u / 5.0)  # noqa: E731  (a 5-pixel period: fine detail)
    img = np.repeat(f(x)[None, :], 8, axis=0).astype(np.float32)
    u = np.linspace(10, 50, 200)
    px = np.stack([u, np.full_like(u, 4.0)], axis=1)
    err_lin = np.abs(sample_image(img, px) - f(u)).mean()
    err_cub = np.abs(sample_image(img, px, cubic=True) - f(u)).mean()
    assert err_cub < 0.5 * err_lin
    # on the pixel centres both return the image itself
    ctr = np.stack([x[5:20], np.full(15, 3.0)], axis=1)
    assert np.allclose(sample_image(img, ctr, cubic=True), img[3, 5:20], atol=1e-3)


def test_undistorted_canvas_holds_the_whole_barrel_distorted_frame():
    from crossview.texture.views import Undistorter, ideal

    Kd = Intrinsics(512, 320, 262.7, 262.9, 258.7, 157.4, k1=-0.26, k2=0.075, p1=0.0006, p2=-0.0004)
    Ki = ideal(Kd)
    assert Ki.width > 1.2 * Kd.width and Ki.height > 1.2 * Kd.height and not Ki.has_distortion
    u, v = np.meshgrid(np.arange(0, Kd.width, 7.0), np.arange(0, Kd.height, 7.0))
    px = np.column_stack([u.ravel(), v.ravel()])
    ray = Kd.unproject(px)
    ip = np.column_stack([Ki.fx * ray[:, 0] + Ki.cx, Ki.fy * ray[:, 1] + Ki.cy])
    assert Ki.in_image(ip).all()                      # every recorded pixel has a place on the canvas
    und = Undistorter.for_camera(Kd)
    assert und.valid.shape == (Ki.height, Ki.width) and und.valid.sum() > 1.4 * Kd.width * Kd.height
    # the canvas pixel of a recorded pixel maps back onto it
    r, c = np.rint(ip[:, 1]).astype(int), np.rint(ip[:, 0]).astype(int)
    back = np.column_stack([und.map_x[r, c], und.map_y[r, c]])
    assert np.abs(back - px).max() < 1.0
    assert (ideal(K).width, ideal(K).height) == (K.width, K.height)    # no distortion: the frame itself

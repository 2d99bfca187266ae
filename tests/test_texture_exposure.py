"""Exposure harmonisation: per-frame gains from shared faces, face targets, and texels
brought to one level across patches from frames of different exposure."""
from __future__ import annotations

import numpy as np
import pytest

from crossview.colour import scale_8bit, srgb_decode, srgb_encode
from crossview.texture.exposure import Exposure, estimate_log_gains, harmonise, log_luminance
from crossview.texture.selection import Labelling, face_adjacency
from crossview.texture.texturing import Selection, TextureParams, build_texture
from crossview.texture.views import ground_view, ortho_view
from crossview.texture.visibility import Candidates
from test_texture_core import K, grid, look_at, top_ortho


def _drive_like(n_views=60, n_faces=3000, window=8, seed=0):
    """Faces each seen by a run of consecutive views (a drive past them); log gains a random walk."""
    rng = np.random.default_rng(seed)
    e_true = np.cumsum(rng.normal(0, 0.08, n_views))
    start = rng.integers(0, n_views - window + 1, n_faces)
    face = np.repeat(np.arange(n_faces), window)
    view = (start[:, None] + np.arange(window)).reshape(-1)
    r = rng.normal(-2.0, 0.5, n_faces)
    y = e_true[view] + r[face] + rng.normal(0, 0.02, len(face))
    return rng, e_true, face, view, y


def test_log_gains_are_recovered_through_noise_and_outliers():
    rng, e_true, face, view, y = _drive_like()
    bad = rng.random(len(y)) < 0.05              # occluders, clipped pixels
    y = y + bad * rng.choice([-0.8, 0.8], len(y))
    e = estimate_log_gains(face, view, y, np.ones(len(y)), len(e_true))
    err = (e - e.mean()) - (e_true - e_true.mean())
    assert np.abs(err).max() < 0.03
    # without the robust loss the outliers cost more
    e1 = estimate_log_gains(face, view, y, np.ones(len(y)), len(e_true), iterations=1)
    err1 = (e1 - e1.mean()) - (e_true - e_true.mean())
    assert np.sqrt((err ** 2).mean()) < 0.8 * np.sqrt((err1 ** 2).mean())


def test_a_view_sharing_no_face_has_no_gain():
    _, e_true, face, view, y = _drive_like(n_views=20, n_faces=400, window=5)
    e = estimate_log_gains(face, view, y, np.ones(len(y)), 21)
    assert np.isnan(e[20]) and np.isfinite(e[:20]).all()


def _candidates(n_faces, views, gains, radiance, pixels):
    """One observation per (face, view): the 8-bit sRGB mean colour of a grey face."""
    face = np.repeat(np.arange(n_faces), len(views))
    view = np.tile(views, n_faces)
    lin = np.asarray(gains)[np.tile(np.arange(len(views)), n_faces)] * radiance[face]
    col = np.repeat((srgb_encode(lin) * 255.0)[:, None], 3, axis=1)
    px = np.tile(pixels, n_faces).astype(float)
    return Candidates(face, view, px, np.ones(len(face)), col, np.ones(len(face)))


def test_face_targets_are_the_pixel_weighted_mean_gain_and_factors_reach_them():
    rng = np.random.default_rng(1)
    n_faces = 200
    gains = [0.5, 1.0, 2.0]
    pixels = [100, 300, 600]
    cand = _candidates(n_faces, np.array([1, 2, 3]), gains, rng.uniform(0.05, 0.3, n_faces), pixels)
    faces = np.arange(3 * n_faces).reshape(-1, 3) % (n_faces + 2)
    faces = faces[:n_faces]
    is_ground = np.array([False, True, True, True])
    ex = harmonise(cand, is_ground, faces, n_faces + 2)
    e = ex.log_gain[1:] - ex.log_gain[1:].mean()
    assert np.allclose(e, np.log(gains) - np.log(gains).mean(), atol=0.02)
    assert np.isnan(ex.log_gain[0])
    want = np.average(ex.log_gain[1:], weights=pixels)
    assert np.allclose(ex.face_target, want, atol=1e-9)
    # every observation scaled to its face's target: one linear luminance per face
    corrected = scale_8bit(cand.colour, ex.observation_factor(cand.face, cand.view))
    lum = np.exp(log_luminance(corrected)).reshape(n_faces, 3)
    assert np.allclose(lum / lum.mean(axis=1, keepdims=True), 1.0, atol=0.03)


def test_texels_of_differently_exposed_frames_meet_at_one_level():
    v, f = grid(4)
    pose = look_at([2.0, -1.5, 2.5], [2.0, 2.0, 0.0])
    views = [ortho_view(top_ortho())] + [ground_view(f"g{k}", K, pose) for k in range(2)]
    rng = np.random.default_rng(2)
    radiance = rng.uniform(0.08, 0.12, (K.height, K.width, 1)).repeat(3, axis=2)
    gains = {1: 1.0, 2: 2.0}
    imgs = {k: np.clip(srgb_encode(radiance * g) * 255 + 0.5, 0, 255).astype(np.uint8) for k, g in gains.items()}
    project = lambda X: views[1].project(X)[0]  # noqa: E731
    left = v[f].mean(axis=1)[:, 0] < 2.0
    labels = np.where(left, 1, 2)
    pairs, edge_verts = face_adjacency(f)
    sel = Selection(Labelling(labels, 0.0, 0.0, 0, 0), pairs, edge_verts)
    p = TextureParams(atlas_size=512, global_adjustment=False, local_poisson=False, blend_views=1)
    target = 0.5 * np.log(2.0)
    ex = Exposure(np.array([np.nan, 0.0, np.log(2.0)]), np.full(len(f), target), np.full(len(v), target))

    def texture(exposure):
        tex = build_texture(v, f, sel, views, lambda labs: ((k, imgs[k], imgs[k], project) for k in labs), p,
                            exposure)
        pages = np.concatenate([pg.reshape(-1, 3) for pg in tex.atlas.pages])
        level = {pt.label: srgb_decode(pages[pt.texels].astype(float) / 255).mean()
                 for pt in tex.atlas.patches if pt.texels is not None and len(pt.texels)}
        return tex.counts["seam_diff_before"], level

    step_raw, level_raw = texture(None)
    step, level = texture(ex)
    assert level_raw[2] / level_raw[1] == pytest.approx(2.0, rel=0.05)
    assert level[2] / level[1] == pytest.approx(1.0, abs=0.03)
    assert level[1] / level_raw[1] == pytest.approx(np.sqrt(2.0), rel=0.05)
    assert step < 0.2 * step_raw

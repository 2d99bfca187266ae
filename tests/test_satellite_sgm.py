"""Hierarchical SGM (satellite/sgm.py) and the OpenCV SGBM baseline on hand-made
stereo pairs with known disparity (convention: left x matches right x + d)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, map_coordinates

from crossview.config import SgmConfig
from crossview.satellite.sgbm_baseline import match_sgbm
from crossview.satellite.sgm import cross_check, match


def texture(h, w, seed=0, pad=0):
    """Band-limited multi-scale noise, roughly satellite-like (0..1)."""
    rng = np.random.default_rng(seed)
    t = np.zeros((h, w + 2 * pad))
    for sigma, amp in ((1.0, 1.0), (3.0, 1.5), (8.0, 2.0)):
        n = gaussian_filter(rng.standard_normal(t.shape), sigma)
        t += amp * n / n.std()
    t = (t - t.min()) / (t.max() - t.min())
    return t


def render_pair(disp_fn, h, w, seed=0, noise=0.01, gain=1.0, offset=0.0, ss=4, low_texture=None):
    """Left = nadir view of a textured surface, right = the surface seen with
    x_r = u + d(u, y), z-buffered on d (larger d = closer), gaps (walls) filled by
    stretching. Returns left, right (float32, 11-bit DN), truth disparity on the
    left grid, and the left occlusion mask."""
    pad = 128
    tex = texture(h, w, seed, pad)
    rng = np.random.default_rng(seed + 1)
    n_s = (w + 2 * pad) * ss
    u_s = (np.arange(n_s) + 0.5) / ss - 0.5 - pad
    left = np.zeros((h, w))
    right = np.zeros((h, w))
    truth = np.zeros((h, w), np.float32)
    occl = np.zeros((h, w), bool)
    centre = pad * ss + np.arange(w) * ss + ss // 2  # sample nearest each left pixel centre
    for y in range(h):
        d_s = disp_fn(u_s, np.full_like(u_s, y))
        v = map_coordinates(tex, [np.full_like(u_s, y), u_s + pad], order=3, mode="nearest")
        if low_texture is not None:
            lt = low_texture(u_s, np.full_like(u_s, y))
            v = np.where(lt, 0.6 + 0.25 * (v - 0.5), v)
        left[y] = v[pad * ss:(pad + w) * ss].reshape(w, ss).mean(1)
        xr = u_s + d_s
        b = np.floor((xr + 0.5) * ss).astype(np.int64)
        ok = (b >= 0) & (b < w * ss)
        order = np.argsort(d_s[ok], kind="stable")
        zb = np.full(w * ss, -np.inf)
        vb = np.full(w * ss, np.nan)
        zb[b[ok][order]] = d_s[ok][order]
        vb[b[ok][order]] = v[ok][order]
        hit = np.isfinite(vb)
        idx = np.arange(w * ss)
        vb[~hit] = 0.6 * np.interp(idx[~hit], idx[hit], vb[hit])
        right[y] = vb.reshape(w, ss).mean(1)
        dc = d_s[centre]
        truth[y] = dc
        bc = np.floor((u_s[centre] + dc + 0.5) * ss).astype(np.int64)
        inside = (bc >= 0) & (bc < w * ss)
        occl[y] = ~inside
        occl[y, inside] = zb[bc[inside]] > dc[inside] + 0.5
    left = 2047 * (0.1 + 0.8 * left) + rng.normal(0, noise * 2047, left.shape)
    right = gain * 2047 * (0.1 + 0.8 * right) + offset + rng.normal(0, noise * 2047, right.shape)
    return left.astype(np.float32), right.astype(np.float32), truth, occl


def city_scene(h, w, seed=0, n_boxes=40):
    """Ground plane (d -40..-15) + raised boxes with flat, shed and gable roofs (up to +60)."""
    rng = np.random.default_rng(seed)
    boxes = []
    for _ in range(n_boxes):
        bw, bh = rng.integers(30, 150, 2)
        x0, y0 = rng.integers(0, w - bw), rng.integers(0, h - bh)
        kind = rng.integers(0, 3)
        boxes.append((x0, y0, bw, bh, rng.uniform(10, 70), kind, rng.uniform(0.05, 0.25)))

    def ground(u, y):
        return -40 + 20 * u / w + 5 * y / h

    def disp(u, y):
        d = ground(u, y)
        for x0, y0, bw, bh, hgt, kind, slope in boxes:
            inb = (u >= x0) & (u < x0 + bw) & (y >= y0) & (y < y0 + bh)
            roof = ground(x0, y0) + hgt
            if kind == 1:
                roof = roof + slope * (u - x0)
            elif kind == 2:
                roof = roof + slope * (bw / 2 - np.abs(u - x0 - bw / 2))
            d = np.where(inb, np.minimum(np.maximum(d, roof), 60.0), d)
        return d

    def roofs(u, y):
        m = np.zeros(np.broadcast(u, y).shape, bool)
        for x0, y0, bw, bh, *_ in boxes[::2]:
            m |= (u >= x0) & (u < x0 + bw) & (y >= y0) & (y < y0 + bh)
        return m

    return disp, roofs


def bad_rate(disp, truth, region, thr=1.0):
    """(bad among valid, bad counting invalid as bad) inside region."""
    v = region & np.isfinite(disp)
    err = np.abs(disp - truth)
    bad_valid = float(np.mean(err[v] > thr)) if v.any() else 1.0
    bad_all = float(np.mean(~v[region] | (err[region] > thr)))
    return bad_valid, bad_all


CFG = SgmConfig()


def _interior(shape, m=8):
    r = np.zeros(shape, bool)
    r[m:-m, m:-m] = True
    return r


@pytest.mark.parametrize("shift", [7.0, -12.0])
def test_constant_shift(shift):
    h, w = 128, 160
    l, r, truth, occ = render_pair(lambda u, y: np.full_like(u, shift), h, w, seed=1)
    res = match(l, r, -20, 20, CFG)
    region = _interior((h, w), 16) & ~occ
    bv, ba = bad_rate(res.disparity, truth, region)
    assert bv < 0.01 and ba < 0.05
    assert res.disparity.dtype == np.float32 and res.cost.dtype == np.float32
    assert np.all(np.isnan(res.cost) == np.isnan(res.disparity))


def test_slanted_plane_with_gain_difference():
    h, w = 128, 192
    l, r, truth, occ = render_pair(lambda u, y: -5 + 0.08 * u + 0.03 * y, h, w, seed=2, gain=1.4, offset=-80)
    res = match(l, r, -10, 20, CFG)
    region = _interior((h, w), 16) & ~occ
    bv, ba = bad_rate(res.disparity, truth, region)
    assert bv < 0.02 and ba < 0.06


def test_step_edge_and_occluded_band():
    h, w = 128, 192
    # a raised strip: the ground just right of it is hidden in the right image
    fn = lambda u, y: np.where((u >= 60) & (u < 120), 18.0, 2.0)  # noqa: E731
    l, r, truth, occ = render_pair(fn, h, w, seed=3)
    assert occ[:, 120:134].mean() > 0.9
    res = match(l, r, -5, 25, CFG)
    region = _interior((h, w), 16) & ~occ
    bv, ba = bad_rate(res.disparity, truth, region)
    assert bv < 0.03 and ba < 0.1
    band = res.disparity[16:-16, 122:134]
    assert np.isnan(band).mean() > 0.8  # left-right check removes the occluded band


def test_cross_check_keeps_only_disparities_the_right_matching_returns():
    left = np.full((2, 12), 3.0, np.float32)
    left[1, 4] = np.nan
    right = np.full((2, 12), -3.0, np.float32)
    right[0, 5:7] = -1.0                # pixels 2, 3 of row 0 land there and come back wrong
    right[1, 9] = np.nan                # pixel 6 of row 1 lands on no right disparity
    cross_check(left, right, 1.0)
    bad = ~np.isfinite(left)
    assert bad[0].tolist() == [False, False, True, True] + [False] * 5 + [True] * 3   # 9..11 leave the image
    assert np.flatnonzero(bad[1]).tolist() == [4, 6, 9, 10, 11]


def test_independent_left_right_check_empties_more_of_the_occlusions():
    """The second matching from the right image (the default) keeps fewer occluded
    pixels and fewer wrong ones than the check read from the left's summed volume."""
    disp_fn, roofs = city_scene(256, 320, seed=1, n_boxes=12)
    l, r, truth, occ = render_pair(disp_fn, 256, 320, seed=1, low_texture=roofs)
    region = _interior(l.shape, 16)
    out = {}
    for mode in ("volume", "independent"):
        d = match(l, r, -45, 65, CFG.model_copy(update={"lr_check": mode})).disparity
        out[mode] = (bad_rate(d, truth, region & ~occ)[0], np.isfinite(d[region & occ]).mean())
    assert CFG.lr_check == "independent"
    assert out["independent"][0] < 0.8 * out["volume"][0]
    assert out["independent"][1] < 0.6 * out["volume"][1]


def test_masks_respected():
    h, w = 96, 128
    l, r, truth, occ = render_pair(lambda u, y: np.full_like(u, 5.0), h, w, seed=4)
    ml = np.ones((h, w), bool)
    ml[:, :20] = False
    mr = np.ones((h, w), bool)
    mr[:, 100:] = False
    l[:, :20] = 0
    r[:, 100:] = 0
    res = match(l, r, -10, 10, CFG, ml, mr)
    assert np.all(np.isnan(res.disparity[:, :20]))
    d = res.disparity
    ys, xs = np.nonzero(np.isfinite(d))
    assert np.all(mr[ys, np.clip(np.round(xs + d[ys, xs]).astype(int), 0, w - 1)])
    assert np.isfinite(d[10:-10, 30:85]).mean() > 0.95
    err = np.abs(d[10:-10, 30:85] - 5)
    assert np.nanpercentile(err, 99) < 1.0 and np.nanmax(err) < 1.5


@pytest.mark.parametrize("shift", [3.25, -4.6])
def test_subpixel_accuracy(shift):
    h, w = 96, 128
    l, r, truth, _ = render_pair(lambda u, y: np.full_like(u, shift), h, w, seed=5, noise=0.003)
    res = match(l, r, -8, 8, CFG)
    d = res.disparity[12:-12, 16:-16]
    assert np.isfinite(d).mean() > 0.95
    assert abs(np.nanmedian(d) - shift) < 0.2
    assert np.nanmean(np.abs(d - shift)) < 0.2


def test_hierarchy_matches_single_level_and_is_smaller():
    h, w = 128, 256
    fn = lambda u, y: np.where((u >= 80) & (u < 170) & (y > 30) & (y < 100), 25.0, -0.05 * u)  # noqa: E731
    l, r, truth, occ = render_pair(fn, h, w, seed=6)
    full = match(l, r, -30, 40, CFG.model_copy(update={"pyramid_levels": 1}))
    hier = match(l, r, -30, 40, CFG.model_copy(update={"pyramid_levels": 3}))
    assert full.evaluations >= h * w * 60
    assert hier.evaluations < 0.5 * full.evaluations
    both = np.isfinite(full.disparity) & np.isfinite(hier.disparity)
    assert both.mean() > 0.85
    assert np.mean(np.abs(full.disparity[both] - hier.disparity[both]) < 1.0) > 0.97
    region = _interior((h, w), 16) & ~occ
    assert bad_rate(hier.disparity, truth, region)[1] < bad_rate(full.disparity, truth, region)[1] + 0.02


@pytest.mark.parametrize("shift", [6.0, -9.0])
def test_sgbm_wrapper_convention(shift):
    h, w = 96, 160
    l, r, truth, occ = render_pair(lambda u, y: np.full_like(u, shift), h, w, seed=7)
    res = match_sgbm(l, r, -15, 15, CFG)
    d = res.disparity[10:-10, 30:-30]
    assert np.isfinite(d).mean() > 0.8
    assert abs(np.nanmedian(d) - shift) < 0.5
    assert res.evaluations % (h * w * 16) == 0


def test_16_paths_and_parabola_run():
    h, w = 64, 96
    l, r, truth, occ = render_pair(lambda u, y: np.full_like(u, 4.0), h, w, seed=8)
    cfg = CFG.model_copy(update={"paths": 16, "subpixel_method": "parabola", "p2_gamma": 0.0})
    res = match(l, r, -6, 10, cfg)
    d = res.disparity[10:-10, 14:-14]
    assert np.isfinite(d).mean() > 0.9 and abs(np.nanmedian(d) - 4.0) < 0.2


@pytest.mark.slow
def test_benchmark_city_1024():
    """Throughput and bad-pixel rate of match vs OpenCV MODE_HH on a 1024^2 synthetic city
    (run: pytest -m slow -s tests/test_satellite_sgm.py)."""
    h = w = 1024
    fn, roofs = city_scene(h, w, seed=0)
    l, r, truth, occ = render_pair(fn, h, w, seed=0, gain=1.3, offset=60, noise=0.01, low_texture=roofs)
    dmin, dmax = -45.0, 65.0
    match(l[:128, :128], r[:128, :128], dmin, dmax, CFG)  # numba warm-up
    match_sgbm(l[:128, :128], r[:128, :128], dmin, dmax, CFG)
    ours = match(l, r, dmin, dmax, CFG)
    base = match_sgbm(l, r, dmin, dmax, CFG)
    region = _interior((h, w), 64) & ~occ
    both = region & np.isfinite(ours.disparity) & np.isfinite(base.disparity)
    out = {}
    for name, res in (("sgm", ours), ("sgbm", base)):
        bv, ba = bad_rate(res.disparity, truth, region)
        bb = bad_rate(res.disparity, truth, both)[0]
        mdes = res.evaluations / res.seconds / 1e6
        out[name] = (mdes, bb, bv, ba)
        print(f"{name}: {res.evaluations/1e6:.1f} M evals, {res.seconds:.2f} s, {mdes:.1f} Mde/s, "
              f"bad(both valid) {bb:.4f}, bad(own valid) {bv:.4f}, bad(incl. invalid) {ba:.4f}")
    print(f"throughput ratio sgm / sgbm: {out['sgm'][0] / out['sgbm'][0]:.2f} (issue target >= 2), "
          f"time ratio sgbm / sgm: {base.seconds / ours.seconds:.2f}")
    assert ours.evaluations < 0.5 * base.evaluations
    assert out["sgm"][1] < out["sgbm"][1] and out["sgm"][3] <= out["sgbm"][3] + 0.002

"""Road-against-orthophoto plan correction (registration/road_match.py) on a hand-made
scene with a known answer: a textured flat road, frames rendered from it by a pinhole
camera driving an L-shaped path, and the cameras handed over shifted."""
import numpy as np
import pytest
from affine import Affine

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3
from crossview.registration import road_match as rm

CELL = 0.5
ORIGIN = Affine(CELL, 0, 1000.0, 0, -CELL, 2000.0)     # east 1000..1200, north 1800..2000


def _texture(seed=0, n=400):
    import cv2

    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (0, 0), 1.5)
    return (100 + 40 * t / t.std()).astype(np.float64)


def _camera(C, heading, pitch_deg=12.0) -> SE3:
    th = np.radians(pitch_deg)
    z = np.array([np.cos(heading) * np.cos(th), np.sin(heading) * np.cos(th), -np.sin(th)])
    x = np.array([np.sin(heading), -np.cos(heading), 0.0])
    y = np.cross(z, x)
    R_wc = np.c_[x, y, z]
    return SE3(R_wc.T, -R_wc.T @ np.asarray(C, float))


def _render(ortho, K: Intrinsics, cam: SE3):
    """The flat road z = 0 seen by the camera, sampled from the orthophoto."""
    import cv2

    u, v = np.meshgrid(np.arange(K.width, dtype=float), np.arange(K.height, dtype=float))
    rays = np.c_[(u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy, np.ones(u.size)] @ cam.R
    C = cam.center
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -C[2] / rays[:, 2]
    X = C + lam[:, None] * rays
    col = (X[:, 0] - ORIGIN.c) / CELL - 0.5
    row = (X[:, 1] - ORIGIN.f) / -CELL - 0.5
    bad = ~(lam > 0)
    col[bad] = row[bad] = -10
    img = cv2.remap(ortho.astype(np.float32), col.reshape(u.shape).astype(np.float32),
                    row.reshape(u.shape).astype(np.float32), cv2.INTER_LINEAR, borderValue=0)
    return img


def _drive():
    """An L: 120 m east along north = 1900, then 80 m north along east = 1140."""
    pts = [(1010.0 + s, 1900.0, 2.0, 0.0) for s in np.arange(0, 130, 1.0)]
    pts += [(1140.0, 1900.0 + s, 2.0, np.pi / 2) for s in np.arange(1, 80, 1.0)]
    return [_camera(p[:3], p[3]) for p in pts]


K = Intrinsics(320, 240, 200.0, 200.0, 159.5, 119.5)


@pytest.fixture(scope="module")
def scene():
    ortho = _texture()
    truth = _drive()
    frames = [_render(ortho, K, c) for c in truth]
    return ortho, truth, frames


def _shifted(cams, d):
    return rm.moved(cams, np.tile(np.asarray(d, float), (len(cams), 1)))


def test_a_shifted_drive_is_moved_back(scene):
    ortho, truth, frames = scene
    shift = np.array([1.3, -0.9])
    cams = _shifted(truth, shift)
    assert np.allclose(cams[0].center[:2] - truth[0].center[:2], shift)
    p = rm.RoadParams(window_m=60, step_m=30, min_cells=500)
    res = rm.match_road(lambda: enumerate(frames), cams, K, ortho, ORIGIN, lambda e, n: np.full(len(e), np.nan), [p])
    assert len(res.windows) >= 3
    # every stretch sees the shift; the blended correction undoes it to a fraction of a cell
    err = shift + res.correction_en
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.2
    # a second, shorter pass starts from the corrected poses and has little left to do
    two = rm.match_road(lambda: enumerate(frames), cams, K, ortho, ORIGIN, lambda e, n: np.full(len(e), np.nan),
                        [p, rm.RoadParams(window_m=40, step_m=20, search_m=1.5, min_cells=500)])
    err2 = shift + two.correction_en
    assert np.sqrt(np.mean(np.sum(err2 ** 2, axis=1))) < 0.2
    assert two.tried > res.tried


def test_a_road_uniform_along_itself_fixes_only_the_cross_track_position(scene):
    _, truth, _ = scene
    rows = np.arange(400)[:, None]
    stripes = np.repeat(100 + 40 * np.sin(rows / 2.3) * np.cos(rows / 7.1), 400, axis=1)
    east_leg = truth[:120]                      # the first leg runs east: the stripes run along it
    frames = [_render(stripes, K, c) for c in east_leg]
    res = rm.match_road(lambda: enumerate(frames), _shifted(east_leg, (1.0, -0.8)), K, stripes, ORIGIN,
                        lambda e, n: np.full(len(e), np.nan), [rm.RoadParams(window_m=60, step_m=30, min_cells=500)])
    assert res.windows
    assert all(w.info[1, 1] > 100 * w.info[0, 0] for w in res.windows)
    c = res.correction_en
    assert np.all(np.abs(c[:, 1] - 0.8) < 0.15)       # north: undone
    assert np.all(np.abs(c[:, 0]) < 0.1)              # east: no evidence, left as it was


def test_no_texture_leaves_the_registration_alone(scene):
    _, truth, _ = scene
    flat = [np.full((K.height, K.width), 120, np.float32) for _ in truth]
    res = rm.match_road(lambda: enumerate(flat), _shifted(truth, (1.0, 1.0)), K, np.full((400, 400), 120.0), ORIGIN,
                        lambda e, n: np.full(len(e), np.nan), [rm.RoadParams(window_m=60, step_m=30, min_cells=500)])
    assert res.windows == []
    assert np.all(res.correction_en == 0)


def test_buildings_in_the_dsm_are_not_road(scene):
    ortho, truth, frames = scene
    cam = truth[10]
    flat, _ = rm.road_samples(frames[10], K, cam, ORIGIN, ortho.shape, lambda e, n: np.full(len(e), np.nan),
                              rm.RoadParams())
    high, _ = rm.road_samples(frames[10], K, cam, ORIGIN, ortho.shape, lambda e, n: np.full(len(e), 10.0),
                              rm.RoadParams())
    assert len(flat) > 100 and len(high) == 0


def test_blend_without_windows_is_zero_and_windows_cover_the_path():
    s = np.linspace(0, 230, 200)
    assert np.all(rm.blend_corrections(s, [], rm.RoadParams()) == 0)
    wins = rm.windows_along(s, rm.RoadParams(window_m=100, step_m=50))
    assert [round(c) for c, _ in wins] == [50, 100, 150, 200]
    assert all(np.all((s[sel] >= c - 50) & (s[sel] < c + 50)) for c, sel in wins)
    one = rm.windows_along(s[:10], rm.RoadParams(window_m=100))
    assert len(one) == 1 and len(one[0][1]) == 10


def test_road_heights_put_the_cameras_above_the_road_under_them():
    from crossview.geometry.path_warp import arc_length
    from crossview.registration.vertical import road_height_offsets

    # a street rising 2 m over 200 m, a tree over it at 100-104 m, holes under some cameras
    T = Affine(0.5, 0, 0.0, 0, -0.5, 20.0)
    cols = np.arange(400)
    dsm = np.tile(100.0 + 0.01 * (cols + 0.5) * 0.5, (40, 1))
    dsm[:, 200:208] += 6.0
    dsm[:, 300:330] = np.nan
    e = np.arange(2.0, 198.0, 0.5)
    road = 100.0 + 0.01 * e
    drift = 0.8 * np.sin(e / 60.0) - 0.5                 # what the registration left in the heights
    centres = np.c_[e, np.full(len(e), 10.0), road + 2.0 + drift]
    fit = road_height_offsets(centres, arc_length(centres[:, :2]), dsm, T, 2.0, sigma_m=10.0)
    err = centres[:, 2] + fit.offset - (road + 2.0)
    assert np.sqrt(np.mean(err ** 2)) < 0.05
    assert np.abs(err).max() < 0.15                      # under the tree and over the hole too
    with pytest.raises(ValueError):
        road_height_offsets(centres, arc_length(centres[:, :2]), np.full_like(dsm, np.nan), T, 2.0, sigma_m=10.0)

"""Local exhaustive search (seed 3.3.2) and the global MRF (seed 3.3.3)."""
import numpy as np
from affine import Affine

from crossview.geometry.transforms import Sim2
from crossview.registration import global_mrf as gm
from crossview.registration import local_search as ls

GSD = 0.5
X0, Y0 = 400000.0, 3000200.0          # a 200 m x 200 m map


def _rect_mask(rects):
    rows, cols = np.mgrid[0:400, 0:400]
    x, y = X0 + (cols + 0.5) * GSD, Y0 - (rows + 0.5) * GSD
    m = np.zeros(x.shape, bool)
    for (x0, y0, x1, y1) in rects:
        m |= (x > X0 + x0) & (x < X0 + x1) & (y < Y0 - y0) & (y > Y0 - y1)
    return m


RECTS = [(20, 20, 60, 45), (90, 30, 120, 90), (30, 110, 70, 130), (140, 120, 180, 170), (60, 150, 100, 185)]
ANNEX = (82, 55, 91, 65)              # a bump on the west wall of RECTS[1]: no rectangle symmetry


def _map():
    from crossview.registration.overview_buildings import segments_from_mask

    o = segments_from_mask(_rect_mask(RECTS + [ANNEX]), Affine(GSD, 0, X0, 0, -GSD, Y0))
    return o, ls.distance_map(o.boundary, Affine(GSD, 0, X0, 0, -GSD, Y0))


def _facade(rect, sides, step=0.5):
    """Map points along some sides of a footprint (what a ground camera sees)."""
    x0, y0, x1, y1 = rect
    X0m, X1m, Ytop, Ybot = X0 + x0, X0 + x1, Y0 - y0, Y0 - y1
    out = []
    if "s" in sides:
        xs = np.arange(X0m, X1m, step)
        out.append(np.c_[xs, np.full(len(xs), Ybot)])
    if "w" in sides:
        ys = np.arange(Ybot, Ytop, step)
        out.append(np.c_[np.full(len(ys), X0m), ys])
    if "n" in sides:
        xs = np.arange(X0m, X1m, step)
        out.append(np.c_[xs, np.full(len(xs), Ytop)])
    return np.vstack(out)


def test_local_search_recovers_a_known_sim2():
    o, dm = _map()
    truth = Sim2(1.0, np.radians(47.3), np.array([X0 + 13.0, Y0 - 170.0]))    # ground -> map
    rng = np.random.default_rng(0)
    o_, _ = _map()
    k = o_.labels[round(60 / GSD), round(105 / GSD)]          # a pixel inside RECTS[1]
    b = o_.boundary_xy[o_.boundary_label == k]
    # the south and west walls with the annex, as a camera passing that corner sees them
    facade_map = b[(b[:, 0] < X0 + 95) | (b[:, 1] < Y0 - 85)] + rng.normal(0, 0.05, (1, 2))
    ground = truth.inverse()(facade_map)
    hyp, stats = ls.search([ground], ground.mean(0)[None], dm, o.bboxes, rotation_step_deg=3.0, group_size=10,
                           radius_m=50.0, max_mean_error_m=2.0)
    assert stats.evaluated == o.count * 120
    assert len(hyp) > 0
    best = int(np.argmin(hyp.radius_error_m))
    T = ls.refine_sim2(ground, hyp.transform(best), dm)
    err = np.sqrt(np.mean(np.sum((T(ground) - facade_map) ** 2, axis=1)))     # RMS over the façade
    assert err < 0.2
    assert np.degrees(T.angle_to(truth)) < 1.0


def test_local_search_rejects_a_segment_far_from_any_boundary():
    o, dm = _map()
    ring = np.c_[np.cos(np.linspace(0, 6, 80)), np.sin(np.linspace(0, 6, 80))] * 6.0    # a roundabout, not a wall
    hyp, _ = ls.search([ring], ring.mean(0)[None], dm, o.bboxes, rotation_step_deg=3.0, group_size=10,
                       radius_m=50.0, max_mean_error_m=0.3)
    assert len(hyp) == 0


def test_gps_prior_confines_an_ambiguous_wall_to_where_the_fix_puts_it():
    """One straight wall fits the side of any building at many rotations; a position
    fix within a few metres leaves only the hypotheses near it."""
    o, dm = _map()
    truth = Sim2(1.0, np.radians(20.0), np.array([X0 + 40.0, Y0 - 45.0]))
    wall = _facade(RECTS[0], "s")[10:50]                   # 20 m of the south wall of RECTS[0]
    ground = truth.inverse()(wall)
    c = ground.mean(0)[None]
    kw = dict(rotation_step_deg=3.0, group_size=10, radius_m=50.0, max_mean_error_m=1.0)
    free, free_stats = ls.search([ground], c, dm, o.bboxes, **kw)
    prior = ls.SearchPrior(truth(c) + np.array([[3.0, -2.0]]), truth.theta + np.radians(4.0), 8.0, np.radians(10.0))
    near, near_stats = ls.search([ground], c, dm, o.bboxes, prior=prior, **kw)
    far = np.linalg.norm(free.t - truth(c), axis=1) > 10.0
    assert far.any()                                       # without the fix: other walls fit too
    assert 0 < len(near) and near_stats.evaluated < free_stats.evaluated / 5
    assert (np.linalg.norm(near.t - prior.centroids, axis=1) <= 8.0).all()
    turn = np.abs((near.theta - prior.theta + np.pi) % (2 * np.pi) - np.pi)
    assert (turn <= np.radians(10.0) + np.radians(1.5)).all()
    best = int(np.argmin(near.radius_error_m))
    T = ls.refine_sim2(ground, near.transform(best), dm)
    assert np.abs(T(ground) - wall)[:, 1].max() < 0.3     # on the wall (it may slide along it)


def _labels_for(truths, extra):
    th = [t.theta for t in truths] + [t.theta for t in extra]
    b = [t.t for t in truths] + [t.t for t in extra]
    return gm.Labels(np.array(th), np.array(b))


def test_mrf_smoothness_corrects_a_wrong_best_local_hypothesis():
    """A chain of five façades along a street; the middle one sees a straight wall that
    also fits a wrong building better. Data alone picks the wrong one; the MRF does not."""
    rng = np.random.default_rng(4)
    truth = Sim2(1.0, np.radians(20.0), np.array([X0 + 100.0, Y0 - 100.0]))
    segs_map = [_facade(RECTS[k], "s") + rng.normal(0, 0.05, (1, 2)) for k in (0, 1, 2, 3, 4)]
    segs = [truth.inverse()(s) for s in segs_map]
    cents = np.array([s.mean(0) for s in segs])
    n = len(segs)
    # labels 0..4: near-truth transforms (small drift); label 5: wrong pose for segment 2
    near = [Sim2(1.0, truth.theta + np.radians(0.3 * k), truth.t + np.array([0.05 * k, 0.0])) for k in range(n)]
    wrong = Sim2(1.0, truth.theta + np.radians(90), truth.t + np.array([30.0, -20.0]))
    labels = _labels_for(near, [wrong])
    groups, edges = gm.adjacency(cents, 3)
    D = gm.data_term(segs, groups, labels, dm_of_map(), 1.0)
    D[2, 5] = D[2].min() - 5.0          # the wrong hypothesis is segment 2's best on data alone
    assert np.argmin(D[2]) == 5
    p = gm.MrfParams()
    h = p.h_fraction * sum(len(s) for s in segs)
    mid = 0.5 * (cents[edges[:, 0]] + cents[edges[:, 1]])
    assign, e = gm.alpha_expansion(D, edges, mid, labels, h, p)
    assert assign[2] != 5
    for k in range(n):
        err = np.linalg.norm(labels.apply(assign[k], segs[k]) - segs_map[k], axis=1).mean()
        assert err < 0.5
    assert e <= gm.energy(np.argmin(D, axis=1), D, edges, mid, labels, h, p)


def dm_of_map():
    return _map()[1]


def test_smoothness_follows_eq3_eq4():
    labels = gm.Labels(np.radians([0.0, 5.0, 30.0]), np.zeros((3, 2)))
    p = gm.MrfParams()
    h = 7.0
    mid = np.zeros((3, 2))
    v = gm.smoothness(labels, np.array([0, 0, 0]), np.array([0, 1, 2]), mid, h, p)
    assert v[0] == 0.0                                   # same label
    assert v[1] == 2 * h                                 # similar: p1 = 2h
    assert np.isclose(v[2], 30 / 10 * h)                 # p2 = (dtheta/theta_th + dt/t_th) h


def test_side_check_rejects_the_wall_across_the_street():
    """A wall seen from the street fits the parallel wall across it just as well in
    the distance map; only the side its cameras are on tells them apart."""
    from crossview.registration.overview_buildings import segments_from_mask

    tf = Affine(GSD, 0, X0, 0, -GSD, Y0)
    mask = _rect_mask([(20, 20, 80, 45), (20, 57, 80, 90)])   # a 12 m street between y = 45 and 57
    o = segments_from_mask(mask, tf)
    dm = ls.distance_map(o.boundary, tf)
    xs = np.arange(X0 + 30, X0 + 70, 0.5)
    wall = np.c_[xs, np.full(len(xs), Y0 - 45.0)]            # south wall of the northern block
    cams = np.c_[xs[::8], np.full(len(xs[::8]), Y0 - 51.0)]   # seen from mid-street
    sides = ls.street_sides([wall], [cams])
    assert sides[0] @ np.array([0.0, -1.0]) > 0.99            # pointing to the street (south)
    c = wall.mean(0)
    hyp = ls.Hypotheses(np.array([0, 0]), np.array([0, 0]), np.zeros(2), np.array([c, c + [0.0, -12.0]]),
                        np.array([c, c]), np.zeros(2), np.zeros(2))
    assert np.abs(dm.lookup(hyp.transform(1)(wall))).max() < 0.6   # the wrong one fits the boundary too
    agree = ls.side_agreement(hyp, [wall], sides, o.labels > 0, tf, offset_m=2.0)
    assert agree[0] > 0.9 and agree[1] < 0.1

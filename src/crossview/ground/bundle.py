"""Bundle adjustment of a segment map with pycolmap (Ceres underneath): a local
window of keyframes (the keyframes that also see its points held fixed) or the
whole map, with self-calibration of focal, principal point and k1 k2 p1 p2
(COLMAP's OPENCV model, one camera) and a robust loss.

`adjust` = `prepare` (copy the problem out of the map as plain arrays) + `solve`
(pycolmap, touching nothing else: it may run in a worker process) + `apply` (write
the solution back, drop the outlying observations)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.geometry.pinhole import Intrinsics, to_colmap_pixels
from crossview.geometry.transforms import SE3
from crossview.ground.slam_map import SlamMap

_LOSS = {"cauchy": "CAUCHY", "huber": "HUBER", "soft_l1": "SOFT_L1", "trivial": "TRIVIAL"}


@dataclass
class BAResult:
    K: Intrinsics
    observations: int
    removed: int
    initial_cost: float
    final_cost: float


@dataclass
class Problem:
    """A BA problem as plain arrays, copied out of the map: it can be solved in another
    process (`solve`) while tracking goes on, and written back later (`apply`)."""
    K: Intrinsics
    model: str
    used: np.ndarray            # keyframes in the problem
    variable: np.ndarray        # ... of which these are adjusted
    R: np.ndarray               # (len(used), 3, 3) cam_from_world
    t: np.ndarray               # (len(used), 3)
    keypoints: list             # per used keyframe, its keypoints (COLMAP pixels)
    pids: np.ndarray            # map points in the problem
    xyz: np.ndarray
    obs_point: np.ndarray       # per observation: index into pids, keyframe, keypoint row
    obs_kf: np.ndarray
    obs_row: np.ndarray
    fix_two_cams: bool
    refine: tuple[bool, bool, bool]    # focal, principal point, distortion
    loss: str
    loss_scale_px: float
    max_iterations: int
    outlier_px: float | None
    priors: dict[int, np.ndarray] | None
    prior_sigma_m: float


@dataclass
class Solution:
    K: Intrinsics
    R: list                     # per variable keyframe
    t: list
    xyz: np.ndarray             # per problem point
    initial_cost: float
    final_cost: float


def adjust(smap: SlamMap, K: Intrinsics, variable: list[int], **kw) -> BAResult:
    """Adjust the keyframes `variable` and every point they see (see `prepare`)."""
    problem = prepare(smap, K, variable, **kw)
    if problem is None:
        return BAResult(K, 0, 0, 0.0, 0.0)
    return apply(smap, problem, solve(problem))


def prepare(smap: SlamMap, K: Intrinsics, variable: list[int], *, fixed: list[int] | None = None,
            refine_focal: bool = True, refine_pp: bool = True, refine_dist: bool = True,
            loss: str = "cauchy", loss_scale_px: float = 1.0, max_iterations: int = 30,
            outlier_px: float | None = 4.0, min_obs: int = 2, model: str = "RADIAL",
            priors: dict[int, np.ndarray] | None = None, prior_sigma_m: float = 5.0) -> Problem | None:
    """The problem of adjusting the keyframes `variable` and every point they see; the
    other keyframes observing those points enter fixed (plus `fixed`). `apply` then
    updates smap and drops the observations reprojecting beyond `outlier_px` (None:
    keeps them all). `priors` (keyframe -> camera centre, e.g. GPS) add a position prior
    of `prior_sigma_m` with a robust loss, and then fix the gauge instead of two cameras.
    None when there is too little to adjust."""
    variable = sorted(set(variable))
    obs = smap.obs
    pids = smap.points_of(variable)
    if len(pids):
        pids = pids[np.fromiter((len(obs[p]) for p in pids.tolist()), np.int64, len(pids)) >= max(2, min_obs)]
    P, Kf, Rows = smap.observations(pids)
    kf_set = set(variable)
    # every keyframe seeing an adjusted point is in the problem: the others held fixed
    fixed_set = (set(fixed or []) | set(np.unique(Kf).tolist())) - kf_set
    used = sorted(kf_set | fixed_set)
    if len(pids) < 10 or len(used) < 2:
        return None
    kfs = [smap.keyframes[k] for k in used]
    priors = {k: np.asarray(v, np.float64) for k, v in priors.items() if k in kf_set} if priors else None
    use_priors = bool(priors) and len(priors) >= 3
    return Problem(
        K, model, np.array(used), np.array(variable), np.array([kf.pose.R for kf in kfs]),
        np.array([kf.pose.t for kf in kfs]), [to_colmap_pixels(kf.kp) for kf in kfs], pids,
        smap.xyz[pids].copy(), np.searchsorted(pids, P), Kf, Rows,
        fix_two_cams=not fixed_set and not use_priors, refine=(refine_focal, refine_pp, refine_dist),
        loss=loss, loss_scale_px=loss_scale_px, max_iterations=max_iterations, outlier_px=outlier_px,
        priors=priors if use_priors else None, prior_sigma_m=prior_sigma_m)


def solve(problem: Problem) -> Solution:
    """Ceres through pycolmap on the problem's own copy of the map (no access to the
    map: this runs in a worker process while the tracker goes on)."""
    import pycolmap

    pr = problem
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera_for(pr.K, pr.model))
    for i, k in enumerate(pr.used.tolist()):
        im = pycolmap.Image(name=f"kf{k}", keypoints=pr.keypoints[i], camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(pr.R[i]), pr.t[i]))
    colmap_pid = np.zeros(len(pr.pids), np.int64)
    starts = np.searchsorted(pr.obs_point, np.arange(len(pr.pids) + 1))
    for i in range(len(pr.pids)):
        track = pycolmap.Track()
        for k, r in zip(pr.obs_kf[starts[i]:starts[i + 1]].tolist(), pr.obs_row[starts[i]:starts[i + 1]].tolist()):
            track.add_element(k + 1, r)
        colmap_pid[i] = rec.add_point3D(pr.xyz[i], track)

    variable = set(pr.variable.tolist())
    config = pycolmap.BundleAdjustmentConfig()
    for k in pr.used.tolist():
        config.add_image(k + 1)
        if k not in variable:
            config.set_constant_rig_from_world_pose(rec.images[k + 1].frame_id)
    if pr.fix_two_cams:
        # gauge: the first camera and the scale through the second (COLMAP's two-camera gauge)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length, options.refine_principal_point, options.refine_extra_params = pr.refine
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, _LOSS[pr.loss])
    options.ceres.loss_function_scale = pr.loss_scale_px
    options.ceres.solver_options.max_num_iterations = pr.max_iterations
    # one thread: a multi-threaded Schur elimination sums in a varying order, and the
    # tracking that follows amplifies the last bits (runs would not be reproducible)
    options.ceres.solver_options.num_threads = 1
    # COLMAP switches to iterative Schur above 1000 images; a video's map is banded (each
    # keyframe sees its neighbours), so sparse Cholesky stays cheap: 4x faster at 434
    # keyframes when forced either way, and the medium drive has 1093
    options.ceres.max_num_images_direct_sparse_cpu_solver = 100_000
    if pr.priors:
        cov = np.eye(3) * pr.prior_sigma_m ** 2
        pp = []
        for k in sorted(pr.priors):
            prior = pycolmap.PosePrior(position=pr.priors[k], position_covariance=cov,
                                       coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
            prior.corr_data_id = rec.images[k + 1].data_id
            pp.append(prior)
        prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
        # a fix metres off (multipath) must not bend the map: Cauchy beyond ~2.8 sigma
        prior_options.ceres.prior_position_loss_function_type = pycolmap.LossFunctionType.CAUCHY
        ba = pycolmap.create_pose_prior_bundle_adjuster(options, prior_options, config, pp, rec)
    else:
        ba = pycolmap.create_default_bundle_adjuster(options, config, rec)
    summary = ba.solve()

    K_new = Intrinsics.from_pycolmap(rec.cameras[1]) if any(pr.refine) else pr.K
    poses = [rec.images[k + 1].cam_from_world() for k in pr.variable.tolist()]
    cost = summary.ceres_summary if hasattr(summary, "ceres_summary") else summary
    # the rotations as Eigen gives them (column-major): matrix products on them round
    # differently from C-ordered copies, and the tracking amplifies the last bits
    return Solution(K_new, [p.rotation.matrix() for p in poses], [np.asarray(p.translation) for p in poses],
                    np.array([rec.points3D[int(c)].xyz for c in colmap_pid]),
                    float(getattr(cost, "initial_cost", 0.0)), float(getattr(cost, "final_cost", 0.0)))


def apply(smap: SlamMap, problem: Problem, sol: Solution) -> BAResult:
    """Write a solution back into the map, then drop its outlying observations."""
    for k, R, t in zip(problem.variable.tolist(), sol.R, sol.t):
        smap.keyframes[k].pose = SE3(R, t)
    smap.xyz[problem.pids] = sol.xyz
    removed = 0 if problem.outlier_px is None else remove_outliers(smap, sol.K, problem.pids.tolist(),
                                                                   problem.outlier_px)
    return BAResult(sol.K, len(problem.obs_point), removed, sol.initial_cost, sol.final_cost)


def camera_for(K: Intrinsics, model: str):
    """RADIAL (one focal, k1 k2) while tracking: fx and fy drift apart when refined
    separately on a short, mostly forward-moving map; OPENCV for the final BA."""
    import pycolmap

    if model == "OPENCV":
        return K.to_pycolmap(camera_id=1)
    f = 0.5 * (K.fx + K.fy)
    return pycolmap.Camera(model="RADIAL", width=K.width, height=K.height,
                           params=[f, K.cx + 0.5, K.cy + 0.5, K.k1, K.k2], camera_id=1)


def remove_outliers(smap: SlamMap, K: Intrinsics, pids: list[int], max_px: float) -> int:
    """Drop observations reprojecting farther than max_px; points left with < 2 die."""
    if not pids:
        return 0
    P, Kf, R = smap.observations(pids)
    err = np.full(len(P), np.inf)
    order = np.argsort(Kf, kind="stable")          # per keyframe, in observation order
    kfs, starts = np.unique(Kf[order], return_index=True)
    for k, sel in zip(kfs.tolist(), np.split(order, starts[1:])):
        kf = smap.keyframes[k]
        Xc = kf.pose.apply(smap.xyz[P[sel]])
        ok = Xc[:, 2] > 1e-6
        px = K.project_cam(Xc[ok])
        err[sel[ok]] = np.linalg.norm(px - kf.kp[R[sel[ok]]], axis=1)
    bad = np.flatnonzero(~(err <= max_px))
    for i in bad.tolist():
        if smap.alive[P[i]]:
            smap.remove_observation(int(P[i]), int(Kf[i]))
    return len(bad)

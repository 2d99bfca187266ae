"""Bundle adjustment of a segment map with pycolmap (Ceres underneath): a local
window of keyframes (the keyframes that also see its points held fixed) or the
whole map, with self-calibration of focal, principal point and k1 k2 p1 p2
(COLMAP's OPENCV model, one camera) and a robust loss."""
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


def adjust(smap: SlamMap, K: Intrinsics, variable: list[int], *, fixed: list[int] | None = None,
           refine_focal: bool = True, refine_pp: bool = True, refine_dist: bool = True,
           loss: str = "cauchy", loss_scale_px: float = 1.0, max_iterations: int = 30,
           outlier_px: float | None = 4.0, min_obs: int = 2, model: str = "RADIAL",
           priors: dict[int, np.ndarray] | None = None, prior_sigma_m: float = 5.0) -> BAResult:
    """Adjust the keyframes `variable` and every point they see; the other keyframes
    observing those points enter fixed (plus `fixed`). Updates smap in place; then
    drops the observations reprojecting beyond `outlier_px` (None: keeps them all).
    `priors` (keyframe -> camera centre, e.g. GPS) add a position prior of
    `prior_sigma_m` with a robust loss, and then fix the gauge instead of two cameras."""
    import pycolmap

    variable = sorted(set(variable))
    obs = smap.obs
    pids = smap.points_of(variable)
    if len(pids):
        pids = pids[np.fromiter((len(obs[p]) for p in pids.tolist()), np.int64, len(pids)) >= min_obs]
    kf_set = set(variable)
    # every keyframe seeing an adjusted point is in the problem: the others held fixed
    fixed_set = (set(fixed or []) | set(np.unique(smap.observations(pids)[1]).tolist())) - kf_set
    used = sorted(kf_set | fixed_set)
    if len(pids) < 10 or len(used) < 2:
        return BAResult(K, 0, 0, 0.0, 0.0)

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera_for(K, model))
    for k in used:
        kf = smap.keyframes[k]
        im = pycolmap.Image(name=f"kf{k}", keypoints=to_colmap_pixels(kf.kp), camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(kf.pose.R), kf.pose.t))
    colmap_pid = {}
    n_obs = 0
    for p in pids.tolist():
        if len(obs[p]) < 2:
            continue
        track = pycolmap.Track()
        for k, r in obs[p].items():
            track.add_element(k + 1, r)
        colmap_pid[p] = rec.add_point3D(smap.xyz[p], track)
        n_obs += len(obs[p])

    config = pycolmap.BundleAdjustmentConfig()
    for k in used:
        config.add_image(k + 1)
    for k in fixed_set:
        config.set_constant_rig_from_world_pose(rec.images[k + 1].frame_id)
    use_priors = bool(priors) and sum(k in kf_set for k in priors) >= 3
    if not fixed_set and not use_priors:
        # gauge: the first camera and the scale through the second (COLMAP's two-camera gauge)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_principal_point = refine_pp
    options.refine_extra_params = refine_dist
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, _LOSS[loss])
    options.ceres.loss_function_scale = loss_scale_px
    options.ceres.solver_options.max_num_iterations = max_iterations
    options.ceres.solver_options.num_threads = 1
    # COLMAP switches to iterative Schur above 1000 images; a video's map is banded (each
    # keyframe sees its neighbours), so sparse Cholesky stays cheap: 4x faster at 434
    # keyframes when forced either way, and the medium drive has 1093
    options.ceres.max_num_images_direct_sparse_cpu_solver = 100_000
    if use_priors:
        cov = np.eye(3) * prior_sigma_m ** 2
        pp = []
        for k in sorted(kf_set & set(priors)):
            prior = pycolmap.PosePrior(position=np.asarray(priors[k], np.float64), position_covariance=cov,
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

    K_new = Intrinsics.from_pycolmap(rec.cameras[1]) if (refine_focal or refine_pp or refine_dist) else K
    for k in kf_set:
        pose = rec.images[k + 1].cam_from_world()
        smap.keyframes[k].pose = SE3(pose.rotation.matrix(), np.asarray(pose.translation))
    for p, cp in colmap_pid.items():
        smap.xyz[p] = rec.points3D[cp].xyz
    removed = 0 if outlier_px is None else remove_outliers(smap, K_new, list(colmap_pid), outlier_px)
    cost = summary.ceres_summary if hasattr(summary, "ceres_summary") else summary
    return BAResult(K_new, n_obs, removed, float(getattr(cost, "initial_cost", 0.0)),
                    float(getattr(cost, "final_cost", 0.0)))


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

"""Pose-refinement bundle adjustment (seed 3.3.4).

The per-camera targets (ground poses carried by the blended transforms) are not
mutually consistent with the images: the blend bends the trajectory. A bundle
adjustment over the sparse model's 2D-3D observations, with every camera's
centre pulled to its target by a position prior (pycolmap's pose-prior bundle
adjuster), restores the epipolar consistency while staying on the registration.
A model without observations has nothing to adjust; the caller is told why.
Only the images that observe points enter (the ground model's keyframes): a
video's other frames carry a pose and no keypoints, so in the adjustment they
would be six free parameters held by a position prior alone (their rotation
undetermined), and 3,276 of them on the medium drive switched Ceres to its
iterative solver and kept the stage busy for over ten minutes. The caller moves
them with their nearest adjusted frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossview.geometry.transforms import SE3, Sim3, pose_under


@dataclass(frozen=True)
class RefineResult:
    poses: dict[int, SE3] | None      # image id -> refined cam_from_world, None when skipped
    reason: str                       # why it was skipped, or a one-line summary
    observations: int


def refine(sparse: Path, image_transforms: dict[int, Sim3], sigma_m: float,
           max_iterations: int = 15) -> RefineResult:
    """image_transforms: per COLMAP image id, the Sim3 taking the ground frame to UTM.

    15 iterations: on the medium city's real chain they reach the cost 50 reach
    (9.37e5, both stopping on the iteration limit) with the same cameras, in 28 s
    instead of 70-80."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    n_obs = sum(len(p.track.elements) for p in rec.points3D.values())
    if n_obs == 0:
        return RefineResult(None, "the sparse model has no 2D-3D observations (cameras only)", 0)
    missing = [iid for iid in rec.images if iid not in image_transforms]
    for iid in missing:
        rec.deregister_image(iid)
    for pid, p in list(rec.points3D.items()):
        els = [e for e in p.track.elements if e.image_id in image_transforms]
        if len(els) < 2:
            rec.delete_point3D(pid)
            continue
        # a point moves with the first image observing it, as the dense points do
        p.xyz = image_transforms[min(e.image_id for e in els)].apply(np.asarray(p.xyz)[None])[0]
    priors = []
    cov = np.eye(3) * sigma_m ** 2
    observing = set()
    for p in rec.points3D.values():
        observing.update(e.image_id for e in p.track.elements)
    for iid, im in rec.images.items():
        if not im.has_pose or iid not in observing:
            continue
        pose = im.cam_from_world()
        target = pose_under(SE3(pose.rotation.matrix(), np.asarray(pose.translation)), image_transforms[iid])
        rec.frames[im.frame_id].set_cam_from_world(im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(target.R),
                                                                                   target.t))
        prior = pycolmap.PosePrior(position=target.center, position_covariance=cov,
                                   coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
        prior.corr_data_id = im.data_id
        priors.append(prior)
    n_obs = sum(len(p.track.elements) for p in rec.points3D.values())
    if n_obs == 0 or len(priors) < 3:
        return RefineResult(None, "too few observations or cameras left inside the registered part", n_obs)
    config = pycolmap.BundleAdjustmentConfig()
    for iid, im in rec.images.items():
        if im.has_pose and iid in observing:
            config.add_image(iid)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    if hasattr(options, "ceres") and hasattr(options.ceres, "solver_options"):
        options.ceres.solver_options.max_num_iterations = max_iterations
        # one thread: Ceres' threaded Schur elimination sums in a varying order, and a
        # last-bit change of a pose moves a point across a LAS quantum and the mesh after it
        options.ceres.solver_options.num_threads = 1
    if hasattr(options, "ceres") and hasattr(options.ceres, "max_num_images_direct_sparse_cpu_solver"):
        # a video's model is banded: sparse Cholesky stays cheap past COLMAP's 1000-image switch
        options.ceres.max_num_images_direct_sparse_cpu_solver = 100_000
    prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
    ba = pycolmap.create_pose_prior_bundle_adjuster(options, prior_options, config, priors, rec)
    summary = ba.solve()
    poses = {}
    for iid, im in rec.images.items():
        if im.has_pose and iid in observing:
            p = im.cam_from_world()
            poses[int(iid)] = SE3(p.rotation.matrix(), np.asarray(p.translation))
    cost = summary.ceres_summary
    return RefineResult(poses, f"pose-prior BA over {n_obs} observations: {summary.termination_type.name}, "
                               f"cost {cost.initial_cost:.3g} -> {cost.final_cost:.3g}", n_obs)

"""Two-view and resection geometry with OpenCV: essential-matrix initialization,
triangulation with cheirality / parallax / reprojection checks, PnP-RANSAC and a
motion-only refinement (Levenberg-Marquardt on the inliers)."""
from __future__ import annotations

import cv2
import numpy as np

from crossview.geometry.pinhole import Intrinsics
from crossview.geometry.transforms import SE3


def normalized(K: Intrinsics, px: np.ndarray) -> np.ndarray:
    return K.unproject(px)[:, :2]


def triangulate(K: Intrinsics, pa: SE3, pb: SE3, px_a: np.ndarray, px_b: np.ndarray, *,
                max_px: float = 2.0, min_parallax_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """-> (points (n, 3), ok mask)."""
    if len(px_a) == 0:
        return np.zeros((0, 3)), np.zeros(0, bool)
    xa, xb = normalized(K, px_a), normalized(K, px_b)
    Pa = np.hstack([pa.R, pa.t[:, None]])
    Pb = np.hstack([pb.R, pb.t[:, None]])
    Xh = cv2.triangulatePoints(Pa, Pb, xa.T.astype(np.float64), xb.T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (Xh[:3] / Xh[3]).T
    ok = np.isfinite(X).all(axis=1)
    X[~ok] = 0
    Xa, Xb = pa.apply(X), pb.apply(X)
    ok &= (Xa[:, 2] > 0) & (Xb[:, 2] > 0)
    ra = X - pa.center
    rb = X - pb.center
    cosang = (ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1) + 1e-12)
    ok &= cosang < np.cos(np.radians(min_parallax_deg))
    with np.errstate(invalid="ignore"):
        ea = np.linalg.norm(K.project_cam(Xa) - px_a, axis=1)
        eb = np.linalg.norm(K.project_cam(Xb) - px_b, axis=1)
    ok &= (ea < max_px) & (eb < max_px)
    return X, ok


def initialize(K: Intrinsics, px_a: np.ndarray, px_b: np.ndarray, *, ransac_px: float, min_parallax_deg: float,
               point_min_parallax_deg: float) -> tuple[SE3, np.ndarray, np.ndarray] | None:
    """Relative pose of b (a = identity) and triangulated points from matches;
    None when the geometry is too weak (too few inliers, median ray angle under
    `min_parallax_deg`). Points are kept down to `point_min_parallax_deg`: a higher gate
    on each point keeps the ones whose noise widened their angle, too near."""
    if len(px_a) < 50:
        return None
    xa, xb = normalized(K, px_a), normalized(K, px_b)
    thr = ransac_px / K.fx
    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
    if E is None or E.shape != (3, 3):
        return None
    n_in, R, t, mask2 = cv2.recoverPose(E, xa, xb, np.eye(3), mask=mask.copy())
    if n_in < 50:
        return None
    pb = SE3(R, t.ravel())
    X, ok = triangulate(K, SE3(np.eye(3), np.zeros(3)), pb, px_a, px_b, max_px=2 * ransac_px,
                        min_parallax_deg=point_min_parallax_deg)
    ok &= mask2.ravel() > 0
    if ok.sum() < 40:
        return None
    ra, rb = X[ok], X[ok] - pb.center
    ang = np.degrees(np.arccos(np.clip((ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1)),
                                       -1, 1)))
    if np.median(ang) < min_parallax_deg:
        return None
    return pb, X, ok


def _rt(pose: SE3) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(pose.R)[0], pose.t.reshape(3, 1).copy()


def _pose(rvec, tvec) -> SE3:
    return SE3(cv2.Rodrigues(rvec)[0], np.asarray(tvec, np.float64).ravel())


def pnp_ransac(K: Intrinsics, X: np.ndarray, px: np.ndarray, ransac_px: float, guess: SE3 | None = None
               ) -> tuple[SE3, np.ndarray] | None:
    """-> (cam_from_world, inlier mask) or None."""
    if len(X) < 6:
        return None
    kw = {}
    if guess is not None:
        r, t = _rt(guess)
        kw = dict(rvec=r, tvec=t, useExtrinsicGuess=True)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X.astype(np.float64), px.astype(np.float64), K.K, K.dist,
                                             reprojectionError=ransac_px, iterationsCount=100, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP if guess is None else cv2.SOLVEPNP_ITERATIVE,
                                             **kw)
    if not ok or inl is None or len(inl) < 6:
        return None
    mask = np.zeros(len(X), bool)
    mask[inl.ravel()] = True
    return _pose(rvec, tvec), mask


def refine_pose(K: Intrinsics, X: np.ndarray, px: np.ndarray, pose: SE3, max_px: float, rounds: int = 2
                ) -> tuple[SE3, np.ndarray]:
    """Motion-only refinement with re-selection of the inliers between rounds."""
    mask = np.ones(len(X), bool)
    for _ in range(rounds):
        err = reproj(K, pose, X, px)
        mask = err < max_px
        if mask.sum() < 6:
            break
        r, t = _rt(pose)
        r, t = cv2.solvePnPRefineLM(X[mask].astype(np.float64), px[mask].astype(np.float64), K.K, K.dist, r, t)
        pose = _pose(r, t)
    err = reproj(K, pose, X, px)
    return pose, err < max_px


def reproj(K: Intrinsics, pose: SE3, X: np.ndarray, px: np.ndarray) -> np.ndarray:
    Xc = pose.apply(X)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.linalg.norm(K.project_cam(Xc) - px, axis=1)
    e[~(Xc[:, 2] > 1e-6)] = np.inf
    e[~np.isfinite(e)] = np.inf
    return e


def rotation_ransac(ra: np.ndarray, rb: np.ndarray, max_angle: float, iters: int = 200, seed: int = 0
                    ) -> np.ndarray | None:
    """Rotation R with rb ~ R ra from ray pairs (n, 3), RANSAC on pairs + Kabsch on the inliers.
    The hypotheses are solved and scored as one batch (every frame runs this: 8 -> 1.7 ms
    per call at 60 iterations), drawn and ranked as one at a time would be."""
    ra = ra / np.linalg.norm(ra, axis=1, keepdims=True)
    rb = rb / np.linalg.norm(rb, axis=1, keepdims=True)
    if len(ra) < 2:
        return None
    rng = np.random.default_rng(seed)
    pairs = np.array([rng.choice(len(ra), 2, replace=False) for _ in range(iters)])
    R = _kabsch_batch(ra[pairs], rb[pairs])
    cos_thr = np.cos(max_angle)
    counts = ((np.einsum("nj,kij->kni", ra, R) * rb[None]).sum(2) >= cos_thr).sum(1)
    best = int(np.argmax(counts))          # the first of the best, as a sequential search keeps
    if counts[best] < max(15, 0.3 * len(ra)):
        return None
    inl = ((ra @ R[best].T) * rb).sum(1) >= cos_thr
    return _kabsch(ra[inl], rb[inl])


def _kabsch_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`_kabsch` of each (m, 3) pair of point sets in (k, m, 3) stacks."""
    U, _, Vt = np.linalg.svd(np.einsum("kij,kil->kjl", b, a))
    U[:, :, 2] *= np.sign(np.linalg.det(U @ Vt))[:, None]
    return U @ Vt


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt

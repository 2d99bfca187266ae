"""Exposure harmonisation of the ground frames (not in the base method).

A video's auto-exposure changes the frames' gain as the car drives from sunlit into
shaded streets, and lags the scene. The model has one colour per surface point, while
every view that will look at it (a held-out frame, a viewer's camera placed like the
car's) sees the point with its own moment's exposure. Copying a patch from the one
frame the MRF chose keeps that frame's exposure; a façade chosen from the frame
closest to it and seen from the whole street under another exposure is off in all of
them, and patches from frames of different exposure meet at steps the seam levelling
then has to hide by moving whole patches.

So each frame's relative exposure (log gain) is estimated from the faces the frames
share: the log luminance of a face in a frame is the frame's log gain plus the face's
log radiance, solved by robust weighted least squares over all (face, frame)
observations with the faces eliminated (a views x views system). Each face then gets
a target: the mean log gain of the frames that see it, weighted by the pixels it
fills in each, which is the level minimising its squared colour error over those
frames. A texel taken from frame j is scaled in linear light by
exp(target - gain_j), the target interpolated from the vertices so that the scale is
continuous inside a patch. Patches from different frames then meet at the same level.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.colour import srgb_decode
from crossview.texture.visibility import Candidates

MIN_LEVEL, MAX_LEVEL = 8.0, 245.0   # 8-bit means beyond these: noise floor or clipping, no gain information
HUBER_LOG = 0.1                    # robust loss scale (log units: about 10 %)
MAX_FACES = 400_000                # faces used to estimate the gains (a random subset beyond this)
IRLS_ITERATIONS = 4
LUMA = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True, eq=False)
class Exposure:
    log_gain: np.ndarray         # (n_views,) relative log gain; NaN: not a ground frame or not estimated
    face_target: np.ndarray      # (n_faces,) pixel-weighted mean log gain of the frames seeing the face
    vertex_target: np.ndarray    # (n_verts,) mean of the adjacent faces' targets; NaN where none

    def applies_to(self, view: int) -> bool:
        """Whether texels of `view` are scaled (a ground frame with an estimated gain)."""
        return bool(np.isfinite(self.log_gain[view]))

    def observation_factor(self, face: np.ndarray, view: np.ndarray) -> np.ndarray:
        """Linear gain that brings (face, view) observations to the face's target (1 where unknown)."""
        d = self.face_target[face] - self.log_gain[view]
        return np.exp(np.where(np.isfinite(d), d, 0.0))

    def texel_factor(self, view: int, tri_verts: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Linear gain of texels from `view` at barycentrics `bary` of triangles `tri_verts` (n, 3)."""
        e = self.log_gain[view]
        if not np.isfinite(e):
            return np.ones(len(bary), np.float32)
        t = self.vertex_target[tri_verts]
        t = np.where(np.isfinite(t), t, e)
        return np.exp(np.einsum("nk,nk->n", bary, t) - e).astype(np.float32)


def log_luminance(colour8: np.ndarray) -> np.ndarray:
    return np.log(np.maximum(srgb_decode(np.asarray(colour8, np.float64) / 255.0) @ LUMA, 1e-6))


def estimate_log_gains(face: np.ndarray, view: np.ndarray, y: np.ndarray, w: np.ndarray, n_views: int,
                       iterations: int = IRLS_ITERATIONS) -> np.ndarray:
    """Log gain per view from y[face, view] = gain[view] + radiance[face] + noise.

    The face unknowns are eliminated: A e = b with A = diag(W^T 1) - W^T D^-1 W (a
    weighted graph Laplacian over the views, D the faces' weight sums), then Huber
    re-weighting on the residuals. Each connected group of views has mean zero;
    views without a shared face are NaN."""
    from scipy.sparse import csr_matrix, diags

    _, f = np.unique(face, return_inverse=True)
    n_f = int(f.max()) + 1 if len(f) else 0
    out = np.full(n_views, np.nan)
    if n_f == 0:
        return out
    rw = np.ones(len(y))
    for _ in range(max(1, iterations)):
        ww = w * rw
        W = csr_matrix((ww, (f, view)), shape=(n_f, n_views))
        D = np.asarray(W.sum(axis=1)).ravel()
        Y = np.bincount(f, weights=ww * y, minlength=n_f)
        inv = diags(1.0 / np.maximum(D, 1e-30))
        A = (diags(np.asarray(W.sum(axis=0)).ravel()) - W.T @ inv @ W).toarray()
        b = np.bincount(view, weights=ww * y, minlength=n_views) - W.T @ (Y / np.maximum(D, 1e-30))
        deg = np.diag(A).copy()
        linked = deg > 1e-9
        ridge = 1e-9 * max(float(deg.max()), 1.0)
        e = np.zeros(n_views)
        e[linked] = np.linalg.solve(A[np.ix_(linked, linked)] + ridge * np.eye(int(linked.sum())), b[linked])
        r_face = np.bincount(f, weights=ww * (y - e[view]), minlength=n_f) / np.maximum(D, 1e-30)
        res = np.abs(y - e[view] - r_face[f])
        rw = np.minimum(1.0, HUBER_LOG / np.maximum(res, 1e-12))
    out[linked] = e[linked]
    return out


def harmonise(cand: Candidates, is_ground_view: np.ndarray, faces: np.ndarray, n_verts: int,
              seed: int = 0) -> Exposure:
    """Gains of the ground views from their shared faces, and each face's target level."""
    n_views, n_faces = len(is_ground_view), len(faces)
    g = np.flatnonzero(is_ground_view[cand.view])
    col = cand.colour[g]
    lum8 = col @ LUMA
    usable = (lum8 >= MIN_LEVEL) & (col.max(axis=1) <= MAX_LEVEL)
    u = g[usable]
    cnt = np.bincount(cand.face[u], minlength=n_faces)
    u = u[cnt[cand.face[u]] >= 2]
    shared = np.flatnonzero(cnt >= 2)
    if len(shared) > MAX_FACES:
        pick = np.zeros(n_faces, bool)
        pick[np.random.default_rng(seed).choice(shared, MAX_FACES, replace=False)] = True
        u = u[pick[cand.face[u]]]
    px = cand.pixels[u]
    # a face's mean colour is a better measurement the more pixels it has, up to the
    # vignetting and shading differences no pixel count averages out
    w = px / (px + 50.0)
    log_gain = estimate_log_gains(cand.face[u], cand.view[u], log_luminance(cand.colour[u]), w, n_views)
    e = log_gain[cand.view[g]]
    ok = np.isfinite(e)
    gf, ge, gp = cand.face[g][ok], e[ok], cand.pixels[g][ok]
    wsum = np.bincount(gf, weights=gp, minlength=n_faces)
    face_t = np.bincount(gf, weights=gp * ge, minlength=n_faces) / np.where(wsum > 0, wsum, 1.0)
    face_t[wsum <= 0] = np.nan
    fin = np.isfinite(face_t)
    vf = faces[fin].reshape(-1)
    vsum = np.bincount(vf, weights=np.repeat(face_t[fin], 3), minlength=n_verts)
    vcnt = np.bincount(vf, minlength=n_verts)
    vert_t = np.where(vcnt > 0, vsum / np.maximum(vcnt, 1), np.nan)
    return Exposure(log_gain, face_t, vert_t)

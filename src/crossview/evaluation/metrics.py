"""Accuracy metrics. Pure functions of arrays; empty inputs give NaN (or 0) with n = 0.

DSM. Heights are compared cell by cell on one grid; `resample_to_grid` brings a
DSM from another grid onto the reference's first (GDAL's warper, so bilinear
heights respect nodata instead of smearing it in). NMAD = 1.4826 · median(|e −
median(e)|) is the robust spread (Höhle & Höhle 2009): it ignores the blunders
that dominate the RMSE of a stereo DSM.

Trajectories. Positions are aligned by Umeyama (Sim3 for monocular video, whose
scale is unknown; SE3 for metric tracks) before the absolute trajectory error;
the relative pose error follows the TUM RGB-D definition with evo's pairing, so
both match `evo_ape` / `evo_rpe` numbers.

Meshes. Precision / recall / F-score at a distance tau (Knapitsch et al. 2017,
Tanks and Temples), with exact distances from samples to the other *surface*.
Sample-to-sample distances overstate the error by the sample spacing, which at
city scale dwarfs any useful tau (measured on a 10^6-face, 600 m x 600 m
mesh at tau = 0.2 m: 16M reference samples still gave P = 0.745 against the
exact 0.783, and took 21 s). trimesh.proximity needs rtree, which crossview
does not depend on, and embree only casts rays. So each decision takes up to
three steps, cheapest first:
1. a KD-tree over guide points (face centroids and surface samples, all lying
   on the surface): a guide point within tau settles it;
2. the exact point-triangle distance to the faces of the k nearest guide points
   settles most of the rest, but can miss the closest face (about 2 % of
   decisions on that city mesh, 1 % for a mesh against itself);
3. whatever is left goes to an implicit linear BVH (faces in Morton order of
   their centroids) searched within radius tau, which is exact.
For a 10^6-face mesh against another, 200k samples each, the whole
`mesh_accuracy` takes about 8 s on 2 cores.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
from affine import Affine
from scipy.spatial import cKDTree

from crossview.geometry.transforms import Sim3, umeyama

NMAD_SCALE = 1.4826  # makes the NMAD equal the standard deviation for normal errors

# A stand-in CRS for grids that share one but did not name it: GDAL's warper
# insists on a CRS, and with identical source and target it only resamples.
_LOCAL_CRS_WKT = 'LOCAL_CS["crossview local",UNIT["metre",1]]'

_QUERY_CHUNK = 65536  # bounds the (chunk, k, 3, 3) candidate-triangle array to ~40 MB
_FRONTIER_MAX = 4_000_000  # (point, face) pairs alive in one BVH search: ~0.5 GB of temporaries
_FACE_CHUNK = 1 << 20      # faces per block where only per-face values are kept
_TILE_FACES = 2_000_000    # a larger surface is queried in xy tiles, one KD-tree and BVH per tile


def _valid(a: np.ndarray, nodata: float | None) -> np.ndarray:
    ok = np.isfinite(a)
    if nodata is not None and not math.isnan(nodata):
        ok &= a != nodata
    return ok


# -- DSM --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DsmErrors:
    """Height errors e = est − ref over the cells valid in both (and inside the mask).

    `completeness` is the share of valid reference cells inside the mask where the
    estimate is valid too; `within_1m` the share where it is valid and within 1 m
    (the satellite issue's completeness); `error_map` holds e on the grid and NaN
    where not compared.
    """

    rmse_m: float
    median_abs_m: float
    nmad_m: float
    mean_m: float
    completeness: float
    n: int
    error_map: np.ndarray
    within_1m: float = math.nan


def dsm_errors(est: np.ndarray, ref: np.ndarray, *, est_nodata: float | None = np.nan,
               ref_nodata: float | None = np.nan, mask: np.ndarray | None = None) -> DsmErrors:
    """Compare two (H, W) height grids cell by cell. Non-finite cells are nodata in
    either, whatever the nodata value; `mask` (H, W) bool restricts the comparison."""
    est = np.asarray(est, np.float64)
    ref = np.asarray(ref, np.float64)
    if est.ndim != 2 or est.shape != ref.shape:
        raise ValueError(f"est and ref must be (H, W) grids of one shape, got {est.shape} and {ref.shape}")
    inside = np.ones(ref.shape, bool) if mask is None else np.asarray(mask, bool)
    if inside.shape != ref.shape:
        raise ValueError(f"mask has shape {inside.shape}, the grids {ref.shape}")
    ref_ok = _valid(ref, ref_nodata) & inside
    both = ref_ok & _valid(est, est_nodata)
    e = est[both] - ref[both]
    error_map = np.full(ref.shape, np.nan)
    error_map[both] = e
    n_ref = int(ref_ok.sum())
    completeness = e.size / n_ref if n_ref else math.nan
    if e.size == 0:
        return DsmErrors(math.nan, math.nan, math.nan, math.nan, completeness, 0, error_map,
                         0.0 if n_ref else math.nan)
    med = np.median(e)
    return DsmErrors(float(np.sqrt(np.mean(e * e))), float(np.median(np.abs(e))),
                     float(NMAD_SCALE * np.median(np.abs(e - med))), float(e.mean()),
                     float(completeness), int(e.size), error_map, float(np.sum(np.abs(e) < 1.0) / n_ref))


def resample_to_grid(src: np.ndarray, src_transform: Affine, dst_transform: Affine,
                     dst_shape: tuple[int, int], nodata: float | None = np.nan, *,
                     resampling: str | None = None, crs: object | None = None) -> np.ndarray:
    """Resample a (H, W) grid onto another grid of the same CRS (GDAL corner-based
    affines, as in `Raster.transform`).

    Floats (heights) default to bilinear, bool and integer grids (masks, labels) to
    nearest; any `rasterio.enums.Resampling` name may be given. Float cells with no
    source data get `nodata`; bool grids come back bool with False outside the
    source; integer grids get `nodata`, or 0 when it is NaN or None. Note that GDAL
    widens the bilinear kernel when downsampling, so it averages rather than picks.
    """
    from rasterio.crs import CRS
    from rasterio.enums import Resampling
    from rasterio.warp import reproject

    src = np.asarray(src)
    if src.ndim != 2:
        raise ValueError(f"src must be a (H, W) grid, got {src.shape}")
    dst_shape = (int(dst_shape[0]), int(dst_shape[1]))
    is_bool = src.dtype == bool
    discrete = is_bool or np.issubdtype(src.dtype, np.integer)
    method = Resampling[resampling or ("nearest" if discrete else "bilinear")]
    no_value = nodata is None or math.isnan(float(nodata))
    if is_bool:
        data, src_nd, fill = src.astype(np.uint8), None, 0
    elif discrete:
        data, src_nd, fill = src, (None if no_value else nodata), (0 if no_value else nodata)
    else:
        data = src.astype(np.float64)
        src_nd = fill = np.nan if nodata is None else float(nodata)
    dst = np.full(dst_shape, fill, dtype=data.dtype)
    if dst.size and data.size:
        c = CRS.from_wkt(_LOCAL_CRS_WKT) if crs is None else CRS.from_user_input(crs)
        reproject(data, dst, src_transform=Affine(*tuple(src_transform)[:6]),
                  dst_transform=Affine(*tuple(dst_transform)[:6]), src_crs=c, dst_crs=c,
                  src_nodata=src_nd, dst_nodata=fill, resampling=method)
    return dst.astype(bool) if is_bool else dst


# -- trajectories ------------------------------------------------------------------------------


def _point_pair(a, b, dim: int | None = 3) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    d = dim or (a.shape[-1] if a.ndim == 2 else 3)
    a = a.reshape(0, d) if a.size == 0 else a
    b = b.reshape(0, d) if b.size == 0 else b
    if a.ndim != 2 or a.shape[1] != d or a.shape != b.shape:
        raise ValueError(f"expected two (n, {d}) arrays of one shape, got {a.shape} and {b.shape}")
    return a, b


def _stats(err: np.ndarray, unit: str) -> dict[str, float]:
    if err.size == 0:
        return {f"{k}_{unit}": math.nan for k in ("rmse", "mean", "median", "std", "max")}
    return {f"rmse_{unit}": float(np.sqrt(np.mean(err * err))), f"mean_{unit}": float(err.mean()),
            f"median_{unit}": float(np.median(err)), f"std_{unit}": float(err.std()),
            f"max_{unit}": float(err.max())}


def align_trajectories(est_xyz: np.ndarray, ref_xyz: np.ndarray, with_scale: bool = True) -> Sim3:
    """The transform S minimising Σ‖S(est_i) − ref_i‖² (Umeyama); an `SE3` without scale."""
    est, ref = _point_pair(est_xyz, ref_xyz)
    return umeyama(est, ref, with_scale=with_scale)


def ate(est_xyz: np.ndarray, ref_xyz: np.ndarray,
        align: Literal["sim3", "se3", "none"] = "sim3") -> dict:
    """Absolute trajectory error of corresponding positions after alignment.

    Returns rmse_m, mean_m, median_m, std_m, max_m of ‖S(est_i) − ref_i‖, n and
    `alignment` (the Sim3 S, identity for 'none'). Fewer than 3 positions cannot
    be aligned: the errors are NaN and `alignment` None.
    """
    if align not in ("sim3", "se3", "none"):
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    est, ref = _point_pair(est_xyz, ref_xyz)
    n = len(est)
    if n == 0 or (align != "none" and n < 3):
        return {**_stats(np.empty(0), "m"), "n": n, "alignment": None}
    S = Sim3.identity() if align == "none" else umeyama(est, ref, with_scale=align == "sim3")
    err = np.linalg.norm(S.apply(est) - ref, axis=1)
    return {**_stats(err, "m"), "n": n, "alignment": S}


def _poses(p) -> np.ndarray:
    p = np.asarray(p, np.float64)
    p = p.reshape(0, 4, 4) if p.size == 0 else p
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (n, 4, 4) matrices, got {p.shape}")
    return p


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle of (n, 3, 3) rotations; atan2 keeps precision near 0 where arccos loses it."""
    s = 0.5 * np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                                       R[:, 1, 0] - R[:, 0, 1]], axis=1), axis=1)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    return np.arctan2(s, c)


def rpe(est_poses: np.ndarray, ref_poses: np.ndarray, delta: int = 1, *, all_pairs: bool = False) -> dict:
    """Relative pose error over index steps of `delta` (TUM RGB-D, evo's conventions).

    Poses are (n, 4, 4) world_from_body matrices, as in evo and TUM files; a
    crossview camera pose (cam_from_world `SE3`) enters as `pose.inverse().matrix()`.
    E_i = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j) with Q the reference, P the estimate and
    j = i + delta; pairs are consecutive (i = 0, delta, 2·delta, …) like evo's
    default, or every i with `all_pairs`. Returns trans_{rmse,mean,median,std,max}_m,
    rot_{…}_deg and n, the number of pairs.
    """
    if int(delta) < 1:
        raise ValueError("delta must be >= 1")
    delta = int(delta)
    P, Q = _poses(est_poses), _poses(ref_poses)
    if P.shape != Q.shape:
        raise ValueError(f"est and ref have {len(P)} and {len(Q)} poses")
    i = np.arange(len(P) - delta) if all_pairs else np.arange(0, len(P), delta)[:-1]
    i = i[i + delta < len(P)]
    j = i + delta
    Q_rel = _rigid_inverse(Q[i]) @ Q[j]
    P_rel = _rigid_inverse(P[i]) @ P[j]
    E = _rigid_inverse(Q_rel) @ P_rel
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(_rotation_angle(E[:, :3, :3]))
    return {**{f"trans_{k}": v for k, v in _stats(trans, "m").items()},
            **{f"rot_{k}": v for k, v in _stats(rot, "deg").items()}, "n": int(len(i))}


# -- images and points ---------------------------------------------------------------------------


def psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None, peak: float = 255.0) -> float:
    """10·log10(peak² / MSE) over all channels of the (masked) pixels; inf if identical.

    `mask` covers the leading dimensions, e.g. (H, W) for (H, W, 3) images.
    """
    img = np.asarray(img, np.float64)
    ref = np.asarray(ref, np.float64)
    if img.shape != ref.shape:
        raise ValueError(f"images differ in shape: {img.shape} and {ref.shape}")
    sq = (img - ref) ** 2
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != img.shape[:m.ndim]:
            raise ValueError(f"mask shape {m.shape} does not cover image shape {img.shape}")
        sq = sq[m]
    if sq.size == 0:
        return math.nan
    mse = float(sq.mean())
    return math.inf if mse == 0 else float(10.0 * np.log10(peak * peak / mse))


def registration_rmse(est_xyz: np.ndarray, true_xyz: np.ndarray) -> float:
    """RMS Euclidean distance between corresponding points ((n, d), any d); NaN if empty."""
    est, true = _point_pair(est_xyz, true_xyz, dim=None)
    if len(est) == 0:
        return math.nan
    return float(np.sqrt(np.mean(np.sum((est - true) ** 2, axis=1))))


# -- meshes ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MeshPRF:
    """Shares of samples within `tau` of the other surface; n_* count the samples used.

    precision is NaN without estimate samples, recall NaN without reference
    samples; F is 0 when either share is 0 (an empty reconstruction scores 0).
    """

    precision: float
    recall: float
    fscore: float
    tau: float
    n_est: int
    n_ref: int


def _mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    v = v.reshape(0, 3) if v.size == 0 else v
    f = f.reshape(0, 3) if f.size == 0 else f
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (V, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices outside 0..{len(v) - 1}")
    return v, f.astype(np.int64, copy=False)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """`n` points uniform by area on a triangle mesh, and the face of each."""
    v, f = _mesh_arrays(vertices, faces)
    area = np.empty(len(f))
    for a in range(0, len(f), _FACE_CHUNK):      # a city mesh's (F, 3, 3) corners would be gigabytes
        tri = v[f[a:a + _FACE_CHUNK]]
        area[a:a + _FACE_CHUNK] = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if n <= 0 or not len(f) or not area.sum() > 0:
        return np.empty((0, 3)), np.empty(0, np.int64)
    cdf = np.cumsum(area)
    # side='right' never lands on a zero-area face (its cdf step is empty)
    fid = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(f) - 1)
    u, w = rng.random((2, n))
    flip = u + w > 1.0
    u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
    t = v[f[fid]]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0])
    return pts, fid


def _part1by2(x: np.ndarray) -> np.ndarray:
    """Spread the low 10 bits of x to every third bit (for 30-bit Morton codes)."""
    x = x.astype(np.uint64) & np.uint64(0x3FF)
    for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


@dataclass(frozen=True, eq=False)
class _Bvh:
    """Implicit linear BVH: faces in Morton order of their centroids, grouped in
    leaves of `leaf` faces, with a complete binary tree of boxes over the leaves.

    `levels[l]` holds the (lo, hi) boxes of the 2**l nodes at depth l; node n's
    children are 2n and 2n + 1 one level down. Leaves past the last face have
    empty boxes (lo = +inf, hi = -inf), which no distance test passes.
    """

    triangles: np.ndarray  # (F, 3, 3), Morton-ordered, padded to a whole number of leaves
    levels: tuple[tuple[np.ndarray, np.ndarray], ...]
    leaf: int
    tri_lo: np.ndarray  # (F, 3) per-triangle boxes and planes: cheap lower bounds
    tri_hi: np.ndarray  # that spare most exact point-triangle tests in a leaf
    normal: np.ndarray  # (F, 3) unit normals, zero for degenerate and sliver triangles
    offset: np.ndarray  # (F,) normal · first vertex


def _bvh(tri: np.ndarray, leaf: int = 8) -> _Bvh:
    c = tri.mean(axis=1)
    lo, hi = c.min(axis=0), c.max(axis=0)
    g = np.floor((c - lo) / np.maximum(hi - lo, 1e-300) * 1023.0)
    code = _part1by2(g[:, 0]) | (_part1by2(g[:, 1]) << np.uint64(1)) | (_part1by2(g[:, 2]) << np.uint64(2))
    order = np.argsort(code, kind="stable")
    n_leaf = -(-len(tri) // leaf)
    order = np.concatenate([order, np.full(n_leaf * leaf - len(order), order[-1])])
    t = tri[order]
    box_lo = t.min(axis=1).reshape(n_leaf, leaf, 3).min(axis=1)
    box_hi = t.max(axis=1).reshape(n_leaf, leaf, 3).max(axis=1)
    depth = int(np.ceil(np.log2(n_leaf))) if n_leaf > 1 else 0
    pad = 2 ** depth - n_leaf
    box_lo = np.concatenate([box_lo, np.full((pad, 3), np.inf)])
    box_hi = np.concatenate([box_hi, np.full((pad, 3), -np.inf)])
    levels = [(box_lo, box_hi)]
    while len(levels[-1][0]) > 1:
        l, h = levels[-1]
        levels.append((np.minimum(l[0::2], l[1::2]), np.maximum(h[0::2], h[1::2])))
    nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    edge2 = np.max(np.sum((t - np.roll(t, 1, axis=1)) ** 2, axis=2), axis=1, keepdims=True)
    # A sliver's computed normal is off by ~1e-16·edge²/area radians; below this
    # shape ratio its plane could wrongly exclude it, so it gets no plane test.
    nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 1e-6 * edge2)
    return _Bvh(t, tuple(reversed(levels)), leaf, t.min(axis=1), t.max(axis=1), nrm,
                np.einsum("ij,ij->i", nrm, t[:, 0]))


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.sqrt(np.einsum("ij,ij->i", gap, gap))


def _point_triangle_distance(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    from trimesh.triangles import closest_point

    return np.linalg.norm(closest_point(tri, p) - p, axis=1)


def _bvh_min_distance(points: np.ndarray, bvh: _Bvh, radius: np.ndarray) -> np.ndarray:
    """Distance to the nearest face per point if it is within the point's radius,
    else inf: a subtree whose box is farther than the radius holds no such face,
    so the search stays small when the radius is. Halves the batch and starts
    again when the frontier outgrows `_FRONTIER_MAX` (large radii)."""
    q = np.arange(len(points))
    node = np.zeros(len(points), np.int64)
    for depth, (lo, hi) in enumerate(bvh.levels):
        if depth:
            q = np.repeat(q, 2)
            node = 2 * np.repeat(node, 2) + np.tile([0, 1], len(node))
        keep = _box_distance(points[q], lo[node], hi[node]) <= radius[q]
        q, node = q[keep], node[keep]
        if len(q) * bvh.leaf > _FRONTIER_MAX and len(points) > 1:
            h = len(points) // 2
            return np.concatenate([_bvh_min_distance(points[:h], bvh, radius[:h]),
                                   _bvh_min_distance(points[h:], bvh, radius[h:])])
    face = (node[:, None] * bvh.leaf + np.arange(bvh.leaf)).ravel()
    q = np.repeat(q, bvh.leaf)
    p = points[q]
    plane = np.abs(np.einsum("ij,ij->i", bvh.normal[face], p) - bvh.offset[face])
    keep = (plane <= radius[q]) & (_box_distance(p, bvh.tri_lo[face], bvh.tri_hi[face]) <= radius[q])
    q, face = q[keep], face[keep]
    out = np.full(len(points), np.inf)
    np.minimum.at(out, q, _point_triangle_distance(bvh.triangles[face], points[q]))
    return out


@dataclass(frozen=True, eq=False)
class _Surface:
    """A mesh prepared for distance queries. The KD-tree over guide points (face
    centroids, then surface samples) gives a cheap, usually tight upper bound;
    the BVH makes the answer exact."""

    triangles: np.ndarray  # (F, 3, 3) in the mesh's face order
    tree: cKDTree | None
    guide_face: np.ndarray
    bvh: _Bvh | None


def _surface(v: np.ndarray, f: np.ndarray, samples: np.ndarray, sample_faces: np.ndarray) -> _Surface:
    tri = v[f]
    if not len(f):
        return _Surface(tri, None, np.empty(0, np.int64), None)
    guide = np.concatenate([tri.mean(axis=1), samples])
    gface = np.concatenate([np.arange(len(f)), sample_faces])
    return _Surface(tri, cKDTree(guide), gface, _bvh(tri))


def _guide_neighbours(points: np.ndarray, surf: _Surface, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances (m, k') and indices of the k nearest guide points."""
    kk = min(k, surf.tree.n)
    d, idx = surf.tree.query(points, k=kk, workers=-1)
    return d.reshape(len(points), kk), idx.reshape(len(points), kk)


def _candidate_distance(points: np.ndarray, surf: _Surface, idx: np.ndarray) -> np.ndarray:
    """Exact distance to the nearest of the faces that own the guide points `idx`
    (m, k'): an upper bound on the distance to the surface, usually equal to it."""
    m, kk = idx.shape
    tri = surf.triangles[surf.guide_face[idx.ravel()]]
    return _point_triangle_distance(tri, np.repeat(points, kk, axis=0)).reshape(m, kk).min(axis=1)


def distance_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
                        k: int = 8, n_guide: int | None = None, seed: int = 0) -> np.ndarray:
    """Exact distance from (m, 3) points to a triangle mesh (inf if it has no faces).

    The faces of the k nearest guide points (centroids plus `n_guide` area samples,
    default max(F, 200k)) bound the distance; the BVH search within that bound
    finds anything nearer. Cost grows with the distance, so far points are slow.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    v, f = _mesh_arrays(vertices, faces)
    if not len(f):
        return np.full(len(pts), np.inf)
    s, sf = sample_surface(v, f, max(len(f), 200_000) if n_guide is None else n_guide,
                           np.random.default_rng(seed))
    surf = _surface(v, f, s, sf)
    out = np.empty(len(pts))
    for a in range(0, len(pts), _QUERY_CHUNK):
        chunk = pts[a:a + _QUERY_CHUNK]
        ub = _candidate_distance(chunk, surf, _guide_neighbours(chunk, surf, k)[1])
        out[a:a + _QUERY_CHUNK] = np.minimum(ub, _bvh_min_distance(chunk, surf.bvh, ub))
    return out


def _within(points: np.ndarray, surf: _Surface, tau: float, k: int) -> np.ndarray:
    """Whether each point is within tau of the surface, exactly.

    A guide point within tau decides at once (it lies on the surface); otherwise
    the candidate faces may; the rest go to the BVH with radius tau, which keeps
    its search small."""
    ok = np.zeros(len(points), bool)
    if not len(points) or surf.tree is None:
        return ok
    for a in range(0, len(points), _QUERY_CHUNK):
        chunk = points[a:a + _QUERY_CHUNK]
        d, idx = _guide_neighbours(chunk, surf, k)
        near = d[:, 0] <= tau
        todo = np.flatnonzero(~near)
        if len(todo):
            hit = _candidate_distance(chunk[todo], surf, idx[todo]) <= tau
            near[todo[hit]] = True
            todo = todo[~hit]
        if len(todo):
            near[todo] = _bvh_min_distance(chunk[todo], surf.bvh, np.full(len(todo), tau)) <= tau
        ok[a:a + _QUERY_CHUNK] = near
    return ok


def _face_xy_bounds(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.empty((len(f), 2)), np.empty((len(f), 2))
    for a in range(0, len(f), _FACE_CHUNK):
        xy = v[f[a:a + _FACE_CHUNK], :2]
        lo[a:a + _FACE_CHUNK], hi[a:a + _FACE_CHUNK] = xy.min(axis=1), xy.max(axis=1)
    return lo, hi


def _within_mesh(points: np.ndarray, v: np.ndarray, f: np.ndarray, samples: np.ndarray,
                 sample_faces: np.ndarray, tau: float, k: int) -> np.ndarray:
    """`_within` against the mesh (v, f) with its guide samples, in xy tiles when it is large.

    A face within tau of a point has its xy box within tau of the point, so a tile
    needs only the faces whose box meets its points' box grown by tau, and the answer
    is the same as against the whole mesh; the tile's structures stay a few hundred
    MB where a city mesh's whole BVH and KD-tree were over 10 GB.
    """
    if len(f) <= _TILE_FACES or not len(points):
        return _within(points, _surface(v, f, samples, sample_faces), tau, k)
    lo, hi = _face_xy_bounds(v, f)
    xy = points[:, :2]
    plo, span = xy.min(axis=0), np.ptp(xy, axis=0)
    n_side = max(1, int(np.ceil(np.sqrt(len(f) / _TILE_FACES))))
    cell = np.floor((xy - plo) / np.maximum(span / n_side, 1e-9)).clip(0, n_side - 1).astype(np.int64)
    tile = cell[:, 0] * n_side + cell[:, 1]
    ok = np.zeros(len(points), bool)
    for t in np.unique(tile):
        idx = np.flatnonzero(tile == t)
        blo, bhi = xy[idx].min(axis=0) - tau, xy[idx].max(axis=0) + tau
        near = ((lo[:, 0] <= bhi[0]) & (hi[:, 0] >= blo[0]) & (lo[:, 1] <= bhi[1]) & (hi[:, 1] >= blo[1]))
        if not near.any():
            continue
        renum = np.cumsum(near) - 1
        guide = near[sample_faces]
        surf = _surface(v, f[near], samples[guide], renum[sample_faces[guide]])
        ok[idx] = _within(points[idx], surf, tau, k)
    return ok


def mesh_accuracy(est_vertices: np.ndarray, est_faces: np.ndarray, ref_vertices: np.ndarray,
                  ref_faces: np.ndarray, tau: float, *, n_samples: int = 200_000, seed: int = 0,
                  region: Callable[[np.ndarray], np.ndarray] | None = None, k: int = 8) -> MeshPRF:
    """Precision, recall and F-score of a mesh against a reference mesh at distance `tau`.

    `n_samples` area-uniform samples are drawn on each surface (seeded); `region`
    maps (m, 3) points to a bool mask and keeps only the samples inside it (drawn
    before the cut, so fewer remain), while distances are still taken to the whole
    other surface so the region's border does not count as missing geometry.
    """
    tau = float(tau)
    if not (tau > 0 and math.isfinite(tau)):
        raise ValueError(f"tau must be a positive distance, got {tau}")
    ve, fe = _mesh_arrays(est_vertices, est_faces)
    vr, fr = _mesh_arrays(ref_vertices, ref_faces)
    rng = np.random.default_rng(seed)
    se, sfe = sample_surface(ve, fe, int(n_samples), rng)
    sr, sfr = sample_surface(vr, fr, int(n_samples), rng)
    # Each surface's guide points are all its samples, the ones the region cuts too.
    qe, qr = se, sr
    if region is not None:
        qe, qr = se[_region_mask(region, se)], sr[_region_mask(region, sr)]
    p = float(_within_mesh(qe, vr, fr, sr, sfr, tau, k).mean()) if len(qe) else math.nan
    r = float(_within_mesh(qr, ve, fe, se, sfe, tau, k).mean()) if len(qr) else math.nan
    f = 0.0 if (p == 0 or r == 0) else 2 * p * r / (p + r)
    return MeshPRF(p, r, float(f), tau, int(len(qe)), int(len(qr)))


def _region_mask(region: Callable[[np.ndarray], np.ndarray], pts: np.ndarray) -> np.ndarray:
    if not len(pts):
        return np.zeros(0, bool)
    m = np.asarray(region(pts), bool)
    if m.shape != (len(pts),):
        raise ValueError(f"region returned shape {m.shape} for {len(pts)} points")
    return m

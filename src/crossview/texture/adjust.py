"""Seam handling (base method sec. 3.4): global colour adjustment and local Poisson editing.

Global: every (vertex, patch) pair gets a colour offset g; along each seam the
offsets should remove the colour step, f_left + g_left = f_right + g_right, and
inside a patch the offsets of adjacent vertices should agree (Lempitsky and
Ivanov's formulation as extended by Waechter et al.). A sparse linear least
squares (scipy) gives g; each texel adds the barycentric mix of its face's
vertex offsets. Local: in a strip along each patch's border the remaining seam
difference is blended out by Poisson editing with the patch itself as guidance,
i.e. a harmonic correction that is half the remaining step on the border and
zero at the strip's inner edge. Both work on the atlas pages, a shelf at a time
(charts on a shelf are separated by empty texels, so they do not interact).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.texture.atlas import Atlas
from crossview.texture.raster import sample_image
from crossview.texture.selection import UNLABELLED

SAMPLES_PER_EDGE = 8
POISSON_ITERATIONS = 4    # conjugate-gradient steps from the linear fall-off (cost: strips of big charts reach 10^6 texels)
RIDGE = 1e-3          # keeps offsets far from any seam at zero and the system regular
MIN_STEP = 2.0        # Poisson editing where the remaining half step exceeds this (8-bit levels)
GROUND_RIDGE = 0.05   # the same for the ground frames' offsets (see global_offsets)


@dataclass(frozen=True, eq=False)
class SeamSamples:
    xyz: np.ndarray          # (m, 3) points on seam edges
    patch: np.ndarray        # (m, 2) the two patches meeting there
    vertex: np.ndarray       # (m,) the nearer end of the edge


def seam_samples(pairs: np.ndarray, edge_verts: np.ndarray, patch_of: np.ndarray, labels: np.ndarray,
                 vertices: np.ndarray, n: int = SAMPLES_PER_EDGE) -> SeamSamples:
    p1, p2 = patch_of[pairs[:, 0]], patch_of[pairs[:, 1]]
    seam = (p1 != p2) & (labels[pairs[:, 0]] != UNLABELLED) & (labels[pairs[:, 1]] != UNLABELLED)
    e = edge_verts[seam]
    t = (np.arange(n) + 0.5) / n
    a, b = vertices[e[:, 0]], vertices[e[:, 1]]
    xyz = (a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]).reshape(-1, 3)
    near = np.where(t[None, :] < 0.5, e[:, :1], e[:, 1:]).reshape(-1)
    pp = np.repeat(np.stack([p1[seam], p2[seam]], axis=1), n, axis=0)
    return SeamSamples(xyz, pp, near)


def page_positions(at: Atlas, views: list, which: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(page, page pixel (m, 2)) of each point in the chart of patch `which[i]`."""
    labels, origins, scales, offsets, pages = at.patch_table
    label, origin, scale, offset, page = labels[which], origins[which], scales[which], offsets[which], pages[which]
    px = np.zeros((len(xyz), 2))
    # grouped by one sort: a mask per view over all samples cost the medium city 9 s
    order = np.argsort(label, kind="stable")
    labs, start = np.unique(label[order], return_index=True)
    for lab, sel in zip(labs, np.split(order, start[1:])):
        if lab == UNLABELLED:
            continue
        px[sel], _ = views[lab].project(xyz[sel])
    return page, (px - origin + 0.5) * scale[:, None] - 0.5 + offset


def sample_atlas(at: Atlas, views: list, which: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    page, pos = page_positions(at, views, which, xyz)
    out = np.zeros((len(xyz), 3), np.float32)
    for k in np.unique(page):
        sel = np.flatnonzero(page == k)
        out[sel] = sample_image(at.pages[k], pos[sel])
    return out


def seam_difference(at: Atlas, views: list, s: SeamSamples, per_texel: bool = False) -> float:
    """Mean colour difference across the seams (8-bit levels, mean over channels): per seam
    edge, the absolute difference of the two sides' mean colours along the edge (the colour
    step the adjustment is for); with `per_texel`, of every sample pair (includes the
    texture's own pixel noise, which no levelling removes)."""
    if not len(s.xyz):
        return 0.0
    a = sample_atlas(at, views, s.patch[:, 0], s.xyz)
    b = sample_atlas(at, views, s.patch[:, 1], s.xyz)
    if per_texel:
        return float(np.abs(a - b).mean())
    n = SAMPLES_PER_EDGE
    return float(np.abs(a.reshape(-1, n, 3).mean(axis=1) - b.reshape(-1, n, 3).mean(axis=1)).mean())


def _variables(at: Atlas) -> tuple[np.ndarray, int]:
    """Sorted keys vertex * P + patch of every (vertex, patch) pair, and P."""
    P = len(at.patches)
    keys = np.concatenate([p.verts.astype(np.int64) * P + k for k, p in enumerate(at.patches)])
    return np.unique(keys), P


def global_offsets(at: Atlas, views: list, faces: np.ndarray, s: SeamSamples, smoothness: float,
                   ortho_label: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Offsets g (n_vars, 3) per (vertex, patch), the variable keys, and the seam vertex count."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import factorized

    keys, P = _variables(at)
    nv = len(keys)
    ca = sample_atlas(at, views, s.patch[:, 0], s.xyz).astype(np.float64)
    cb = sample_atlas(at, views, s.patch[:, 1], s.xyz).astype(np.float64)
    va = np.searchsorted(keys, s.vertex * P + s.patch[:, 0])
    vb = np.searchsorted(keys, s.vertex * P + s.patch[:, 1])
    # one seam row per (vertex, patch a, patch b): the mean colours of its samples
    rk, inv = np.unique(va * nv + vb, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    fa = np.stack([np.bincount(inv, weights=ca[:, c]) for c in range(3)], axis=1) / cnt[:, None]
    fb = np.stack([np.bincount(inv, weights=cb[:, c]) for c in range(3)], axis=1) / cnt[:, None]
    ra, rb = rk // nv, rk % nv
    m = len(rk)
    rows, cols = [np.arange(m), np.arange(m)], [ra, rb]
    vals, rhs = [np.ones(m), -np.ones(m)], [fb - fa]
    # smoothness inside each patch: the edges of its faces
    e_all, p_all = [], []
    for k, p in enumerate(at.patches):
        if p.label == UNLABELLED:
            continue
        f = faces[p.faces]
        e_all.append(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]))
        p_all.append(np.full(3 * len(f), k, np.int64))
    if e_all:
        e = np.sort(np.concatenate(e_all), axis=1)
        pk = np.concatenate(p_all)
        e, first = np.unique(np.column_stack([e, pk]), axis=0, return_index=True)
        si, sj = np.searchsorted(keys, e[:, 0] * P + e[:, 2]), np.searchsorted(keys, e[:, 1] * P + e[:, 2])
        w = np.sqrt(smoothness)
        r = m + np.arange(len(si))
        rows += [r, r]
        cols += [si, sj]
        vals += [np.full(len(si), w), np.full(len(si), -w)]
        rhs.append(np.zeros((len(si), 3)))
    A = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(sum(len(r) for r in rhs), nv)).tocsr()
    b = np.vstack(rhs)
    # the ground frames carry the reference radiometry: their offsets cost more than the
    # orthophoto's (whose colours are a fit), so ortho-ground seams are levelled on the ortho side
    is_ortho = np.array([p.label == ortho_label for p in at.patches])[keys % P]
    ridge = np.where(is_ortho, RIDGE, GROUND_RIDGE)
    solve = factorized((A.T @ A + diags(ridge)).tocsc())
    Atb = A.T @ b
    g = np.stack([solve(Atb[:, c]) for c in range(3)], axis=1)
    return g, keys, int(len(np.unique(s.vertex)))


def _texel_values(at: Atlas, faces: np.ndarray, per_var: np.ndarray, keys: np.ndarray, patches: list[int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(flat page texels, barycentric mix (n, 3) of per-(vertex, patch) values) of some patches.

    Vectorised over the patches: the medium city has 129k of them, and a few small
    numpy calls per patch, twice per shelf pass, cost most of the seam steps' time."""
    P = len(at.patches)
    use = [k for k in patches
           if (q := at.patches[k]).label != UNLABELLED and q.texels is not None and len(q.texels)]
    if not use:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    ps = [at.patches[k] for k in use]
    pid = np.asarray(use, np.int64)
    nv = np.array([len(q.verts) for q in ps])
    nf = np.array([len(q.faces) for q in ps])
    nt = np.array([len(q.texels) for q in ps])
    verts = np.concatenate([q.verts for q in ps]).astype(np.int64)
    vpatch = np.repeat(pid, nv)
    var = np.searchsorted(keys, verts * P + vpatch)            # variable of every (patch, vertex)
    # each patch face's corners as rows of `verts`: (patch, vertex) pairs sorted as concatenated
    span = int(faces.max()) + 1 if len(faces) else 1
    fcorner = faces[np.concatenate([q.faces for q in ps])].astype(np.int64)
    fpatch = np.repeat(pid, nf)
    row = np.searchsorted(vpatch * span + verts, fpatch[:, None] * span + fcorner)
    first_face = np.r_[0, np.cumsum(nf)[:-1]]
    tface = np.concatenate([q.texel_face for q in ps]).astype(np.int64) + np.repeat(first_face, nt)
    bary = np.concatenate([q.texel_bary for q in ps])
    val = np.einsum("nk,nkc->nc", bary, per_var[var[row[tface]]])
    return np.concatenate([q.texels for q in ps]), val


def _by_shelf(at: Atlas) -> list[list[int]]:
    out: list[list[int]] = [[] for _ in at.shelves]
    for k, p in enumerate(at.patches):
        out[p.shelf].append(k)
    return out


def _shelf_field(at: Atlas, shelf: int, tex: np.ndarray, val: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(field (h, W, 3) float32 of the values on the shelf's rows, inside mask)."""
    page, y0, y1 = at.shelves[shelf]
    W = at.pages[page].shape[1]
    h = min(y1, at.pages[page].shape[0]) - y0
    f = np.zeros((h * W, 3), np.float32)
    inside = np.zeros(h * W, bool)
    loc = tex - y0 * W
    f[loc] = val
    inside[loc] = True
    return f.reshape(h, W, 3), inside.reshape(h, W)


def _add_to_shelf(at: Atlas, shelf: int, field: np.ndarray, near) -> None:
    """page += field, every texel taking the value of its nearest inside texel `near`
    (so the padding around the charts moves with them)."""
    page, y0, _ = at.shelves[shelf]
    h = field.shape[0]
    rows = at.pages[page][y0:y0 + h].astype(np.float32)
    at.pages[page][y0:y0 + h] = np.clip(np.rint(rows + field[near[0], near[1]]), 0, 255).astype(np.uint8)


def _add_at(at: Atlas, shelf: int, flat: np.ndarray, values: np.ndarray) -> None:
    """page += values (float32, (n, 3)) at the shelf's flat texel indices `flat`."""
    page, y0, _ = at.shelves[shelf]
    img = at.pages[page]
    r, c = np.divmod(flat, img.shape[1])
    r += y0
    img[r, c] = np.clip(np.rint(img[r, c].astype(np.float32) + values), 0, 255).astype(np.uint8)


def _nearest_inside(inside: np.ndarray):
    """(rows, cols) of the nearest texel of `inside` for every texel. OpenCV's labelled
    distance transform (5x5 mask: the nearest texel can be off by a texel far out in
    the padding) is an order of magnitude faster than scipy's exact one."""
    import cv2

    if inside.all() or not inside.any():
        return np.indices(inside.shape)
    src = (~inside).astype(np.uint8)
    _, lab = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # DIST_LABEL_PIXEL numbers the zero texels 1, 2, ... in row-major order
    near = np.flatnonzero(src.ravel() == 0)[lab.ravel() - 1]
    r, c = np.divmod(near, inside.shape[1])
    return r.reshape(inside.shape), c.reshape(inside.shape)


def _depth_inside(inside: np.ndarray) -> np.ndarray:
    """Euclidean distance of every inside texel to the nearest texel outside."""
    import cv2

    return cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)


def apply_offsets(at: Atlas, faces: np.ndarray, g: np.ndarray, keys: np.ndarray) -> None:
    """Every texel += the barycentric mix of its face's vertex offsets (padding: nearest)."""
    for shelf, members in enumerate(_by_shelf(at)):
        tex, val = _texel_values(at, faces, g, keys, members)
        if not len(tex):
            continue
        f, inside = _shelf_field(at, shelf, tex, val)
        _add_to_shelf(at, shelf, f, _nearest_inside(inside))


def local_poisson(at: Atlas, views: list, faces: np.ndarray, s: SeamSamples, strip_px: int) -> int:
    """Poisson editing of a `strip_px` border strip of every chart; returns the edited texels."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import cg

    if not len(s.xyz):
        return 0
    ca = sample_atlas(at, views, s.patch[:, 0], s.xyz).astype(np.float64)
    cb = sample_atlas(at, views, s.patch[:, 1], s.xyz).astype(np.float64)
    keys, P = _variables(at)
    # half the remaining step, per (vertex, patch), on both sides of every seam
    half, cnt = np.zeros((len(keys), 3)), np.zeros(len(keys))
    for side, d in ((0, (cb - ca) / 2), (1, (ca - cb) / 2)):
        v = np.searchsorted(keys, s.vertex * P + s.patch[:, side])
        np.add.at(half, v, d)
        np.add.at(cnt, v, 1)
    half[cnt > 0] /= cnt[cnt > 0, None]
    edited = 0
    for shelf, members in enumerate(_by_shelf(at)):
        tex, val = _texel_values(at, faces, half, keys, members)
        if not len(tex) or not np.abs(val).max() > 0.5:
            continue
        bval, inside = _shelf_field(at, shelf, tex, val)
        h, w = inside.shape
        dist = _depth_inside(inside).ravel()
        border = (inside.ravel() & (dist <= 1.0))
        # Only the strip's texels are touched below: whole-shelf passes over the
        # medium city's 134 M texels were most of this step's time.
        cand = np.flatnonzero(inside.ravel() & (dist > 1.0) & (dist < strip_px))
        nr, nc = _nearest_inside(border.reshape(h, w))
        bflat = bval.reshape(-1, 3)
        nb_val = bflat[nr.ravel()[cand] * w + nc.ravel()[cand]]
        # only where a noticeable step remains (after the global adjustment most seams are level)
        keep = np.abs(nb_val).max(axis=1) >= MIN_STEP
        unk, nb_val = cand[keep], nb_val[keep]
        if not len(unk):
            continue
        idx = np.full(h * w, -1, np.int64)
        idx[unk] = np.arange(len(unk))
        r, c = np.divmod(unk, w)
        rows, cols, vals = [np.arange(len(unk))], [np.arange(len(unk))], [np.full(len(unk), 4.0)]
        rhs = np.zeros((len(unk), 3))
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nb = np.clip(r + dr, 0, h - 1) * w + np.clip(c + dc, 0, w - 1)
            j = idx[nb]
            known = j < 0
            rows.append(np.flatnonzero(~known)); cols.append(j[~known]); vals.append(-np.ones(int((~known).sum())))
            nbk = nb[known]
            # border values; the strip's inner edge (and anything else off the border) is 0
            rhs[known] += bflat[nbk] * border[nbk][:, None]
        L = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(unk), len(unk))).tocsr()
        fall = np.clip(1.0 - (dist[unk] - 1.0) / max(strip_px - 1.0, 1.0), 0, 1)[:, None]
        guess = nb_val * fall
        x = np.empty((len(unk), 3), np.float32)
        for ch in range(3):
            x[:, ch], _ = cg(L, rhs[:, ch], x0=guess[:, ch], rtol=1e-3, maxiter=POISSON_ITERATIONS)
        on_border = np.flatnonzero(border)
        _add_at(at, shelf, np.concatenate([on_border, unk]), np.concatenate([bflat[on_border], x]))
        edited += int(len(on_border) + len(unk))
    return edited

"""Multi-view blending of the texels inside a patch (an extension of the base method).

The base method copies every patch from its one selected view. Each frame of a
compressed video carries its own noise, compression artefacts and aliasing of fine
texture, so a single frame is a noisy sample of the surface; other frames that see
the same face fully and agree with it photometrically (the outlier test already
ran) are further samples. Every texel inside a face is therefore the weighted
mean of the selected view and up to `n_views - 1` other candidates of the face, of
the same kind (never the orthophoto with ground frames), each weighted by its
data-term quality relative to the selected view's (a view seeing the face from
twice as far counts about a quarter). The patch layout, the seams and the chart
resolution stay those of the MRF labelling; only the colours are averaged. With
`n_views = 1` this is the base method. On the synthetic medium city's held-out
frames, 4 views at a 0.9 visible fraction gave +0.24 dB PSNR over 1; looser
(8 views at 0.8, or uniform weights at 0.6) was worse than 1: partly occluded
and distant views add more error than the noise they average out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.colour import scale_8bit
from crossview.texture.raster import sample_image


@dataclass(frozen=True, eq=False)
class BlendSet:
    """Extra (face, view, weight) samples, sorted by view; the selected view is not in it."""

    face: np.ndarray
    view: np.ndarray
    weight: np.ndarray

    def __len__(self) -> int:
        return len(self.face)


def blend_sets(face: np.ndarray, view: np.ndarray, cost: np.ndarray, quality: np.ndarray,
               fraction: np.ndarray, labels: np.ndarray, is_ortho_view: np.ndarray, n_views: int,
               min_fraction: float) -> BlendSet:
    """For every face labelled with a ground view: its next `n_views - 1` cheapest
    candidates (other ground views seeing at least `min_fraction` of it)."""
    empty = BlendSet(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    if n_views <= 1 or not len(face):
        return empty
    lab = labels[face]
    sel = (lab >= 0) & (view == lab)
    q_sel = np.zeros(len(labels))
    q_sel[face[sel]] = quality[sel]
    ok = (lab >= 0) & (view != lab) & ~is_ortho_view[view] & ~is_ortho_view[np.maximum(lab, 0)]
    ok &= (fraction >= min_fraction) & (q_sel[face] > 0)
    idx = np.flatnonzero(ok)
    if not idx.size:
        return empty
    order = idx[np.lexsort((cost[idx], face[idx]))]
    fs = face[order]
    rank = np.arange(len(fs)) - np.searchsorted(fs, fs, side="left")
    keep = order[rank < n_views - 1]
    w = np.minimum(1.0, quality[keep] / q_sel[face[keep]]).astype(np.float32)
    by_view = np.argsort(view[keep], kind="stable")
    keep = keep[by_view]
    return BlendSet(face[keep].astype(np.int64), view[keep].astype(np.int64), w[by_view])


class Blender:
    """Accumulates the weighted samples of every inside texel over the streamed views.

    The selected view enters with weight 1 through `add_selected` (its samples are the
    ones `atlas.cut_charts` wrote), the extra views through `add`; `write` puts the
    means into the pages. Memory: 16 bytes per inside texel of the blended faces."""

    def __init__(self, at, faces: np.ndarray, vertices: np.ndarray, patch_of: np.ndarray, bs: BlendSet,
                 exposure=None):
        self.at, self.faces, self.vertices, self.patch_of, self.bs = at, faces, vertices, patch_of, bs
        self.exposure = exposure
        blended = np.zeros(len(faces), bool)
        blended[bs.face] = True
        self.blended = blended
        self.starts = np.searchsorted(bs.view, np.arange(int(bs.view.max()) + 2)) if len(bs) else np.zeros(1, int)
        self.acc: dict[int, np.ndarray] = {}
        self.wsum: dict[int, np.ndarray] = {}
        self.mask: dict[int, np.ndarray] = {}
        self.local: dict[int, np.ndarray] = {}          # patch-local face of each blended texel
        self.of_label: dict[int, list[int]] = {}        # blended patches of each selected view
        for k in np.unique(patch_of[bs.face]) if len(bs) else []:
            k = int(k)
            p = at.patches[k]
            if p.texels is None or not len(p.texels):
                continue
            m = blended[p.faces[p.texel_face]]
            if m.any():
                self.mask[k] = m
                self.local[k] = p.local_faces(faces)[p.texel_face[m]]
                self.acc[k] = np.zeros((int(m.sum()), 3), np.float32)
                self.wsum[k] = np.zeros(int(m.sum()), np.float32)
                self.of_label.setdefault(p.label, []).append(k)
        self.samples = 0

    def views(self) -> set[int]:
        return set(np.unique(self.bs.view).tolist()) if len(self.bs) else set()

    def add_selected(self, label: int) -> None:
        """The selected view's samples, read back from the pages `cut_charts` filled."""
        for k in self.of_label.get(label, []):
            p = self.at.patches[k]
            page = self.at.pages[p.page].reshape(-1, 3)
            self.acc[k] += page[p.texels[self.mask[k]]].astype(np.float32)
            self.wsum[k] += 1.0

    def add(self, view: int, raw: np.ndarray, raw_project) -> None:
        if view + 1 >= len(self.starts):
            return
        a, b = self.starts[view], self.starts[view + 1]
        if a == b:
            return
        w_face = np.zeros(len(self.faces), np.float32)
        w_face[self.bs.face[a:b]] = self.bs.weight[a:b]
        H, W = raw.shape[:2]
        parts, pts, gains = [], [], []
        for k in np.unique(self.patch_of[self.bs.face[a:b]]):
            k = int(k)
            if k not in self.mask:
                continue
            p = self.at.patches[k]
            w = w_face[p.faces[p.texel_face[self.mask[k]]]]
            sub = np.flatnonzero(w > 0)
            if sub.size:
                parts.append((k, sub, w[sub]))
                tri_verts = p.verts[self.local[k][sub]]
                bary = p.texel_bary[self.mask[k]][sub]
                pts.append(np.einsum("nk,nkc->nc", bary, self.vertices[tri_verts]))
                if self.exposure is not None and self.exposure.applies_to(view):
                    gains.append(self.exposure.texel_factor(view, tri_verts, bary))
        if not parts:
            return
        px = raw_project(np.vstack(pts))
        inside = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] <= W - 1) & (px[:, 1] <= H - 1)
        inside &= np.isfinite(px).all(axis=1)
        col = sample_image(raw, np.where(inside[:, None], px, 0.0), cubic=True)
        if gains:
            col = scale_8bit(col, np.concatenate(gains))
        o = 0
        for k, sub, w in parts:
            n = len(sub)
            wk = np.where(inside[o:o + n], w, 0.0).astype(np.float32)
            self.acc[k][sub] += col[o:o + n] * wk[:, None]
            self.wsum[k][sub] += wk
            self.samples += int((wk > 0).sum())
            o += n

    def write(self) -> int:
        """Means into the pages; returns the texels blended from more than one view."""
        n = 0
        for k, m in self.mask.items():
            p = self.at.patches[k]
            w = self.wsum[k]
            ok = w > 1.0 + 1e-6
            page = self.at.pages[p.page].reshape(-1, 3)
            idx = p.texels[m][ok]
            page[idx] = np.clip(np.rint(self.acc[k][ok] / w[ok, None]), 0, 255).astype(np.uint8)
            n += int(ok.sum())
        return n

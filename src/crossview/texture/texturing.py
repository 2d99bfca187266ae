"""The texturing algorithm on arrays: candidates -> labelling -> patches -> seam
adjustment -> atlas. Views deliver their images through callbacks so a stage can
stream frames from a video twice instead of holding them all."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from crossview.texture import adjust, atlas
from crossview.texture.blend import BlendSet, Blender, blend_sets
from crossview.texture.export import TexturedModel, assemble
from crossview.texture.selection import (UNLABELLED, Labelling, alpha_expansion, best_candidates, data_costs,
                                         face_adjacency, face_normals, photo_consistent)
from crossview.texture.views import ORTHO
from crossview.texture.visibility import Candidates

CHART_PAD = 4     # view pixels of context around each patch


@dataclass
class TextureParams:
    ortho_weight: float = 4.0
    up_facing_deg: float = 30.0
    potts_weight: float = 10.0
    global_adjustment: bool = True
    local_poisson: bool = True
    atlas_size: int = 4096
    min_visible_fraction: float = 0.75
    max_candidates: int = 8
    outlier_sigma: float = 30.0
    adjustment_smoothness: float = 0.001
    poisson_strip_px: int = 16
    blend_views: int = 4
    blend_min_fraction: float = 0.9

    @classmethod
    def from_config(cls, cfg) -> "TextureParams":
        return cls(**{k: getattr(cfg, k) for k in cls.__dataclass_fields__})


@dataclass
class Selection:
    labelling: Labelling
    pairs: np.ndarray
    edge_verts: np.ndarray
    blend: BlendSet | None = None
    counts: dict = field(default_factory=dict)


def select_views(vertices: np.ndarray, faces: np.ndarray, cand: Candidates, kinds: list[str],
                 p: TextureParams) -> Selection:
    """Candidate filtering (visible fraction, photo-consistency), data costs, Potts MRF."""
    is_ortho = np.array([k == ORTHO for k in kinds], bool)
    seen_any = np.zeros(len(faces), bool)
    seen_any[cand.face] = True
    # a view must see most of a face; a face no view sees that well keeps its best-seen views
    best_frac = np.zeros(len(faces))
    np.maximum.at(best_frac, cand.face, cand.fraction)
    need = np.minimum(p.min_visible_fraction, 0.8 * best_frac[cand.face])
    c = cand.take(cand.fraction >= need)
    keep = photo_consistent(c, is_ortho[c.view], p.outlier_sigma)
    n_outliers = int((~keep).sum())
    c = c.take(keep)
    nrm = face_normals(vertices, faces)
    up = nrm[:, 2] >= np.cos(np.radians(p.up_facing_deg))
    cost = data_costs(c, is_ortho, up, p.ortho_weight)
    best = best_candidates(c.face, cost, p.max_candidates)
    pairs, edge_verts = face_adjacency(faces)
    lab = alpha_expansion(len(faces), c.face[best], c.view[best], cost[best], pairs, p.potts_weight)
    labelled = lab.labels >= 0
    blend = blend_sets(c.face, c.view, cost, c.quality, c.fraction, lab.labels, is_ortho, p.blend_views,
                       p.blend_min_fraction)
    counts = {
        "faces": int(len(faces)), "faces_seen": int(seen_any.sum()),
        "faces_candidate": int(len(np.unique(c.face))), "faces_textured": int(labelled.sum()),
        "faces_unseen_neutral": int((~labelled).sum()),
        "textured_ratio_of_seen": float(labelled[seen_any].mean()) if seen_any.any() else 0.0,
        "observations": int(len(cand)), "photo_outliers": n_outliers,
        "faces_up_facing": int(up.sum()),
        "faces_from_ortho": int((labelled & is_ortho[np.maximum(lab.labels, 0)]).sum()),
        "up_facing_from_ortho": float((is_ortho[lab.labels[up & labelled]]).mean()) if (up & labelled).any() else 0.0,
        "mrf_energy": lab.energy, "mrf_data_energy": lab.data_energy, "mrf_sweeps": lab.sweeps,
        "seam_edges": lab.seam_edges,
        "blend_samples_planned": int(len(blend)),
        "faces_blended": int(len(np.unique(blend.face))),
    }
    return Selection(lab, pairs, edge_verts, blend, counts)


@dataclass
class Texture:
    model: TexturedModel
    atlas: atlas.Atlas
    counts: dict


ImageSource = Callable[[list[int]], Iterable[tuple[int, np.ndarray, np.ndarray, Callable]]]


def build_texture(vertices: np.ndarray, faces: np.ndarray, sel: Selection, views: list, images: ImageSource,
                  p: TextureParams, exposure=None) -> Texture:
    """Patches cut from the views' images, seams levelled globally and locally, in pages.

    `images(labels)` yields (label, undistorted RGB, recorded RGB, X -> recorded pixels);
    `exposure` (texture.exposure.Exposure) brings every sample to its face's target level."""
    import time

    t0 = time.perf_counter()
    times: dict = {}

    def lap(name):
        nonlocal t0
        t = time.perf_counter()
        times[name] = round(t - t0, 3)
        t0 = t

    labels = sel.labelling.labels
    patch_of = atlas.connected_patches(labels, sel.pairs)
    patches = atlas.make_patches(labels, patch_of, faces, vertices, views, CHART_PAD + p.poisson_strip_px // 4,
                                 p.atlas_size)
    at = atlas.pack(patches, p.atlas_size)
    atlas.rasterize_charts(at, faces)
    lap("pack_raster")
    used = sorted({pt.label for pt in patches if pt.label != UNLABELLED})
    blender = Blender(at, faces, vertices, patch_of, sel.blend, exposure) if sel.blend is not None and len(sel.blend) else None
    extra = blender.views() - set(used) if blender else set()
    of_label = atlas.patches_by_label(at)
    for lab, img, raw, raw_project in images(sorted(set(used) | extra)):
        # sampled once per patch: a strided frame (BGR -> RGB view) would be copied
        # by every lookup (the medium city: 65 s of copies)
        raw = np.ascontiguousarray(raw)
        if lab in of_label:
            atlas.cut_charts(at, of_label[lab], img, raw, raw_project, vertices, faces, exposure)
        if blender:
            blender.add_selected(lab)
            blender.add(lab, raw, raw_project)
    counts: dict = {"patches": len(patches), "views_used": len(used), "views_blended_only": len(extra)}
    if blender:
        counts["texels_blended"] = blender.write()
        counts["blend_samples"] = blender.samples
    lap("cut_blend")
    s = adjust.seam_samples(sel.pairs, sel.edge_verts, patch_of, labels, vertices)
    counts["seam_samples"] = int(len(s.xyz))
    counts["seam_diff_before"] = adjust.seam_difference(at, views, s)
    counts["seam_texel_diff_before"] = adjust.seam_difference(at, views, s, per_texel=True)
    if p.global_adjustment and len(s.xyz):
        g, keys, n_seam_v = adjust.global_offsets(at, views, faces, s, p.adjustment_smoothness)
        adjust.apply_offsets(at, faces, g, keys)
        counts["seam_vertices"] = n_seam_v
        counts["offset_abs_mean"] = float(np.abs(g).mean())
        counts["seam_diff_global"] = adjust.seam_difference(at, views, s)
        lap("global")
    if p.local_poisson and len(s.xyz):
        counts["poisson_texels"] = adjust.local_poisson(at, views, faces, s, p.poisson_strip_px)
        lap("poisson")
    counts["seam_diff_after"] = adjust.seam_difference(at, views, s)
    counts["seam_texel_diff_after"] = adjust.seam_difference(at, views, s, per_texel=True)
    counts["build_times_s"] = times
    counts["pages"] = len(at.pages)
    counts["texels"] = int(sum(pg.shape[0] * pg.shape[1] for pg in at.pages))
    return Texture(assemble(patches, vertices, faces, at.pages), at, counts)

"""Texture patches and the atlas (base method sec. 3.3, 3.5).

A patch is a connected set of faces labelled with the same view; its chart is the
crop of that view around the patch's projection, with `pad` pixels of real image
context around it against bleeding (mip-mapping, bilinear lookups). Charts are
packed by a shelf packer straight into square pages (a chart larger than a page
is scaled down to fit); the seam adjustment then works on the pages, one shelf
at a time. Faces without a view share one neutral grey chart.

A renderer interpolates uv affinely over a triangle, while a view maps the
triangle projectively: for a road triangle a few metres from the camera the two
differ by pixels. So every texel inside a face is re-sampled where the 3D point
the affine uv puts there projects into the recorded frame (perspective-correct
charts, and one resampling of the frame fewer than going through the undistorted
image); the padding around the faces is the plain crop of the undistorted view.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from crossview.colour import scale_8bit
from crossview.texture.raster import rasterize, sample_image
from crossview.texture.selection import UNLABELLED

NEUTRAL_GREY = 128
CHART_GAP = 2          # empty texels between charts on a page


@dataclass(eq=False)
class Patch:
    label: int                     # view index (UNLABELLED: the neutral chart)
    faces: np.ndarray              # mesh face ids
    verts: np.ndarray              # mesh vertex ids used by the faces (sorted)
    px: np.ndarray                 # (len(verts), 2) projection of the verts in the view
    origin: tuple[int, int]        # (col, row) of the chart's top-left pixel in the view
    size: tuple[int, int]          # (width, height) of the crop, in view pixels
    scale: float = 1.0             # chart texels per view pixel (< 1 when shrunk to fit a page)
    page: int = -1
    at: tuple[int, int] = (0, 0)   # (col, row) of the chart on its page
    shelf: int = -1
    texels: np.ndarray | None = field(default=None, repr=False)   # flat page index of inside texels
    texel_face: np.ndarray | None = field(default=None, repr=False)  # local face of each inside texel
    texel_bary: np.ndarray | None = field(default=None, repr=False)  # (n, 3) float32

    def chart_px(self, view_px: np.ndarray) -> np.ndarray:
        """View pixel coordinates -> chart texel coordinates."""
        o = np.asarray(self.origin, np.float64)
        return (np.asarray(view_px, np.float64) - o + 0.5) * self.scale - 0.5

    @property
    def chart_shape(self) -> tuple[int, int]:
        w, h = self.size
        return max(1, int(round(h * self.scale))), max(1, int(round(w * self.scale)))

    def local_faces(self, faces: np.ndarray) -> np.ndarray:
        """The patch's faces as indices into `verts`."""
        return np.searchsorted(self.verts, faces[self.faces])


@dataclass(eq=False)
class Atlas:
    patches: list[Patch]
    pages: list[np.ndarray]              # (H, W, 3) uint8 RGB
    shelves: list[tuple[int, int, int]]  # (page, first row, end row)
    page_size: int

    @cached_property
    def patch_table(self) -> tuple[np.ndarray, ...]:
        """Per patch (label, origin, scale, atlas offset, page) as arrays: seam
        sampling looks them up a dozen times, and rebuilding them from 129k patch
        objects each time cost the medium city 16 s."""
        P = self.patches
        return (np.array([p.label for p in P]), np.array([p.origin for p in P], np.float64).reshape(-1, 2),
                np.array([p.scale for p in P], np.float64), np.array([p.at for p in P], np.float64).reshape(-1, 2),
                np.array([p.page for p in P]))


def connected_patches(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Patch id per face: connected components of equal labels over edge adjacency (-1 unlabelled)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(labels)
    same = (labels[pairs[:, 0]] == labels[pairs[:, 1]]) & (labels[pairs[:, 0]] >= 0)
    p = pairs[same]
    g = coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    out = np.full(n, -1, np.int64)
    lab = labels >= 0
    _, out[lab] = np.unique(comp[lab], return_inverse=True)
    return out


def make_patches(labels: np.ndarray, patch_of: np.ndarray, faces: np.ndarray, vertices: np.ndarray,
                 views: list, pad: int, page_size: int) -> list[Patch]:
    """One Patch per component (projected, cropped box), then the neutral patch if needed."""
    patches: list[Patch] = []
    n_p = int(patch_of.max()) + 1 if len(patch_of) else 0
    order = np.argsort(patch_of, kind="stable")
    ps = patch_of[order]
    starts = np.searchsorted(ps, np.arange(n_p))
    ends = np.searchsorted(ps, np.arange(n_p), side="right")
    for k in range(n_p):
        fids = order[starts[k]:ends[k]]
        lab = int(labels[fids[0]])
        verts = np.unique(faces[fids])
        px, _ = views[lab].project(vertices[verts])
        lo = np.floor(px.min(axis=0)).astype(int) - pad
        hi = np.ceil(px.max(axis=0)).astype(int) + pad
        size = (int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
        patches.append(Patch(lab, fids, verts, px, (int(lo[0]), int(lo[1])), size,
                             min(1.0, (page_size - 2 * CHART_GAP) / max(size))))
    unseen = np.flatnonzero(labels == UNLABELLED)
    if unseen.size:
        verts = np.unique(faces[unseen])
        patches.append(Patch(UNLABELLED, unseen, verts, np.full((len(verts), 2), 1.5), (0, 0), (4, 4)))
    return patches


def pack(patches: list[Patch], page_size: int) -> Atlas:
    """Shelf packing (tallest first) into square pages, each cropped to its used height,
    and the inside texels (face, barycentrics) of every chart."""
    order = sorted(range(len(patches)), key=lambda i: -patches[i].chart_shape[0])
    page, x, y, shelf_h = 0, 0, 0, 0
    shelves: list[list[int]] = []
    for i in order:
        h, w = patches[i].chart_shape
        w2, h2 = w + CHART_GAP, h + CHART_GAP
        if x + w2 > page_size:
            shelves[-1][2] = y + shelf_h
            x, y, shelf_h = 0, y + shelf_h, 0
        if y + h2 > page_size:
            page, x, y, shelf_h = page + 1, 0, 0, 0
        if x == 0:
            shelves.append([page, y, y + h2])
        patches[i].page, patches[i].at, patches[i].shelf = page, (x, y), len(shelves) - 1
        x += w2
        shelf_h = max(shelf_h, h2)
        shelves[-1][2] = y + shelf_h
    n_pages = page + 1 if patches else 0
    used = [0] * n_pages
    for s in shelves:
        used[s[0]] = max(used[s[0]], s[2])
    pages = [np.full((max(4, -(-u // 4) * 4), page_size, 3), NEUTRAL_GREY, np.uint8) for u in used]
    return Atlas(patches, pages, [tuple(s) for s in shelves], page_size)


def rasterize_charts(at: Atlas, faces: np.ndarray) -> None:
    """Inside texels of every chart: flat page index, local face, barycentrics."""
    for p in at.patches:
        h, w = p.chart_shape
        lf = p.local_faces(faces)
        fid, bary = rasterize(p.chart_px(p.px)[lf], h, w)
        r, c = np.nonzero(fid >= 0)
        W = at.pages[p.page].shape[1]
        p.texels = (r + p.at[1]) * W + (c + p.at[0])
        p.texel_face = fid[r, c]
        p.texel_bary = bary[r, c].astype(np.float32)


def crop(image: np.ndarray, origin: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """image[rows, cols] of the box, border pixels replicated outside the image."""
    c0, r0 = origin
    w, h = size
    rows = np.clip(np.arange(r0, r0 + h), 0, image.shape[0] - 1)
    cols = np.clip(np.arange(c0, c0 + w), 0, image.shape[1] - 1)
    return image[rows[:, None], cols[None, :]]


def patches_by_label(at: Atlas) -> dict[int, list[Patch]]:
    """The patches of each view: cutting view by view must not scan every patch of
    the atlas per view (the medium city: 656 views x 129k patches)."""
    out: dict[int, list[Patch]] = {}
    for p in at.patches:
        out.setdefault(p.label, []).append(p)
    return out


def cut_charts(at: Atlas, patches: list[Patch], image: np.ndarray, raw: np.ndarray, raw_project,
               vertices: np.ndarray, faces: np.ndarray, exposure=None) -> None:
    """Write the charts `patches` (of one view) into the pages: the crop of the
    undistorted `image`, and each inside texel sampled from the recorded frame `raw`
    at `raw_project(X)` (pixels) of its 3D point. `exposure` (texture.exposure.Exposure):
    inside texels are brought to their faces' target level, the padding by the patch's median."""
    import cv2

    for p in patches:
        c = crop(image, p.origin, p.size)
        k = None
        local = p.local_faces(faces)
        if exposure is not None and exposure.applies_to(p.label) and p.texels is not None and len(p.texels):
            k = exposure.texel_factor(p.label, p.verts[local[p.texel_face]], p.texel_bary)
            c = scale_8bit(c.reshape(-1, 3), np.full(c.shape[0] * c.shape[1], np.median(k))).reshape(c.shape)
            c = np.rint(c).astype(np.uint8)
        h, w = p.chart_shape
        if p.scale < 1.0:
            c = cv2.resize(c, (w, h), interpolation=cv2.INTER_AREA)
        page = at.pages[p.page]
        x, y = p.at
        page[y:y + h, x:x + w] = c
        if p.texels is not None and len(p.texels):
            tri = vertices[p.verts][local[p.texel_face]]
            X = np.einsum("nk,nkc->nc", p.texel_bary, tri)
            col = sample_image(raw, raw_project(X), cubic=True)
            if k is not None:
                col = scale_8bit(col, k)
            page.reshape(-1, 3)[p.texels] = np.clip(np.rint(col), 0, 255).astype(np.uint8)


def page_uv(p: Patch, page_shape: tuple[int, int]) -> np.ndarray:
    """OBJ/trimesh uv of the patch's verts on its page (v = 0 at the bottom row)."""
    H, W = page_shape
    t = p.chart_px(p.px) + np.asarray(p.at, np.float64)
    return np.stack([(t[:, 0] + 0.5) / W, 1.0 - (t[:, 1] + 0.5) / H], axis=1)

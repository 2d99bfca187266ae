"""Face-view visibility and the data term (base method: Waechter et al. 2014, sec. 3.1).

A view sees a face where the first hit of a pixel's ray (Embree) is that face on
its front side: this is the depth test, the frustum test (only the view's pixels
cast rays) and back-face culling in one pass, the same for perspective and
parallel projection. The data term of (face, view) is the gradient-magnitude
integral over the face's visible projection, i.e. the sum of the gradient
magnitude over the pixels that hit it; the visible fraction (visible pixels /
projected area) tells partly occluded or partly out-of-frame faces apart.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.texture.views import ORTHO, View

MIN_COS = 0.05        # grazing hits (|cos| below this) carry no usable texture
ORTHO_Z_MARGIN = 10.0  # orthographic rays start this far above the highest vertex


@dataclass(frozen=True, eq=False)
class Observations:
    """What one view sees: one row per visible face."""

    view: int
    faces: np.ndarray       # (m,) int64
    pixels: np.ndarray      # (m,) visible pixels
    quality: np.ndarray     # (m,) gradient-magnitude integral
    colour: np.ndarray      # (m, 3) mean colour of the visible pixels
    fraction: np.ndarray    # (m,) visible pixels / projected area (1 for sub-pixel faces)

    @classmethod
    def empty(cls, view: int) -> "Observations":
        z = np.zeros(0)
        return cls(view, np.zeros(0, np.int64), z, z, np.zeros((0, 3)), z)


def first_hits(caster, view: View, step: int = 1, chunk_rays: int = 1 << 20) -> np.ndarray:
    """Face id of the first front-facing hit through every step x step pixel block
    (H // step, W // step), -1 where none. Rays are made and cast in bands of rows, so
    an upsampled orthophoto of 10^7 pixels costs tens of MB, not GB."""
    h, w = view.height // step, view.width // step
    z0 = caster.zmax + ORTHO_Z_MARGIN if view.kind == ORTHO else None
    out = np.full(h * w, -1, np.int64)
    band = max(1, chunk_rays // max(w, 1))
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        o, d = view.rays(z0, step, rows=(r0, r1))
        tri = np.asarray(caster._scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)),
                         np.int64)
        hit = np.flatnonzero(tri >= 0)
        cos = np.einsum("ij,ij->i", caster.face_normals[tri[hit]], d[hit])
        tri[hit[cos > -MIN_COS]] = -1      # back faces and grazing hits
        out[r0 * w:r1 * w] = tri
    return out.reshape(h, w)


def projected_area(view: View, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area in pixels of each face's projection and the longer side of its pixel
    bounding box; both inf when a vertex is behind the camera."""
    px, depth = view.project(vertices[faces.reshape(-1)])
    px = px.reshape(-1, 3, 2)
    a = 0.5 * np.abs((px[:, 1, 0] - px[:, 0, 0]) * (px[:, 2, 1] - px[:, 0, 1])
                     - (px[:, 2, 0] - px[:, 0, 0]) * (px[:, 1, 1] - px[:, 0, 1]))
    behind = (depth.reshape(-1, 3) <= 1e-6).any(axis=1)
    a[behind] = np.inf
    ext = (px.max(axis=1) - px.min(axis=1)).max(axis=1)
    ext[behind | ~np.isfinite(ext)] = np.inf
    return a, ext


def _blocks(a: np.ndarray, step: int, how: str) -> np.ndarray:
    """Sum / mean / all over step x step blocks (the ray grid of `first_hits`)."""
    if step == 1:
        return a
    h, w = a.shape[0] // step, a.shape[1] // step
    b = a[:h * step, :w * step].reshape((h, step, w, step) + a.shape[2:])
    if how == "all":
        return b.all(axis=(1, 3))
    s = b.sum(axis=(1, 3), dtype=np.float64)
    return s if how == "sum" else s / step ** 2


def observe(view_index: int, ids: np.ndarray, image: np.ndarray, grad: np.ndarray, valid: np.ndarray | None,
            view: View, vertices: np.ndarray, faces: np.ndarray) -> Observations:
    """Per visible face: pixel count, gradient integral, mean colour, visible fraction.
    `ids` may be on a coarser grid than the image (step x step blocks per ray)."""
    step = image.shape[0] // ids.shape[0]
    sel = ids.reshape(-1)
    keep = sel >= 0
    if valid is not None:
        keep &= _blocks(valid, step, "all").reshape(-1)
    idx = np.flatnonzero(keep)
    if not idx.size:
        return Observations.empty(view_index)
    f = sel[idx]
    uniq, inv = np.unique(f, return_inverse=True)
    rays = np.bincount(inv).astype(np.float64)
    n = rays * step ** 2
    q = np.bincount(inv, weights=_blocks(grad, step, "sum").reshape(-1)[idx])
    rgb = _blocks(image, step, "mean").reshape(-1, 3)[idx]
    col = np.stack([np.bincount(inv, weights=rgb[:, c]) for c in range(3)], axis=1) / rays[:, None]
    area, extent = projected_area(view, vertices, faces[uniq])
    # A face reaching behind the camera, or projecting wider than twice the image
    # (a vertex just in front of the lens), cannot be cut into a chart of this view:
    # its projection runs off towards infinity. Other views or the orthophoto take it.
    sane = np.isfinite(area) & (extent <= 2 * max(view.width, view.height))
    if not sane.all():
        uniq, n, q, col, area = uniq[sane], n[sane], q[sane], col[sane], area[sane]
    frac = np.minimum(1.0, n / np.maximum(area, 1.0))
    return Observations(view_index, uniq.astype(np.int64), n, q, col, frac)


@dataclass(frozen=True, eq=False)
class Candidates:
    """All (face, view) observations, concatenated."""

    face: np.ndarray
    view: np.ndarray
    pixels: np.ndarray
    quality: np.ndarray
    colour: np.ndarray
    fraction: np.ndarray

    @classmethod
    def concat(cls, obs: list[Observations]) -> "Candidates":
        if not obs:
            z = np.zeros(0)
            return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, np.zeros((0, 3)), z)
        return cls(np.concatenate([o.faces for o in obs]),
                   np.concatenate([np.full(len(o.faces), o.view, np.int64) for o in obs]),
                   np.concatenate([o.pixels for o in obs]), np.concatenate([o.quality for o in obs]),
                   np.concatenate([o.colour for o in obs]), np.concatenate([o.fraction for o in obs]))

    def take(self, mask_or_index) -> "Candidates":
        return Candidates(self.face[mask_or_index], self.view[mask_or_index], self.pixels[mask_or_index],
                          self.quality[mask_or_index], self.colour[mask_or_index], self.fraction[mask_or_index])

    def __len__(self) -> int:
        return len(self.face)

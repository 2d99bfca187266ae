"""Rendering a textured model into a camera (Embree first hits, bilinear texture lookup):
what the held-out-view PSNR of the texture bench compares with the real frames."""
from __future__ import annotations

import numpy as np

from crossview.geometry.pinhole import PinholeCamera
from crossview.texture.export import TexturedModel
from crossview.texture.raster import sample_image


class ModelRenderer:
    def __init__(self, model: TexturedModel):
        from crossview.synthetic.render import RayCaster

        self.model = model
        self.caster = RayCaster(model.vertices, model.faces)

    def render(self, camera: PinholeCamera, px: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(RGB float32 (n, 3), hit mask (n,), model face per ray) for the pixels `px`
        (default: every pixel, row-major). Rays follow the camera's lens model, so
        the result compares with the frame as recorded (no resampling of it)."""
        K = camera.intrinsics
        if px is None:
            u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
            px = np.stack([u.ravel(), v.ravel()], axis=1)
        d = camera.ray_directions(px)
        o = np.broadcast_to(camera.center, d.shape)
        h = self.caster.cast(o, d)
        out = np.zeros((len(px), 3), np.float32)
        hit = h.hit
        idx = np.flatnonzero(hit)
        if not idx.size:
            return out, hit, h.tri
        m = self.model
        f = m.faces[h.tri[idx]]
        a, b, c = m.vertices[f[:, 0]], m.vertices[f[:, 1]], m.vertices[f[:, 2]]
        bary = _barycentric(h.points[idx], a, b, c)
        uv = np.einsum("nk,nkc->nc", bary, m.uv[f])
        page = m.face_page[h.tri[idx]]
        for k, img in enumerate(m.pages):
            sel = np.flatnonzero(page == k)
            if not sel.size:
                continue
            H, W = img.shape[:2]
            tp = np.stack([uv[sel, 0] * W - 0.5, (1.0 - uv[sel, 1]) * H - 0.5], axis=1)
            out[idx[sel]] = sample_image(img, tp)
        return out, hit, h.tri


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-30, d00 * d11 - d01 * d01, 1e-30)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.clip(np.stack([1.0 - w1 - w2, w1, w2], axis=1), 0.0, 1.0)


def psnr(err_sq_sum: float, n: int, peak: float = 255.0) -> float:
    if n == 0:
        return float("nan")
    mse = err_sq_sum / n
    return float(10 * np.log10(peak ** 2 / max(mse, 1e-12)))

"""Small image kernels of the texturing: triangle rasterization into a texel grid and
bilinear sampling. Pixel convention of `crossview.geometry`: the centre of pixel
(col, row) is at (col, row)."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _raster(tri: np.ndarray, height: int, width: int, face_out: np.ndarray, bary_out: np.ndarray) -> None:
    for k in range(tri.shape[0]):
        x0, y0 = tri[k, 0, 0], tri[k, 0, 1]
        x1, y1 = tri[k, 1, 0], tri[k, 1, 1]
        x2, y2 = tri[k, 2, 0], tri[k, 2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        c0 = max(0, int(np.floor(min(x0, x1, x2))))
        c1 = min(width - 1, int(np.ceil(max(x0, x1, x2))))
        r0 = max(0, int(np.floor(min(y0, y1, y2))))
        r1 = min(height - 1, int(np.ceil(max(y0, y1, y2))))
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                w0 = ((x1 - c) * (y2 - r) - (x2 - c) * (y1 - r)) / area
                w1 = ((x2 - c) * (y0 - r) - (x0 - c) * (y2 - r)) / area
                w2 = 1.0 - w0 - w1
                if w0 >= -1e-9 and w1 >= -1e-9 and w2 >= -1e-9:
                    face_out[r, c] = k
                    bary_out[r, c, 0] = w0
                    bary_out[r, c, 1] = w1
                    bary_out[r, c, 2] = w2


def rasterize(tri_px: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (n, 3, 2) in pixel coordinates -> (triangle index per texel, -1 outside;
    barycentric weights (H, W, 3)). A texel belongs to a triangle when its centre does."""
    face = np.full((height, width), -1, np.int64)
    bary = np.zeros((height, width, 3), np.float64)
    if len(tri_px):
        _raster(np.ascontiguousarray(tri_px, np.float64), int(height), int(width), face, bary)
    return face, bary


def sample_image(image: np.ndarray, px: np.ndarray, cubic: bool = False) -> np.ndarray:
    """Image (H, W[, C]) at pixel positions (n, 2) -> (n[, C]) float32, clamped at the border.
    uint8 images are interpolated in 8 bits (OpenCV's fixed point: within 1/2 level).
    `cubic`: bicubic instead, for cutting texels from frames (the renderer's bilinear
    lookup blurs them once more; bicubic keeps more of the frame's detail)."""
    import cv2

    px = np.asarray(px, np.float32).reshape(-1, 2)
    n = len(px)
    img = image if image.dtype in (np.uint8, np.float32) else image.astype(np.float32)
    img = np.ascontiguousarray(img)
    if n == 0:
        return np.zeros((0,) + img.shape[2:], np.float32)
    # remap's maps are images (each side < 32767): lay the points out as rows of 4096
    cols = min(n, 4096)
    rows = -(-n // cols)
    grid = np.zeros((rows * cols, 2), np.float32)
    grid[:n] = px
    grid = grid.reshape(rows, cols, 2)
    mode = cv2.INTER_CUBIC if cubic else cv2.INTER_LINEAR
    out = cv2.remap(img, grid[..., 0], grid[..., 1], mode, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape((rows * cols,) + img.shape[2:])[:n].astype(np.float32)

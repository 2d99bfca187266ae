"""Epipolar rectification of an RPC pair, one ground tile at a time (as s2p does).

Over a tile of a few hundred metres a pushbroom camera is very close to an affine
camera, so the pair has an affine fundamental matrix: a u' + b v' + c u + d v + e = 0
for a left pixel (u, v) and its right match (u', v'). It is fitted (total least
squares) to virtual correspondences: a 3D grid over the tile and its height range
projected through both bias-corrected RPCs. From it, two affine maps take each image
to a frame where epipolar lines are rows (y_left = y_right exactly under the affine
model) and, after a horizontal shear/scale/offset fitted on the same correspondences,
where the right column is close to the left one, so the disparity range is only what
the heights cause. The residual of the affine model is reported: it is the vertical
parallax the matcher cannot absorb.

Conventions: pixel centres at integer coordinates (crossview and OpenCV agree);
a left rectified pixel (x, y) matches the right rectified pixel (x + d, y).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from crossview.geometry.rpc import RPCModel


@dataclass(frozen=True)
class TileRectification:
    HL: np.ndarray              # 2x3: left image pixel -> left rectified pixel
    HR: np.ndarray              # 2x3: right image pixel -> right rectified pixel
    width: int                  # rectified tile size (both images)
    height: int
    d_min: float                # disparity range the tile's heights need (margins included)
    d_max: float
    vertical_residual_px: float  # RMS y_left - y_right of the virtual correspondences
    world_from_rect: np.ndarray  # 3x4: (x, y, d, 1) -> (lon, lat, h), the affine camera pair's inverse

    def left_source(self) -> np.ndarray:
        return _invert(self.HL)

    def right_source(self) -> np.ndarray:
        return _invert(self.HR)


def _invert(H: np.ndarray) -> np.ndarray:
    return cv2.invertAffineTransform(np.asarray(H, np.float64))


def apply_affine(H: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return H[0, 0] * u + H[0, 1] * v + H[0, 2], H[1, 0] * u + H[1, 1] * v + H[1, 2]


def virtual_correspondences(left: RPCModel, right: RPCModel, lon: tuple[float, float], lat: tuple[float, float],
                            h: tuple[float, float], n_xy: int = 9, n_h: int = 5
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ground (n, 3) lon/lat/h, left pixels (n, 2), right pixels (n, 2)) of a 3D grid."""
    L, P, H = np.meshgrid(np.linspace(*lon, n_xy), np.linspace(*lat, n_xy), np.linspace(*h, n_h), indexing="ij")
    g = np.stack([L.ravel(), P.ravel(), H.ravel()], axis=1)
    pl = np.stack(left.project(*g.T), axis=1)
    pr = np.stack(right.project(*g.T), axis=1)
    return g, pl, pr


def affine_fundamental(pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
    """(a, b, c, d, e) with a u' + b v' + c u + d v + e = 0, |(a, b, c, d)| = 1."""
    M = np.c_[pr, pl]
    mean = M.mean(axis=0)
    _, _, vt = np.linalg.svd(M - mean, full_matrices=False)
    n = vt[-1]
    return np.r_[n, -n @ mean]


def rectify_tile(left: RPCModel, right: RPCModel, lon: tuple[float, float], lat: tuple[float, float],
                 h: tuple[float, float], *, margin_px: float = 8.0, pad_px: int = 16) -> TileRectification:
    """Rectifying maps for the ground box lon x lat over heights h (min, max)."""
    g, pl, pr = virtual_correspondences(left, right, lon, lat, h)
    a, b, c, d, e = affine_fundamental(pl, pr)
    s = float(np.hypot(c, d))
    if s < 1e-12 or np.hypot(a, b) < 1e-12:
        raise ValueError("degenerate pair geometry (no parallax direction)")
    # left: a rotation putting the epipolar direction along x; right: the matching rows
    RL = np.array([[d, -c, 0.0], [c, d, 0.0]]) / s
    yR = np.array([-a, -b, -e]) / s
    xR0 = np.array([-b, a, 0.0]) / s
    ul = np.c_[pl, np.ones(len(pl))]
    ur = np.c_[pr, np.ones(len(pr))]
    xl, yl = ul @ RL[0], ul @ RL[1]
    # the right columns: a shear/scale/offset making x_right ~ x_left over all heights
    basis = np.c_[ur @ xR0, ur @ yR, np.ones(len(ur))]
    coef, *_ = np.linalg.lstsq(basis, xl, rcond=None)
    xR = coef[0] * xR0 + coef[1] * yR + np.array([0.0, 0.0, coef[2]])
    RR = np.stack([xR, yR])
    xr, yr = ur @ RR[0], ur @ RR[1]
    disp = xr - xl
    resid = float(np.sqrt(np.mean((yl - yr) ** 2)))
    # the tile: the left footprint of the ground box, widened so right matches stay inside
    d_min, d_max = float(disp.min() - margin_px), float(disp.max() + margin_px)
    x0 = np.floor(xl.min() - pad_px + min(d_min, 0.0))
    x1 = np.ceil(xl.max() + pad_px + max(d_max, 0.0))
    y0 = np.floor(min(yl.min(), yr.min()) - pad_px)
    y1 = np.ceil(max(yl.max(), yr.max()) + pad_px)
    shift = np.array([[0.0, 0.0, -x0], [0.0, 0.0, -y0]])
    HL, HR = RL + shift, RR + shift
    xl, yl = apply_affine(HL, pl[:, 0], pl[:, 1])
    xr, _ = apply_affine(HR, pr[:, 0], pr[:, 1])
    world, *_ = np.linalg.lstsq(np.c_[xl, yl, xr - xl, np.ones(len(xl))], g, rcond=None)
    return TileRectification(HL, HR, int(x1 - x0) + 1, int(y1 - y0) + 1, d_min, d_max, resid, world.T)


def source_window(H: np.ndarray, width: int, height: int, image_shape: tuple[int, int], pad: int = 4
                  ) -> tuple[int, int, int, int] | None:
    """(col0, row0, cols, rows) of the image region a rectified tile samples, clipped; None if outside."""
    inv = _invert(H)
    cx = np.array([0, width - 1, width - 1, 0], float)
    cy = np.array([0, 0, height - 1, height - 1], float)
    u, v = apply_affine(inv, cx, cy)
    c0 = max(int(np.floor(u.min())) - pad, 0)
    r0 = max(int(np.floor(v.min())) - pad, 0)
    c1 = min(int(np.ceil(u.max())) + pad, image_shape[1] - 1)
    r1 = min(int(np.ceil(v.max())) + pad, image_shape[0] - 1)
    if c1 <= c0 or r1 <= r0:
        return None
    return c0, r0, c1 - c0 + 1, r1 - r0 + 1


def warp(image: np.ndarray, H: np.ndarray, width: int, height: int, origin: tuple[int, int] = (0, 0),
         valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Resample `image` (a window whose pixel (0, 0) is image pixel `origin`) into the
    rectified tile. Returns (float32 tile, bool mask of pixels with image support)."""
    M = H.astype(np.float64).copy()
    # rectified <- window pixel: the window's pixel (i, j) is image pixel (i + c0, j + r0)
    M[:, 2] += M[:, 0] * origin[0] + M[:, 1] * origin[1]
    img = np.asarray(image, np.float32)
    out = cv2.warpAffine(img, M, (width, height), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0.0)
    support = np.ones(img.shape, np.uint8) if valid is None else valid.astype(np.uint8)
    mask = cv2.warpAffine(support, M, (width, height), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0) > 0
    # cubic overshoot at the support's border is not image content
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    out[~mask] = 0.0
    return out, mask

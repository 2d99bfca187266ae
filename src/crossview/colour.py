"""The sRGB transfer function (IEC 61966-2-1), shared by the synthetic camera and the
texture's exposure harmonisation: gains act on linear light, images are stored encoded."""
from __future__ import annotations

import numpy as np


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear light (0-1) -> sRGB-encoded values (0-1), not clipped above."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.clip(x, 0.0031308, None), 1 / 2.4) - 0.055)


def srgb_decode(v: np.ndarray) -> np.ndarray:
    """sRGB-encoded values (0-1) -> linear light."""
    v = np.asarray(v)
    return np.where(v <= 0.04045, v / 12.92, np.power((np.clip(v, 0.04045, None) + 0.055) / 1.055, 2.4))


def scale_8bit(values: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """8-bit sRGB values (n, 3) float times a linear-light gain (n,), as float 8-bit."""
    lin = srgb_decode(np.asarray(values, np.float32) / np.float32(255.0)) * np.asarray(gain, np.float32)[:, None]
    return np.clip(srgb_encode(lin) * 255.0, 0, 255).astype(np.float32)

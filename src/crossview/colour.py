"""The sRGB transfer function (IEC 61966-2-1), shared by the synthetic camera and the
texture's exposure harmonisation: gains act on linear light, images are stored encoded."""
from __future__ import annotations

import functools

import numpy as np


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear light (0-1) -> sRGB-encoded values (0-1), not clipped above."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.clip(x, 0.0031308, None), 1 / 2.4) - 0.055)


def srgb_decode(v: np.ndarray) -> np.ndarray:
    """sRGB-encoded values (0-1) -> linear light."""
    v = np.asarray(v)
    return np.where(v <= 0.04045, v / 12.92, np.power((np.clip(v, 0.04045, None) + 0.055) / 1.055, 2.4))


_ENCODE_STEPS = 1 << 14     # linear-light bins of the encoding table: 0.2 levels at black, finer above


@functools.cache
def _tables() -> tuple[np.ndarray, np.ndarray]:
    """Decoding of the 256 levels, and encoding of `_ENCODE_STEPS` + 1 linear values."""
    dec = srgb_decode(np.arange(256) / 255.0).astype(np.float32)
    enc = (srgb_encode(np.arange(_ENCODE_STEPS + 1) / _ENCODE_STEPS) * 255.0).astype(np.float32)
    return dec, enc


def scale_8bit(values: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """8-bit sRGB values (n, 3) times a linear-light gain (n,), as float 8-bit levels.

    Through tables (values rounded to whole levels first): the texture scales hundreds
    of millions of texels, and two powers per value cost minutes on the medium city."""
    dec, enc = _tables()
    v = np.clip(np.rint(np.asarray(values, np.float32)), 0, 255).astype(np.uint8)
    lin = dec[v] * np.asarray(gain, np.float32)[:, None]
    idx = np.minimum(lin * np.float32(_ENCODE_STEPS) + np.float32(0.5), np.float32(_ENCODE_STEPS)).astype(np.int32)
    return enc[idx]

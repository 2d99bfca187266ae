"""Rational polynomial camera (RPC00B), vectorised.

    row = LINE_OFF + LINE_SCALE * Num_L(P, L, H) / Den_L(P, L, H)
    col = SAMP_OFF + SAMP_SCALE * Num_S(P, L, H) / Den_S(P, L, H)

with P, L, H the latitude, longitude and height normalised by their offsets and
scales, and the 20 cubic terms in RPC00B order (the order GDAL and the NITF
standard use). Pixel (0, 0) is the centre of the top-left pixel.

An image-space bias correction (shift or affine, seed 3.1 relative orientation)
is part of the model: `project` returns corrected pixels, `localize` inverts it.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

_KEYS_SCALAR = ("LINE_OFF", "SAMP_OFF", "LAT_OFF", "LONG_OFF", "HEIGHT_OFF",
                "LINE_SCALE", "SAMP_SCALE", "LAT_SCALE", "LONG_SCALE", "HEIGHT_SCALE")
_KEYS_COEFF = ("LINE_NUM_COEFF", "LINE_DEN_COEFF", "SAMP_NUM_COEFF", "SAMP_DEN_COEFF")


_CHUNK = 1 << 16


def _terms(L: np.ndarray, P: np.ndarray, H: np.ndarray) -> np.ndarray:
    """The 20 RPC00B monomials, shape (20, n)."""
    return np.stack([
        np.ones_like(L), L, P, H, L * P, L * H, P * H, L * L, P * P, H * H,
        P * L * H, L ** 3, L * P * P, L * H * H, L * L * P, P ** 3, P * H * H,
        L * L * H, P * P * H, H ** 3,
    ])


def _terms_dL(L, P, H):
    z, o = np.zeros_like(L), np.ones_like(L)
    return np.stack([z, o, z, z, P, H, z, 2 * L, z, z, P * H, 3 * L * L, P * P, H * H,
                     2 * L * P, z, z, 2 * L * H, z, z])


def _terms_dP(L, P, H):
    z, o = np.zeros_like(L), np.ones_like(L)
    return np.stack([z, z, o, z, L, z, H, z, 2 * P, z, L * H, z, 2 * L * P, z, L * L,
                     3 * P * P, H * H, z, 2 * P * H, z])


def _terms_dH(L, P, H):
    z, o = np.zeros_like(L), np.ones_like(L)
    return np.stack([z, z, z, o, z, L, P, z, z, 2 * H, P * L, z, z, 2 * L * H, z, z, 2 * P * H,
                     L * L, P * P, 3 * H * H])


@dataclass(frozen=True)
class RPCModel:
    line_off: float
    samp_off: float
    lat_off: float
    lon_off: float
    height_off: float
    line_scale: float
    samp_scale: float
    lat_scale: float
    lon_scale: float
    height_scale: float
    line_num: np.ndarray
    line_den: np.ndarray
    samp_num: np.ndarray
    samp_den: np.ndarray
    # Image-space correction applied after the polynomial: [col, row] -> A @ [col, row] + b.
    bias_A: np.ndarray = field(default_factory=lambda: np.eye(2))
    bias_b: np.ndarray = field(default_factory=lambda: np.zeros(2))

    # -- construction ----------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> "RPCModel":
        """From GDAL-style RPC metadata (keys as in the GeoTIFF RPC domain / .RPB)."""
        up = {k.upper(): v for k, v in d.items()}
        missing = [k for k in _KEYS_SCALAR + _KEYS_COEFF if k not in up]
        if missing:
            raise ValueError(f"RPC metadata lacks {', '.join(missing)}")

        def coeffs(k):
            v = up[k]
            arr = np.array(v.split() if isinstance(v, str) else v, dtype=np.float64).ravel()
            if arr.size != 20:
                raise ValueError(f"{k} has {arr.size} coefficients, expected 20")
            return arr

        s = {k: float(str(up[k]).split()[0]) for k in _KEYS_SCALAR}
        for k in ("LINE_SCALE", "SAMP_SCALE", "LAT_SCALE", "LONG_SCALE", "HEIGHT_SCALE"):
            if s[k] == 0:
                raise ValueError(f"{k} is zero")
        return cls(s["LINE_OFF"], s["SAMP_OFF"], s["LAT_OFF"], s["LONG_OFF"], s["HEIGHT_OFF"],
                   s["LINE_SCALE"], s["SAMP_SCALE"], s["LAT_SCALE"], s["LONG_SCALE"], s["HEIGHT_SCALE"],
                   coeffs("LINE_NUM_COEFF"), coeffs("LINE_DEN_COEFF"),
                   coeffs("SAMP_NUM_COEFF"), coeffs("SAMP_DEN_COEFF"))

    def to_dict(self) -> dict[str, str]:
        """GDAL RPC-domain metadata (the polynomial only: a bias is baked in by the caller)."""
        f = lambda x: f"{x:.15g}"
        d = {"LINE_OFF": f(self.line_off), "SAMP_OFF": f(self.samp_off), "LAT_OFF": f(self.lat_off),
             "LONG_OFF": f(self.lon_off), "HEIGHT_OFF": f(self.height_off),
             "LINE_SCALE": f(self.line_scale), "SAMP_SCALE": f(self.samp_scale),
             "LAT_SCALE": f(self.lat_scale), "LONG_SCALE": f(self.lon_scale),
             "HEIGHT_SCALE": f(self.height_scale)}
        for k, v in zip(_KEYS_COEFF, (self.line_num, self.line_den, self.samp_num, self.samp_den)):
            d[k] = " ".join(f(x) for x in v)
        return d

    def with_bias(self, A: np.ndarray | None = None, b: np.ndarray | None = None) -> "RPCModel":
        return replace(self, bias_A=np.eye(2) if A is None else np.asarray(A, float),
                       bias_b=np.zeros(2) if b is None else np.asarray(b, float))

    # -- normalisation ------------------------------------------------------------
    def _norm(self, lon, lat, h):
        return ((np.asarray(lon, np.float64) - self.lon_off) / self.lon_scale,
                (np.asarray(lat, np.float64) - self.lat_off) / self.lat_scale,
                (np.asarray(h, np.float64) - self.height_off) / self.height_scale)

    def _raw(self, L, P, H):
        if L.size > _CHUNK:
            # The 20 monomials of a whole grid would be 160 bytes per point of temporaries
            # (5 GB for a 33 M-cell DSM); per chunk they stay in cache. Same values.
            col, row = np.empty(L.size), np.empty(L.size)
            for s in range(0, L.size, _CHUNK):
                col[s:s + _CHUNK], row[s:s + _CHUNK] = self._raw(L[s:s + _CHUNK], P[s:s + _CHUNK], H[s:s + _CHUNK])
            return col, row
        T = _terms(L, P, H)
        row = self.line_off + self.line_scale * (self.line_num @ T) / (self.line_den @ T)
        col = self.samp_off + self.samp_scale * (self.samp_num @ T) / (self.samp_den @ T)
        return col, row

    # -- the model --------------------------------------------------------------------
    def project(self, lon, lat, h) -> tuple[np.ndarray, np.ndarray]:
        """(lon, lat, h) in degrees / metres above the ellipsoid -> (col, row)."""
        lon, lat, h = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (lon, lat, h)))
        shape = lon.shape
        L, P, H = (a.ravel() for a in self._norm(lon, lat, h))
        col, row = self._raw(L, P, H)
        c = self.bias_A @ np.stack([col, row]) + self.bias_b[:, None]
        return c[0].reshape(shape), c[1].reshape(shape)

    def project_with_jacobian(self, lon, lat, h) -> tuple[np.ndarray, np.ndarray]:
        """Flat arrays -> (pixels (n, 2) [col, row], Jacobian (n, 2, 3) per unit lon, lat, h),
        bias correction included: analytic, for dense triangulation."""
        L, P, H = (a.ravel() for a in self._norm(lon, lat, h))
        T, dT = _terms(L, P, H), (_terms_dL(L, P, H), _terms_dP(L, P, H), _terms_dH(L, P, H))
        scales = (self.lon_scale, self.lat_scale, self.height_scale)
        raw = np.empty((L.size, 2))
        Jraw = np.empty((L.size, 2, 3))
        for i, (num, den, off, sc) in enumerate(((self.samp_num, self.samp_den, self.samp_off, self.samp_scale),
                                                 (self.line_num, self.line_den, self.line_off, self.line_scale))):
            n, d = num @ T, den @ T
            raw[:, i] = off + sc * n / d
            for j in range(3):
                Jraw[:, i, j] = sc * ((num @ dT[j]) * d - n * (den @ dT[j])) / d ** 2 / scales[j]
        px = raw @ self.bias_A.T + self.bias_b
        return px, np.einsum("ab,nbj->naj", self.bias_A, Jraw)

    def localize(self, col, row, h, *, tol_px: float = 1e-8, max_iter: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """(col, row, h) -> (lon, lat): Newton on the analytic Jacobian, all points at once."""
        col, row, h = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (col, row, h)))
        shape = col.shape
        target = np.linalg.solve(self.bias_A, np.stack([col.ravel(), row.ravel()]) - self.bias_b[:, None])
        H = (h.ravel() - self.height_off) / self.height_scale
        L = np.zeros_like(H)
        P = np.zeros_like(H)
        for _ in range(max_iter):
            T = _terms(L, P, H)
            TL, TP = _terms_dL(L, P, H), _terms_dP(L, P, H)
            nl, dl = self.line_num @ T, self.line_den @ T
            ns, ds = self.samp_num @ T, self.samp_den @ T
            row_i = self.line_off + self.line_scale * nl / dl
            col_i = self.samp_off + self.samp_scale * ns / ds
            # d(n/d) = (n' d - n d') / d^2
            r_L = self.line_scale * ((self.line_num @ TL) * dl - nl * (self.line_den @ TL)) / dl ** 2
            r_P = self.line_scale * ((self.line_num @ TP) * dl - nl * (self.line_den @ TP)) / dl ** 2
            c_L = self.samp_scale * ((self.samp_num @ TL) * ds - ns * (self.samp_den @ TL)) / ds ** 2
            c_P = self.samp_scale * ((self.samp_num @ TP) * ds - ns * (self.samp_den @ TP)) / ds ** 2
            ec, er = target[0] - col_i, target[1] - row_i
            det = c_L * r_P - c_P * r_L
            dL = (r_P * ec - c_P * er) / det
            dP = (-r_L * ec + c_L * er) / det
            L += dL
            P += dP
            if max(np.max(np.abs(ec), initial=0), np.max(np.abs(er), initial=0)) < tol_px:
                break
        lon = L * self.lon_scale + self.lon_off
        lat = P * self.lat_scale + self.lat_off
        return lon.reshape(shape), lat.reshape(shape)

    # -- derived geometry --------------------------------------------------------------------
    def view_direction(self, col: float, row: float, h: float | None = None) -> tuple[float, float]:
        """(zenith, azimuth) in degrees of the ray through a pixel, seen from the ground.

        From where the pixel lands on two heights: the horizontal shift per metre of
        height is tan(zenith); its direction (towards the satellite) the azimuth,
        clockwise from north.
        """
        h0 = self.height_off if h is None else h
        dh = max(self.height_scale * 0.1, 10.0)
        lon, lat = self.localize(np.array([col, col]), np.array([row, row]), np.array([h0, h0 + dh]))
        from crossview.geometry.geodesy import meters_per_degree

        mx, my = meters_per_degree(float(lat[0]))
        de = (lon[1] - lon[0]) * mx
        dn = (lat[1] - lat[0]) * my
        zen = np.degrees(np.arctan2(np.hypot(de, dn), dh))
        az = np.degrees(np.arctan2(de, dn)) % 360.0
        return float(zen), float(az)

    def gsd_m(self, col: float, row: float, h: float | None = None) -> float:
        """Ground sampling distance at a pixel: mean ground size of a one-pixel step."""
        h0 = self.height_off if h is None else h
        lon, lat = self.localize(np.array([col, col + 1, col]), np.array([row, row, row + 1]), h0)
        from crossview.geometry.geodesy import meters_per_degree

        mx, my = meters_per_degree(float(lat[0]))
        dx = np.hypot((lon[1] - lon[0]) * mx, (lat[1] - lat[0]) * my)
        dy = np.hypot((lon[2] - lon[0]) * mx, (lat[2] - lat[0]) * my)
        return float(np.sqrt(dx * dy))

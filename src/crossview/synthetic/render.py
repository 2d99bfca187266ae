"""Ray casting of the synthetic city with Embree (embreex, the engine trimesh wraps):
first hits, sun shadows, and Lambertian sun + sky shading.

Rays go to Embree in float32, so every origin is first moved close to the scene
(satellite rays start just above the tallest building, not 600 km away).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

CHUNK = 1 << 20


@dataclass(frozen=True)
class Hits:
    tri: np.ndarray        # (n,) int64, -1 where the ray missed
    t: np.ndarray          # (n,) distance along the (unit) ray
    points: np.ndarray     # (n, 3) float64 hit points (NaN on a miss)
    normals: np.ndarray    # (n, 3) unit face normals turned towards the ray origin

    @property
    def hit(self) -> np.ndarray:
        return self.tri >= 0


def _finite_rows(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Rows whose origin and direction are finite. Embree misses a NaN ray too, but only
    after visiting the whole scene: 200x the time of a real ray on the small city's
    mesh, and the large city's matcher bench spent over 20 min on its missed rays."""
    return np.flatnonzero(np.isfinite(origins).all(axis=1) & np.isfinite(dirs).all(axis=1))


class RayCaster:
    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        # plane offset of every triangle: the hit distance follows from the primitive id
        # alone, so Embree need not return its full hit record (a third faster)
        self._plane_d = np.einsum("ij,ij->i", self.face_normals, tri[:, 0])
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self._scene, tri.astype(np.float32))
        self.zmax = float(self.vertices[:, 2].max())
        self.zmin = float(self.vertices[:, 2].min())

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        origins = np.asarray(origins, np.float64)
        dirs = np.asarray(dirs, np.float64)
        n = len(origins)
        tri = np.full(n, -1, np.int64)
        rows = _finite_rows(origins, dirs)
        for s in range(0, len(rows), CHUNK):
            r = rows[s:s + CHUNK]
            tri[r] = self._scene.run(origins[r].astype(np.float32), dirs[r].astype(np.float32))
        hit = tri >= 0
        idx = np.flatnonzero(hit)
        nh = self.face_normals[tri[idx]]
        dn = np.einsum("ij,ij->i", nh, dirs[idx])
        t = np.full(n, np.nan)
        t[idx] = (self._plane_d[tri[idx]] - np.einsum("ij,ij->i", nh, origins[idx])) / dn
        points = origins + dirs * t[:, None]
        normals = np.full((n, 3), np.nan)
        nh[dn > 0] *= -1
        normals[idx] = nh
        return Hits(tri, t, points, normals)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        n = len(origins)
        occ = np.zeros(n, bool)
        rows = _finite_rows(origins, dirs)
        for s in range(0, len(rows), CHUNK):
            r = rows[s:s + CHUNK]
            hit = self._scene.run(np.asarray(origins[r], np.float32), np.asarray(dirs[r], np.float32),
                                  query="OCCLUDED")
            occ[r] = np.asarray(hit) >= 0
        return occ

    def heights_from_above(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """First return of vertical rays: the LiDAR-like DSM value at (x, y); NaN off the mesh."""
        o = np.stack([x, y, np.full_like(x, self.zmax + 10.0)], axis=-1).reshape(-1, 3)
        d = np.tile([0.0, 0.0, -1.0], (len(o), 1))
        h = self.cast(o, d)
        return h.points[:, 2].reshape(np.shape(x))


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector towards the sun, azimuth clockwise from north (x east, y north, z up)."""
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])


@dataclass(frozen=True)
class Lighting:
    sun: np.ndarray            # unit vector towards the sun
    sun_irradiance: float = 1.0
    sky_irradiance: float = 0.25


AlbedoFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(points (n,3), normals (n,3), triangle ids (n,)) -> reflectance (n, bands)."""


def shade(caster: RayCaster, hits: Hits, albedo: AlbedoFn, light: Lighting, bands: int,
          background: float = 0.0) -> np.ndarray:
    """Radiance per ray: albedo x (sun x cos x unshadowed + sky x sky-view), (n, bands) float32."""
    n = len(hits.tri)
    out = np.full((n, bands), background, np.float32)
    idx = np.flatnonzero(hits.hit)
    if idx.size == 0:
        return out
    p, nrm = hits.points[idx], hits.normals[idx]
    cos = nrm @ light.sun
    lit = cos > 0
    # offset along the normal so a shadow ray does not hit its own triangle
    origin = p[lit] + nrm[lit] * 0.02
    shadow = np.zeros(idx.size, bool)
    shadow[np.flatnonzero(lit)] = caster.occluded(origin, np.broadcast_to(light.sun, origin.shape))
    direct = np.where(lit & ~shadow, cos, 0.0) * light.sun_irradiance
    sky = light.sky_irradiance * (0.6 + 0.4 * nrm[:, 2])
    a = albedo(p, nrm, hits.tri[idx])
    out[idx] = (a * (direct + sky)[:, None]).astype(np.float32)
    return out


def hemisphere_directions(n: int) -> np.ndarray:
    """n unit vectors spread evenly over the upper hemisphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1 - i / n
    phi = i * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def exterior_faces(caster: RayCaster, n_dirs: int = 32, offset_m: float = 0.05) -> np.ndarray:
    """Faces that can be seen from outside the scene: from a point just off the face on
    its outward side (the city's meshes are oriented), at least one ray over the
    hemisphere around the normal escapes without heading under the world (d_z > -0.2:
    near-horizontal rays may leave past the edge, steeper ones would only pass under the
    terrain sheet). Terrain under buildings, buried wall bottoms and faces sealed inside
    stacked blocks fail: no camera or LiDAR can see them, so the truth leaves them out."""
    tri = caster.vertices[caster.faces]
    centroid = tri.mean(axis=1)
    n = caster.face_normals
    base = hemisphere_directions(n_dirs)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(np.broadcast_to(z, n.shape), n)            # rotation axis * sin, from +z to n
    c = n[:, 2]
    out = np.zeros(len(tri), bool)
    todo = np.arange(len(tri))
    for d0 in base:
        if todo.size == 0:
            break
        vv, cc = v[todo], c[todo]
        k = 1.0 / np.maximum(1.0 + cc, 1e-9)
        d = d0 + np.cross(vv, d0) + np.cross(vv, np.cross(vv, d0)) * k[:, None]   # Rodrigues
        down = cc < -0.999999                                 # normal straight down: mirror
        d[down] = d0 * np.array([1.0, 1.0, -1.0])
        o = centroid[todo] + n[todo] * offset_m
        esc = ~caster.occluded(o, d) & (d[:, 2] > -0.2)
        out[todo[esc]] = True
        todo = todo[~esc]
    return out

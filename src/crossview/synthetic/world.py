"""The synthetic world per process: layout, meshes and ray casters, built from
(scene, seed) alone so that executor tasks rebuild what they need instead of
shipping an Embree scene between processes (it cannot be pickled).

`large` is rendered tile by tile: a task asks `world_for(box)` and gets only the
city blocks touching that box (snapped to TILE_M so neighbouring tasks share a
cached build), never the whole multi-km² mesh.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from crossview.geometry.geodesy import LocalFrame
from crossview.synthetic.render import RayCaster

# The OSU campus, Columbus, Ohio: the seed chapter's test site. Ellipsoidal height
# (WGS84) of the ground there is about 190 m (orthometric ~223 m, geoid ~ -33 m).
SITE_LON, SITE_LAT, SITE_H = -83.0145, 40.0005, 190.0
TILE_M = 250.0
TILED_SCENES = ("large",)


def site_frame() -> LocalFrame:
    return LocalFrame.around(SITE_LON, SITE_LAT, SITE_H, round_to=1.0)


@dataclass
class World:
    scene: str
    seed: int
    spec: object
    city: object
    caster: RayCaster
    frame: LocalFrame

    def albedo(self, points: np.ndarray, normals: np.ndarray, tri: np.ndarray, min_feature_m: float = 0.0
               ) -> np.ndarray:
        """Reflectance; `min_feature_m` averages out detail finer than a pixel's footprint
        (a satellite pixel integrates its 0.3-0.5 m; a point sample would alias)."""
        from crossview.synthetic.materials import albedo

        return albedo(self.city, points, normals, self.city.face_material[tri], self.city.face_object[tri],
                      min_feature_m=min_feature_m)

    @property
    def bounds(self) -> tuple[float, float, float, float, float, float]:
        xmin, ymin, xmax, ymax = self.city.extent
        return (xmin, ymin, xmax, ymax, self.caster.zmin, self.caster.zmax)


@lru_cache(maxsize=2)
def get_layout(scene: str, seed: int):
    """Streets, blocks, buildings and trees of the whole city, without meshes (cheap)."""
    from crossview.synthetic.city import city_layout
    from crossview.synthetic.scene import CitySpec

    return city_layout(CitySpec.preset(scene), seed)


@lru_cache(maxsize=4)
def get_world(scene: str, seed: int, bounds: tuple[float, float, float, float] | None = None) -> World:
    from crossview.synthetic.city import build_city
    from crossview.synthetic.scene import CitySpec

    spec = CitySpec.preset(scene)
    city = build_city(spec, seed, bounds)
    return World(scene, seed, spec, city, RayCaster(city.vertices, city.faces), site_frame())


def world_for(scene: str, seed: int, box: tuple[float, float, float, float]) -> World:
    """The world a task needs to render what lies inside `box` (x0, y0, x1, y1)."""
    if scene not in TILED_SCENES:
        return get_world(scene, seed)
    snapped = (math.floor(box[0] / TILE_M) * TILE_M, math.floor(box[1] / TILE_M) * TILE_M,
               math.ceil(box[2] / TILE_M) * TILE_M, math.ceil(box[3] / TILE_M) * TILE_M)
    return get_world(scene, seed, snapped)


@lru_cache(maxsize=2)
def scene_bounds(scene: str, seed: int) -> tuple[float, float, float, float, float, float]:
    """(xmin, ymin, xmax, ymax, zmin, zmax) of the whole city, from its layout."""
    if scene not in TILED_SCENES:
        return get_world(scene, seed).bounds
    lay = get_layout(scene, seed)
    xmin, ymin, xmax, ymax = lay.extent
    X, Y = np.meshgrid(np.linspace(xmin, xmax, 201), np.linspace(ymin, ymax, 201))
    ground = lay.terrain_height(X, Y)
    tops = [b.top_z for b in lay.buildings] + [t.crown_z + t.crown_height for t in lay.trees]
    return (xmin, ymin, xmax, ymax, float(ground.min()) - 1.5, max(float(ground.max()), max(tops, default=0.0)))

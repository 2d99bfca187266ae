"""One synthetic world per process: the city, its ray caster and its albedo, built
from (scene, seed) alone so that executor tasks rebuild it instead of shipping an
Embree scene between processes (it cannot be pickled)."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from crossview.geometry.geodesy import LocalFrame
from crossview.synthetic.render import RayCaster

# The OSU campus, Columbus, Ohio: the seed chapter's test site. Ellipsoidal height
# (WGS84) of the ground there is about 190 m (orthometric ~223 m, geoid ~ -33 m).
SITE_LON, SITE_LAT, SITE_H = -83.0145, 40.0005, 190.0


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
def get_world(scene: str, seed: int) -> World:
    from crossview.synthetic.city import build_city
    from crossview.synthetic.scene import CitySpec

    spec = CitySpec.preset(scene)
    city = build_city(spec, seed)
    caster = RayCaster(city.vertices, city.faces)
    frame = LocalFrame.around(SITE_LON, SITE_LAT, SITE_H, round_to=1.0)
    return World(scene, seed, spec, city, caster, frame)

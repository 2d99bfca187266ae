"""Parameters of the synthetic city, its size presets, and the stable seeding that
every random choice in it derives from.

Every generator seeds its own `np.random.default_rng(seed_for(seed, purpose, *idx))`,
so a city block, a street line or a noise field can be rebuilt from its key alone,
whatever else was or was not generated in the same process (tiles of a large city).
"""
from __future__ import annotations

import hashlib
import operator
from dataclasses import dataclass, fields, replace


def seed_for(*key: str | int) -> int:
    """A 64-bit seed from a key such as (seed, "block", i, j).

    blake2b rather than `hash()`: Python salts string hashes per process, and the
    seed must be the same in every worker and every run.
    """
    if not key:
        raise ValueError("seed_for needs at least one key part")
    parts = []
    for k in key:
        if isinstance(k, str):
            parts.append(k)
        elif hasattr(k, "__index__"):
            parts.append(str(operator.index(k)))
        else:
            raise TypeError(f"seed key parts must be str or int, got {type(k).__name__}")
    digest = hashlib.blake2b("\x1f".join(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def _check_range(name: str, lo: float, hi: float, low_bound: float = 0.0) -> None:
    if not (low_bound <= lo <= hi):
        raise ValueError(f"{name} must satisfy {low_bound} <= min <= max, got ({lo}, {hi})")


def _check_fraction(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value}")


@dataclass(frozen=True)
class CitySpec:
    """What the city looks like; the seed passed to `build_city` picks one instance.

    Lengths in metres, angles in degrees. The city covers
    [-W/2, W/2] x [-H/2, H/2] of the local frame (x east, y north, z up).
    """

    extent_m: tuple[float, float] = (500.0, 500.0)
    # clear block depth between street edges (before the jitter of the street nodes)
    block_size_m: tuple[float, float] = (50.0, 110.0)
    # full street width, kerb to kerb plus both sidewalks
    street_width_m: tuple[float, float] = (10.0, 18.0)
    sidewalk_m: float = 2.5
    grid_rotation_deg: float = 12.0          # the street grid turns by up to this, city-wide
    street_jitter_m: float = 2.0             # per-intersection displacement
    street_skew_deg: float = 1.5             # per-line direction change, capped by the extent
    street_omit_fraction: float = 0.12       # share of interior street segments dropped (bigger blocks)
    # median peak-to-peak relief over a square one wavelength wide (more over a larger city)
    terrain_amplitude_m: float = 8.0
    terrain_wavelength_m: float = 400.0      # longest terrain octave
    terrain_octaves: int = 4
    terrain_step_m: float = 2.0
    storeys: tuple[int, int] = (1, 20)
    storey_height_m: tuple[float, float] = (3.0, 3.5)
    downtown_radius_m: float = 200.0         # blocks within it lean to mid- and high-rise
    park_fraction: float = 0.12
    # shares of the parcels large enough for the shape (courtyards: mid- and high-rise only)
    l_shape_fraction: float = 0.25
    courtyard_fraction: float = 0.3
    pitched_roof_fraction: float = 0.35      # of the low-rise buildings (rectangles only)
    parapet_fraction: float = 0.5            # of the flat roofs
    rooftop_object_fraction: float = 0.5     # of the flat roofs large enough for one
    setback_m: tuple[float, float] = (2.0, 6.0)
    building_spacing_m: float = 3.0
    building_skew_deg: float = 3.0           # footprint rotation relative to its block
    tree_density_per_ha: float = 70.0        # in parks; yards get `yard_tree_factor` of it
    yard_tree_factor: float = 0.3
    street_tree_fraction: float = 0.55       # of the block sides that get a row of trees
    street_tree_spacing_m: tuple[float, float] = (8.0, 14.0)
    crown_radius_m: tuple[float, float] = (2.0, 5.0)

    def __post_init__(self):
        w, h = self.extent_m
        if w <= 0 or h <= 0:
            raise ValueError(f"extent_m must be positive, got {self.extent_m}")
        _check_range("block_size_m", *self.block_size_m, low_bound=10.0)
        _check_range("street_width_m", *self.street_width_m, low_bound=2 * self.sidewalk_m + 4.0)
        _check_range("storeys", *self.storeys, low_bound=1)
        _check_range("storey_height_m", *self.storey_height_m, low_bound=2.0)
        _check_range("setback_m", *self.setback_m)
        _check_range("street_tree_spacing_m", *self.street_tree_spacing_m, low_bound=1.0)
        _check_range("crown_radius_m", *self.crown_radius_m, low_bound=0.5)
        for f in ("park_fraction", "l_shape_fraction", "courtyard_fraction", "pitched_roof_fraction",
                  "parapet_fraction", "rooftop_object_fraction", "street_tree_fraction",
                  "street_omit_fraction", "yard_tree_factor"):
            _check_fraction(f, getattr(self, f))
        for f in ("terrain_amplitude_m", "tree_density_per_ha", "street_jitter_m", "grid_rotation_deg",
                  "street_skew_deg", "building_skew_deg"):
            if getattr(self, f) < 0:
                raise ValueError(f"{f} must be >= 0, got {getattr(self, f)}")
        if self.terrain_step_m <= 0 or self.terrain_wavelength_m <= 0 or self.terrain_octaves < 1:
            raise ValueError("terrain_step_m, terrain_wavelength_m and terrain_octaves must be positive")
        if self.building_spacing_m < 0 or self.sidewalk_m <= 0:
            raise ValueError("building_spacing_m must be >= 0 and sidewalk_m > 0")
        # a street node may move by the jitter on both sides of a block
        if self.block_size_m[0] < 4 * self.street_jitter_m + 20.0:
            raise ValueError("block_size_m[0] too small for street_jitter_m")

    @property
    def extent(self) -> tuple[float, float, float, float]:
        w, h = self.extent_m
        return (-w / 2, -h / 2, w / 2, h / 2)

    seed_for = staticmethod(seed_for)

    @classmethod
    def preset(cls, name: str) -> CitySpec:
        try:
            return _PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown city preset {name!r}; choose one of {sorted(_PRESETS)}") from None

    def with_(self, **changes) -> CitySpec:
        """A copy with some fields changed (validated like a new spec)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"unknown CitySpec fields {sorted(unknown)}")
        return replace(self, **changes)


_PRESETS = {
    # CI runs the whole pipeline on `small`: blocks a little smaller than the city
    # range so that 180 m still holds a street network with loops (3 x 3 blocks).
    "small": CitySpec(extent_m=(180.0, 180.0), block_size_m=(40.0, 62.0), terrain_amplitude_m=4.0,
                      terrain_wavelength_m=220.0, terrain_octaves=3, downtown_radius_m=80.0,
                      street_omit_fraction=0.08, park_fraction=0.06),
    "medium": CitySpec(),
    "large": CitySpec(extent_m=(2000.0, 2000.0), terrain_amplitude_m=12.0, terrain_wavelength_m=900.0,
                      terrain_octaves=5, downtown_radius_m=500.0),
}

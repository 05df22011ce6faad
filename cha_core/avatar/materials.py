"""Cloth material presets (StVK Lamé parameters, bending, density) and HOOD-style randomisation.

Ranges follow the HOOD configs (ENVIRONMENT.md "Physics"): mu 15,909-63,636 Pa (log-uniform),
lambda 3,535-93,334 Pa (uniform), bending 6.4e-8-1.3e-3 N m (log-uniform),
density 0.043-0.7 kg/m^2 (uniform), thickness 4.7e-4 m.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

THICKNESS_M = 4.7e-4


@dataclass(frozen=True)
class ParameterRange:
    """A closed interval sampled uniformly, or log-uniformly when `log` is set."""

    low: float
    high: float
    log: bool = False

    def sample(self, rng: np.random.Generator) -> float:
        if self.log:
            return float(np.exp(rng.uniform(np.log(self.low), np.log(self.high))))
        return float(rng.uniform(self.low, self.high))

    def contains(self, value: float) -> bool:
        return self.low <= value <= self.high


HOOD_RANGES = {
    "lame_mu": ParameterRange(15_909.0, 63_636.0, log=True),
    "lame_lambda": ParameterRange(3_535.0, 93_334.0),
    "bending_stiffness": ParameterRange(6.4e-8, 1.3e-3, log=True),
    "density": ParameterRange(0.043, 0.7),
}


@dataclass(frozen=True)
class Material:
    """Cloth material in SI units: density kg/m^2, Lamé mu/lambda Pa, bending N m, thickness m."""

    name: str
    density: float
    lame_mu: float
    lame_lambda: float
    bending_stiffness: float
    thickness: float = THICKNESS_M

    def validate(self) -> None:
        for key, bounds in HOOD_RANGES.items():
            if not bounds.contains(getattr(self, key)):
                raise ValueError(f"material {self.name!r}: {key}={getattr(self, key)} outside "
                                 f"[{bounds.low}, {bounds.high}]")
        if self.thickness <= 0:
            raise ValueError(f"material {self.name!r}: thickness must be > 0")


MATERIAL_PRESETS: dict[str, Material] = {
    "jersey": Material("jersey", density=0.15, lame_mu=18_000.0, lame_lambda=12_000.0,
                       bending_stiffness=4.0e-6),
    "cotton": Material("cotton", density=0.2, lame_mu=23_600.0, lame_lambda=44_400.0,
                       bending_stiffness=3.96e-5),
    "denim": Material("denim", density=0.45, lame_mu=55_000.0, lame_lambda=85_000.0,
                      bending_stiffness=5.0e-4),
    "silk": Material("silk", density=0.06, lame_mu=16_500.0, lame_lambda=5_000.0,
                     bending_stiffness=2.0e-7),
}

# Half-width of the randomisation window around a preset: a factor for log-uniform
# parameters, a fraction of the HOOD interval for uniform ones.
_PRESET_LOG_FACTOR = 1.5
_PRESET_LINEAR_FRACTION = 0.1


def preset_range(preset: str, key: str) -> ParameterRange:
    """Randomisation range of one parameter around a preset, clipped to the HOOD range."""
    hood = HOOD_RANGES[key]
    centre = getattr(MATERIAL_PRESETS[preset], key)
    if hood.log:
        low, high = centre / _PRESET_LOG_FACTOR, centre * _PRESET_LOG_FACTOR
    else:
        half = _PRESET_LINEAR_FRACTION * (hood.high - hood.low)
        low, high = centre - half, centre + half
    return ParameterRange(max(low, hood.low), min(high, hood.high), hood.log)


def resolve_material(material: str | Material) -> Material:
    if isinstance(material, Material):
        material.validate()
        return material
    if material not in MATERIAL_PRESETS:
        raise ValueError(f"unknown material {material!r}; presets are {sorted(MATERIAL_PRESETS)}")
    return MATERIAL_PRESETS[material]


def sample_material(rng: np.random.Generator, preset: str | None = None) -> Material:
    """Random material: over the full HOOD ranges (preset None, named 'random') or around a preset."""
    if preset is None:
        values = {key: bounds.sample(rng) for key, bounds in HOOD_RANGES.items()}
        return Material("random", **values)
    base = resolve_material(preset)
    return replace(base, **{key: preset_range(preset, key).sample(rng) for key in HOOD_RANGES})

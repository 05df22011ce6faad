"""Seeded appearance randomisation: garment materials, skin and hair, light and background."""
from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

from cha_core.render.scene import CLASS_IDS, PATTERNS, SEMANTIC_CLASSES, Material


@dataclass(frozen=True)
class Light:
    """Directional light in the camera frame (x right, y down, z forward).

    direction points from the surface towards the light (normalised by the renderer);
    shading = albedo (ambient + intensity max(0, n.l)) + specular (Blinn-Phong, exponent shininess).
    """

    direction: tuple[float, float, float] = (0.3, -0.5, -1.0)
    intensity: float = 0.8
    ambient: float = 0.3
    specular: float = 0.1
    shininess: float = 32.0


@dataclass(frozen=True)
class Background:
    """Vertical gradient from top_color (row 0) to bottom_color, plus value noise.

    noise_amplitude is the peak-to-peak colour change of the noise, noise_frequency its
    cycles per image height, noise_offset shifts the noise field (a seeded variation).
    """

    top_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bottom_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_amplitude: float = 0.0
    noise_frequency: float = 8.0
    noise_offset: tuple[float, float] = (0.0, 0.0)


def _default_materials() -> tuple[Material, ...]:
    colors = {
        "background": (0.0, 0.0, 0.0), "skin": (0.8, 0.6, 0.5), "hair": (0.2, 0.15, 0.1),
        "upper_garment": (0.3, 0.4, 0.7), "lower_garment": (0.25, 0.25, 0.3),
        "dress": (0.7, 0.3, 0.3), "shoes": (0.15, 0.15, 0.15),
    }
    return tuple(Material(base_color=colors[name]) for name in SEMANTIC_CLASSES)


@dataclass(frozen=True)
class Appearance:
    """Everything the renderer needs besides geometry and camera.

    materials[c] is the material of semantic class c (len(SEMANTIC_CLASSES) entries; entry 0,
    background, is unused).
    """

    materials: tuple[Material, ...] = field(default_factory=_default_materials)
    light: Light = field(default_factory=Light)
    background: Background = field(default_factory=Background)

    def __post_init__(self) -> None:
        if len(self.materials) != len(SEMANTIC_CLASSES):
            raise ValueError(f"need {len(SEMANTIC_CLASSES)} materials, got {len(self.materials)}")


@dataclass
class AppearanceSamplerConfig:
    """Ranges the sampler draws from (uniform unless stated)."""

    pattern_probabilities: tuple[float, ...] = (0.4, 0.2, 0.2, 0.2)  # over PATTERNS
    pattern_frequency_range: tuple[float, float] = (4.0, 30.0)  # cycles per metre
    garment_saturation_range: tuple[float, float] = (0.0, 0.9)
    garment_value_range: tuple[float, float] = (0.1, 0.95)
    light_elevation_range: tuple[float, float] = (-0.3, 1.0)  # rad above the camera's horizontal plane
    light_azimuth_range: tuple[float, float] = (-1.2, 1.2)  # rad left/right of the view axis
    light_intensity_range: tuple[float, float] = (0.5, 1.1)
    ambient_range: tuple[float, float] = (0.15, 0.5)
    specular_range: tuple[float, float] = (0.0, 0.3)
    background_noise_range: tuple[float, float] = (0.0, 0.3)
    background_noise_frequency_range: tuple[float, float] = (2.0, 40.0)


# Skin reflectances from light to dark; the sampler interpolates between neighbours.
_SKIN_TONES = np.array([
    [0.96, 0.80, 0.69], [0.90, 0.69, 0.56], [0.78, 0.57, 0.44],
    [0.63, 0.44, 0.32], [0.45, 0.30, 0.21], [0.29, 0.19, 0.13],
])
_HAIR_COLORS = np.array([
    [0.05, 0.04, 0.03], [0.20, 0.12, 0.07], [0.40, 0.26, 0.13],
    [0.75, 0.60, 0.35], [0.55, 0.20, 0.08], [0.60, 0.60, 0.60],
])


class AppearanceSampler:
    """Draws Appearances from a seeded numpy Generator: the same seed gives the same sequence.

    Example:
        sampler = AppearanceSampler(seed=7)
        appearance = sampler.sample()
    """

    def __init__(self, seed: int, config: AppearanceSamplerConfig | None = None) -> None:
        self.config = config or AppearanceSamplerConfig()
        if len(self.config.pattern_probabilities) != len(PATTERNS):
            raise ValueError(f"pattern_probabilities needs {len(PATTERNS)} entries")
        self.rng = np.random.default_rng(seed)

    def _uniform(self, bounds: tuple[float, float]) -> float:
        return float(self.rng.uniform(*bounds))

    def _garment(self) -> Material:
        config = self.config
        hue = self.rng.uniform()
        base = colorsys.hsv_to_rgb(hue, self._uniform(config.garment_saturation_range),
                                   self._uniform(config.garment_value_range))
        second = colorsys.hsv_to_rgb((hue + self.rng.uniform(0.1, 0.9)) % 1.0,
                                     self._uniform(config.garment_saturation_range),
                                     self._uniform(config.garment_value_range))
        probabilities = np.asarray(config.pattern_probabilities, dtype=np.float64)
        pattern = PATTERNS[int(self.rng.choice(len(PATTERNS), p=probabilities / probabilities.sum()))]
        direction = self.rng.normal(size=3)
        direction /= max(np.linalg.norm(direction), 1e-12)
        return Material(base_color=tuple(base), pattern=pattern, pattern_color=tuple(second),
                        pattern_frequency=self._uniform(config.pattern_frequency_range),
                        pattern_direction=tuple(direction))

    def _palette_color(self, palette: np.ndarray) -> tuple[float, ...]:
        position = self.rng.uniform(0, len(palette) - 1)
        low = int(np.floor(position))
        high = min(low + 1, len(palette) - 1)
        weight = position - low
        color = (1 - weight) * palette[low] + weight * palette[high]
        return tuple(np.clip(color * self.rng.uniform(0.9, 1.1), 0.0, 1.0))

    def sample(self) -> Appearance:
        config = self.config
        materials = list(_default_materials())
        materials[CLASS_IDS["skin"]] = Material(base_color=self._palette_color(_SKIN_TONES))
        materials[CLASS_IDS["hair"]] = Material(base_color=self._palette_color(_HAIR_COLORS), pattern="noise",
                                                pattern_color=self._palette_color(_HAIR_COLORS),
                                                pattern_frequency=self._uniform((20.0, 60.0)))
        for name in ("upper_garment", "lower_garment", "dress", "shoes"):
            materials[CLASS_IDS[name]] = self._garment()

        elevation = self._uniform(config.light_elevation_range)
        azimuth = self._uniform(config.light_azimuth_range)
        # Camera frame: -z towards the camera, -y up.
        direction = (np.sin(azimuth) * np.cos(elevation), -np.sin(elevation), -np.cos(azimuth) * np.cos(elevation))
        light = Light(direction=tuple(float(v) for v in direction),
                      intensity=self._uniform(config.light_intensity_range),
                      ambient=self._uniform(config.ambient_range),
                      specular=self._uniform(config.specular_range),
                      shininess=self._uniform((8.0, 64.0)))

        top = tuple(float(v) for v in self.rng.uniform(0.0, 1.0, size=3))
        kind = self.rng.integers(3)  # 0 solid, 1 gradient, 2 gradient with noise
        bottom = top if kind == 0 else tuple(float(v) for v in self.rng.uniform(0.0, 1.0, size=3))
        background = Background(
            top_color=top, bottom_color=bottom,
            noise_amplitude=self._uniform(config.background_noise_range) if kind == 2 else 0.0,
            noise_frequency=self._uniform(config.background_noise_frequency_range),
            noise_offset=tuple(float(v) for v in self.rng.uniform(0.0, 1000.0, size=2)),
        )
        return Appearance(materials=tuple(materials), light=light, background=background)

"""Settings of the scene effects planner (thresholds with units, forced overrides), from YAML.

Each effect the planner can drop has a key in `force`:

    separation            garment-garment separation (an outer layer kept outside an inner one)
    cloth_dynamics        cloth simulation of a garment (off: its drape carried by the skinning
                          delta + collision projection)
    inertia               the dynamic step (off: static update that carries the garment with the body)
    offscreen_simulation  simulating garments outside the viewer's camera (off: skip them)

There is no reduced solver budget for slow motion: measured on `cha bench effects` scenes, 4x
the tolerance removed 0-1 of 8-12 Newton iterations (Newton converges quadratically, so the
last iteration gains orders of magnitude), and 1-3 iterations warm-started from the skinning-
delta prediction cost 2-12 mm (2 iterations diverged on a falling shell); see planner.py.

force[effect] = True keeps the effect everywhere, False drops it everywhere, None (the
default) lets the planner decide from the avatar, the motion and the viewer.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import yaml

_INTEGER_SETTINGS = ("revalidate_frames",)
EFFECTS = ("separation", "cloth_dynamics", "inertia", "offscreen_simulation")


@dataclass(frozen=True)
class EffectsConfig:
    """Planner thresholds (SI units) and overrides.

    tight_fit_m: a garment whose largest canonical-pose distance to the body is below this
        counts as tight (m); a tight garment is carried cheaply (skin + projection) only while
        the simulation measurably agrees with that (drape_tolerance_m).
    drape_tolerance_m: a tight garment is carried cheaply when its last simulated step left
        the cheap path (its previous state carried by the skinning delta and projected out of
        the body) by less than this, largest vertex distance (m).
    revalidate_frames: a garment carried cheaply is simulated again after this many frames to
        measure the deviation anew (so the cheap path never runs on a stale measurement).
    overlap_distance_m: an outer-garment vertex overlaps an inner garment when the inner
        surface lies between it and the body and is closer than this (m); layers apart in the
        canonical pose keep separation while, posed, they come closer than this + the frame's
        reach (cha_core.effects.planner, rule 4).
    still_speed_mps: body (and garment) vertex speed below which the body counts as still (m/s).
    view_margin_px: a garment counts as in view when a vertex projects inside the image
        grown by this margin (pixels).
    projection_margin_m: cheap paths push garment vertices at least this far outside the body (m).
    force: {effect: True | False | None} overrides, keys in EFFECTS.
    """

    tight_fit_m: float = 0.02
    drape_tolerance_m: float = 5e-4
    revalidate_frames: int = 4
    overlap_distance_m: float = 0.03
    still_speed_mps: float = 0.05
    view_margin_px: float = 32.0
    projection_margin_m: float = 2e-3
    force: dict[str, bool | None] = field(default_factory=lambda: {effect: None for effect in EFFECTS})

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name in ("tight_fit_m", "drape_tolerance_m", "overlap_distance_m", "still_speed_mps",
                     "view_margin_px", "projection_margin_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in _INTEGER_SETTINGS:
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        unknown = set(self.force) - set(EFFECTS)
        if unknown:
            raise ValueError(f"unknown effects in force: {sorted(unknown)}; effects are {EFFECTS}")
        for effect, value in self.force.items():
            if value not in (True, False, None):
                raise ValueError(f"force[{effect!r}] must be true, false or null, got {value!r}")

    def forced(self, effect: str) -> bool | None:
        """The override of one effect (None: the planner decides)."""
        if effect not in EFFECTS:
            raise ValueError(f"unknown effect {effect!r}; effects are {EFFECTS}")
        return self.force.get(effect)

    def with_force(self, **overrides: bool | None) -> "EffectsConfig":
        """A copy with some overrides changed, e.g. with_force(separation=False)."""
        force = dict(self.force)
        force.update(overrides)
        values = asdict(self)
        values["force"] = force
        return EffectsConfig(**values)

    @classmethod
    def from_dict(cls, values: dict) -> "EffectsConfig":
        """From a mapping of field names (unknown keys raise ValueError). Overrides come as a
        `force` mapping or as flat `force.<effect>` keys (ROS parameters); the string "auto"
        means None (ROS parameters cannot be null); effects not given stay None."""
        values = dict(values)
        force = {effect: None for effect in EFFECTS}
        force.update(values.pop("force", None) or {})
        for key in [key for key in values if key.startswith("force.")]:
            force[key[len("force."):]] = values.pop(key)
        force = {effect: None if value == "auto" else value for effect, value in force.items()}
        known = {f.name for f in fields(cls)} - {"force"}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown effects settings {sorted(unknown)}; settings are {sorted(known)}")
        return cls(**{key: _as_int(key, value) if key in _INTEGER_SETTINGS else float(value)
                      for key, value in values.items()}, force=force)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "EffectsConfig":
        """From a YAML file: either the settings at the top level or under `effects:`."""
        data = yaml.safe_load(Path(path).read_text()) or {}
        return cls.from_dict(data.get("effects", data))


def _as_int(key: str, value) -> int:
    if float(value) != int(float(value)):
        raise ValueError(f"{key} must be an integer, got {value!r}")
    return int(float(value))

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
default) lets the planner decide from the avatar, the motion and the viewer; as flat settings
(ROS parameters: `effects.force.<effect>`) these are the words keep / drop / auto.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from cha_core.config import setting

EFFECTS = ("separation", "cloth_dynamics", "inertia", "offscreen_simulation")
FORCE_NAMES = {"auto": None, "keep": True, "drop": False}


@dataclass(frozen=True)
class EffectsConfig:
    """Planner thresholds (SI units) and overrides; cha_core.effects.planner says how each is used.

    A tight garment is carried cheaply (skin + projection) only while the simulation measurably
    agrees with that (drape_tolerance_m), and is simulated again every revalidate_frames frames so
    that the cheap path never runs on a stale measurement. Layers apart in the canonical pose keep
    separation while, posed, they come closer than overlap_distance_m + the frame's reach (rule 4).
    """

    tight_fit_m: float = setting(0.02, "a garment whose largest canonical distance to the body is below this "
                                       "counts as tight, m")
    drape_tolerance_m: float = setting(5e-4, "a tight garment is carried cheaply while its last simulated step "
                                             "left the cheap path by less than this (largest vertex distance), m")
    revalidate_frames: int = setting(4, "a cheaply carried garment is simulated again after this many frames")
    overlap_distance_m: float = setting(0.03, "an outer-garment vertex overlaps an inner garment closer than this "
                                              "between it and the body, m")
    still_speed_mps: float = setting(0.05, "body and garment vertex speed below which the body counts as still, m/s")
    view_margin_px: float = setting(32.0, "a garment is in view when a vertex projects inside the image grown by "
                                          "this margin, px")
    projection_margin_m: float = setting(2e-3, "cheap paths push garment vertices at least this far outside the "
                                               "body, m")
    force: dict[str, bool | None] = setting(factory=lambda: {effect: None for effect in EFFECTS},
                                            description="per-effect override: keep, drop or auto (the planner "
                                                        "decides)", names=FORCE_NAMES)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name in ("tight_fit_m", "drape_tolerance_m", "overlap_distance_m", "still_speed_mps",
                     "view_margin_px", "projection_margin_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not (isinstance(self.revalidate_frames, int) and self.revalidate_frames >= 1):
            raise ValueError(f"revalidate_frames must be an integer >= 1, got {self.revalidate_frames!r}")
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
        return replace(self, force={**self.force, **overrides})

"""Per-frame decisions: which effects each garment gets, with a reason for every decision.

Rules, in order of precedence for each garment (each can be forced in EffectsConfig.force):
1. offscreen_simulation: with a viewer camera, a garment projecting entirely outside the image
   (+ view_margin_px) is skipped (mode 'skip': it follows the body's skinning, unsimulated,
   unprojected).
2. cloth_dynamics: a garment tight everywhere (max canonical distance to the body
   < tight_fit_m) is skinned and pushed out of the body ('skin_and_project').
3. inertia: when the body and the garment are still (max vertex speeds < still_speed_mps) the
   garment gets a static update: it moves with the body's skinning delta and is projected out
   of the body, velocity zeroed, no solve ('static_update').
4. full_iterations: slow motion (max body speed < slow_speed_mps) runs max_iterations ×
   iteration_scale and tolerance × tolerance_scale.
5. separation: a simulated outer garment is kept outside the inner garments it overlaps
   in the canonical pose (AvatarAnalysis.overlaps).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cha_core.effects.analysis import AvatarAnalysis, BodyMotion, view_fraction
from cha_core.effects.config import EffectsConfig
from cha_core.render.camera import Camera

MODES = ("simulate", "skin_and_project", "static_update", "skip")
TERMS = ("inertia", "strain", "bending", "gravity", "collision")
_MODE_TERMS = {
    "simulate": dict.fromkeys(TERMS, True),
    "skin_and_project": {**dict.fromkeys(TERMS, False), "collision": True},
    "static_update": {**dict.fromkeys(TERMS, False), "collision": True},
    "skip": dict.fromkeys(TERMS, False),
}


@dataclass
class GarmentPlan:
    """What one garment gets this frame.

    mode: one of MODES; terms: {term: on} over TERMS ('collision' in the cheap modes is the
    projection out of the body); separation_from: inner garments this one is kept outside of;
    max_iterations, tolerance (m/s²): the solver budget (simulate only); reasons: why."""

    name: str
    mode: str
    terms: dict[str, bool]
    separation_from: tuple[str, ...] = ()
    max_iterations: int = 0
    tolerance: float = 0.0
    reasons: list[str] = field(default_factory=list)

    def summary(self) -> str:
        terms = "+".join(term for term, on in self.terms.items() if on) or "none"
        text = f"{self.name}: {self.mode} [{terms}]"
        if self.separation_from:
            text += f" separation from {','.join(self.separation_from)}"
        if self.mode == "simulate":
            text += f" ({self.max_iterations} it, tol {self.tolerance:g} m/s²)"
        return text


@dataclass
class FramePlan:
    """Plans of every garment in simulation order (inner layers first), frame-level reasons
    and the motion they were made from."""

    garments: dict[str, GarmentPlan]
    reasons: list[str]
    motion: BodyMotion | None = None

    def effects_strings(self) -> list[str]:
        """One line per frame-level reason, then per garment 'summary | reason; reason'
        (for cha_msgs/AvatarFrame.effects)."""
        return list(self.reasons) + [f"{plan.summary()} | {'; '.join(plan.reasons)}"
                                     for plan in self.garments.values()]

    def signature(self) -> tuple:
        """Everything that changes the computation (for comparing two plans)."""
        return tuple((p.name, p.mode, p.separation_from, p.max_iterations, p.tolerance)
                     for p in self.garments.values())


def _decide(config: EffectsConfig, effect: str, auto_keep: bool, auto_reason: str) -> tuple[bool, str]:
    forced = config.forced(effect)
    if forced is None:
        return auto_keep, auto_reason
    return forced, f"{effect} forced {'on' if forced else 'off'} in config (planner: {auto_reason})"


def plan_frame(analysis: AvatarAnalysis, config: EffectsConfig, motion: BodyMotion | None,
               max_iterations: int, tolerance: float, garment_speeds: dict[str, float] | None = None,
               garment_points: dict[str, np.ndarray] | None = None, camera: Camera | None = None
               ) -> FramePlan:
    """Decide the effects of one frame.

    Args:
        analysis: analyze_avatar() of the avatar.
        config: thresholds and overrides.
        motion: body_motion() of the last body frames, or None (unknown: the body counts as moving).
        max_iterations, tolerance: the full solver budget (SolverConfig's), tolerance m/s².
        garment_speeds: {name: max vertex speed m/s} of the current garment states (a garment
            missing here counts as moving).
        garment_points: {name: (V, 3) positions} to test against the camera (needed with a camera).
        camera: the viewer's camera, or None (nothing is skipped).
    Returns:
        FramePlan with one GarmentPlan per garment in analysis.order.
    """
    if max_iterations < 1 or not tolerance > 0:
        raise ValueError("max_iterations must be >= 1 and tolerance > 0")
    garment_speeds = garment_speeds or {}
    frame_reasons = []
    if motion is None:
        frame_reasons.append("body motion unknown (fewer than two body frames): treated as moving")
        still = slow = False
    else:
        still = motion.max_speed < config.still_speed_mps
        slow = motion.max_speed < config.slow_speed_mps
        frame_reasons.append(f"body max speed {motion.max_speed:.3f} m/s, mean {motion.mean_speed:.3f} m/s "
                             f"(still < {config.still_speed_mps:g}, slow < {config.slow_speed_mps:g})")
    if camera is None:
        frame_reasons.append("no viewer camera: every garment is in view")

    keep_full, budget_reason = _decide(
        config, "full_iterations", not slow,
        "motion unknown: full solver budget" if motion is None else
        (f"slow motion (max speed {motion.max_speed:.3f} m/s < {config.slow_speed_mps:g}): "
         f"{config.iteration_scale:g}x iterations, {config.tolerance_scale:g}x tolerance" if slow else
         f"fast motion (max speed {motion.max_speed:.3f} m/s >= {config.slow_speed_mps:g}): full solver budget"))
    iterations = max_iterations if keep_full else max(1, int(round(max_iterations * config.iteration_scale)))
    budget_tolerance = tolerance if keep_full else tolerance * config.tolerance_scale

    plans: dict[str, GarmentPlan] = {}
    for name in analysis.order:
        reasons = []
        in_view, view_reason = True, "no viewer camera"
        if camera is not None:
            if garment_points is None or name not in garment_points:
                raise ValueError(f"a camera needs garment_points for {name!r}")
            fraction = view_fraction(camera, garment_points[name], config.view_margin_px)
            in_view = fraction > 0.0
            view_reason = (f"{100 * fraction:.0f}% of vertices in view" if in_view else
                           f"outside the view (+{config.view_margin_px:g} px margin)")
        keep, reason = _decide(config, "offscreen_simulation", in_view, view_reason)
        if not keep:
            plans[name] = GarmentPlan(name, "skip", dict(_MODE_TERMS["skip"]), reasons=[f"skip: {reason}"])
            continue
        reasons.append(f"view: {reason}")

        fit = analysis.fits[name]
        tight = fit.max_m < config.tight_fit_m
        keep, reason = _decide(config, "cloth_dynamics", not tight,
                               f"{'tight' if tight else 'loose'}: max ease {1e3 * fit.max_m:.1f} mm "
                               f"{'<' if tight else '>='} {1e3 * config.tight_fit_m:.0f} mm")
        if not keep:
            plans[name] = GarmentPlan(name, "skin_and_project", dict(_MODE_TERMS["skin_and_project"]),
                                      reasons=reasons + [f"skin + collision projection: {reason}"])
            continue
        reasons.append(f"dynamics: {reason}")

        speed = garment_speeds.get(name)
        garment_still = speed is not None and speed < config.still_speed_mps
        if motion is None:
            auto_reason = "body motion unknown"
        elif not still:
            auto_reason = f"body moving (max speed {motion.max_speed:.3f} m/s >= {config.still_speed_mps:g})"
        elif not garment_still:
            auto_reason = ("garment speed unknown" if speed is None else
                           f"body still but garment moving ({speed:.3f} m/s >= {config.still_speed_mps:g})")
        else:
            auto_reason = (f"body still (max speed {motion.max_speed:.3f} m/s < {config.still_speed_mps:g}) "
                           f"and garment still ({speed:.3f} m/s)")
        keep, reason = _decide(config, "inertia", not (still and garment_still), auto_reason)
        if not keep:
            plans[name] = GarmentPlan(name, "static_update", dict(_MODE_TERMS["static_update"]),
                                      reasons=reasons + [f"static update, no inertia: {reason}"])
            continue
        reasons.append(f"inertia on: {reason}")
        reasons.append(f"budget: {budget_reason}")

        separation = []
        for overlap in analysis.overlaps:
            if overlap.outer != name:
                continue
            keep, reason = _decide(
                config, "separation", overlap.overlaps,
                f"overlaps {overlap.inner} over {100 * overlap.extent_m:.1f} cm "
                f"({100 * overlap.vertex_fraction:.0f}% of vertices)" if overlap.overlaps else
                f"no overlap with {overlap.inner}")
            reasons.append(f"separation with {overlap.inner} {'on' if keep else 'off'}: {reason}")
            if keep:
                separation.append(overlap.inner)
        if not any(overlap.outer == name for overlap in analysis.overlaps):
            reasons.append("separation off: no garment under it")
        plans[name] = GarmentPlan(name, "simulate", dict(_MODE_TERMS["simulate"]), tuple(separation),
                                  iterations, budget_tolerance, reasons)
    return FramePlan(plans, frame_reasons, motion)

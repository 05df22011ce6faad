"""Per-frame decisions: which effects each garment gets, with a reason for every decision.

Rules, in order of precedence for each garment (each can be forced in EffectsConfig.force):
1. offscreen_simulation: with a viewer camera, a garment projecting entirely outside the image
   (+ view_margin_px) is skipped (mode 'skip': it follows the body's skinning, unsimulated,
   unprojected).
2. cloth_dynamics: a tight garment (max canonical distance to the body < tight_fit_m) whose
   last simulated step stayed within drape_tolerance_m of the cheap path (the previous state
   carried by the skinning delta, projected out of the body) is carried that way
   ('skin_and_project'). Tightness alone is not enough: LBS strains the garment and gravity
   pulls it down a frictionless body, so the simulation moves tight garments away from the
   skinned shape by centimetres; the measured deviation is the cheap path's actual error for one
   frame. The measurement is renewed every revalidate_frames frames (PlannedStepper); without
   one the garment is simulated.
3. inertia: when the body and the garment are still (max vertex speeds < still_speed_mps) the
   garment gets a static update: it moves with the body's skinning delta and is projected out
   of the body, velocity zeroed, no solve ('static_update').
4. separation: a simulated outer garment is kept outside an inner garment it overlaps in the
   canonical pose (AvatarAnalysis.overlaps), or, where the posed state is measured (layer_gaps,
   from PlannedStepper every frame), one that comes closer than overlap_distance_m + the reach
   of this frame. Dropping it is exact only where the joint solve would keep no vertex: garments
   apart by more than overlap_distance_m at the frame's start are solved independently by
   cha_core.physics.layered either way, so the dropped term costs nothing there.

Simulated garments always get the full solver budget. A slow-motion rule (fewer iterations, a
looser tolerance) was measured and dropped: on the bench's slow walk 4x the tolerance removed
0-1 of 8-12 Newton iterations (quadratic convergence: a looser tolerance skips at most the last
iteration); capping Newton at 1-3 iterations warm-started from the skinning-delta prediction
cost 3.6 mm there and 2-12 mm on a shell falling onto a sphere (2 iterations diverged to 69 mm),
and even a fully converged warm start lands 0.4-3.6 mm away (a different local minimum of the
non-convex potential). None of these is the ~0 error a dropped effect must cost.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cha_core.effects.analysis import AvatarAnalysis, BodyMotion, LayerGap, LayerOverlap, view_fraction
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
               garment_points: dict[str, np.ndarray] | None = None, camera: Camera | None = None,
               drape_deviation: dict[str, float] | None = None,
               layer_gaps: dict[tuple[str, str], LayerGap] | None = None) -> FramePlan:
    """Decide the effects of one frame.

    Args:
        analysis: analyze_avatar() of the avatar.
        config: thresholds and overrides.
        motion: body_motion() of the last body frames, or None (unknown: the body counts as moving).
        max_iterations, tolerance: the solver budget (SolverConfig's) of simulated garments, m/s².
        garment_speeds: {name: max vertex speed m/s} of the current garment states (a garment
            missing here counts as moving).
        garment_points: {name: (V, 3) positions} to test against the camera (needed with a camera).
        camera: the viewer's camera, or None (nothing is skipped).
        drape_deviation: {name: m} largest vertex distance between the garment's last simulated
            step and the cheap path from the same state (PlannedStepper measures it; a garment
            missing here has no measurement and a tight one is simulated to get one).
        layer_gaps: {(outer, inner): LayerGap} of the current garment states (PlannedStepper
            measures them); a pair missing here is judged by its canonical overlap alone.
    Returns:
        FramePlan with one GarmentPlan per garment in analysis.order.
    """
    if max_iterations < 1 or not tolerance > 0:
        raise ValueError("max_iterations must be >= 1 and tolerance > 0")
    garment_speeds = garment_speeds or {}
    drape_deviation = drape_deviation or {}
    layer_gaps = layer_gaps or {}
    frame_reasons = []
    if motion is None:
        frame_reasons.append("body motion unknown (fewer than two body frames): treated as moving")
        still = False
    else:
        still = motion.max_speed < config.still_speed_mps
        frame_reasons.append(f"body max speed {motion.max_speed:.3f} m/s, mean {motion.mean_speed:.3f} m/s "
                             f"(still < {config.still_speed_mps:g})")
    if camera is None:
        frame_reasons.append("no viewer camera: every garment is in view")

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
        keep, reason = _decide(config, "cloth_dynamics", *_dynamics_needed(config, fit.max_m,
                                                                             drape_deviation.get(name)))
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

        separation = []
        for overlap in analysis.overlaps:
            if overlap.outer != name:
                continue
            keep, reason = _decide(config, "separation",
                                   *_separation_needed(config, overlap, layer_gaps.get((overlap.outer, overlap.inner))))
            reasons.append(f"separation with {overlap.inner} {'on' if keep else 'off'}: {reason}")
            if keep:
                separation.append(overlap.inner)
        if not any(overlap.outer == name for overlap in analysis.overlaps):
            reasons.append("separation off: no garment under it")
        plans[name] = GarmentPlan(name, "simulate", dict(_MODE_TERMS["simulate"]), tuple(separation),
                                  max_iterations, tolerance, reasons)
    return FramePlan(plans, frame_reasons, motion)


def _dynamics_needed(config: EffectsConfig, max_ease_m: float, deviation_m: float | None) -> tuple[bool, str]:
    """(simulate?, why) of the cloth_dynamics rule for a garment of this fit and measured deviation."""
    ease = f"max ease {1e3 * max_ease_m:.1f} mm"
    if max_ease_m >= config.tight_fit_m:
        return True, f"loose: {ease} >= {1e3 * config.tight_fit_m:.0f} mm"
    tight = f"tight ({ease} < {1e3 * config.tight_fit_m:.0f} mm)"
    if deviation_m is None or not np.isfinite(deviation_m):
        return True, f"{tight}, no recent measurement of the cheap path's error: simulate to measure it"
    measured = (f"the last simulated step left the cheap path by {1e3 * deviation_m:.2f} mm "
                f"({'<' if deviation_m < config.drape_tolerance_m else '>='} {1e3 * config.drape_tolerance_m:g} mm)")
    return deviation_m >= config.drape_tolerance_m, f"{tight}, {measured}"


def _separation_needed(config: EffectsConfig, overlap: LayerOverlap, gap: LayerGap | None) -> tuple[bool, str]:
    """(keep separation?, why) for an outer garment over an inner one."""
    if overlap.overlaps:
        return True, (f"overlaps {overlap.inner} over {100 * overlap.extent_m:.1f} cm "
                      f"({100 * overlap.vertex_fraction:.0f}% of vertices) in the canonical pose")
    if gap is None:
        return False, f"no overlap with {overlap.inner} in the canonical pose (posed state not measured)"
    limit = config.overlap_distance_m + gap.reach_m
    if not np.isfinite(gap.closest_m):
        posed = "posed: no vertex nearer to it than to the body"
    else:
        posed = (f"posed: closest {1e3 * gap.closest_m:.1f} mm {'<' if gap.closest_m < limit else '>='} "
                 f"{1e3 * config.overlap_distance_m:.0f} mm + {1e3 * gap.reach_m:.1f} mm reach this frame")
    if gap.closest_m < limit:
        return True, f"apart from {overlap.inner} in the canonical pose, but close when posed ({posed})"
    return False, f"no overlap with {overlap.inner} (canonical pose; {posed})"

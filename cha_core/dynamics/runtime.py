"""Frame-by-frame garment animation for a streaming graph (the `dynamics` node's algorithm).

    animator = GarmentAnimator(AnimatorConfig(solver="network+global"))
    animator.set_avatar(avatar)                       # a new avatar id/version resets the state
    frame = animator.animate(body_params, stamp_s)    # posed body + garments, effects, stage ms

Solvers: `skinning` (garments follow the body's skin), `network` (the trained dual-layer network,
cha_core.dynamics.inference), `network+global` (the network, then the per-frame global
optimisation of cha_core.dynamics.global_opt) and `reference` (the implicit ClothSolver run by
cha_core.effects.PlannedStepper). For the network solvers the effects planner
(cha_core.effects.plan_frame) decides per garment and frame: 'simulate' runs the network (and
the global optimisation, with the planner's separation pairs and its iteration budget),
'skin_and_project' / 'static_update' / 'skip' take the planner's cheap paths. Its reasons go
into AnimatedFrame.effects.

What the planner measures in the network solvers (`plan_measurements`, as PlannedStepper does
for the reference solver): the drape deviation of a tight garment (how far its simulated step
left the cheap path from the same state), taken when it is simulated without a measurement of
the last `effects.revalidate_frames` frames, so a garment whose cheap path agrees is carried
cheaply and simulated again every revalidate_frames + 1 frames; the posed gap of every layered
pair apart in the canonical pose (their separation follows it); and, with a camera given to
animate(), which garments are in view (the skinned garments, in the input frame). Every drop is
counted against always simulating (GarmentAnimator.effect_savings), from the measured cost per
vertex of simulating (the network + global optimisation ms of a frame over its simulated
vertices; the median of the last COST_FRAMES simulated garment-frames, with separation and
without, so that the first step's graph building does not count): a garment on a cheap path
saves its vertices × that cost minus the cheap path's ms; a simulated garment without a
separation it has a layer pair for saves its vertices × the cost with separation minus this
frame's. Savings are estimates; a drop before any simulated frame of that kind is counted
but saves nothing in the sum.

Gravity: the network and the solver simulate with gravity along −y. Body parameters may come in
another frame (the camera's optical frame has y down): `up` is the world's up direction in the
input frame; the simulation runs in that frame rotated to y up and the outputs are rotated back.

Frame timing comes from the capture stamps. A gap of more than `catch_up_after` frame times
(frames dropped upstream or by newest-only delivery) is bridged without exploding: the garments
are carried by the skinning delta over all but the last frame time of the gap (keeping their
velocity) and the last frame time is simulated; a stamp that does not increase or a gap beyond
`restart_after_s` restarts every garment from the skinned pose at rest. A garment whose
simulation turns non-finite or strays more than `max_deviation_m` from its skinned pose is
restarted the same way and says so in the effects.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cha_core.avatar.model import Avatar
from cha_core.body.smplx_layout import SmplxParams
from cha_core.config import setting
from cha_core.drive.poser import AvatarPoser
from cha_core.dynamics.global_opt import GlobalOptConfig, GlobalOptimizer
from cha_core.dynamics.inference import DEFAULT_CHECKPOINT, ClothDynamics
from cha_core.dynamics.tiers import DeadlineConfig, DeadlineController, VertexSubset
from cha_core.effects.analysis import analyze_avatar, body_motion, layer_gaps, max_vertex_speed
from cha_core.effects.cheap import cheap_path_deviation, project_out_of_body
from cha_core.effects.config import EFFECTS, EffectsConfig
from cha_core.effects.planner import FramePlan, plan_frame
from cha_core.effects.stepper import PlannedStepper
from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.solver import SolverConfig
from cha_core.render.camera import Camera

SOLVERS = ("network", "network+global", "reference", "skinning")
DROPPED_BY_MODE = {"skip": "offscreen_simulation", "skin_and_project": "cloth_dynamics", "static_update": "inertia"}
COST_FRAMES = 8  # the simulation cost per vertex is the median of the last this many simulated garment-frames


def rotation_to_y_up(up) -> np.ndarray:
    """(3, 3) rotation R with R @ up/|up| = (0, 1, 0) (the shortest one; 180° about x for −y)."""
    up = np.asarray(up, np.float64)
    length = np.linalg.norm(up)
    if up.shape != (3,) or not np.isfinite(length) or length < 1e-9:
        raise ValueError(f"up must be a finite non-zero 3-vector, got {up}")
    up = up / length
    target = np.array([0.0, 1.0, 0.0])
    axis = np.cross(up, target)
    sine, cosine = np.linalg.norm(axis), float(up @ target)
    if sine < 1e-9:
        return np.eye(3) if cosine > 0 else np.diag([1.0, -1.0, -1.0])
    axis /= sine
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    angle = np.arctan2(sine, cosine)
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * (cross @ cross)


@dataclass(frozen=True)
class AnimatorConfig:
    """Settings of a GarmentAnimator (the `dynamics` node's parameters; see the module docstring
    for the gap and restart rules)."""

    solver: str = setting("network+global", f"garment solver, one of {SOLVERS}")
    checkpoint: str = setting(str(DEFAULT_CHECKPOINT), "dynamics network checkpoint of the network solvers "
                                                       "(`cha train dynamics`)")
    frame_time_s: float = setting(1.0 / 30.0, "nominal frame time of the input and the network's step, s")
    up: tuple[float, float, float] = setting((0.0, -1.0, 0.0), "world up direction in the input frame "
                                                               "(the camera optical frame: y down)")
    catch_up_after: float = setting(1.5, "stamp gaps beyond this many frame times are bridged by the skinning "
                                         "delta")
    restart_after_s: float = setting(1.0, "larger stamp gaps (or stamps that do not increase) restart every "
                                          "garment from the skinned pose, s")
    max_deviation_m: float = setting(0.5, "a garment straying this far from its skinned pose restarts from it, m")
    effects: EffectsConfig = setting(factory=EffectsConfig, description="the effects planner's settings")
    global_opt: GlobalOptConfig = setting(factory=GlobalOptConfig, description="the per-frame global "
                                                                                "optimisation's settings")
    deadline: DeadlineConfig = setting(factory=DeadlineConfig, description="network solvers: the quality tiers "
                                                                          "and the deadline controller")
    reference: SolverConfig = setting(factory=lambda: SolverConfig(max_iterations=20), ros=False,
                                      description="ClothSolver settings of the reference solver (its budget: "
                                                  "the planner's)")
    plan_measurements: bool = setting(True, "network solvers: give the effects planner the drape deviation of "
                                            "tight garments, the posed layer gaps and the camera (off: it sees "
                                            "the motion only)")
    garment_threads: int = setting(1, "simulated garments the network steps at once, each on its own thread "
                                      "(ClothDynamics.garment_threads). 1 in a graph, whose other nodes use the other "
                                      "core; 2 on an idle 2-core machine: 8k vertices in 69 ms instead of 83")
    batch_garments: bool = setting(True, "one network call on all simulated garments' graphs side by side (features "
                                         "and projections on garment_threads threads): the per-call cost once. With "
                                         "one garment thread 10 % faster at the quarter/eighth tiers the live graph "
                                         "runs (`cha bench tiers --batch / --no-batch`), slower at full")

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        for name in ("frame_time_s", "restart_after_s", "max_deviation_m"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)}")
        if not (np.isfinite(self.catch_up_after) and self.catch_up_after >= 1.0):
            raise ValueError(f"catch_up_after must be >= 1 (frame times), got {self.catch_up_after}")
        if self.restart_after_s <= self.catch_up_after * self.frame_time_s:
            raise ValueError("restart_after_s must exceed catch_up_after frame times")
        if self.garment_threads < 1:
            raise ValueError(f"garment_threads must be >= 1, got {self.garment_threads}")
        rotation_to_y_up(self.up)
        self.global_opt.validate()
        self.deadline.validate()
        self.effects.validate()
        self.reference.validate()

    @property
    def uses_network(self) -> bool:
        return self.solver in ("network", "network+global")


@dataclass
class AnimatedFrame:
    """One animated frame in the input frame: body (N, 3) and garments [(V_g, 3)] float32 m
    (avatar order); stage_ms {stage: ms} in order of first use (posing; network: the network
    steps; global_opt; dynamics: everything else: planner, cheap paths, reference solver);
    effects: the planner's decisions and the animator's notes; missed_frames: frame times skipped
    before this frame (0 = consecutive);
    restarted: the garments restarted from the skinned pose; plan_changed: the effect decisions
    or the tier differ from the previous frame's (worth logging); tier: the quality tier the network
    ran at (cha_core.dynamics.tiers; None: the network did not run this frame)."""

    body: np.ndarray
    garments: list[np.ndarray]
    stage_ms: dict[str, float]
    effects: list[str]
    missed_frames: int = 0
    restarted: bool = False
    plan_changed: bool = False
    tier: str | None = None


@dataclass
class EffectSavings:
    """One effect (cha_core.effects.EFFECTS) dropped by the planner, counted against always
    simulating it: skipped garment-frames and the estimated ms that saved (module docstring)."""

    skipped: int = 0
    saved_ms: float = 0.0


class _Timer:
    def __init__(self):
        self.ms: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] = self.ms.get(stage, 0.0) + 1e3 * (now - self._last)
        self._last = now


def load_dynamics(checkpoint: str | Path, garment_threads: int = 1) -> ClothDynamics:
    """The dynamics network of a checkpoint, with a clear error when the file is missing."""
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(
            f"dynamics checkpoint {path} not found: train one with `cha train dynamics` and point "
            f"`checkpoint` at it, or use solver 'skinning' or 'reference'")
    return ClothDynamics(path, garment_threads=garment_threads)


class GarmentAnimator:
    """Owns the garment state of one avatar at a time and animates it frame by frame.

    Args:
        config: the settings (validated).
        dynamics: a loaded ClothDynamics for the network solvers (default: load config.checkpoint;
            raises FileNotFoundError with the reason when it is missing).
    """

    def __init__(self, config: AnimatorConfig, dynamics=None):
        config.validate()
        self.config = config
        self.dynamics = dynamics if dynamics is not None or not config.uses_network else load_dynamics(
            config.checkpoint, config.garment_threads)
        self._rotation = rotation_to_y_up(config.up).astype(np.float32)
        self.avatar: Avatar | None = None
        self._last_signature: tuple | None = None
        self.deadline = DeadlineController(config.deadline, config.frame_time_s)
        self.extra_frame_ms = 0.0
        """ms the caller spends per frame around animate() (message conversion, publishing): counted
        with animate()'s own time against the deadline."""

    # --- avatar -------------------------------------------------------------------------------
    @property
    def avatar_key(self) -> tuple[str, int] | None:
        return None if self.avatar is None else (self.avatar.avatar_id, int(self.avatar.version))

    def set_avatar(self, avatar: Avatar) -> bool:
        """Animate `avatar` from now on; returns False (and keeps the state) when it has the
        current avatar's id and version. Raises ValueError for an avatar that cannot be posed."""
        key = (avatar.avatar_id, int(avatar.version))
        if key == self.avatar_key:
            return False
        poser = AvatarPoser(avatar)  # validates the avatar and its skinning
        planned = self.config.solver != "skinning" and avatar.garments
        analysis = analyze_avatar(avatar, self.config.effects) if planned else None
        optimizer = (GlobalOptimizer.for_garments(self.config.global_opt, avatar.garments, analysis)
                     if self.config.solver == "network+global" and avatar.garments else None)
        stepper = (PlannedStepper(avatar.garments, avatar.body.faces, analysis, self.config.effects,
                                  self.config.reference, self.config.frame_time_s)
                   if self.config.solver == "reference" and avatar.garments else None)
        fractions = self.config.deadline.tier_fractions
        subsets: dict[str, dict[float, VertexSubset]] = {}
        tier_states: dict[float, dict] = {fraction: {} for fraction in fractions}
        if self.config.uses_network:  # canonical pose (y up); the first frame sets the posed state
            for garment in avatar.garments:
                rest = garment.mesh.vertices
                subsets[garment.name] = VertexSubset.nested(rest, fractions)
                for fraction, subset in subsets[garment.name].items():
                    simulated = rest[subset.rows]
                    tier_states[fraction][garment.name] = self.dynamics.start(
                        simulated, garment.material(), simulated, avatar.body.vertices, avatar.body.faces,
                        self.config.frame_time_s)
        self.avatar, self._poser, self._analysis = avatar, poser, analysis
        self._names = [garment.name for garment in avatar.garments]
        self._optimizer, self._stepper = optimizer, stepper
        self._subsets, self._tier_states = subsets, tier_states
        self._fraction = self.deadline.tier.simulated_fraction
        self._faces = {garment.name: garment.mesh.faces for garment in avatar.garments}
        self._ms_per_vertex = {separated: deque(maxlen=COST_FRAMES) for separated in (False, True)}
        self._savings = {effect: EffectSavings() for effect in EFFECTS}
        self.reset()
        return True

    @property
    def effect_savings(self) -> dict[str, EffectSavings]:
        """{effect: EffectSavings} since the current avatar was set (a copy)."""
        return {effect: replace(savings) for effect, savings in self._savings.items()}

    @property
    def _states(self) -> dict:
        """{name: GarmentState} of the network at the current tier's vertex subsets."""
        return self._tier_states.get(self._fraction, {})

    def _use_tier(self) -> None:
        """Switch the network states to the controller's tier (from the full garments' history)."""
        fraction = self.deadline.tier.simulated_fraction
        if fraction == self._fraction:
            return
        self._fraction = fraction
        for name, state in self._states.items():
            state.cache = None  # its KNN graphs are from the last time this tier ran
            if self._history.get(name) and self._bodies:
                self._set_network_state(name, self._bodies[-1])

    def reset(self) -> None:
        """Forget the motion: the next frame restarts every garment from its skinned pose."""
        self._stamp: float | None = None
        self._history: dict[str, list[np.ndarray]] = {}
        self._skinned: dict[str, np.ndarray] = {}
        self._bodies: list[np.ndarray] = []
        self._drape: dict[str, tuple[float, int]] = {}  # name: (cheap path deviation m, frames since measured)
        self._last_signature = None

    # --- frames -------------------------------------------------------------------------------
    def _to_sim(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, np.float32) @ self._rotation.T

    def _from_sim(self, points: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(points, np.float32) @ self._rotation)

    def animate(self, params: SmplxParams, stamp_s: float, camera: Camera | None = None) -> AnimatedFrame:
        """Pose the body with `params` and advance the garments to capture time stamp_s (s);
        camera: the viewer's camera in the input frame (network solvers skip garments out of its
        view), or None."""
        if self.avatar is None:
            raise RuntimeError("set_avatar() before animate()")
        if not np.isfinite(stamp_s):
            raise ValueError(f"stamp must be finite, got {stamp_s}")
        timer = _Timer()
        if self.config.uses_network:
            self._use_tier()
        body, skinned_list = self._poser.pose(params)
        timer.lap("posing")
        skinned = {name: self._to_sim(x) for name, x in zip(self._names, skinned_list)}
        body_sim = self._to_sim(body)
        effects = [f"solver: {self.config.solver}"]
        gap = None if self._stamp is None else stamp_s - self._stamp
        frame_time = self.config.frame_time_s
        restart = gap is None or gap <= 0.0 or gap > self.config.restart_after_s
        missed = 0 if gap is None or gap <= 0 else max(0, int(round(gap / frame_time)) - 1)
        plan = None
        if self.config.solver == "skinning" or not self._names:
            positions = skinned
            effects.append("garments follow the body's skinning" if self._names else "no garments")
        elif restart:
            positions = self._restart(body_sim, skinned)
            effects.append("start: garments from the skinned pose, at rest" if gap is None else
                           f"restart: stamp gap {gap:+.3f} s (not increasing or > {self.config.restart_after_s:g} s); "
                           f"garments from the skinned pose, at rest")
        else:
            if gap > self.config.catch_up_after * frame_time:
                self._bridge(body_sim, skinned, (gap - frame_time) / gap)
                effects.append(f"catch-up: {missed} frame(s) missing (gap {1e3 * gap:.0f} ms): carried by the "
                               f"skinning delta over {1e3 * (gap - frame_time):.0f} ms, simulated the last "
                               f"{1e3 * frame_time:.0f} ms")
            if self.config.solver == "reference":
                positions, plan = self._reference_step(body_sim, skinned)
            else:
                positions, plan = self._network_step(body_sim, skinned, dict(zip(self._names, skinned_list)),
                                                     camera, timer, effects)
            positions = self._guard(positions, body_sim, skinned, effects)
            effects += plan.effects_strings()
        self._stamp = stamp_s
        self._skinned = skinned
        self._bodies = (self._bodies + [body_sim])[-2:]
        tier = self.deadline.tier.name if "network" in timer.ms else None
        if tier is not None:
            effects.insert(1, f"tier: {tier} ({self._fraction:g} of the vertices simulated, budget "
                              f"{self.deadline.budget_ms:.0f} ms{'' if self.deadline.controlled else ', fixed'})")
        signature = None if plan is None else (plan.signature(), tier)
        changed = signature != self._last_signature
        self._last_signature = signature
        garments = [self._from_sim(positions[name]) for name in self._names]
        timer.lap("dynamics")
        if tier is not None:
            self.deadline.observe(sum(timer.ms.values()) + self.extra_frame_ms)
        return AnimatedFrame(body, garments, timer.ms, effects, missed, restart and self.config.solver != "skinning",
                             changed, tier)

    def _restart(self, body_sim: np.ndarray, skinned: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self._bodies = [body_sim]
        self._drape = {}
        self._history = {name: [x.copy()] for name, x in skinned.items()}
        if self._stepper is not None:
            self._stepper.reset(body_sim, skinned)
        if self._optimizer is not None:
            self._optimizer.reset()
        for name in self._states:
            self._set_network_state(name, body_sim)
        return {name: x.copy() for name, x in skinned.items()}

    def _set_network_state(self, name: str, body_sim: np.ndarray) -> None:
        """Copy the history of one garment into its network state (x_t, x_{t−1}, body at t)."""
        state, history = self._states[name], self._history[name]
        rows = self._subsets[name][self._fraction].rows
        state.x_current = history[0][rows]
        state.x_previous = (history[1] if len(history) > 1 else history[0])[rows]
        state.body_vertices = np.asarray(body_sim, np.float32).copy()

    def _bridge(self, body_sim: np.ndarray, skinned: dict[str, np.ndarray], fraction: float) -> None:
        """Carry every garment (its whole history) by the skinning delta over `fraction` of the gap."""
        delta = {name: fraction * (skinned[name] - self._skinned[name]) for name in self._names}
        body_mid = self._bodies[-1] + fraction * (body_sim - self._bodies[-1])
        self._history = {name: [x + delta[name] for x in history] for name, history in self._history.items()}
        self._skinned = {name: self._skinned[name] + delta[name] for name in self._names}
        self._bodies = [body_mid]
        if self._stepper is not None:
            history = self._history
            self._stepper.reset(body_mid, {n: history[n][0] for n in self._names}, self._skinned,
                                {n: history[n][min(1, len(history[n]) - 1)] for n in self._names})
        for name in self._states:
            self._set_network_state(name, body_mid)

    def _push(self, name: str, x: np.ndarray) -> None:
        self._history[name] = [np.asarray(x, np.float32)] + self._history[name][:2]

    def _reference_step(self, body_sim, skinned) -> tuple[dict[str, np.ndarray], FramePlan]:
        result = self._stepper.step(body_sim, skinned)
        for name in self._names:
            self._push(name, result.positions[name])
        return {name: np.asarray(x, np.float32) for name, x in result.positions.items()}, result.plan

    def _network_step(self, body_sim, skinned, skinned_input, camera, timer, effects
                      ) -> tuple[dict[str, np.ndarray], FramePlan]:
        config = self.config
        plan = self._plan(body_sim, skinned, skinned_input, camera)
        body_frame = self.dynamics.prepare_body(body_sim, self.avatar.body.faces)
        surface = None
        positions, cheap_ms = {}, {}
        carried = {name: self._history[name][0] + (skinned[name] - self._skinned[name]) for name in self._names}
        simulated = [name for name, garment_plan in plan.garments.items() if garment_plan.mode == "simulate"]
        timer.lap("dynamics")
        started = time.perf_counter()
        subsets = [self._subsets[name][self._fraction] for name in simulated]
        stepped = self.dynamics.step_garments([self._states[name] for name in simulated], body_frame,
                                              [skinned[name][subset.rows] for name, subset in zip(simulated, subsets)],
                                              batched=config.batch_garments)
        predicted = {name: subset.expand(x, skinned[name]) for name, subset, x in zip(simulated, subsets, stepped)}
        simulate_ms = 1e3 * (time.perf_counter() - started)
        timer.lap("network")
        for name, garment_plan in plan.garments.items():
            if garment_plan.mode == "simulate":
                continue
            started = time.perf_counter()
            previous = self._history[name][0]
            if garment_plan.mode == "skip":
                x = carried[name]
            else:
                surface = surface or SurfaceQuery(body_sim, self.avatar.body.faces)
                x = project_out_of_body(carried[name], body_sim, self.avatar.body.faces,
                                        config.effects.projection_margin_m, surface)[0].astype(np.float32)
            positions[name] = x
            self._history[name] = ([x, previous] if garment_plan.mode == "skin_and_project" else [x, x])
            cheap_ms[name] = 1e3 * (time.perf_counter() - started)
        timer.lap("dynamics")
        iterations = min([p.max_iterations for p in plan.garments.values() if p.mode == "simulate"]
                         + [config.global_opt.iterations, self.deadline.tier.global_iterations])
        if predicted and self._optimizer is not None and iterations > 0:
            self._optimizer.config = replace(config.global_opt, iterations=iterations)
            result = self._optimizer.refine(
                predicted, {name: self._history[name] for name in predicted}, body_frame,
                reference={name: skinned[name] for name in predicted},
                separation={name: plan.garments[name].separation_from for name in predicted}, fixed=positions)
            effects.append(f"global optimisation: {self._optimizer.config.iterations} Gauss–Newton iteration(s), "
                           f"energy {sum(result.energy_before.values()):.3g} -> {sum(result.energy_after.values()):.3g}")
            predicted = result.positions
            simulate_ms += result.ms
            timer.lap("global_opt")
        if config.plan_measurements:
            self._measure_drape(predicted, carried, body_sim, surface)
        for name, x in predicted.items():
            self._push(name, x)
            positions[name] = x
        for name in self._names:
            self._set_network_state(name, body_sim)
        self._count_savings(plan, simulate_ms, cheap_ms)
        return positions, plan

    def _plan(self, body_sim, skinned, skinned_input, camera) -> FramePlan:
        """plan_frame() of this frame, with the planner's measurements where plan_measurements is on."""
        config = self.config
        motion = body_motion(self._bodies[-2:] + [body_sim], config.frame_time_s)
        speeds = {name: max_vertex_speed(h[0], h[1], config.frame_time_s)
                  for name, h in self._history.items() if len(h) > 1}
        budget = max(1, config.global_opt.iterations)
        if not config.plan_measurements:
            return plan_frame(self._analysis, config.effects, motion, budget, config.reference.tolerance, speeds)
        self._drape = {name: (deviation, age + 1) for name, (deviation, age) in self._drape.items()}
        drape = {name: deviation for name, (deviation, age) in self._drape.items()
                 if age <= config.effects.revalidate_frames}
        gaps = None
        if any(not overlap.overlaps for overlap in self._analysis.overlaps):
            gaps = layer_gaps(self._analysis, {name: h[0] for name, h in self._history.items()}, self._faces,
                              SurfaceQuery(body_sim, self.avatar.body.faces), speeds,
                              motion.max_speed if motion else float("inf"), config.frame_time_s)
        return plan_frame(self._analysis, config.effects, motion, budget, config.reference.tolerance, speeds,
                          skinned_input if camera is not None else None, camera, drape, gaps)

    def _measure_drape(self, simulated: dict[str, np.ndarray], carried: dict[str, np.ndarray], body_sim,
                       surface: SurfaceQuery | None) -> None:
        """Deviation from the cheap path of the simulated tight garments without a valid measurement."""
        effects = self.config.effects
        for name, x in simulated.items():
            fresh = name in self._drape and self._drape[name][1] <= effects.revalidate_frames
            if fresh or self._analysis.fits[name].max_m >= effects.tight_fit_m:
                continue
            surface = surface or SurfaceQuery(body_sim, self.avatar.body.faces)
            self._drape[name] = (cheap_path_deviation(x, carried[name], body_sim, self.avatar.body.faces,
                                                      effects.projection_margin_m, surface), 0)

    def _count_savings(self, plan: FramePlan, simulate_ms: float, cheap_ms: dict[str, float]) -> None:
        """Add this frame's drops to effect_savings and its cost per simulated vertex to the recent costs."""
        layered: dict[str, set[str]] = {}
        for overlap in self._analysis.overlaps:
            layered.setdefault(overlap.outer, set()).add(overlap.inner)
        simulated = [name for name, p in plan.garments.items() if p.mode == "simulate"]
        per_vertex = simulate_ms / max(1, sum(len(self._history[name][0]) for name in simulated))
        for name, garment_plan in plan.garments.items():
            vertices = len(self._history[name][0])
            inner = layered.get(name, set())
            if garment_plan.mode != "simulate":
                full = self._cost_per_vertex(bool(inner))
                full = self._cost_per_vertex(not inner) if full is None else full
                savings = self._savings[DROPPED_BY_MODE[garment_plan.mode]]
                savings.skipped += 1
                savings.saved_ms += 0.0 if full is None else full * vertices - cheap_ms[name]
            elif inner - set(garment_plan.separation_from):
                with_separation = self._cost_per_vertex(True)
                savings = self._savings["separation"]
                savings.skipped += 1
                savings.saved_ms += 0.0 if with_separation is None else (with_separation - per_vertex) * vertices
        for name in simulated:
            self._ms_per_vertex[bool(plan.garments[name].separation_from)].append(per_vertex)

    def _cost_per_vertex(self, separated: bool) -> float | None:
        """Median ms per simulated vertex of the recent garment-frames with / without separation (None: none)."""
        recent = self._ms_per_vertex[separated]
        return float(np.median(recent)) if recent else None

    def _guard(self, positions: dict[str, np.ndarray], body_sim, skinned, effects) -> dict[str, np.ndarray]:
        """Restart garments whose result is non-finite or strays from the skinned pose."""
        for name, x in positions.items():
            finite = bool(np.all(np.isfinite(x)))
            deviation = float(np.linalg.norm(x - skinned[name], axis=1).max()) if finite else float("inf")
            if deviation <= self.config.max_deviation_m:
                continue
            effects.append(f"{name}: restarted from the skinned pose ("
                           f"{'non-finite result' if not finite else f'{deviation:.2f} m from the skinned pose'})")
            positions[name] = skinned[name].copy()
            self._history[name] = [skinned[name].copy()]
            self._drape.pop(name, None)
            if name in self._states:
                self._set_network_state(name, body_sim)
            if self._stepper is not None:
                self._stepper.reset(body_sim, {n: positions[n] for n in self._names}, skinned)
        return positions

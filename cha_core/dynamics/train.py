"""Self-supervised training of the dual-layer cloth dynamics network: `cha train dynamics`.

Two stages, as in the paper: stage "coarse" trains the coarse layer alone (its blended
acceleration moves the whole garment and the physics loss is evaluated on the full mesh); stage
"fine" freezes the coarse layer and trains the fine layer, whose inputs include the coarse
output. The switch happens after `coarse_fraction` of the step budget or of the time budget,
whichever comes first.

Rollout training with detached history (HOOD style): every sequence keeps a running garment
state; a step takes the next sequence (round robin), predicts x_{t+1} from (x_t, x_{t−1}) and
the body at t + 1, minimises the physics loss of that prediction (loss.py), and continues the
rollout from the detached prediction after the end-of-step projection of inference
(inference.Projection): the collision projection (`projection_clearance`; 0 disables it) and,
with `strain_limit_iterations` > 0, strain limiting (off by default; the shipped checkpoint was
trained without it). The loss sees the raw prediction, so the network itself learns to keep
out of the body; the projection keeps its training rollouts in the states inference produces.

A rollout restarts from the skinned first frame with its initial velocity and a freshly drawn
HOOD-range material when the clip ends, after the curriculum's rollout length (from
`curriculum_start_frames` at step 0 linearly up to `rollout_frames` at `curriculum_steps`),
when a prediction turns non-finite, when more than `max_inside_fraction` of the garment's
inertial prediction is inside the body, or when the state's inertial-guess loss (friction left out)
exceeds `restart_loss` J/kg (a crumpled or overstretched state that teaches nothing).

Logged loss: the physics loss minus that of the inertial guess 2x_t − x_{t−1} (zero network
output), in J/kg; it starts at 0 and goes negative as the network learns (gradients are the
same as for the plain loss, the difference only removes the frame-to-frame offset of gravity).

The command line is `cha train dynamics` (cha_ros.train_dynamics_cli).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cha_core.dynamics.features import (BodyFrame, BodySurface, FeatureConfig, GarmentGraph, GraphCache, frame_inputs,
                                        normalised_material)
from cha_core.dynamics.graph import StrainLimiter
from cha_core.dynamics.inference import DEFAULT_PROJECTION_CLEARANCE_M, Projection
from cha_core.dynamics.loss import (DEFAULT_COLLISION_DEPTH_CLIP_M, DEFAULT_FRICTION_DISTANCE_M, GarmentPhysics,
                                    friction_contact, friction_loss, physics_loss, step_problem)
from cha_core.dynamics.model import ClothDynamicsNet, ModelConfig, integrate, parameter_count
from cha_core.dynamics.sequences import TrainingSequence
from cha_core.garments import sample_material
from cha_core.plotting import loss_axes, plot_running_mean

STAGES = ("coarse", "fine")
_LEVELS = {"coarse": "coarse", "fine": "both"}  # ClothDynamicsNet levels run in each stage
CHECKPOINT_VERSION = 2


@dataclass(frozen=True)
class TrainConfig:
    """Training schedule. steps / minutes: budgets (whichever ends first); coarse_fraction: share
    of either budget for stage 1; rollout_frames: frames before a rollout restarts;
    collision_depth_clip m: depth beyond which the collision loss grows linearly (loss.py);
    friction_stiffness 1/s² (0: frictionless body, how the shipped checkpoint was trained),
    friction_distance m: contact friction of the loss (loss.friction_contact); max_inside_fraction: share of vertices inside the body that
    restarts a rollout."""

    steps: int = 20000
    minutes: float = 60.0
    coarse_fraction: float = 0.4
    learning_rate: float = 5e-4
    gradient_clip: float = 1.0
    rollout_frames: int = 60
    curriculum_start_frames: int = 4
    curriculum_steps: int = 3000
    restart_loss: float = 100.0
    collision_depth_clip: float = DEFAULT_COLLISION_DEPTH_CLIP_M
    friction_stiffness: float = 0.0
    friction_distance: float = DEFAULT_FRICTION_DISTANCE_M
    max_inside_fraction: float = 0.2
    projection_clearance: float = DEFAULT_PROJECTION_CLEARANCE_M
    strain_limit: float = 0.1
    strain_limit_iterations: int = 0
    checkpoint_every: int = 250
    seed: int = 0

    def projection(self) -> Projection:
        """The end-of-step projection of training rollouts (no tether: the loss must see the
        network's own drift)."""
        return Projection(self.projection_clearance, self.strain_limit, self.strain_limit_iterations, tether_slack=0.0)

    def validate(self) -> None:
        if self.steps < 1 or not self.minutes > 0 or not 0.0 <= self.coarse_fraction <= 1.0:
            raise ValueError(f"need steps >= 1, minutes > 0, coarse_fraction in [0, 1]: {self}")
        if not self.learning_rate > 0 or self.rollout_frames < 1:
            raise ValueError(f"need learning_rate > 0 and rollout_frames >= 1: {self}")
        if self.curriculum_start_frames < 1 or self.curriculum_steps < 1 or not self.restart_loss > 0:
            raise ValueError(f"need curriculum_start_frames, curriculum_steps >= 1, restart_loss > 0: {self}")
        self.projection().validate()
        if not self.collision_depth_clip > 0 or not 0.0 < self.max_inside_fraction <= 1.0:
            raise ValueError(f"need collision_depth_clip > 0 and max_inside_fraction in (0, 1]: {self}")
        if not (self.friction_stiffness >= 0 and self.friction_distance >= 0):
            raise ValueError(f"need friction_stiffness >= 0 and friction_distance >= 0: {self}")


@dataclass
class _Rollout:
    """Running state of one sequence's rollout (float32 garment positions (V, 3))."""

    frame: int
    x_current: torch.Tensor
    x_previous: torch.Tensor
    graph: GarmentGraph
    physics: GarmentPhysics
    limiter: StrainLimiter
    cache: GraphCache | None = None
    material_name: str = ""


@dataclass
class HistoryEntry:
    step: int
    stage: str
    loss: float
    relative_loss: float
    inside_fraction: float = 0.0


class Trainer:
    """Trains a ClothDynamicsNet on TrainingSequences with the physics loss.

    Args:
        sequences: the motion to train on (sequences.build_sequences, or hand-made scenes).
        model_config, feature_config, train_config: settings.
        recipe: the data recipe (list of dicts) stored in checkpoints.
        provenance: stored in checkpoints as is (the command line, the held-out evaluation data).
    """

    def __init__(self, sequences: list[TrainingSequence], model_config: ModelConfig | None = None,
                 feature_config: FeatureConfig | None = None, train_config: TrainConfig | None = None,
                 recipe: list[dict] | None = None, provenance: dict | None = None):
        if not sequences:
            raise ValueError("need at least one training sequence")
        self.sequences = sequences
        self.feature_config = feature_config or FeatureConfig()
        self.feature_config.validate()
        self.train_config = train_config or TrainConfig()
        self.train_config.validate()
        self.recipe = recipe or []
        self.provenance = provenance or {}
        self._surfaces = [BodySurface(sequence.body_faces, sequence.body_vertices.shape[1]) for sequence in sequences]
        torch.manual_seed(self.train_config.seed)
        self.model = ClothDynamicsNet(model_config)
        self.rng = np.random.default_rng(self.train_config.seed)
        self.step = 0
        self.seconds = 0.0
        self.stage = "coarse" if self.train_config.coarse_fraction > 0 else "fine"
        self.history: list[HistoryEntry] = []
        self.stage_switch_step: int | None = None if self.stage == "coarse" else 0
        self._garment_graphs: dict[int, GarmentGraph] = {}
        self._limiters: dict[int, StrainLimiter] = {}
        self._rollouts: list[_Rollout | None] = [None] * len(sequences)
        self.optimizer = self._make_optimizer()

    def _make_optimizer(self) -> torch.optim.Optimizer:
        coarse_stage = self.stage == "coarse"
        for parameter in self.model.coarse.parameters():
            parameter.requires_grad_(coarse_stage)
        for parameter in self.model.fine.parameters():
            parameter.requires_grad_(not coarse_stage)
        level = self.model.coarse if coarse_stage else self.model.fine
        return torch.optim.Adam(level.parameters(), lr=self.train_config.learning_rate)

    def _start_rollout(self, index: int) -> _Rollout:
        sequence = self.sequences[index]
        material = sample_material(self.rng)
        if index not in self._garment_graphs:
            self._garment_graphs[index] = GarmentGraph.build(sequence.rest_vertices, material, self.feature_config)
        # the coarse level depends on the rest shape only: a new material just replaces its features
        graph = replace(self._garment_graphs[index], material=normalised_material(material))
        start = torch.as_tensor(sequence.garment_start, dtype=torch.float32)
        previous = start if sequence.garment_previous is None else torch.as_tensor(sequence.garment_previous,
                                                                                   dtype=torch.float32)
        if index not in self._limiters:
            self._limiters[index] = StrainLimiter.build(sequence.rest_vertices, self.feature_config.k)
        return _Rollout(0, start.clone(), previous.clone(), graph, GarmentPhysics.build(sequence.topology, material),
                        self._limiters[index], material_name=material.name)

    def _scheduled_stage(self) -> str:
        config = self.train_config
        if self.stage == "fine":
            return "fine"
        if self.step >= config.coarse_fraction * config.steps or self.seconds >= config.coarse_fraction * 60 * config.minutes:
            return "fine"
        return "coarse"

    def prediction_loss(self, index: int, rollout: _Rollout, levels: str
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, GraphCache, float,
                                   np.ndarray]:
        """(x_{t+1}, loss, loss of the inertial guess, that loss without friction, graph cache, share
        of vertices whose inertial prediction is inside the body, x_{t+1} projected out of the body
        (V, 3) numpy) for one rollout state."""
        sequence = self.sequences[index]
        frame = rollout.frame
        body_next = sequence.body_vertices[frame + 1]
        body_velocity = (body_next - sequence.body_vertices[frame]) / sequence.dt
        inputs, cache = frame_inputs(rollout.graph, rollout.x_current.numpy(), rollout.x_previous.numpy(),
                                     BodyFrame(body_next, self._surfaces[index]), body_velocity, sequence.dt,
                                     self.feature_config, rollout.cache)
        prediction = self.model(inputs, levels)
        acceleration = prediction.coarse if levels == "coarse" else prediction.total
        x_next = integrate(rollout.x_current, rollout.x_previous, acceleration, sequence.dt)
        problem = step_problem(rollout.physics, rollout.x_current, rollout.x_previous, body_next,
                               inputs.proximity, sequence.dt)
        config = self.train_config
        clip = config.collision_depth_clip
        friction = None
        if config.friction_stiffness > 0:
            friction = friction_contact(rollout.physics, inputs.proximity, sequence.body_vertices[frame], body_next,
                                        config.friction_stiffness, config.friction_distance)
        loss = physics_loss(x_next, problem, clip, friction)
        with torch.no_grad():
            guess = integrate(rollout.x_current, rollout.x_previous, torch.zeros_like(acceleration), sequence.dt)
            frictionless = physics_loss(guess, problem, clip)
            inertial = frictionless if friction is None else frictionless + friction_loss(guess, problem, friction)
        inside = float(np.mean(inputs.proximity.signed_distance < 0.0))
        projected = x_next.detach().numpy()
        if np.all(np.isfinite(projected)):
            projected = config.projection().apply(projected, rollout.limiter, inputs.proximity, body_next)
        return x_next, loss, inertial, frictionless, cache, inside, projected

    def train_step(self) -> HistoryEntry:
        """One optimisation step on the next sequence's rollout; advances that rollout."""
        stage = self._scheduled_stage()
        if stage != self.stage:
            self.stage, self.stage_switch_step = stage, self.step
            self.optimizer = self._make_optimizer()
        index = self.step % len(self.sequences)
        rollout = self._rollouts[index]
        if rollout is None:
            rollout = self._rollouts[index] = self._start_rollout(index)
        x_next, loss, inertial, frictionless, cache, inside, projected = self.prediction_loss(
            index, rollout, _LEVELS[self.stage])
        entry = HistoryEntry(self.step, self.stage, loss.item(), (loss - inertial).item(), inside)
        self.optimizer.zero_grad(set_to_none=True)
        if math.isfinite(entry.loss):
            loss.backward()
            level = self.model.coarse if self.stage == "coarse" else self.model.fine
            torch.nn.utils.clip_grad_norm_(level.parameters(), self.train_config.gradient_clip)
            self.optimizer.step()
        self.step += 1
        self.history.append(entry)
        x_next = torch.as_tensor(projected, dtype=torch.float32)
        sequence = self.sequences[index]
        finished = (rollout.frame + 2 >= len(sequence.body_vertices)
                    or rollout.frame + 1 >= self.rollout_length())
        config = self.train_config
        diverged = (inside > config.max_inside_fraction or not math.isfinite(entry.loss)
                    or not float(frictionless) < config.restart_loss)
        if finished or diverged or not bool(torch.isfinite(x_next).all()):
            self._rollouts[index] = None
        else:
            rollout.x_previous, rollout.x_current = rollout.x_current, x_next
            rollout.frame += 1
            rollout.cache = cache
        return entry

    def rollout_length(self) -> int:
        """Frames a rollout runs before it restarts, by the curriculum at the current step."""
        config = self.train_config
        progress = min(1.0, self.step / config.curriculum_steps)
        start = min(config.curriculum_start_frames, config.rollout_frames)
        return int(round(start + progress * (config.rollout_frames - start)))

    def evaluation_loss(self, index: int = 0, seed: int = 1234) -> float:
        """Relative loss (J/kg) of one step from the first frame of sequence `index` with a fixed
        material (drawn from `seed`), for the current stage; no parameter changes."""
        saved_rng, self.rng = self.rng, np.random.default_rng(seed)
        try:
            rollout = self._start_rollout(index)
        finally:
            self.rng = saved_rng
        with torch.no_grad():
            _, loss, inertial, _, _, _, _ = self.prediction_loss(index, rollout, _LEVELS[self.stage])
        return float(loss - inertial)

    def run(self, steps: int | None = None, minutes: float | None = None, progress: bool = True,
            checkpoint: Path | None = None) -> None:
        """Train until `steps` total steps or `minutes` total training time (defaults: the config)."""
        steps = self.train_config.steps if steps is None else steps
        minutes = self.train_config.minutes if minutes is None else minutes
        bar = tqdm(total=steps, initial=min(self.step, steps), desc="train dynamics", unit="step",
                   disable=not progress)
        while self.step < steps and self.seconds < 60.0 * minutes:
            started = time.perf_counter()
            entry = self.train_step()
            self.seconds += time.perf_counter() - started
            bar.update(1)
            bar.set_postfix(stage=entry.stage, rel=f"{entry.relative_loss:+.4f}", inside=f"{entry.inside_fraction:.3f}")
            if checkpoint is not None and self.step % self.train_config.checkpoint_every == 0:
                self.save(checkpoint)
        bar.close()
        if checkpoint is not None:
            self.save(checkpoint)

    def checkpoint(self) -> dict:
        return {"version": CHECKPOINT_VERSION, "model": self.model.state_dict(),
                "model_config": asdict(self.model.config), "feature_config": asdict(self.feature_config),
                "train_config": asdict(self.train_config), "recipe": self.recipe, **self.provenance,
                "step": self.step,
                "seconds": self.seconds, "stage": self.stage, "stage_switch_step": self.stage_switch_step,
                "optimizer": self.optimizer.state_dict(), "rng": self.rng.bit_generator.state,
                "history": [asdict(entry) for entry in self.history],
                "parameters": parameter_count(self.model)}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.checkpoint(), temporary)
        temporary.replace(path)
        return path

    def restore(self, state: dict) -> None:
        """Continue from a checkpoint dict (rollouts restart from their first frames)."""
        self.model.load_state_dict(state["model"])
        self.step, self.seconds = int(state["step"]), float(state["seconds"])
        self.stage, self.stage_switch_step = state["stage"], state["stage_switch_step"]
        self.optimizer = self._make_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
        self.rng.bit_generator.state = state["rng"]
        self.history = [HistoryEntry(**entry) for entry in state["history"]]


def plot_history(history: list[HistoryEntry], path: str | Path, switch_step: int | None = None) -> Path:
    """Loss curve PNG: relative loss per step and its running mean, the stage switch marked."""
    with loss_axes(path, "cloth dynamics self-supervised training", "physics loss − inertial guess (J/kg)") as axis:
        plot_running_mean(axis, [entry.step for entry in history], [entry.relative_loss for entry in history],
                          "relative loss", color="C0")
        if switch_step is not None and switch_step > 0:
            axis.axvline(switch_step, color="C3", linestyle="--", label="coarse → fine")
        axis.axhline(0.0, color="k", linewidth=0.5)
        axis.set_yscale("symlog", linthresh=0.1)  # collision spikes reach 1e5 J/kg, learning shows near 0
    return Path(path)



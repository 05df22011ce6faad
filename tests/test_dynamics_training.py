"""Dynamics training: a few self-supervised steps lower the physics loss in both stages; the
checkpoint saves, resumes, stays small and loads into the inference API; the loss PNG is written."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cha_core.dynamics import ClothDynamics, LevelConfig, ModelConfig
from cha_core.dynamics.sequences import TrainingSequence
from cha_core.dynamics.train import TrainConfig, Trainer, plot_history
from cha_core.garments import MATERIAL_PRESETS
from cha_core.physics import ClothTopology
from cha_core.physics.scenes import grid_cloth, sphere_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def falling_cloth_sequence(frames: int = 12) -> TrainingSequence:
    """A 13×13 cloth 0.35 m above a slowly rising sphere: short rollouts never touch it, so the
    loss is driven by gravity, inertia, strain and bending."""
    vertices, faces = grid_cloth(12, 0.4, 0.5)
    sphere, sphere_faces = sphere_body(0.15, subdivisions=2)
    body = np.stack([sphere + [0.0, 0.002 * frame, 0.0] for frame in range(frames)])
    return TrainingSequence("falling-grid", vertices, faces, vertices.copy(), body, sphere_faces, 1.0 / 30.0,
                            ClothTopology.from_mesh(vertices, faces))


def make_trainer(steps: int = 50) -> Trainer:
    return Trainer([falling_cloth_sequence()], ModelConfig(LevelConfig(32, 2), LevelConfig(16, 1)),
                   train_config=TrainConfig(steps=steps, coarse_fraction=0.5, learning_rate=1e-3,
                                            rollout_frames=4, seed=0),
                   recipe=[{"scene": "falling-grid"}])


def test_training_lowers_the_physics_loss_in_both_stages(tmp_path):
    trainer = make_trainer()
    assert trainer.evaluation_loss() == 0.0  # zero-initialised output: exactly the inertial guess
    trainer.run(steps=25, progress=False)
    assert trainer.stage == "coarse"
    coarse_loss = trainer.evaluation_loss()
    assert coarse_loss < -0.01  # J/kg below free (inertial) motion: it learned to fall under gravity
    trainer.run(steps=50, progress=False)
    assert trainer.stage == "fine" and trainer.stage_switch_step == 25
    fine_loss = trainer.evaluation_loss()
    assert fine_loss < coarse_loss + 1e-3
    early = np.mean([entry.relative_loss for entry in trainer.history[:8]])
    late = np.mean([entry.relative_loss for entry in trainer.history[17:25]])
    assert late < early
    plot = plot_history(trainer.history, tmp_path / "loss.png", trainer.stage_switch_step)
    assert plot.stat().st_size > 10_000


def test_checkpoint_resume_and_inference(tmp_path):
    trainer = make_trainer(steps=30)
    trainer.run(steps=20, progress=False)
    path = trainer.save(tmp_path / "dynamics.pt")
    assert path.stat().st_size < 20e6
    state = torch.load(path, weights_only=False)
    assert state["recipe"] == [{"scene": "falling-grid"}] and state["step"] == 20
    resumed = make_trainer(steps=30)
    resumed.restore(state)
    assert resumed.step == 20 and resumed.stage == "fine" and len(resumed.history) == 20
    for name, value in trainer.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[name])
    resumed.run(progress=False)
    assert resumed.step == 30
    sequence = falling_cloth_sequence()
    dynamics = ClothDynamics(path)
    garment = dynamics.start(sequence.rest_vertices, MATERIAL_PRESETS["cotton"], sequence.garment_start,
                             sequence.body_vertices[0], sequence.body_faces, sequence.dt)
    positions = [dynamics.step(garment, body) for body in sequence.body_vertices[1:4]]
    drop = sequence.garment_start[:, 1].mean() - positions[-1][:, 1].mean()
    assert np.all(np.isfinite(positions[-1])) and drop > 0.005  # the trained model lets the cloth fall

"""Contact friction of the dynamics loss: only tangential slip relative to the body costs energy,
its gradient is the spring force, non-contact vertices are free; the loss marks contacts from the
body proximity; training with friction makes a garment resting on a moving body follow it."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cha_core.dynamics import LevelConfig, ModelConfig
from cha_core.dynamics.features import BodyFrame, BodySurface, frame_inputs
from cha_core.dynamics.loss import GarmentPhysics, friction_contact
from cha_core.dynamics.sequences import TrainingSequence
from cha_core.dynamics.train import TrainConfig, Trainer
from cha_core.garments import MATERIAL_PRESETS
from cha_core.physics import ClothTopology, FrictionContact, friction_energy, tangential_slip
from cha_core.physics.scenes import grid_cloth, sphere_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DT = 1.0 / 30.0


def flat_contact(count: int, stiffness: float, body_step=(0.0, 0.0, 0.0)) -> FrictionContact:
    normals = torch.zeros(1, count, 3, dtype=torch.float64)
    normals[..., 1] = 1.0
    displacement = torch.tensor(body_step, dtype=torch.float64).expand(1, count, 3)
    return FrictionContact(displacement, normals, torch.full((1, count), stiffness, dtype=torch.float64))


def test_only_tangential_slip_relative_to_the_body_costs_energy():
    x = torch.rand(1, 6, 3, dtype=torch.float64)
    contact = flat_contact(6, 2.0, body_step=(0.01, 0.0, -0.02))
    moving_with_body = x + torch.tensor([0.01, 0.0, -0.02], dtype=torch.float64)
    assert friction_energy(moving_with_body, x, contact).item() == pytest.approx(0.0, abs=1e-15)
    lifted = moving_with_body + torch.tensor([0.0, 0.05, 0.0], dtype=torch.float64)
    assert friction_energy(lifted, x, contact).item() == pytest.approx(0.0, abs=1e-15)
    sliding = moving_with_body + torch.tensor([0.003, 0.04, 0.004], dtype=torch.float64)
    assert friction_energy(sliding, x, contact).item() == pytest.approx(6 * 0.5 * 2.0 * (0.003**2 + 0.004**2))


def test_gradient_is_the_tangential_spring_force_and_free_vertices_cost_nothing():
    x = torch.zeros(1, 4, 3, dtype=torch.float64)
    contact = flat_contact(4, 5.0)
    contact.stiffness[0, 2:] = 0.0  # vertices 2, 3 do not touch the body
    x_next = torch.tensor([[[0.01, 0.2, 0.0], [0.0, 0.0, -0.02], [0.3, 0.0, 0.3], [1.0, 1.0, 1.0]]],
                          dtype=torch.float64, requires_grad=True)
    friction_energy(x_next, x, contact).backward()
    expected = 5.0 * tangential_slip(x_next.detach(), x, contact)
    expected[0, 2:] = 0.0
    assert torch.allclose(x_next.grad, expected)
    assert torch.equal(x_next.grad[0, :, 1], torch.zeros(4, dtype=torch.float64))


def test_bad_inputs_are_refused():
    x = torch.zeros(1, 3, 3)
    contact = flat_contact(3, 1.0)
    with pytest.raises(ValueError, match="must match"):
        friction_energy(torch.zeros(1, 4, 3), torch.zeros(1, 4, 3), contact)
    with pytest.raises(ValueError):
        friction_energy(torch.full((1, 3, 3), float("nan")), x, contact)


def resting_cloth_on_moving_sphere(frames: int = 10, step: float = 0.01) -> TrainingSequence:
    """A 9×9 cloth at rest 3 mm above the top of a sphere that starts to slide sideways `step` m per
    frame: only friction can carry the cloth along."""
    sphere, sphere_faces = sphere_body(0.15, subdivisions=3)
    vertices, faces = grid_cloth(8, 0.12, 0.0)
    vertices[:, 1] = np.sqrt(np.maximum(0.153**2 - vertices[:, 0] ** 2 - vertices[:, 2] ** 2, 0.0))
    body = np.stack([sphere + [step * frame, 0.0, 0.0] for frame in range(frames)])
    return TrainingSequence("cloth-on-sliding-sphere", vertices, faces, vertices.copy(), body, sphere_faces, DT,
                            ClothTopology.from_mesh(vertices, faces))


def test_friction_contact_marks_touching_vertices_and_their_body_motion():
    sequence = resting_cloth_on_moving_sphere()
    trainer = Trainer([sequence], ModelConfig(LevelConfig(16, 1), LevelConfig(8, 1)), train_config=TrainConfig())
    rollout = trainer._start_rollout(0)
    inputs, _ = frame_inputs(rollout.graph, rollout.x_current.numpy(), rollout.x_previous.numpy(),
                             BodyFrame(sequence.body_vertices[1], BodySurface(sequence.body_faces,
                                                                              sequence.body_vertices.shape[1])),
                             np.zeros_like(sequence.body_vertices[1]), DT,
                             trainer.feature_config)
    physics = GarmentPhysics.build(sequence.topology, MATERIAL_PRESETS["cotton"])
    contact = friction_contact(physics, inputs.proximity, sequence.body_vertices[0], sequence.body_vertices[1],
                               stiffness=1e4, distance=5e-3)
    touching = contact.stiffness[0] > 0
    assert touching.float().mean() > 0.5  # on the sphere; its trailing edge lifts off as the sphere moves away
    assert torch.allclose(contact.stiffness[0][touching], 1e4 * physics.masses[0][touching])
    assert torch.allclose(contact.body_displacement[0][touching], torch.tensor([0.01, 0.0, 0.0]), atol=1e-6)
    far = friction_contact(physics, inputs.proximity, sequence.body_vertices[0], sequence.body_vertices[1],
                           stiffness=1e4, distance=-1.0)
    assert not bool((far.stiffness > 0).any())


def mean_slip_after_training(friction_stiffness: float) -> float:
    """Train a small model on the sliding-sphere scene; mean slip (mm) behind the sphere in its first step."""
    sequence = resting_cloth_on_moving_sphere()
    trainer = Trainer([sequence], ModelConfig(LevelConfig(32, 2), LevelConfig(16, 1)),
                      train_config=TrainConfig(steps=150, coarse_fraction=1.0, learning_rate=3e-3, rollout_frames=3,
                                               curriculum_start_frames=3, friction_stiffness=friction_stiffness,
                                               seed=0))
    trainer.run(progress=False)
    rollout = trainer._start_rollout(0)
    with torch.no_grad():
        x_next, *_ = trainer.prediction_loss(0, rollout, "coarse")
    return 1000.0 * float((x_next - rollout.x_current)[:, 0].mean() - 0.01).__abs__()


@pytest.mark.slow
def test_training_with_friction_makes_a_resting_cloth_follow_the_body():
    frictionless, with_friction = mean_slip_after_training(0.0), mean_slip_after_training(1e4)
    assert with_friction < 0.5 * frictionless, (with_friction, frictionless)

"""The reference solver over a whole body sequence: the physics ground truth of the dynamics sets.

`simulate_reference` has the signature of cha_core.data.sets.Simulator, so
`cha data dynamics --simulator cha_core.physics.sequence:simulate_reference` stores
ClothSolver sequences as garment_simulated.
"""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from cha_core.avatar import Avatar
from cha_core.body.smplx_layout import SmplxParams
from cha_core.physics.solver import ClothSolver, ClothState, SolverConfig
from cha_core.physics.topology import ClothTopology


def simulate_reference(avatar: Avatar, garment_index: int, params: list[SmplxParams], body_vertices: np.ndarray,
                       fps: float, config: SolverConfig | None = None) -> np.ndarray:
    """Simulate one garment of the avatar through the posed body sequence.

    Frame 0 is the garment skinned to the first pose, at rest; every later frame is one
    implicit step against the body of that frame.

    Args:
        avatar: body + garments in the canonical rest state (garment rest mesh = topology rest).
        garment_index: which of avatar.garments to simulate.
        params: T per-frame SMPL-X parameters (frame 0 places the garment).
        body_vertices: (T, N_body, 3) posed body vertices, m.
        fps: frame rate, Hz (> 0).
        config: solver settings (default SolverConfig()).
    Returns:
        (T, N_g, 3) float32 garment vertices, m.
    """
    from cha_core.drive.poser import AvatarPoser

    if not 0 <= garment_index < len(avatar.garments):
        raise ValueError(f"garment_index {garment_index} outside the avatar's {len(avatar.garments)} garments")
    if body_vertices.ndim != 3 or len(body_vertices) != len(params) or fps <= 0:
        raise ValueError(f"need (T, N, 3) body vertices for T = {len(params)} frames and fps > 0, "
                         f"got {body_vertices.shape} and {fps}")
    garment = avatar.garments[garment_index]
    solver = ClothSolver(ClothTopology.from_mesh(garment.mesh.vertices, garment.mesh.faces), garment.material(),
                         config)
    _, garments = AvatarPoser(avatar).pose(params[0])
    state = ClothState.at_rest(garments[garment_index])
    frames = [garments[garment_index].astype(np.float32)]
    for body in tqdm(body_vertices[1:], desc=f"reference {garment.name}", unit="frame", leave=False):
        state, _ = solver.step(state, body, avatar.body.faces, 1.0 / fps)
        frames.append(state.x_current.numpy().astype(np.float32))
    return np.stack(frames)

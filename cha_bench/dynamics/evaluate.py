"""How usable a dynamics checkpoint is: rollouts on held-out motion against skinning and the
reference solver.

For one sequence (sequences.TrainingSequence built with keep_skinned=True) and one material,
`evaluate_rollout` runs a method through all frames from the sequence's collision-free start and
measures every `metric_every`-th frame:
- finite: every predicted position finite over the whole rollout;
- ε_c (HOOD, % of vertices closer than 1 mm to the body or inside it) and ε_c (GAPS, % inside),
  and the deepest penetration (exact closest points on the body mesh, cha_core.metrics);
- strain: principal stretch − 1 percentiles (50, 90, 99) of the triangles;
- ε_e: the physical energy of the frame per kilogram (inertia + strain + bending + gravity, J/kg,
  cha_core.metrics.energy), meaningful only between methods on the same frames;
- drift: mean vertex distance from the skinned garment (mm), over the measured frames and at the
  last one. Dynamics should move loose cloth away from skinning, but a garment that keeps sliding
  down or lagging the body shows as a drift that grows to the end of the rollout.
Methods: "network" (ClothDynamics; tethered to the skinned garment where the sequence keeps it
and the projection's tether is on), "skinning" (the skinned garment of each frame), "reference"
(cha_core.physics.ClothSolver, one implicit step per frame). `cha train dynamics --evaluate`
prints the table for a checkpoint.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cha_bench.common import Column, format_table
from cha_core.dynamics.inference import Projection
from cha_core.dynamics.sequences import TrainingSequence, build_sequences
from cha_core.garments import Material
from cha_core.metrics.energy import frame_energy
from cha_core.metrics.penetration import HOOD_THRESHOLD_M, signed_distances
from cha_core.metrics.strain import strain_percentiles
from cha_core.physics import ClothParameters, ClothSolver, ClothState, SolverConfig

METHODS = ("network", "skinning", "reference")


@dataclass(frozen=True)
class RolloutReport:
    """Means over the measured frames of one rollout (see module docstring)."""

    sequence: str
    method: str
    frames: int
    finite: bool
    collision_hood_percent: float
    collision_gaps_percent: float
    max_penetration_m: float
    strain_p50: float
    strain_p90: float
    strain_p99: float
    energy_j_per_kg: float
    drift_mm: float
    end_drift_mm: float
    ms_per_frame: float


def rollout_positions(method: str, sequence: TrainingSequence, material: Material, frames: int,
                      dynamics=None, solver_config: SolverConfig | None = None) -> tuple[np.ndarray, float]:
    """((frames, V, 3) float64 garment positions from frame 0, ms per simulated frame)."""
    import time

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    frames = min(frames, len(sequence.body_vertices))
    if method == "skinning":
        if sequence.garment_skinned is None:
            raise ValueError("the skinning baseline needs a sequence built with keep_skinned=True")
        return np.asarray(sequence.garment_skinned[:frames], np.float64), 0.0
    previous = sequence.garment_start if sequence.garment_previous is None else sequence.garment_previous
    positions = [np.asarray(sequence.garment_start, np.float64)]
    started = time.perf_counter()
    if method == "network":
        if dynamics is None:
            raise ValueError("the network method needs a ClothDynamics")
        state = dynamics.start(sequence.rest_vertices, material, sequence.garment_start, sequence.body_vertices[0],
                               sequence.body_faces, sequence.dt, previous_positions=previous)
        positions[0] = state.x_current.astype(np.float64)
        anchors = sequence.garment_skinned
        for frame in range(1, frames):
            anchor = None if anchors is None else anchors[frame]
            positions.append(dynamics.step(state, sequence.body_vertices[frame], anchor).astype(np.float64))
    else:
        solver = ClothSolver(sequence.topology, material, solver_config)
        state = ClothState(torch.as_tensor(sequence.garment_start, dtype=torch.float64),
                           torch.as_tensor(previous, dtype=torch.float64))
        for body in sequence.body_vertices[1:frames]:
            state, _ = solver.step(state, body, sequence.body_faces, sequence.dt)
            positions.append(state.x_current.numpy().astype(np.float64))
    elapsed = time.perf_counter() - started
    return np.stack(positions), 1000.0 * elapsed / max(1, frames - 1)


def measure_rollout(positions: np.ndarray, sequence: TrainingSequence, material: Material, method: str,
                    ms_per_frame: float, metric_every: int = 5) -> RolloutReport:
    """RolloutReport of (T, V, 3) positions of `sequence` (frame 0 = its start)."""
    finite = bool(np.all(np.isfinite(positions)))
    topology = sequence.topology.to(torch.float64)
    params = ClothParameters.from_materials(material, torch.float64)
    masses = topology.vertex_masses(params.density)
    rows, drifts = [], []
    measured = list(range(2, len(positions), metric_every))
    if measured and measured[-1] != len(positions) - 1:
        measured.append(len(positions) - 1)
    for frame in measured:
        x = positions[frame]
        if not np.all(np.isfinite(x)):
            continue
        distance = signed_distances(x, sequence.body_vertices[frame], sequence.body_faces)
        stretch = strain_percentiles(x, sequence.topology, (50.0, 90.0, 99.0))
        energy = frame_energy(*(torch.as_tensor(positions[frame - lag])[None] for lag in (0, 1, 2)),
                              topology, params, sequence.dt)
        rows.append((100.0 * np.mean(distance < HOOD_THRESHOLD_M), 100.0 * np.mean(distance < 0.0),
                     max(0.0, -float(distance.min())), stretch[50.0], stretch[90.0], stretch[99.0],
                     float(energy[0] / masses.sum())))
        if sequence.garment_skinned is not None:
            drifts.append(1000.0 * float(np.linalg.norm(x - sequence.garment_skinned[frame], axis=1).mean()))
    means = np.mean(rows, axis=0) if rows else np.full(7, np.nan)
    drift, end_drift = (float(np.mean(drifts)), drifts[-1]) if drifts else (np.nan, np.nan)
    return RolloutReport(sequence.name, method, len(positions), finite, *(float(value) for value in means),
                         drift, end_drift, ms_per_frame)


def evaluate_rollout(method: str, sequence: TrainingSequence, material: Material, frames: int,
                     dynamics=None, metric_every: int = 5, solver_config: SolverConfig | None = None
                     ) -> RolloutReport:
    positions, ms = rollout_positions(method, sequence, material, frames, dynamics, solver_config)
    return measure_rollout(positions, sequence, material, method, ms, metric_every)


REPORT_COLUMNS = [
    Column("sequence", "sequence", width=34, align="<"), Column("method", "method", width=9, align="<"),
    Column("frames", "frames", "d", 6), Column("finite", "finite", width=6),
    Column("eps_c HOOD %", "collision_hood_percent", ".2f", 12),
    Column("eps_c GAPS %", "collision_gaps_percent", ".2f", 12),
    Column("max pen mm", lambda report: 1000 * report.max_penetration_m, ".1f", 10),
    Column("strain p50", "strain_p50", ".3f", 10), Column("p90", "strain_p90", ".3f", 7),
    Column("p99", "strain_p99", ".3f", 7), Column("eps_e J/kg", "energy_j_per_kg", ".3f", 10),
    Column("drift mm", "drift_mm", ".1f", 8), Column("end", "end_drift_mm", ".1f", 6),
    Column("ms/frame", "ms_per_frame", ".1f", 9)]


def format_reports(reports: list[RolloutReport]) -> str:
    """A plain-text table of reports."""
    return format_table(REPORT_COLUMNS, reports)


def evaluate_checkpoint(checkpoint: Path, frames: int, garments: tuple[str, ...], clips: tuple[str, ...],
                        reference_frames: int = 0, progress: bool = True,
                        tether_slack: float = Projection().tether_slack) -> str:
    """The held-out rollout table of a checkpoint, one cotton material per garment;
    "network" ends each step with Projection(tether_slack=tether_slack), "raw net" with none."""
    from cha_core.dynamics.inference import ClothDynamics
    from cha_core.dynamics.sequences import held_out_recipe
    from cha_core.garments import MATERIAL_PRESETS

    sequences = build_sequences(held_out_recipe(frames, garments, clips), progress=progress, keep_skinned=True)
    material = MATERIAL_PRESETS["cotton"]
    network = ClothDynamics(checkpoint, projection=Projection(tether_slack=tether_slack))
    raw = ClothDynamics(checkpoint, projection=Projection.off())
    reports = []
    for sequence in tqdm(sequences, desc="held-out rollouts", unit="sequence", disable=not progress):
        reports.append(evaluate_rollout("network", sequence, material, frames, network))
        reports.append(replace(evaluate_rollout("network", sequence, material, frames, raw), method="raw net"))
        reports.append(evaluate_rollout("skinning", sequence, material, frames))
        if reference_frames > 0:
            reports.append(replace(evaluate_rollout("network", sequence, material, reference_frames, network,
                                                    metric_every=1), method="net short"))
            reports.append(replace(evaluate_rollout("skinning", sequence, material, reference_frames, metric_every=1),
                                   method="skin short"))
            reports.append(evaluate_rollout("reference", sequence, material, reference_frames, metric_every=1))
    return format_reports(reports)

"""`cha bench dynamics` pieces: topology graphs of the HOOD-like baseline, the baselines' short
trainings lower the physics loss, the held-out split, and the bench end to end on a tiny
checkpoint (finite rows, the reference scores zero against itself, global optimisation removes
body collisions, PNGs written)."""
from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from cha_core.dynamics import LevelConfig, ModelConfig
from cha_bench.dynamics.baselines import (NEVER_REBUILD, POSE_FEATURES, PoseMLPBaseline, PoseMLPConfig, SkinnedMotion,
                                          TopologyTrainer, mesh_edges, pose_features, topology_coarse_edges,
                                          topology_feature_config)
from cha_core.dynamics.features import FeatureConfig
from cha_bench.common import ResultCache
from cha_bench.dynamics.bench import BenchConfig, DynamicsBench, held_out_split, report
from cha_core.dynamics.sequences import SequenceRecipe, TrainingSequence
from cha_core.dynamics.train import TrainConfig, Trainer
from cha_core.garments import MATERIAL_PRESETS, GarmentSize
from cha_core.physics import ClothTopology
from cha_core.physics.scenes import grid_cloth, sphere_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def falling_grid(frames: int = 10) -> TrainingSequence:
    vertices, faces = grid_cloth(10, 0.4, 0.5)
    sphere, sphere_faces = sphere_body(0.15, subdivisions=2)
    body = np.stack([sphere for _ in range(frames)])
    return TrainingSequence("falling-grid", vertices, faces, vertices.copy(), body, sphere_faces, 1.0 / 30.0,
                            ClothTopology.from_mesh(vertices, faces))


def test_mesh_edges_are_the_symmetric_face_edges():
    vertices, faces = grid_cloth(3, 0.3, 0.0)
    edges = mesh_edges(len(vertices), faces)
    undirected = {tuple(sorted(pair)) for face in faces for pair in ((face[0], face[1]), (face[1], face[2]),
                                                                     (face[2], face[0]))}
    assert edges.shape == (2, 2 * len(undirected))
    assert {tuple(pair) for pair in edges.T} == {pair for a, b in undirected for pair in ((a, b), (b, a))}


def test_coarse_topology_edges_never_cross_between_pieces():
    """Two cloth pieces 5 mm apart: 3-D KNN would join them, the topology hierarchy must not."""
    vertices, faces = grid_cloth(8, 0.3, 0.0)
    second = vertices + [0.0, 0.005, 0.0]
    both = np.concatenate([vertices, second])
    both_faces = np.concatenate([faces, faces + len(vertices)])
    nodes = np.array([0, 40, 80, len(vertices), len(vertices) + 40, len(vertices) + 80])
    coarse = topology_coarse_edges(both, both_faces, nodes)
    piece = (nodes >= len(vertices)).astype(int)
    assert coarse.shape[1] > 0
    assert np.all(piece[coarse[0]] == piece[coarse[1]])
    assert {tuple(pair) for pair in coarse.T} == {tuple(pair) for pair in coarse[::-1].T}  # symmetric


def test_topology_trainer_uses_mesh_graphs_and_lowers_the_loss():
    sequence = falling_grid()
    trainer = TopologyTrainer([sequence], ModelConfig(LevelConfig(16, 1), LevelConfig(8, 1)),
                              topology_feature_config(),
                              TrainConfig(steps=30, coarse_fraction=1.0, learning_rate=2e-3, rollout_frames=4))
    assert trainer.feature_config.rebuild_every == NEVER_REBUILD
    trainer.run(steps=30, progress=False)
    cache = trainer._rollouts[0].cache if trainer._rollouts[0] is not None else None
    if cache is not None:
        assert np.array_equal(cache.fine, mesh_edges(len(sequence.rest_vertices), sequence.faces))
    assert trainer.evaluation_loss() < -0.01  # below the inertial guess: it learned to fall
    with pytest.raises(ValueError, match="NEVER_REBUILD"):
        TopologyTrainer([sequence], feature_config=FeatureConfig())


def synthetic_motion(frames: int = 16) -> tuple[np.ndarray, np.ndarray, SkinnedMotion]:
    """A cloth grid skinned by identity transforms with a swaying 'pose', far above a sphere."""
    vertices, faces = grid_cloth(6, 0.3, 0.6)
    rng = np.random.default_rng(0)
    body_pose = 0.3 * np.sin(np.linspace(0, 3, frames))[:, None, None] * rng.normal(size=(1, 21, 3))
    features = pose_features(np.zeros((frames, 3)), body_pose, np.zeros((frames, 3)), 1.0 / 30.0)
    transforms = np.zeros((frames, len(vertices), 3, 4), np.float32)
    transforms[..., :3] = np.eye(3, dtype=np.float32)
    sphere, sphere_faces = sphere_body(0.1, subdivisions=2)
    return vertices, faces, SkinnedMotion(transforms, features, np.stack([sphere] * frames), sphere_faces, 1.0 / 30.0)


def test_pose_features_are_finite_and_checked():
    _, _, motion = synthetic_motion()
    assert motion.features.shape == (16, POSE_FEATURES) and np.all(np.isfinite(motion.features))
    assert np.allclose(motion.features[0, 63:126], 0.0)  # no pose change before the first frame
    with pytest.raises(ValueError, match="finite"):
        pose_features(np.zeros((2, 3)), np.full((2, 21, 3), np.nan), np.zeros((2, 3)), 1.0 / 30.0)


def test_snug_like_training_lowers_the_physics_loss():
    vertices, faces, motion = synthetic_motion()
    baseline = PoseMLPBaseline(vertices, faces, MATERIAL_PRESETS["cotton"],
                               PoseMLPConfig(hidden=32, steps=60, minutes=1.0, batch=4, learning_rate=1e-3))
    history = baseline.train([motion])
    assert len(history) == 60 and np.all(np.isfinite(history))
    assert np.mean(history[-10:]) < np.mean(history[:10]) - 1e-3
    positions, ms = baseline.rollout(motion, vertices)
    assert positions.shape == (16, len(vertices), 3) and np.all(np.isfinite(positions)) and ms > 0
    assert np.array_equal(positions[0], vertices)


def test_held_out_split_reads_the_checkpoint_and_falls_back_to_the_recipe():
    clips = ["a", "b", "c", "deepmimic_dance_b"]
    recipe = [{"seed": 3, "clip": "a"}, {"seed": 4, "clip": "b"}]
    stored = held_out_split({"recipe": recipe, "held_out": {"clips": ["c"], "subject_seeds_from": 500}}, clips, 3)
    assert stored.clips == ("c",) and stored.seeds == (500, 501, 502) and stored.training_clips == ("a", "b")
    derived = held_out_split({"recipe": recipe}, clips, 2)
    assert derived.clips == ("deepmimic_dance_b", "c") and not set(derived.seeds) & {3, 4}


TINY = BenchConfig(
    garments=("tshirt", "pants"), frames=2, vertex_budget=150, generalisation_budget=150, generalisation_frames=2,
    sizes=(("loose", GarmentSize(ease_m=0.05)),), shapes=(), speed_budgets=(300,), speed_frames=2,
    snug=PoseMLPConfig(hidden=16, steps=4, minutes=0.1, batch=2), snug_frames=5, graph_steps=3, graph_minutes=0.1,
    training_sequences=1, training_frames=4, sweep_k=(4,), sweep_coarse_ratio=(0.2,), sweep_rebuild=(1,),
    sweep_global_iterations=(1,), sweep_tether_slack=(0.0,),
    sweep_variants=(("latent 8/4", ModelConfig(LevelConfig(8, 1), LevelConfig(4, 1))),), variant_minutes=0.05)


@pytest.mark.slow
def test_quick_bench_end_to_end_on_a_tiny_checkpoint(tmp_path, capsys):
    trainer = Trainer([falling_grid()], ModelConfig(LevelConfig(16, 1), LevelConfig(8, 1)),
                      train_config=TrainConfig(steps=4, coarse_fraction=0.5))
    trainer.run(progress=False)
    checkpoint = trainer.checkpoint()
    checkpoint["recipe"] = [asdict(SequenceRecipe(0, "tshirt", "deepmimic_walk", 0, 4))]
    checkpoint["held_out"] = {"clips": ["deepmimic_dance_b"], "subject_seeds_from": 1000}
    bench = DynamicsBench(checkpoint, TINY, ResultCache(tmp_path / "cache"), newton=False, progress=False)
    outfit = bench.outfits[0]
    for case in outfit.garments:  # the SNUG-like skinning transforms reproduce the poser's skinning
        assert np.allclose(case.motion.skin(case.scene.rest_vertices), case.skinned, atol=1e-4)
    results = report(bench, tmp_path)
    rows = results["table1"]
    assert {row.method for row in rows} >= {"skinning only", "SNUG-like pose MLP", "HOOD-like topology graph (short)",
                                             "ours (checkpoint)", "ours + global opt", "reference solver"}
    for row in rows:
        assert np.isfinite([row.eps_g, row.eps_e, row.eps_c, row.penetration, row.ms]).all() and row.ms > 0
        if row.method == "reference solver":
            assert row.eps_g == 0.0
        else:
            assert row.eps_g > 0.0
    for garment in ("tshirt", "pants"):
        by_method = {row.method: row for row in rows if row.garment == garment}
        assert by_method["ours + global opt"].eps_c <= by_method["ours (checkpoint)"].eps_c + 1e-9
    ablation = {row.method: row for row in results["table6"]}
    assert set(ablation) == {"full", "w/o E_spat", "w/o E_temp", "w/o E_sep", "w/o all (network only)"}
    for row in ablation.values():  # its times are the benchmark's output, not asserted
        assert np.isfinite([row.eps_g, row.eps_e, row.eps_c]).all() and 0.0 <= row.extra["cross %"] <= 100.0
    assert results["speed"][0]["vertices"] == sum(case.scene.vertex_count for case in outfit.garments)
    assert np.isfinite(results["speed"][0]["eps_g ours"])
    assert len(results["sweep"]) == 7 and all(np.isfinite(point["eps_g"]) for point in results["sweep"])
    assert (tmp_path / "dynamics.png").stat().st_size > 10_000
    assert (tmp_path / "dynamics_pareto.png").stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "Table I analogue" in printed and "Table VI analogue" in printed and "Speed" in printed
    assert any(path.name.startswith("reference_") for path in (tmp_path / "cache").iterdir())

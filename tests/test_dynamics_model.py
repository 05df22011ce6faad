"""Dynamics network: KNN graphs (also on damaged topology), shapes, permutation equivariance,
finite outputs on extreme inputs, material conditioning, the inference API."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from cha_core.dynamics import (BodyFrame, ClothDynamics, ClothDynamicsNet, FeatureConfig, GarmentGraph,
                               LevelConfig, ModelConfig, coarse_level, frame_inputs, knn_edges)
from cha_core.dynamics.features import BODY_EDGE_FEATURES, EDGE_FEATURES, NODE_FEATURES
from cha_core.dynamics.model import GraphLevel
from cha_core.garments import MATERIAL_PRESETS
from cha_core.physics.scenes import grid_cloth, sphere_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DT = 1.0 / 30.0


@pytest.fixture(scope="module")
def scene():
    vertices, faces = grid_cloth(16, 0.4, 0.17)
    body_vertices, body_faces = sphere_body(0.15, subdivisions=3)
    return vertices, faces, body_vertices, body_faces


def trained_like_model(seed: int = 0) -> ClothDynamicsNet:
    """A small model whose zero-initialised decoders are randomised, so outputs depend on inputs."""
    torch.manual_seed(seed)
    model = ClothDynamicsNet(ModelConfig(LevelConfig(16, 2), LevelConfig(16, 1)))
    with torch.no_grad():
        for level in (model.coarse, model.fine):
            torch.nn.init.normal_(level.decoder.output.weight, std=0.3)
    return model.eval()


def inputs_for(scene, x_current, x_previous, body_vertices=None, material=MATERIAL_PRESETS["cotton"]):
    vertices, _, sphere, body_faces = scene
    body_vertices = sphere if body_vertices is None else body_vertices
    config = FeatureConfig()
    garment = GarmentGraph.build(vertices, material, config)
    inputs, _ = frame_inputs(garment, x_current, x_previous, BodyFrame(body_vertices, body_faces),
                             np.zeros_like(body_vertices), DT, config)
    return inputs


def test_knn_edges_symmetric_without_self_loops_or_duplicates():
    points = np.random.default_rng(0).normal(size=(300, 3))
    edges = knn_edges(points, k=8)
    pairs = set(map(tuple, edges.T.tolist()))
    assert len(pairs) == edges.shape[1]
    assert all((j, i) in pairs for i, j in pairs)
    assert not np.any(edges[0] == edges[1])
    out_degree = np.bincount(edges[0], minlength=300)
    assert out_degree.min() >= 8 and out_degree.max() <= 16 + 8  # k own + some reverse pairs
    # the 8 nearest neighbours of vertex 0 are all among its graph neighbours
    nearest = np.argsort(np.linalg.norm(points - points[0], axis=1))[1:9]
    assert set(nearest) <= set(edges[1][edges[0] == 0].tolist())


def test_knn_graph_on_damaged_topology_holes_components_uneven_density():
    vertices, faces = grid_cloth(20, 0.4, 0.0)
    rng = np.random.default_rng(1)
    # damage: cut a hole (drop vertices in a disc), split into two components far apart,
    # thin one half to a quarter of its density; faces are never used by the graph
    centre_distance = np.linalg.norm(vertices[:, [0, 2]], axis=1)
    keep = centre_distance > 0.06
    left = vertices[:, 0] < 0
    keep &= ~left | (rng.random(len(vertices)) < 0.25)
    damaged = vertices[keep].copy()
    damaged[damaged[:, 2] > 0.1] += [0.0, 0.5, 0.0]  # a separate, floating component
    edges = knn_edges(damaged, k=8)
    degree = np.bincount(edges[1], minlength=len(damaged))
    assert degree.min() >= 8
    lengths = np.linalg.norm(damaged[edges[0]] - damaged[edges[1]], axis=1)
    assert lengths.max() < 0.5  # no edge jumps across the 0.5 m gap between components
    level = coarse_level(damaged, ratio=0.1)
    assert len(level.nodes) == int(np.ceil(0.1 * len(damaged)))
    assert np.allclose(level.interpolation_weight.sum(1), 1.0, atol=1e-5)
    # both components carry coarse nodes
    assert (damaged[level.nodes, 1] > 0.25).any() and (damaged[level.nodes, 1] < 0.25).any()


def test_shapes_and_counts(scene):
    vertices = scene[0]
    inputs = inputs_for(scene, vertices, vertices)
    count = len(vertices)
    assert inputs.node.shape == (count, NODE_FEATURES) and inputs.node.dtype == torch.float32
    assert inputs.edge.shape == (inputs.edges.shape[1], EDGE_FEATURES)
    assert inputs.body_edge.shape == (inputs.body_target.shape[0], BODY_EDGE_FEATURES)
    assert inputs.body_target.shape[0] > 0  # the cloth hangs 2 cm above the sphere top
    assert inputs.coarse_nodes.shape[0] == int(np.ceil(0.1 * count))
    prediction = trained_like_model()(inputs)
    assert prediction.coarse.shape == prediction.total.shape == (count, 3)
    untrained = ClothDynamicsNet(ModelConfig(LevelConfig(16, 1), LevelConfig(16, 1)))
    assert torch.count_nonzero(untrained(inputs).total) == 0  # zero-initialised decoders: inertial motion


@torch.no_grad()
def test_message_passing_is_permutation_equivariant():
    torch.manual_seed(3)
    level = GraphLevel(NODE_FEATURES, LevelConfig(16, 3)).eval()
    torch.nn.init.normal_(level.decoder.output.weight, std=0.3)
    count = 60
    points = np.random.default_rng(2).normal(size=(count, 3))
    edges = torch.as_tensor(knn_edges(points, 6))
    node = torch.randn(count, NODE_FEATURES)
    edge = torch.randn(edges.shape[1], EDGE_FEATURES)
    body_target = torch.randint(0, count, (25,))
    body_edge = torch.randn(25, BODY_EDGE_FEATURES)
    output, _ = level(node, edges, edge, body_target, body_edge)
    permutation = torch.randperm(count)
    inverse = torch.argsort(permutation)
    edge_order = torch.randperm(edges.shape[1])
    body_order = torch.randperm(25)
    permuted, _ = level(node[permutation], inverse[edges][:, edge_order], edge[edge_order],
                        inverse[body_target][body_order], body_edge[body_order])
    assert float(output.abs().max()) > 1e-3
    assert torch.allclose(permuted, output[permutation], atol=1e-5)


@pytest.mark.parametrize("case", ["teleporting_body", "zero_velocity", "huge_velocity"])
def test_finite_outputs_on_extreme_inputs(scene, case):
    vertices, _, sphere, _ = scene
    model = trained_like_model()
    previous = vertices.copy()
    body = sphere
    if case == "teleporting_body":
        body = sphere + [50.0, -30.0, 1e3]
    if case == "huge_velocity":
        previous = vertices - np.random.default_rng(4).normal(scale=100.0, size=vertices.shape) * DT
    prediction = model(inputs_for(scene, vertices, previous, body))
    assert torch.isfinite(prediction.total).all()
    # features are clipped, so the output stays bounded by the network, not by the input
    assert float(prediction.total.detach().abs().max()) < 1e4


def test_material_conditioning_changes_the_output(scene):
    vertices = scene[0]
    model = trained_like_model()
    silk = model(inputs_for(scene, vertices, vertices, material=MATERIAL_PRESETS["silk"])).total
    denim = model(inputs_for(scene, vertices, vertices, material=MATERIAL_PRESETS["denim"])).total
    assert float((silk - denim).detach().abs().mean()) > 1e-3 * float(silk.detach().abs().mean() + 1e-6)
    assert float((silk - denim).detach().abs().max()) > 1e-3


def test_inference_api_keeps_two_states_and_rebuilds_graph(scene):
    vertices, _, sphere, body_faces = scene
    model = trained_like_model()
    dynamics = ClothDynamics.from_model(model, replace(FeatureConfig(), rebuild_every=2))
    state = dynamics.start(vertices, MATERIAL_PRESETS["cotton"], vertices, sphere, body_faces, DT)
    first = dynamics.step(state, sphere + [0.0, 0.01, 0.0])
    fine_edges = state.cache.fine
    assert first.shape == vertices.shape and first.dtype == np.float32
    assert np.allclose(state.x_previous, vertices) and np.allclose(state.x_current, first)
    second = dynamics.step(state, sphere + [0.0, 0.02, 0.0])
    assert state.cache.fine is fine_edges  # reused within rebuild_every
    dynamics.step(state, sphere + [0.0, 0.03, 0.0])
    assert state.cache.fine is not fine_edges
    assert np.allclose(state.x_previous, second) and state.frame == 3
    with pytest.raises(ValueError):
        dynamics.step(state, sphere[:10])

"""Dual-layer graph network for cloth dynamics (CHA Sec. III-D, Fig. 5), HOOD-style message passing.

Coarse layer (global deformation): on farthest-point-sampled coarse nodes with their own KNN
graph; encodes node / edge / body-edge features, runs `coarse.steps` message-passing steps and
decodes a per-node acceleration, blended to every fine vertex by the inverse-distance weights
of its nearest coarse nodes. Fine layer (local detail): on the full KNN graph, its node input is
the fine features plus the coarse output (blended coarse acceleration and blended final coarse
latent); it decodes a residual acceleration added to the coarse one.

Each message-passing step (residual updates, sum aggregation, messages source → target):
    e_ij ← e_ij + MLP_e(h_i, h_j, e_ij)              garment edges
    b_i  ← b_i  + MLP_b(h_i, b_i)                    body → garment edges
    h_i  ← h_i  + MLP_n(h_i, Σ_j e_ji, Σ b_i)
An MLP is Linear–SiLU–Linear–LayerNorm (decoders: no LayerNorm, last layer zero-initialised,
so an untrained model predicts zero acceleration, i.e. inertial motion). The first Linear of an
edge MLP is applied per node and gathered (W [h_i, h_j, e] = W_s h_i + W_t h_j + W_e e), which
costs one node-sized product instead of one edge-sized product per endpoint.

The output is a world-frame acceleration a (V, 3) m/s² computed only from relative features;
x_{t+1} = x_t + v Δt + a Δt².
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import torch
from torch import nn

from cha_core.dynamics.features import BODY_EDGE_FEATURES, EDGE_FEATURES, NODE_FEATURES, FrameInputs


@dataclass(frozen=True)
class LevelConfig:
    """One layer of the network: latent width and message-passing steps."""

    latent: int
    steps: int


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes; acceleration_scale m/s² multiplies the decoder output."""

    coarse: LevelConfig = field(default_factory=lambda: LevelConfig(latent=48, steps=4))
    fine: LevelConfig = field(default_factory=lambda: LevelConfig(latent=16, steps=1))
    acceleration_scale: float = 10.0

    def validate(self) -> None:
        for level in (self.coarse, self.fine):
            if level.latent < 4 or level.steps < 1:
                raise ValueError(f"latent must be >= 4 and steps >= 1: {level}")
        if not self.acceleration_scale > 0:
            raise ValueError("acceleration_scale must be > 0")


class MLP(nn.Module):
    """Linear–SiLU–Linear, then LayerNorm unless it is a decoder (zero-initialised output)."""

    def __init__(self, inputs: int, width: int, outputs: int, decoder: bool = False):
        super().__init__()
        self.hidden = nn.Linear(inputs, width)
        self.output = nn.Linear(width, outputs)
        self.norm = nn.Identity() if decoder else nn.LayerNorm(outputs)
        if decoder:
            nn.init.zeros_(self.output.weight)
            nn.init.zeros_(self.output.bias)

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        return self.norm(self.output(nn.functional.silu(self.hidden(values))))


class EdgeUpdate(nn.Module):
    """e_ij + MLP(h_i, h_j, e_ij) with the first layer split per endpoint (see module docstring)."""

    def __init__(self, latent: int):
        super().__init__()
        self.source = nn.Linear(latent, latent, bias=False)
        self.target = nn.Linear(latent, latent, bias=False)
        self.edge = nn.Linear(latent, latent)
        self.output = nn.Linear(latent, latent)
        self.norm = nn.LayerNorm(latent)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        hidden = (self.source(nodes).index_select(0, index[0]) + self.target(nodes).index_select(0, index[1])
                  + self.edge(edges))
        return edges + self.norm(self.output(nn.functional.silu(hidden)))


class BodyEdgeUpdate(nn.Module):
    """b + MLP(h_target, b) for body → garment edges (the body side carries no latent)."""

    def __init__(self, latent: int):
        super().__init__()
        self.target = nn.Linear(latent, latent, bias=False)
        self.edge = nn.Linear(latent, latent)
        self.output = nn.Linear(latent, latent)
        self.norm = nn.LayerNorm(latent)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        hidden = self.target(nodes).index_select(0, target) + self.edge(edges)
        return edges + self.norm(self.output(nn.functional.silu(hidden)))


def sum_into(values: torch.Tensor, target: torch.Tensor, count: int) -> torch.Tensor:
    """Σ of rows `values` (E, L) per target row (E,) -> (count, L) (zeros where none arrive)."""
    return values.new_zeros(count, values.shape[1]).index_add_(0, target, values)


class MessagePassingStep(nn.Module):
    """One HOOD-style step over garment and body edges (residual, sum aggregation)."""

    def __init__(self, latent: int):
        super().__init__()
        self.edge_update = EdgeUpdate(latent)
        self.body_update = BodyEdgeUpdate(latent)
        self.node_update = MLP(3 * latent, latent, latent)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, index: torch.Tensor, body: torch.Tensor,
                body_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        edges = self.edge_update(nodes, edges, index)
        body = self.body_update(nodes, body, body_target)
        count = nodes.shape[0]
        messages = torch.cat([nodes, sum_into(edges, index[1], count), sum_into(body, body_target, count)], 1)
        return nodes + self.node_update(messages), edges, body


class GraphLevel(nn.Module):
    """Encoder – message passing – decoder on one graph.

    forward(node (N, node_inputs), index (2, E), edge (E, EDGE_FEATURES), body_target (Eb,),
    body_edge (Eb, BODY_EDGE_FEATURES)) -> (decoded (N, 3), final latent (N, L)).
    """

    def __init__(self, node_inputs: int, config: LevelConfig):
        super().__init__()
        latent = config.latent
        self.node_encoder = MLP(node_inputs, latent, latent)
        self.edge_encoder = MLP(EDGE_FEATURES, latent, latent)
        self.body_encoder = MLP(BODY_EDGE_FEATURES, latent, latent)
        self.steps = nn.ModuleList(MessagePassingStep(latent) for _ in range(config.steps))
        self.decoder = MLP(latent, latent, 3, decoder=True)

    def forward(self, node: torch.Tensor, index: torch.Tensor, edge: torch.Tensor, body_target: torch.Tensor,
                body_edge: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        nodes, edges, body = self.node_encoder(node), self.edge_encoder(edge), self.body_encoder(body_edge)
        for step in self.steps:
            nodes, edges, body = step(nodes, edges, index, body, body_target)
        return self.decoder(nodes), nodes


@dataclass
class Prediction:
    """Accelerations (V, 3) m/s²: the coarse layer's (blended to every vertex) and the total
    (coarse + fine residual; equal to coarse when only the coarse layer ran)."""

    coarse: torch.Tensor
    total: torch.Tensor


def blend(values: torch.Tensor, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Σ_m w_vm values[index_vm]: (V, L) from coarse rows (C, L), index and weight (V, m).

    One (V, L) gather per column m instead of a (V, m, L) gather: 4x faster at V = 4k, L = 48."""
    blended = values.index_select(0, index[:, 0]) * weight[:, :1]
    for column in range(1, index.shape[1]):
        blended = blended + values.index_select(0, index[:, column]) * weight[:, column:column + 1]
    return blended


class ClothDynamicsNet(nn.Module):
    """The dual-layer network. forward(inputs, levels="both" | "coarse") -> Prediction."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or ModelConfig()
        self.config.validate()
        self.coarse = GraphLevel(NODE_FEATURES, self.config.coarse)
        self.fine = GraphLevel(NODE_FEATURES + 3 + self.config.coarse.latent, self.config.fine)

    def forward(self, inputs: FrameInputs, levels: str = "both") -> Prediction:
        if levels not in ("both", "coarse"):
            raise ValueError(f"levels must be 'both' or 'coarse', got {levels!r}")
        if inputs.node.ndim != 2 or inputs.node.shape[1] != NODE_FEATURES:
            raise ValueError(f"node features must be (V, {NODE_FEATURES}), got {tuple(inputs.node.shape)}")
        scale = self.config.acceleration_scale
        coarse_output, coarse_latent = self.coarse(inputs.node[inputs.coarse_nodes], inputs.coarse_edges,
                                                   inputs.coarse_edge, inputs.coarse_body_target,
                                                   inputs.coarse_body_edge)
        coarse = blend(coarse_output, inputs.interpolation_index, inputs.interpolation_weight)
        if levels == "coarse":
            return Prediction(scale * coarse, scale * coarse)
        latent = blend(coarse_latent, inputs.interpolation_index, inputs.interpolation_weight)
        fine_output, _ = self.fine(torch.cat([inputs.node, coarse, latent], 1), inputs.edges, inputs.edge,
                                   inputs.body_target, inputs.body_edge)
        return Prediction(scale * coarse, scale * (coarse + fine_output))


INPUT_FIELDS = ("node", "edges", "edge", "body_target", "body_edge", "coarse_nodes", "coarse_edges", "coarse_edge",
                "coarse_body_target", "coarse_body_edge", "interpolation_index", "interpolation_weight")


class _TotalAcceleration(nn.Module):
    """forward(*the tensors of a FrameInputs, in INPUT_FIELDS order) -> total acceleration (V, 3)."""

    def __init__(self, net: ClothDynamicsNet, levels: str):
        super().__init__()
        self.net = net
        self.levels = levels

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.net(FrameInputs(*tensors), self.levels).total


_PROFILING_RUNS = 2


class TracedNet:
    """The total acceleration of a ClothDynamicsNet, traced (torch.jit.trace + freeze) for inference.

    Tracing removes the Python overhead of ~100 module calls per forward (15 % of the network's time
    at 4k vertices). The traced graph does not depend on vertex or edge counts (checked against the
    eager model on other garments in tests/test_dynamics_speed.py); it is traced once per count of
    interpolation columns, on the first inputs it sees. Call it under torch.inference_mode; it keeps
    a reference to `net`, so later weight changes need a new TracedNet.
    """

    def __init__(self, net: ClothDynamicsNet, levels: str = "both"):
        if levels not in ("both", "coarse"):
            raise ValueError(f"levels must be 'both' or 'coarse', got {levels!r}")
        self.net = net.eval()
        self.levels = levels
        self._traced: dict[int, torch.jit.ScriptModule] = {}
        self._tracing = threading.Lock()  # garments stepped on several threads may meet a new width together

    def __call__(self, inputs: FrameInputs) -> torch.Tensor:
        return self.prepare(inputs)(*(getattr(inputs, name) for name in INPUT_FIELDS))

    def prepare(self, inputs: FrameInputs) -> torch.jit.ScriptModule:
        """The traced module for inputs like these (traced now if it is not yet: ~0.5 s)."""
        if inputs.node.ndim != 2 or inputs.node.shape[1] != NODE_FEATURES:
            raise ValueError(f"node features must be (V, {NODE_FEATURES}), got {tuple(inputs.node.shape)}")
        columns = int(inputs.interpolation_index.shape[1])
        if columns not in self._traced:
            with self._tracing:
                if columns not in self._traced:
                    self._traced[columns] = self._trace(tuple(getattr(inputs, name) for name in INPUT_FIELDS))
        return self._traced[columns]

    def _trace(self, tensors: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
        import warnings

        with warnings.catch_warnings():
            # the input checks become trace-time constants (they hold for every input of this net), and
            # torch 2.13 marks torch.jit deprecated; requirements.txt pins it
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            with torch.no_grad():
                traced = torch.jit.freeze(torch.jit.trace(_TotalAcceleration(self.net, self.levels), tensors,
                                                          check_trace=False).eval())
        with torch.inference_mode():
            # TorchScript's profiling executor optimises the graph only after its first calls: at 8k
            # vertices the first two steps took 127 and 60 ms against 31 ms afterwards; run them here
            for _ in range(_PROFILING_RUNS):
                traced(*tensors)
        return traced


def integrate(x_current: torch.Tensor, x_previous: torch.Tensor, acceleration: torch.Tensor, dt: float
              ) -> torch.Tensor:
    """x_{t+1} = x_t + v Δt + a Δt² with v Δt = x_t − x_{t−1}: all (V, 3)."""
    return 2.0 * x_current - x_previous + acceleration * (dt * dt)


def parameter_count(module: nn.Module) -> int:
    return sum(parameter.numel() for parameter in module.parameters())

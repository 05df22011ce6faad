"""Independent cloth reference: the same garment and body sequence simulated by NVIDIA `newton`.

`NewtonReference` builds a newton model of one garment (a free particle cloth) and the body (a
static-world triangle-mesh collider whose vertices are rewritten every substep, with its vertex
velocities, so the collider follows the posed body), steps SolverStyle3D or SolverVBD on the CPU
and returns the garment positions per frame.

Material mapping (our StVK / discrete-shell energies -> newton parameters, thickness h):

Style3D (Baraff–Witkin stretch + Bergou quadratic bending, implicit Euler by projective dynamics):
- stretch: E = A [½k_u(‖F_u‖−1)² + ½k_v(‖F_v‖−1)² + ½k_s(F̂_u·F̂_v)²] per rest area. Matching the
  second derivatives of StVK A h ψ at the rest state, ψ = μ‖G‖² + ½λ tr(G)²:
  k_u = k_v = (2μ + λ) h (stretch along one axis with the other held),
  k_s = μ h (shear, G_uv = ½ F_u·F_v). Baraff–Witkin has no Poisson coupling (the λ ε_u ε_v
  term of StVK), so uniaxial stretch with free contraction is stiffer by (2μ+λ)/(4μ(μ+λ)/(2μ+λ)).
  The rest metric comes from per-triangle flattened "panels" (each rest triangle laid out in
  its own 2-D frame), i.e. the same Dm as ClothTopology.
- bending: E = ½ k 3/(A₁+A₂) ‖Σ_j w_j x_j‖² (cotangent weights): equal to our
  ½ k 3‖e‖²/(A₁+A₂) θ² for small angles about a *flat* rest (edge_ke = k), but the Bergou model
  has no rest angle: our garments' curved rest shape is pulled flat by newton (our energy keeps
  the rest dihedral angles). For the HOOD bending range this is a small force.
- density -> particle mass (density × one third of the adjacent panel areas, as ours).
VBD (stable neo-Hookean membrane, dihedral-angle bending with rest angles, block descent):
- tri_ke = μ h, tri_ka = λ h (Lamé parameters per area; equal to StVK at small strain);
- bending E = ½ k_e ‖ē‖ (θ−θ̄)² per edge: edge_ke = k 3‖ē‖/(Ā₁+Ā₂) per edge (exactly our
  discrete-shell weight, rest angles included).
Both: no material damping (tri_kd = edge_kd = 0), so dissipation is the implicit integrator's
alone, as in our solver. Body contact: newton's soft contact, a linear penalty
f = k_c (r − d) n inside the particle radius r, with r = our collision margin (2 mm) and k_c
chosen so that at 1 mm depth the force equals our cubic hinge's 3k(1 mm)² (k_c = 3 k ε);
plus Coulomb friction (mu; by default the reference solver's μ of cloth on skin,
cha_core.physics.coulomb). Self-collision is off by default (our solver has none). What differs and cannot be mapped: integrator accuracy (a fixed
number of PD/PCG or VBD iterations per substep vs our Newton solved to a tolerance once per
frame), the contact model (closest point with a mesh-sign test vs our tangent-plane hinge),
and substepping (the body is interpolated linearly between frames).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cha_core.avatar.materials import Material
from cha_core.physics.collision import DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS
from cha_core.physics.coulomb import DEFAULT_FRICTION_COEFFICIENT
from cha_core.physics.gravity import STANDARD_GRAVITY

SOLVERS = ("style3d", "vbd")
CONTACT_MATCH_DEPTH_M = 1e-3


@dataclass(frozen=True)
class NewtonConfig:
    """Settings of the newton run.

    solver: "style3d" or "vbd"; substeps per frame; iterations per substep (Style3D non-linear
    PD iterations, VBD block-descent sweeps); linear_iterations: Style3D PCG iterations;
    contact_radius m (particle radius); contact_stiffness N/m (None: matched to our cubic
    hinge, see module docstring); contact_damping; friction (Coulomb mu); contact_gap m (extra
    distance at which contacts are generated: it must reach vertices the body has already
    overtaken within a substep, since a walking limb moves > 1 cm per substep; with 1 cm the
    garment tunnels 4 cm into the arms on deepmimic_walk, with 5 cm it stays within 2 mm);
    self_collision (Style3D only).
    """

    solver: str = "style3d"
    substeps: int = 2
    iterations: int = 10
    linear_iterations: int = 10
    contact_radius: float = DEFAULT_COLLISION_MARGIN_M
    contact_stiffness: float | None = None
    contact_damping: float = 0.0
    friction: float = DEFAULT_FRICTION_COEFFICIENT
    contact_gap: float = 0.05
    self_collision: bool = False
    gravity: tuple[float, float, float] = STANDARD_GRAVITY

    def validate(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.substeps < 1 or self.iterations < 1 or self.linear_iterations < 1:
            raise ValueError("substeps, iterations and linear_iterations must be >= 1")
        if not self.contact_radius > 0 or self.contact_gap < 0:
            raise ValueError("contact_radius must be > 0 and contact_gap >= 0")

    def resolved_contact_stiffness(self) -> float:
        """k_c (N/m): given, or matched to our cubic hinge k max(ε − d, 0)³: the same force
        3 k δ² at the depth δ = CONTACT_MATCH_DEPTH_M, i.e. k_c = 3 k δ (3,000 N/m by default)."""
        if self.contact_stiffness is not None:
            return float(self.contact_stiffness)
        return 3.0 * DEFAULT_COLLISION_STIFFNESS * CONTACT_MATCH_DEPTH_M


@dataclass(frozen=True)
class NewtonMaterial:
    """newton parameters of one material (see the module docstring for the mapping)."""

    style3d_stretch: tuple[float, float, float]
    """(k_u, k_v, k_s) N/m."""
    bending: float
    """k, N m (Style3D edge_ke; VBD per-edge edge_ke = k × discrete-shell weight / ‖ē‖)."""
    vbd_mu: float
    vbd_lambda: float
    """μ h, λ h (N/m)."""
    density: float


def newton_material(material: Material) -> NewtonMaterial:
    """Map our StVK material to newton's Style3D / VBD parameters."""
    h = material.thickness
    along = (2.0 * material.lame_mu + material.lame_lambda) * h
    return NewtonMaterial((along, along, material.lame_mu * h), material.bending_stiffness,
                          material.lame_mu * h, material.lame_lambda * h, material.density)


def flattened_panels(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each rest triangle laid out in its own 2-D frame: panel vertices (3F, 2), indices (F, 3).

    The first edge lies on +u, the third corner at positive v (counter-clockwise, positive area),
    so the panel reproduces the triangle's rest edge lengths exactly.
    """
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    first = tri[:, 1] - tri[:, 0]
    second = tri[:, 2] - tri[:, 0]
    length = np.linalg.norm(first, axis=1)
    u_axis = first / np.maximum(length, 1e-12)[:, None]
    along = np.einsum("ij,ij->i", second, u_axis)
    across = np.linalg.norm(second - along[:, None] * u_axis, axis=1)
    panel = np.zeros((len(tri), 3, 2))
    panel[:, 1, 0] = length
    panel[:, 2, 0] = along
    panel[:, 2, 1] = across
    return panel.reshape(-1, 2), np.arange(3 * len(tri)).reshape(-1, 3)


class NewtonReference:
    """One garment on a moving body, simulated by newton on the CPU.

    Args:
        rest_vertices: (V, 3) garment rest (and initial) positions, m.
        faces: (F, 3) garment faces (non-degenerate).
        material: the garment's Material.
        body_vertices: (T, N, 3) body vertices per frame, m (frame 0 = the garment's initial frame).
        body_faces: (M, 3) body faces, outward winding.
        config: NewtonConfig.
        initial_positions: (V, 3) start positions (default: rest_vertices).
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, material: Material,
                 body_vertices: np.ndarray, body_faces: np.ndarray, config: NewtonConfig | None = None,
                 initial_positions: np.ndarray | None = None) -> None:
        import newton
        import warp as wp

        self.config = config or NewtonConfig()
        self.config.validate()
        rest = np.asarray(rest_vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        body = np.asarray(body_vertices, np.float64)
        if rest.ndim != 2 or rest.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"rest_vertices (V, 3) and faces (F, 3) expected, got {rest.shape}, {faces.shape}")
        if body.ndim != 3 or body.shape[2] != 3 or body.shape[0] < 1:
            raise ValueError(f"body_vertices must have shape (T, N, 3), got {body.shape}")
        for name, value in (("rest_vertices", rest), ("body_vertices", body)):
            if not np.isfinite(value).all():
                raise ValueError(f"{name} contains non-finite values")
        self._wp, self._newton = wp, newton
        self.body_vertices = body
        self.vertex_count = len(rest)
        start = rest if initial_positions is None else np.asarray(initial_positions, np.float64)
        if start.shape != rest.shape or not np.isfinite(start).all():
            raise ValueError(f"initial_positions must be finite with shape {rest.shape}, got {start.shape}")
        mapped = newton_material(material)
        config = self.config
        wp.config.log_level = wp.LOG_WARNING   # no per-module load timings on stdout

        builder = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=tuple(float(g) for g in config.gravity))
        if config.solver == "style3d":
            from newton.solvers import style3d

            newton.solvers.SolverStyle3D.register_custom_attributes(builder)
            panel_vertices, panel_indices = flattened_panels(rest, faces)
            style3d.add_cloth_mesh(builder, pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(),
                                   vel=wp.vec3(0.0, 0.0, 0.0), vertices=rest.tolist(),
                                   indices=faces.reshape(-1).tolist(), density=mapped.density,
                                   panel_verts=panel_vertices.tolist(),
                                   panel_indices=panel_indices.reshape(-1).tolist(),
                                   tri_aniso_ke=wp.vec3(*mapped.style3d_stretch),
                                   edge_aniso_ke=wp.vec3(mapped.bending, mapped.bending, mapped.bending),
                                   tri_kd=0.0, edge_kd=0.0, particle_radius=config.contact_radius)
        else:
            builder.add_cloth_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
                                   vel=wp.vec3(0.0, 0.0, 0.0), vertices=rest.tolist(),
                                   indices=faces.reshape(-1).tolist(), density=mapped.density,
                                   tri_ke=mapped.vbd_mu, tri_ka=mapped.vbd_lambda, tri_kd=0.0,
                                   edge_ke=mapped.bending, edge_kd=0.0, particle_radius=config.contact_radius)
            builder.color()
        if len(builder.particle_q) != len(rest):
            raise ValueError("newton dropped garment vertices (degenerate input)")
        self._body_mesh = newton.Mesh(body[0].astype(np.float32), np.asarray(body_faces, np.int32).reshape(-1),
                                      compute_inertia=False)
        shape_config = newton.ModelBuilder.ShapeConfig(mu=config.friction, density=0.0)
        builder.add_shape_mesh(body=-1, mesh=self._body_mesh, cfg=shape_config)
        model = builder.finalize(device="cpu")
        if config.solver == "vbd":
            self._set_vbd_bending(model, rest, mapped.bending)
        # the collider moves: its broad-phase box must cover every frame of the sequence
        padding = 0.5
        model.shape_collision_aabb_lower = wp.array([body.min(axis=(0, 1)) - padding], dtype=wp.vec3, device="cpu")
        model.shape_collision_aabb_upper = wp.array([body.max(axis=(0, 1)) + padding], dtype=wp.vec3, device="cpu")
        model.soft_contact_ke = config.resolved_contact_stiffness()
        model.soft_contact_kd = config.contact_damping
        model.soft_contact_mu = config.friction
        self.model = model
        if config.solver == "style3d":
            self.solver = newton.solvers.SolverStyle3D(model, config=newton.solvers.SolverStyle3D.Config(
                iterations=config.iterations, linear_iterations=config.linear_iterations))
            if not config.self_collision:
                self.solver.collision.stiff_vf = self.solver.collision.stiff_ee = 0.0
                self.solver.collision.stiff_ef = 0.0
        else:
            self.solver = newton.solvers.SolverVBD(model, iterations=config.iterations)
        self.state_0, self.state_1 = model.state(), model.state()
        # the rest shape (VBD rest angles, Dm) came from rest_vertices; the run starts at `start`
        self.state_0.particle_q.assign(wp.array(start.astype(np.float32), dtype=wp.vec3, device="cpu"))
        self.control = model.control()
        self.pipeline = newton.CollisionPipeline(model, soft_contact_gap=config.contact_gap)
        self.contacts = self.pipeline.contacts()
        self._collider = self._body_mesh.mesh

    @staticmethod
    def _set_vbd_bending(model, rest: np.ndarray, bending: float) -> None:
        """Per-edge VBD stiffness k 3‖ē‖/(Ā₁+Ā₂) (our discrete-shell weight divided by ‖ē‖)."""
        import warp as wp

        edges = model.edge_indices.numpy()   # (E, 4): opposite vertex 1, opposite vertex 2, edge a, edge b
        properties = model.edge_bending_properties.numpy()
        interior = (edges[:, 0] >= 0) & (edges[:, 1] >= 0)
        a, b = rest[edges[:, 2]], rest[edges[:, 3]]
        edge_length = np.linalg.norm(b - a, axis=1)
        area_sum = np.zeros(len(edges))
        for column in (0, 1):
            opposite = rest[np.clip(edges[:, column], 0, None)]
            area_sum += 0.5 * np.linalg.norm(np.cross(b - a, opposite - a), axis=1)
        weight = np.where(interior & (area_sum > 1e-12), 3.0 * edge_length / np.maximum(area_sum, 1e-12), 0.0)
        properties[:, 0] = bending * weight
        model.edge_bending_properties = wp.array(properties, dtype=model.edge_bending_properties.dtype,
                                                 device="cpu")

    def _place_collider(self, vertices: np.ndarray, velocities: np.ndarray) -> None:
        wp = self._wp
        self._collider.points.assign(wp.array(vertices.astype(np.float32), dtype=wp.vec3, device="cpu"))
        self._collider.velocities.assign(wp.array(velocities.astype(np.float32), dtype=wp.vec3, device="cpu"))
        self._collider.refit()

    def positions(self) -> np.ndarray:
        """(V, 3) current garment positions, float64."""
        return self.state_0.particle_q.numpy()[: self.vertex_count].astype(np.float64)

    def run(self, dt: float, frames: int | None = None, progress: bool = False) -> np.ndarray:
        """Simulate frames 1..T−1 at step dt (s); returns (T, V, 3) positions, frame 0 = start.

        Within a frame the collider is interpolated linearly from frame t to t+1 per substep and
        moves with velocity (body_{t+1} − body_t)/dt. Raises FloatingPointError on non-finite
        positions.
        """
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        total = len(self.body_vertices) if frames is None else min(frames, len(self.body_vertices))
        substeps = self.config.substeps
        sub_dt = dt / substeps
        out = [self.positions()]
        frame_range = range(1, total)
        if progress:
            from tqdm import tqdm

            frame_range = tqdm(frame_range, desc=f"newton {self.config.solver}", leave=False)
        for frame in frame_range:
            before, after = self.body_vertices[frame - 1], self.body_vertices[frame]
            velocity = (after - before) / dt
            for substep in range(1, substeps + 1):
                blend = substep / substeps
                self._place_collider((1.0 - blend) * before + blend * after, velocity)
                self.pipeline.collide(self.state_0, self.contacts)
                self.state_0.clear_forces()
                self.solver.step(self.state_0, self.state_1, self.control, self.contacts, sub_dt)
                self.state_0, self.state_1 = self.state_1, self.state_0
            positions = self.positions()
            if not np.isfinite(positions).all():
                raise FloatingPointError(f"newton {self.config.solver} produced non-finite positions at frame {frame}")
            out.append(positions)
        return np.stack(out)


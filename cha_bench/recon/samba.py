"""The real Vlasic samba meshes (../shared/data/vlasic_samba) as a reconstruction subject.

The capture is a woman in a loose dress, 35 watertight meshes (every 5th of 175 frames),
metres, y up. It has no body model fit, so the bench makes one (`fit_body`): the pose
(SMPL-X global orient, 21 body joints, translation) of the anny body is fitted to each mesh
by Adam on two-way surface distances (robust body-to-scan, pseudo-Huber scan-to-body) plus
a penalty on body points outside the scan, and the phenotype (gender, height) is picked
from a small grid on the first frame. The first frame is fitted from restarts, then the pose
is tracked through the sequence. The fit is a stand-in for an HPS fit: it sees the 3D scan,
so it is better than HPS from images would be, but it cannot see the legs under the dress
(they follow only from the outside penalty and the visible shins).

A keyframe set of N frames takes pose k M / N of the M pool frames and view k V / N of V
orbit cameras (cha_core.data.frames.orbit_cameras, the data engine's camera recipe) for
k = 0..N-1, like the synthetic subjects' sets. The RGB is rendered by the project renderer
with one sampled appearance: vertices further than `dress_gap_m` from the fitted body take
the dress material, the others skin (the scan has no labels or texture).

The reconstruction is canonical; it is compared with the real meshes after posing it back
into every pool frame's pose by LBS (its own skin weights, the fitted skinning matrices):
metrics averaged over the M pool frames.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

from cha_bench import SHARED_DATA
from cha_core.avatar.model import Avatar
from cha_core.body.anny_backend import AnnyBody
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.body.smplx_adapter import SmplxAdapter, SmplxPoseBatch
from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS
from cha_core.data.frames import orbit_cameras
from cha_core.data.subjects import a_pose_params
from cha_core.recon.skinning import BodySkinWeights, blend_transforms, skin_points
from cha_core.render import CLASS_IDS, AppearanceSampler, Camera, Mesh, Renderer, vertex_normals

SAMBA_DIR = SHARED_DATA / "vlasic_samba"


def samba_frames(directory: str | Path = SAMBA_DIR) -> list[int]:
    """Frame numbers of the meshes present (mesh_NNNN.obj), sorted."""
    return sorted(int(path.stem.split("_")[1]) for path in Path(directory).glob("mesh_*.obj"))


def load_samba(frame: int, directory: str | Path = SAMBA_DIR) -> tuple[np.ndarray, np.ndarray]:
    """One samba mesh: vertices (V, 3) float64 metres, faces (F, 3) int64."""
    mesh = trimesh.load(Path(directory) / f"mesh_{frame:04d}.obj", process=False)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def pool_frames(available: list[int], count: int) -> list[int]:
    """`count` frames spread evenly over the available frame numbers (first one included)."""
    if not 1 <= count <= len(available):
        raise ValueError(f"need 1 <= count <= {len(available)}, got {count}")
    return [available[(index * len(available)) // count] for index in range(count)]


def keyframe_choice(count: int, poses: int, views: int) -> list[tuple[int, int]]:
    """(pose, view) of N keyframes over P pool poses and V views: pose k P / N, view k V / N."""
    if not 1 <= count <= poses:
        raise ValueError(f"need 1 <= N <= {poses} pool poses, got {count}")
    return [((k * poses) // count, (k * views) // count) for k in range(count)]


def robust_distance(distance: torch.Tensor, scale: float) -> torch.Tensor:
    """Geman-McClure rho(d) = d^2 / (d^2 + s^2): quadratic near 0, saturating at 1."""
    squared = distance * distance
    return squared / (squared + scale * scale)


@dataclass(frozen=True)
class FitConfig:
    """Body fit to a scan (fit_pose, fit_body).

    iterations: Adam steps of the full pose fit of the first frame; restart_iterations: rigid
    (orientation + translation) steps of each trial start (yaws of the global orientation times
    shoulder lowerings from the canonical pose), the best of which the full fit continues;
    track_iterations, track_robust_start_m: steps and first robust scale of each later frame,
    started from the previous frame's fit; lr: Adam step; robust_start_m -> robust_m:
    Geman-McClure scale of the body-to-scan distances (and the divisor of the pseudo-Huber
    scan-to-body term), annealed geometrically; scan_weight: weight of the scan-to-body term
    (it makes the arms reach the scan's arms instead of resting on the dress); outside_weight:
    weight of the squared distance (in units of robust_m) of body points outside the scan;
    pose_weight: L2 on the body pose change from the canonical pose; body_points (drawn by
    surface area) / scan_points: points used per term; genders, heights: the phenotype grid
    tried on the first frame (the samba subject is a woman: anny gender 1)."""

    iterations: int = 300
    restart_iterations: int = 40
    track_iterations: int = 100
    track_robust_start_m: float = 0.08
    lr: float = 0.03
    robust_start_m: float = 0.3
    robust_m: float = 0.03
    outside_weight: float = 1.0
    pose_weight: float = 0.02
    body_points: int = 3000
    scan_points: int = 4000
    restart_yaws_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    restart_arms_deg: tuple[float, ...] = (0.0, 17.0)
    scan_weight: float = 4.0
    genders: tuple[float, ...] = (1.0,)
    heights: tuple[float, ...] = (0.5, 0.65, 0.8)
    seed: int = 0


@dataclass
class BodyFit:
    """The fitted body: avatar (anny, the chosen phenotype), per frame SMPL-X pose
    global_orient (M, 3), body_pose (M, 21, 3), transl (M, 3), LBS matrices skinning
    (M, B, 4, 4), and the mean unrobust scan-to-body / body-to-scan distances (M,) metres."""

    avatar: Avatar
    phenotype: dict[str, float]
    global_orient: np.ndarray
    body_pose: np.ndarray
    transl: np.ndarray
    skinning: np.ndarray
    scan_to_body_m: np.ndarray
    body_to_scan_m: np.ndarray

    def posed_body(self, index: int) -> np.ndarray:
        """(V, 3) body vertices in pool frame `index`."""
        return pose_points(self.avatar.body.vertices, BodySkinWeights.from_avatar(self.avatar),
                           self.skinning[index])


def pose_points(points: np.ndarray, weights: BodySkinWeights, skinning: np.ndarray) -> np.ndarray:
    """Canonical points (Q, 3) posed by LBS with nearest-body-vertex weights and one frame's
    skinning matrices (B, 4, 4): (Q, 3) float64."""
    transforms = blend_transforms(torch.from_numpy(weights.query(points)), torch.from_numpy(skinning[None]))
    return skin_points(torch.from_numpy(np.asarray(points, np.float64)), transforms)[0].numpy()


class PoseModel:
    """Differentiable SMPL-X pose -> LBS matrices -> posed body points of one avatar.

    point_index: the body vertices posed (None: all); rest_pose (21, 3): the SMPL-X body pose
    of the avatar's canonical pose, the fit's start and prior (None: canonical_body_pose).
    """

    def __init__(self, avatar: Avatar, point_index: np.ndarray | None = None, rest_pose: np.ndarray | None = None):
        self.avatar = avatar
        self.adapter = SmplxAdapter(avatar.skeleton)
        weights = BodySkinWeights.from_avatar(avatar)
        chosen = avatar.body.vertices if point_index is None else avatar.body.vertices[point_index]
        self.points = torch.from_numpy(np.asarray(chosen, np.float64))
        self.weights = torch.from_numpy(weights.query(chosen))
        self.rest_pose = canonical_body_pose(self) if rest_pose is None else np.asarray(rest_pose, np.float64)

    def skinning(self, global_orient: torch.Tensor, body_pose: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
        """(1, B, 4, 4) LBS matrices of one pose (3,), (21, 3), (3,)."""
        rotations, translation = self.adapter.bone_rotations(SmplxPoseBatch(
            global_orient[None], body_pose[None], transl=transl[None]))
        return self.avatar.skeleton.skinning_matrices(self.avatar.skeleton.forward(rotations, translation))

    def posed(self, global_orient, body_pose, transl) -> torch.Tensor:
        """(Q, 3) posed points."""
        return skin_points(self.points, blend_transforms(self.weights, self.skinning(global_orient, body_pose,
                                                                                        transl)))[0]


def canonical_body_pose(model: PoseModel, iterations: int = 300, lr: float = 0.02) -> np.ndarray:
    """(21, 3) SMPL-X body pose that poses the avatar closest to its own canonical rest
    pose (anny's A-pose; the SMPL-X zero pose is a T-pose): Adam on the vertex L2 with exact
    correspondences, root orientation and translation fitted alongside."""
    target = model.points
    parameters = [torch.zeros(3, dtype=torch.float64, requires_grad=True),
                  torch.from_numpy(np.asarray(a_pose_params().body_pose, np.float64)).requires_grad_(True),
                  torch.zeros(3, dtype=torch.float64, requires_grad=True)]
    optimiser = torch.optim.Adam(parameters, lr=lr)
    for _ in range(iterations):
        optimiser.zero_grad()
        loss = (model.posed(*parameters) - target).pow(2).sum(dim=1).mean()
        loss.backward()
        optimiser.step()
    return parameters[1].detach().numpy().copy()


def _yaw_axis_angle(yaw_deg: float) -> np.ndarray:
    return np.array([0.0, np.deg2rad(yaw_deg), 0.0])


def fit_pose(model: PoseModel, scan: np.ndarray, scan_normals: np.ndarray, start: tuple[np.ndarray, ...],
             iterations: int, config: FitConfig, rng: np.random.Generator, rigid: bool = False,
             robust_start_m: float | None = None) -> tuple[float, tuple[np.ndarray, ...]]:
    """Adam fit of (global_orient (3,), body_pose (21, 3), transl (3,)) from `start` to a scan
    (points (S, 3), outward normals (S, 3)); the robust scale shrinks geometrically from
    robust_start_m (default config.robust_start_m) to config.robust_m. rigid: keep the body
    pose fixed. Returns (final loss at robust_m, fitted parameters)."""
    tree = cKDTree(scan)
    scan_sample = scan[rng.choice(len(scan), min(config.scan_points, len(scan)), replace=False)]
    scan_tensor, normal_tensor = torch.from_numpy(scan), torch.from_numpy(scan_normals)
    sample_tensor = torch.from_numpy(scan_sample)
    parameters = [torch.tensor(np.asarray(value, np.float64), requires_grad=True) for value in start]
    rest_pose = torch.from_numpy(model.rest_pose)
    optimiser = torch.optim.Adam([parameters[0], parameters[2]] if rigid else parameters, lr=config.lr)

    def loss_at(scale: float) -> torch.Tensor:
        posed = model.posed(*parameters)
        nearest = torch.from_numpy(tree.query(posed.detach().numpy())[1])
        offset = posed - scan_tensor[nearest]
        body_to_scan = robust_distance(offset.norm(dim=1), scale).mean()
        outside = torch.relu((offset * normal_tensor[nearest]).sum(dim=1)).pow(2).mean()
        back = torch.from_numpy(cKDTree(posed.detach().numpy()).query(scan_sample)[1])
        scan_gap = (sample_tensor - posed[back]).norm(dim=1)
        scan_to_body = (torch.sqrt(scan_gap * scan_gap + config.robust_m ** 2) - config.robust_m).mean() / scale
        prior = (parameters[1] - rest_pose).pow(2).sum()
        return (body_to_scan + config.scan_weight * scan_to_body
                + config.outside_weight * outside / config.robust_m ** 2 + config.pose_weight * prior)

    first_scale = config.robust_start_m if robust_start_m is None else robust_start_m
    ratio = config.robust_m / first_scale
    for step in range(iterations):
        optimiser.zero_grad()
        loss = loss_at(first_scale * ratio ** (step / max(iterations - 1, 1)))
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        final = float(loss_at(config.robust_m))
    return final, tuple(parameter.detach().numpy().copy() for parameter in parameters)


def area_sample(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` distinct vertex indices drawn with probability proportional to each vertex's
    share of the surface area (anny's fingers and face are densely meshed: a uniform vertex
    draw would let them dominate the fit)."""
    corners = np.asarray(vertices, np.float64)[faces]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    vertex_area = np.zeros(len(vertices))
    np.add.at(vertex_area, faces.ravel(), np.repeat(areas / 3.0, 3))
    total = vertex_area.sum()
    if not total > 0:
        raise ValueError("the mesh has no area")
    count = min(count, int((vertex_area > 0).sum()))
    return np.sort(rng.choice(len(vertices), count, replace=False, p=vertex_area / total))


def _scan_with_normals(frame: int, directory: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces = load_samba(frame, directory)
    return vertices, vertex_normals(vertices, faces).astype(np.float64)


def _fit_frame(model: PoseModel, scan: np.ndarray, normals: np.ndarray, starts: list[tuple[np.ndarray, ...]],
               config: FitConfig, rng: np.random.Generator) -> tuple[float, tuple[np.ndarray, ...]]:
    trials = [fit_pose(model, scan, normals, start, config.restart_iterations, config, rng, rigid=True)
              for start in starts]
    best = min(trials, key=lambda trial: trial[0])[1]
    return fit_pose(model, scan, normals, best, config.iterations, config, rng)


def lowered_arms(body_pose: np.ndarray, angle: float) -> np.ndarray:
    """(21, 3) body pose with both shoulders lowered by `angle` rad (about the SMPL-X z axis)."""
    lowered = np.array(body_pose, np.float64)
    lowered[SMPLX_BODY_JOINTS.index("left_shoulder") - 1, 2] -= angle
    lowered[SMPLX_BODY_JOINTS.index("right_shoulder") - 1, 2] += angle
    return lowered


def _starts(scan: np.ndarray, body_pose: np.ndarray, config: FitConfig) -> list[tuple[np.ndarray, ...]]:
    centre = 0.5 * (scan.min(axis=0) + scan.max(axis=0))
    return [(_yaw_axis_angle(yaw), lowered_arms(body_pose, np.deg2rad(arms)), centre)
            for yaw in config.restart_yaws_deg for arms in config.restart_arms_deg]


def fit_body(frames: list[int], config: FitConfig = FitConfig(), directory: str | Path = SAMBA_DIR,
             anny: AnnyBody | None = None, progress: bool = True) -> BodyFit:
    """Fit the anny body to the samba meshes of `frames` (see the module docstring).

    The phenotype and the first frame's pose come from restarts; then the pose is tracked
    through every mesh of the sequence from the first to the last of `frames` (5 capture frames
    apart), each fit starting from the previous one, and the fits of `frames` are kept."""
    directory = Path(directory)
    anny = AnnyBody() if anny is None else anny
    rng = np.random.default_rng(config.seed)
    available = samba_frames(directory)
    if not frames or any(frame not in available for frame in frames):
        raise ValueError(f"frames must be samba frames {available[0]}..{available[-1]}, got {frames}")
    tracked = [frame for frame in available if frames[0] <= frame <= frames[-1]]

    def model_for(phenotype: dict[str, float]) -> PoseModel:
        avatar = make_body_avatar(phenotype, "samba_fit", anny)
        return PoseModel(avatar, area_sample(avatar.body.vertices, avatar.body.faces, config.body_points,
                                             np.random.default_rng(config.seed)))

    candidates = [{"gender": gender, "height": height} for gender in config.genders for height in config.heights]
    first_scan, first_normals = _scan_with_normals(frames[0], directory)
    scored = []
    for phenotype in tqdm(candidates, desc="samba phenotype", disable=not progress):
        model = model_for(phenotype)
        loss, parameters = _fit_frame(model, first_scan, first_normals, _starts(first_scan, model.rest_pose, config),
                                      config, rng)
        scored.append((loss, phenotype, model, parameters))
    _, phenotype, model, parameters = min(scored, key=lambda item: item[0])
    fitted = {frames[0]: parameters}
    for frame in tqdm(tracked[1:], desc="samba pose tracking", disable=not progress):
        scan, normals = _scan_with_normals(frame, directory)
        parameters = fit_pose(model, scan, normals, parameters, config.track_iterations, config, rng,
                              robust_start_m=config.track_robust_start_m)[1]
        fitted[frame] = parameters
    kept = [fitted[frame] for frame in frames]
    global_orient, body_pose, transl = (np.stack([values[index] for values in kept]) for index in range(3))
    with torch.no_grad():
        skinning = np.stack([model.skinning(*(torch.from_numpy(v) for v in values))[0].numpy() for values in kept])
    avatar = model.avatar
    weights = BodySkinWeights.from_avatar(avatar)
    scan_to_body, body_to_scan = [], []
    for index, frame in enumerate(frames):
        scan, _ = load_samba(frame, directory)
        posed = pose_points(avatar.body.vertices, weights, skinning[index])
        scan_to_body.append(float(cKDTree(posed).query(scan)[0].mean()))
        body_to_scan.append(float(cKDTree(scan).query(posed)[0].mean()))
    return BodyFit(avatar, phenotype, global_orient, body_pose, transl, skinning, np.array(scan_to_body),
                   np.array(body_to_scan))


def scan_labels(scan: np.ndarray, posed_body: np.ndarray, dress_gap_m: float) -> np.ndarray:
    """(S,) renderer class ids of scan vertices: dress where the scan lies further than
    dress_gap_m from the fitted body's vertices, skin elsewhere."""
    gap = cKDTree(posed_body).query(scan)[0]
    return np.where(gap > dress_gap_m, CLASS_IDS["dress"], CLASS_IDS["skin"]).astype(np.int64)


@dataclass
class SambaViews:
    """Rendered pool frames: rgb (P, V, H, H, 3) uint8 and cameras[p][v]."""

    rgb: np.ndarray
    cameras: list[list[Camera]]


def render_views(renderer: Renderer, fit: BodyFit, frames: list[int], views: int, resolution: int,
                 seed: int = 0, dress_gap_m: float = 0.02, directory: str | Path = SAMBA_DIR) -> SambaViews:
    """RGB renders of the pool frames from `views` orbit cameras each (the data engine's recipe)."""
    rng = np.random.default_rng(seed)
    appearance = AppearanceSampler(seed).sample()
    images, cameras = [], []
    for index, frame in enumerate(frames):
        vertices, faces = load_samba(frame, directory)
        labels = scan_labels(vertices, fit.posed_body(index), dress_gap_m)
        scene = [Mesh(vertices=vertices.astype(np.float32), faces=faces, labels=labels, texcoords=vertices,
                      two_sided=False)]
        frame_cameras = orbit_cameras(rng, vertices, views, resolution)
        images.append([renderer.render(scene, camera, appearance, channels=("rgb",)).rgb for camera in frame_cameras])
        cameras.append(frame_cameras)
    return SambaViews(np.asarray(images), cameras)

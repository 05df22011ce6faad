"""The person's body shape from N keyframes: anny phenotype + global scale from landmarks and masks.

Input per keyframe (ShapeKeyframe): the pose fitted by the HPS backend (SMPL-X parameters in
the camera optical frame, cha_core.hps.mediapipe_backend), MediaPipe's 2D and world landmarks
and a person mask (MediaPipe's segmentation), plus the camera K (CameraInfo, else
assumed_intrinsics with ShapeConfig.assumed_vertical_fov_deg).

Unknowns: the 6 anny phenotype values (gender, age, muscle, weight, height, proportions, bounded
to [0, 1], age to ShapeConfig.age_range), a log global scale, and one translation per keyframe
(the pose's rotations stay fixed). The posed body is X_k = s P_k(phenotype) + t_k with P_k the
body posed by keyframe k's rotations at the origin.

Residuals (robust soft-L1 least squares, damped Gauss-Newton within the bounds):
- keypoints: the 12 limb joints (shoulders .. ankles) projected vs MediaPipe's 2D landmarks,
  visibility weighted, / keypoint_sigma_px;
- silhouette, inside: body vertices that project outside the mask, by the mask's distance
  transform (pixels) / silhouette_sigma_px;
- silhouette, coverage: mask contour samples to the nearest projected body vertex
  / coverage_sigma_px (clothes widen the mask, so this term is weaker than the inside term);
- metric scale: log of the model's to MediaPipe's world limb lengths / scale_sigma (monocular
  images fix the size only up to depth; MediaPipe's metric landmarks are the only size cue);
- a weak prior of the phenotype towards the mean body / phenotype_sigma.

P_k is linear in the phenotype only piecewise (anny mixes blendshapes between anchors), so the
posed vertices and joints are linearised by finite differences (7 body builds), the linear
problem is solved, and the linearisation is redone at the solution (`linearisations` times).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS, SmplxParams
from cha_core.hps.fitting import LANDMARK_INDEX
from cha_core.hps.mediapipe_backend import DEFAULT_VERTICAL_FOV_DEG, assumed_intrinsics
from cha_core.hps.silhouette import (SilhouetteTarget, coverage_residuals, inside_residuals, keypoint_residuals,
                                     robust_gauss_newton)

LIMB_JOINTS: tuple[str, ...] = tuple(f"{side}_{part}" for part in
                                     ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
                                     for side in ("left", "right"))
"""SMPL-X joints matched to the MediaPipe landmarks of the same name."""

SCALE_SEGMENTS: tuple[tuple[str, str], ...] = tuple(
    (f"{side}_{a}", f"{side}_{b}") for side in ("left", "right")
    for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("hip", "knee"), ("knee", "ankle"),
                 ("shoulder", "hip")))
"""Joint pairs whose summed length compares the model's size with MediaPipe's metric world landmarks."""


@dataclass
class ShapeConfig:
    """Settings of the keyframe shape estimate (pixels, radians, log units)."""

    assumed_vertical_fov_deg: float = DEFAULT_VERTICAL_FOV_DEG
    """Vertical field of view assumed when a keyframe comes without intrinsics (CameraInfo)."""
    vertex_samples: int = 2000
    """Body vertices (a fixed random subset) projected for the silhouette terms."""
    contour_samples: int = 300
    """Mask contour points per keyframe for the coverage term."""
    mask_threshold: float = 0.5
    keypoint_sigma_px: float = 6.0
    silhouette_sigma_px: float = 3.0
    coverage_sigma_px: float = 6.0
    scale_sigma: float = 0.04
    """Log-size tolerance against MediaPipe's metric limb lengths. Measured on renders of anny
    bodies 1.30-2.35 m tall: MediaPipe's summed world limb lengths stay at 3.35-3.57 m while the
    true ones span 2.62-5.06 m, so this term is an average-size prior, not a measurement."""
    scale_prior_sigma: float = 0.03
    """Log-scale prior towards 1 (the phenotype's height explains the size first)."""
    max_log_scale: float = 0.15
    phenotype_sigma: float = 0.3
    min_visibility: float = 0.3
    age_range: tuple[float, float] = (2.0 / 3.0, 1.0)
    """anny age values searched (adults: young 2/3 .. old 1)."""
    linearisations: int = 2
    iterations: int = 15
    """Gauss-Newton iterations per linearisation."""
    finite_difference_step: float = 0.05
    seed: int = 0


@dataclass
class ShapeKeyframe:
    """One keyframe's observations.

    params: the fitted pose (camera optical frame); pixels (33, 2) MediaPipe image landmarks
    (OpenCV pixel centres); world (33, 3) MediaPipe world landmarks (metres); visibility (33,);
    mask (H, W) person probability or bool; intrinsics (3, 3) K or None (assumed FOV).
    """

    params: SmplxParams
    pixels: np.ndarray
    world: np.ndarray
    visibility: np.ndarray
    mask: np.ndarray
    intrinsics: np.ndarray | None = None

    def validate(self) -> None:
        if np.shape(self.pixels) != (33, 2) or np.shape(self.world) != (33, 3) or np.shape(self.visibility) != (33,):
            raise ValueError("a keyframe needs (33, 2) pixels, (33, 3) world landmarks and (33,) visibility")
        if np.ndim(self.mask) != 2 or min(np.shape(self.mask)) < 8:
            raise ValueError(f"mask must be (H, W) with both sides >= 8, got {np.shape(self.mask)}")
        if self.intrinsics is not None and np.shape(self.intrinsics) != (3, 3):
            raise ValueError("intrinsics must be (3, 3) or None")
        for name in ("pixels", "world", "visibility"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"keyframe {name} contain NaN or inf")


@dataclass
class ShapeEstimate:
    """The estimated body: phenotype {name: value}, scale (multiplies the body about its pelvis),
    translations (N, 3) of the keyframes (camera frame, with the scaled body), final_cost, seconds
    and the per-keyframe mean silhouette inside / coverage distances in pixels."""

    phenotype: dict[str, float]
    scale: float
    translations: np.ndarray
    final_cost: float
    seconds: float
    inside_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    coverage_px: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class _View:
    """Per-keyframe observations prepared for the residuals."""

    silhouette: SilhouetteTarget
    keypoints: np.ndarray
    keypoint_weights: np.ndarray
    metric_length: float
    params: SmplxParams


def scale_avatar(avatar, scale: float):
    """A copy of a body Avatar scaled by `scale` about the canonical origin (the pelvis):
    vertices and bone rest positions scale, rotations and skin weights stay."""
    import copy

    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    scaled = copy.deepcopy(avatar)
    scaled.body.vertices = (scaled.body.vertices * scale).astype(np.float32)
    transforms = scaled.skeleton.rest_transforms.copy()
    transforms[:, :3, 3] *= scale
    scaled.skeleton.rest_transforms = transforms
    scaled.validate()
    return scaled


class ShapeEstimator:
    """Estimates anny phenotype + scale over keyframes (see the module docstring).

    Args:
        anny: a loaded cha_core.body.anny_backend.AnnyBody (reused for every body build).
        config: settings.
    """

    def __init__(self, anny, config: ShapeConfig | None = None):
        self.anny = anny
        self.config = config or ShapeConfig()
        self.names = list(anny.shape_names)
        rng = np.random.default_rng(self.config.seed)
        vertex_count = int(anny.faces.max()) + 1
        self.vertex_rows = np.sort(rng.choice(vertex_count, size=min(self.config.vertex_samples, vertex_count),
                                              replace=False))
        self.joint_rows = [SMPLX_BODY_JOINTS.index(name) for name in LIMB_JOINTS]
        self._segments = np.array([(SMPLX_BODY_JOINTS.index(a), SMPLX_BODY_JOINTS.index(b))
                                   for a, b in SCALE_SEGMENTS])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper phenotype bounds (S,)."""
        lower, upper = np.zeros(len(self.names)), np.ones(len(self.names))
        if "age" in self.names:
            lower[self.names.index("age")], upper[self.names.index("age")] = self.config.age_range
        return lower, upper

    def posed(self, phenotype: np.ndarray, poses: list[SmplxParams]) -> tuple[np.ndarray, np.ndarray]:
        """Sampled vertices (N, M, 3) and SMPL-X joints (N, 22, 3) of the body posed at the origin."""
        from cha_core.avatar.body_avatar import make_body_avatar
        from cha_core.body.smplx_adapter import smplx_joint_positions
        from cha_core.drive.poser import AvatarPoser

        avatar = make_body_avatar(dict(zip(self.names, map(float, phenotype))), "shape-estimate", self.anny)
        poser = AvatarPoser(avatar)
        vertices, joints = [], []
        for params in poses:
            at_origin = SmplxParams(global_orient=params.global_orient, body_pose=params.body_pose)
            vertices.append(poser.pose(at_origin)[0][self.vertex_rows])
            go = torch.as_tensor(np.asarray(params.global_orient, np.float64))[None]
            pose = torch.as_tensor(np.asarray(params.body_pose, np.float64))[None]
            joints.append(smplx_joint_positions(avatar.skeleton, go, pose)[0].numpy())
        return np.asarray(vertices, np.float64), np.asarray(joints, np.float64)

    def _views(self, keyframes: list[ShapeKeyframe]) -> list[_View]:
        views = []
        rows = [LANDMARK_INDEX[name] for name in LIMB_JOINTS]
        for index, keyframe in enumerate(keyframes):
            keyframe.validate()
            height, width = np.shape(keyframe.mask)
            intrinsics = np.asarray(keyframe.intrinsics, np.float64) if keyframe.intrinsics is not None else \
                assumed_intrinsics(width, height, self.config.assumed_vertical_fov_deg)
            silhouette = SilhouetteTarget.from_mask(keyframe.mask, intrinsics, self.config.contour_samples,
                                                    self.config.mask_threshold, self.config.seed + index)
            visibility = np.asarray(keyframe.visibility, np.float64)
            weights = np.where(visibility[rows] >= self.config.min_visibility, visibility[rows], 0.0)
            world = np.asarray(keyframe.world, np.float64)
            metric = sum(np.linalg.norm(world[LANDMARK_INDEX[a]] - world[LANDMARK_INDEX[b]]) for a, b in SCALE_SEGMENTS)
            views.append(_View(silhouette, np.asarray(keyframe.pixels, np.float64)[rows], np.sqrt(weights),
                               float(metric), keyframe.params))
        return views

    def _residuals(self, x: np.ndarray, linear: tuple, views: list[_View]) -> tuple[np.ndarray, np.ndarray, list]:
        """Residuals (R,), Jacobian (R, P) and per-keyframe (inside, coverage) mean pixels at parameters x.

        linear: (origin (S,), vertices (N, M, 3), vertex Jacobian (N, M, 3, S), joints (N, 22, 3),
        joint Jacobian (N, 22, 3, S)), the body posed at the origin, linearised in the phenotype.
        """
        config = self.config
        origin, base_vertices, vertex_jacobian, base_joints, joint_jacobian = linear
        shape_count, count = len(origin), len(views)
        parameter_count = shape_count + 1 + 3 * count
        delta = x[:shape_count] - origin
        scale = float(np.exp(x[shape_count]))
        blocks, jacobians, stats = [], [], []
        for index, view in enumerate(views):
            translation = x[shape_count + 1 + 3 * index:shape_count + 4 + 3 * index]
            columns = np.r_[0:shape_count + 1, shape_count + 1 + 3 * index:shape_count + 4 + 3 * index]

            def points_and_jacobian(base, jacobian, translation=translation):
                local = base + jacobian @ delta
                point_jacobian = np.concatenate([scale * jacobian, (scale * local)[:, :, None],
                                                 np.broadcast_to(np.eye(3), (len(local), 3, 3))], 2)
                return scale * local + translation, point_jacobian

            points, point_jacobian = points_and_jacobian(base_vertices[index], vertex_jacobian[index])
            keypoints, keypoint_jacobian = points_and_jacobian(base_joints[index][self.joint_rows],
                                                               joint_jacobian[index][self.joint_rows])
            inside, inside_jacobian = inside_residuals(points, point_jacobian, view.silhouette,
                                                       config.silhouette_sigma_px)
            # The inside term has M rows against C contour rows: weigh it as C rows in all.
            balance = np.sqrt(len(view.silhouette.contour) / len(points))
            cover, cover_jacobian = coverage_residuals(points, point_jacobian, view.silhouette, config.coverage_sigma_px)
            keys, keys_jacobian = keypoint_residuals(keypoints, keypoint_jacobian, view.keypoints, view.keypoint_weights,
                                                     view.silhouette.intrinsics, config.keypoint_sigma_px)
            joints = base_joints[index] + joint_jacobian[index] @ delta
            difference = joints[self._segments[:, 0]] - joints[self._segments[:, 1]]
            difference_jacobian = joint_jacobian[index][self._segments[:, 0]] - joint_jacobian[index][self._segments[:, 1]]
            lengths = np.linalg.norm(difference, axis=1)
            total = max(float(lengths.sum()), 1e-9)
            length_gradient = np.einsum("sa,sap->p", difference / np.maximum(lengths, 1e-9)[:, None],
                                        difference_jacobian) / total
            size = np.log(scale * total / max(view.metric_length, 1e-6)) / config.scale_sigma
            size_jacobian = np.concatenate([length_gradient, [1.0], np.zeros(3)])[None] / config.scale_sigma
            for values, jacobian in ((keys, keys_jacobian), (balance * inside, balance * inside_jacobian),
                                     (cover, cover_jacobian), (np.array([size]), size_jacobian)):
                full = np.zeros((len(values), parameter_count))
                full[:, columns] = jacobian
                blocks.append(values)
                jacobians.append(full)
            stats.append((config.silhouette_sigma_px * inside.mean(), config.coverage_sigma_px * cover.mean()))
        prior = np.zeros((shape_count + 1, parameter_count))
        prior[np.arange(shape_count), np.arange(shape_count)] = 1.0 / config.phenotype_sigma
        prior[shape_count, shape_count] = 1.0 / config.scale_prior_sigma
        blocks.append(np.concatenate([(x[:shape_count] - 0.5) / config.phenotype_sigma,
                                      [x[shape_count] / config.scale_prior_sigma]]))
        jacobians.append(prior)
        return np.concatenate(blocks), np.concatenate(jacobians), stats

    def linearise(self, phenotype: np.ndarray, poses: list[SmplxParams]) -> tuple:
        """The body posed by each keyframe at the origin and its finite-difference phenotype Jacobian
        (one body build per phenotype value): (origin, vertices, vertex Jacobian, joints, joint Jacobian)."""
        _, upper = self.bounds()
        step = self.config.finite_difference_step
        base_vertices, base_joints = self.posed(phenotype, poses)
        directions = np.where(phenotype + step <= upper, step, -step)
        vertex_jacobian, joint_jacobian = [], []
        for dimension in range(len(phenotype)):
            moved = phenotype.copy()
            moved[dimension] += directions[dimension]
            vertices, joints = self.posed(moved, poses)
            vertex_jacobian.append((vertices - base_vertices) / directions[dimension])
            joint_jacobian.append((joints - base_joints) / directions[dimension])
        return (phenotype.copy(), base_vertices, np.stack(vertex_jacobian, -1), base_joints,
                np.stack(joint_jacobian, -1))

    def estimate(self, keyframes: list[ShapeKeyframe], initial: dict[str, float] | None = None) -> ShapeEstimate:
        """Phenotype, scale and keyframe translations (each keyframe's params.transl starts its own)."""
        if not keyframes:
            raise ValueError("the shape estimate needs at least one keyframe")
        start = time.perf_counter()
        views = self._views(keyframes)
        poses = [view.params for view in views]
        shape_count = len(self.names)
        lower, upper = self.bounds()
        phenotype = np.clip(np.array([float((initial or {}).get(name, 0.5)) for name in self.names]), lower, upper)
        x = np.concatenate([phenotype, [0.0], np.concatenate([np.asarray(p.transl, np.float64) for p in poses])])
        free = np.full(3 * len(views), np.inf)
        bounds = (np.concatenate([lower, [-self.config.max_log_scale], -free]),
                  np.concatenate([upper, [self.config.max_log_scale], free]))
        cost = np.inf
        for _ in range(self.config.linearisations):
            linear = self.linearise(x[:shape_count], poses)
            x, cost = robust_gauss_newton(lambda z, linear=linear: self._residuals(z, linear, views)[:2], x,
                                          bounds[0], bounds[1], self.config.iterations)
        vertices, joints = self.posed(x[:shape_count], poses)
        exact = (x[:shape_count], vertices, np.zeros(vertices.shape + (shape_count,)), joints,
                 np.zeros(joints.shape + (shape_count,)))
        _, _, stats = self._residuals(x, exact, views)
        stats = np.array(stats)
        return ShapeEstimate(dict(zip(self.names, map(float, x[:shape_count]))), float(np.exp(x[shape_count])),
                             x[shape_count + 1:].reshape(-1, 3), cost, time.perf_counter() - start,
                             stats[:, 0], stats[:, 1])

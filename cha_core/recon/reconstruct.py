"""The reconstruction pipeline: keyframes + body fit -> watertight canonical clothed mesh.

    keyframes = make_keyframes(renderer, body, images, cameras, poses)   # body prior renders
    avatar_mesh = Reconstructor(normal_net, implicit).reconstruct(keyframes, body)

Steps (timed in ReconstructedMesh.seconds): normal prediction, image features, coarse-to-fine
SDF evaluation + marching cubes, skinning weights of the mesh vertices (nearest body vertex).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cha_core.avatar.model import Avatar
from cha_core.physics.checks import check_finite
from cha_core.progress import Progress, report, within
from cha_core.recon.frames import KeyframeBatch, render_body_prior, resize_images, scaled_camera
from cha_core.recon.groundtruth import BodyDistance
from cha_core.recon.model import ImplicitReconstructor, NormalNet, body_sdf_feature, load_implicit, load_normal_net
from cha_core.recon.skinning import (BodySkinWeights, blend_transforms, pose_skinning_matrices,
                                     skin_points)
from cha_core.recon.surface import ExtractionConfig, extract_surface
from cha_core.render import Camera, Renderer

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


@dataclass
class BodyPrior:
    """The canonical body the avatar is reconstructed around (the HPS fit's shape).

    vertices (V, 3) canonical, faces (F, 3) (watertight), skin_bones / skin_weights (V, K),
    bone_count B, and an avatar (its skeleton poses the body) where one exists.
    """

    vertices: np.ndarray
    faces: np.ndarray
    skin_bones: np.ndarray
    skin_weights: np.ndarray
    bone_count: int
    avatar: Avatar | None = None

    def __post_init__(self) -> None:
        self.skin = BodySkinWeights(self.vertices, self.skin_bones, self.skin_weights, self.bone_count)
        self.distance = BodyDistance(self.vertices, self.faces)

    @classmethod
    def from_avatar(cls, avatar: Avatar) -> "BodyPrior":
        body = avatar.body
        return cls(body.vertices, body.faces, body.skin_bones, body.skin_weights, avatar.skeleton.bone_count, avatar)


@dataclass
class ReconstructedMesh:
    """Canonical clothed mesh: vertices (N, 3) float32, faces (M, 3) int64 (closed, outward),
    skin_bones / skin_weights (N, K) from the nearest body vertex; seconds per step;
    evaluations: SDF points evaluated (coarse-to-fine)."""

    vertices: np.ndarray
    faces: np.ndarray
    skin_bones: np.ndarray
    skin_weights: np.ndarray
    seconds: dict[str, float] = field(default_factory=dict)
    evaluations: int = 0


def make_keyframes(renderer: Renderer, body: BodyPrior, images: np.ndarray, cameras: list[Camera],
                   global_orient: np.ndarray, body_pose: np.ndarray, transl: np.ndarray,
                   image_size: int = 128) -> KeyframeBatch:
    """Keyframes from F square images (F, H, H, 3) uint8 with their pinhole cameras and the
    body fit's SMPL-X pose per frame (global_orient (F, 3), body_pose (F, 21, 3), transl (F, 3))."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[3] != 3 or images.shape[1] != images.shape[2]:
        raise ValueError(f"images must be (F, H, H, 3), got {images.shape}")
    if len(cameras) != len(images) or len(global_orient) != len(images):
        raise ValueError(f"need one camera and one pose per image: {len(images)} images, {len(cameras)} "
                         f"cameras, {len(global_orient)} poses")
    if body.avatar is None:
        raise ValueError("posing the body needs BodyPrior.avatar (its skeleton)")
    check_finite("images", images.astype(np.float32))
    skinning = pose_skinning_matrices(body.avatar, global_orient, body_pose, transl)
    own_weights = torch.from_numpy(body.skin.query(body.vertices))
    posed_bodies = skin_points(torch.from_numpy(np.asarray(body.vertices, np.float64)),
                               blend_transforms(own_weights, torch.from_numpy(skinning))).numpy()
    scaled = [scaled_camera(camera.intrinsics, camera.rotation, camera.translation, camera.width, image_size)
              for camera in cameras]
    prior = [render_body_prior(renderer, posed, body.faces, [camera]) for posed, camera in zip(posed_bodies, scaled)]
    rgb = resize_images(images.astype(np.float32) / 255.0, image_size)
    to_tensor = lambda values: torch.from_numpy(np.ascontiguousarray(values, np.float32))  # noqa: E731
    frames = KeyframeBatch(
        rgb=to_tensor(rgb).permute(0, 3, 1, 2),
        body_normal=to_tensor(np.concatenate([normals for normals, _ in prior])).permute(0, 3, 1, 2),
        body_depth=to_tensor(np.concatenate([depth for _, depth in prior]))[:, None],
        intrinsics=to_tensor(np.stack([camera.intrinsics for camera in scaled])),
        rotation=to_tensor(np.stack([camera.rotation for camera in scaled])),
        translation=to_tensor(np.stack([camera.translation for camera in scaled])),
        skinning=to_tensor(skinning), body_centre=to_tensor(posed_bodies.mean(axis=1)))
    frames.validate()
    return frames


RECON_PROGRESS = {"normals": (0.0, 5.0), "image_features": (5.0, 6.0), "surface": (6.0, 99.0),
                  "skinning": (99.0, 100.0)}
"""Share (percent range) of each step in Reconstructor.reconstruct's progress reports: the surface
took 8.0 of 8.4 s on five demo keyframes at a 128 grid (normals 0.34 s, the rest 0.04 s)."""


class Reconstructor:
    """NormalNet + ImplicitReconstructor + extraction (see the module docstring).

    padding: metres added around the canonical body's box (loose garments reach past it).
    """

    def __init__(self, normal_net: NormalNet, implicit: ImplicitReconstructor,
                 extraction: ExtractionConfig = ExtractionConfig(), padding: float = 0.15):
        extraction.validate()
        if padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding}")
        self.normal_net, self.implicit = normal_net.eval(), implicit.eval()
        self.extraction, self.padding = extraction, padding

    @classmethod
    def shipped(cls, fusion: str = "attention", weights: str | Path = WEIGHTS_DIR, **kwargs) -> "Reconstructor":
        """The networks in a weights folder (default the shipped cha_core/recon/weights/):
        normal_net.pt and implicit.pt (attention) or implicit_<fusion>.pt."""
        weights = Path(weights)
        implicit_name = "implicit.pt" if fusion == "attention" else f"implicit_{fusion}.pt"
        return cls(load_normal_net(weights / "normal_net.pt"), load_implicit(weights / implicit_name), **kwargs)

    def canonical_sdf(self, points: np.ndarray, body: BodyPrior, frames: KeyframeBatch,
                      image_features: torch.Tensor) -> np.ndarray:
        """(Q,) canonical SDF (metres) at points (Q, 3)."""
        distance, closest = body.distance(points)
        weights = torch.from_numpy(body.skin.query(points).astype(np.float32))
        tensor = torch.from_numpy(np.asarray(points, np.float32))
        with torch.no_grad():
            body_sdf = body_sdf_feature(tensor, torch.from_numpy(closest.astype(np.float32)),
                                        torch.from_numpy(np.sign(distance).astype(np.float32)))
            return self.implicit(tensor, weights, body_sdf, frames, image_features).double().numpy()

    def reconstruct(self, frames: KeyframeBatch, body: BodyPrior, progress: Progress | None = None
                    ) -> ReconstructedMesh:
        """The canonical mesh of `frames` around `body`; progress (cha_core.progress) after each
        frame's normals, each chunk of SDF points and each step (shares: RECON_PROGRESS)."""
        frames.validate()
        seconds: dict[str, float] = {}
        started = time.perf_counter()
        with torch.no_grad():
            if frames.normal is None:
                normals = within(progress, *RECON_PROGRESS["normals"])
                predicted = []
                for index in range(frames.count):
                    predicted.append(self.normal_net.predict(frames.select([index])))
                    report(normals, "normals", 100.0 * (index + 1) / frames.count)
                frames.normal = torch.cat(predicted)
            seconds["normals"] = time.perf_counter() - started
            started = time.perf_counter()
            image_features = self.implicit.image_features(frames)
        seconds["image_features"] = time.perf_counter() - started
        report(progress, "image_features", RECON_PROGRESS["image_features"][1])
        started = time.perf_counter()
        low = body.vertices.min(axis=0) - self.padding
        high = body.vertices.max(axis=0) + self.padding
        surface = extract_surface(lambda points: self.canonical_sdf(points, body, frames, image_features),
                                  low, high, self.extraction, within(progress, *RECON_PROGRESS["surface"]))
        seconds["surface"] = time.perf_counter() - started
        started = time.perf_counter()
        nearest = body.skin.nearest(surface.vertices)
        seconds["skinning"] = time.perf_counter() - started
        report(progress, "skinning", 100.0)
        return ReconstructedMesh(surface.vertices.astype(np.float32), surface.faces, body.skin_bones[nearest],
                                 body.skin_weights[nearest], seconds, surface.evaluations)

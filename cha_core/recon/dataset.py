"""Training material for the reconstruction networks, derived from the data engine's recon set.

`prepare_set(recon_dir)` writes one cache file per subject under recon_dir/recon_cache/:

* frames at the working resolution (P poses x V views): rgb, ground-truth normal and mask,
  the body prior (posed body normals and depth), cameras (intrinsics rescaled);
* the body: canonical vertices, skin weights and per-pose LBS matrices (rebuilt from the
  subject's phenotype with anny and checked against the set's posed body vertices);
* SDF supervision: canonical query points (outer-surface samples, Gaussian offsets of 1 and
  4 cm, uniform in the box), their posed-space ground truth SDF for every pose (Eq. 6: the
  point is skinned to the pose and measured against that pose's clothed mesh), the body SDF
  and closest body points, and the canonical outer-surface normals of the surface samples
  (Eq. 7).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cha_core.body.anny_backend import AnnyBody
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.data import storage
from cha_core.data.loaders import ReconDataset
from cha_core.recon.frames import KeyframeBatch, render_body_prior, resize_images, resize_normals, scaled_camera
from cha_core.recon.groundtruth import BodyDistance, ClothedSurface
from cha_core.recon.skinning import BodySkinWeights, blend_transforms, pose_skinning_matrices, skin_points
from cha_core.render import Renderer

CACHE_DIRECTORY = "recon_cache"
CACHE_VERSION = 1
BODY_MATCH_TOLERANCE_M = 1e-3


@dataclass(frozen=True)
class PrepareConfig:
    """image_size: working resolution (px); surface / near / far / uniform: query points per
    subject on the outer surface, at 1 cm and 4 cm Gaussian offsets and uniform in the
    padded box; padding: metres around the canonical clothed mesh."""

    image_size: int = 128
    surface: int = 3000
    near: int = 3000
    far: int = 1500
    uniform: int = 500
    padding: float = 0.1
    seed: int = 0

    def validate(self) -> None:
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must lie in [16, 1024], got {self.image_size}")
        if min(self.surface, self.near, self.far, self.uniform) < 0 or self.surface < 1 or self.padding < 0:
            raise ValueError(f"need surface >= 1, other counts >= 0, padding >= 0: {self}")


def query_points(rng: np.random.Generator, surface: ClothedSurface, config: PrepareConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Canonical query points (Q, 3) (the first config.surface on the surface) and the
    surface normals of those first points (config.surface, 3)."""
    points, normals = surface.sample(rng, config.surface + config.near + config.far)
    near = points[config.surface:config.surface + config.near] + rng.normal(0.0, 0.01, (config.near, 3))
    far = points[config.surface + config.near:] + rng.normal(0.0, 0.04, (config.far, 3))
    low = surface.vertices.min(axis=0) - config.padding
    high = surface.vertices.max(axis=0) + config.padding
    uniform = rng.uniform(low, high, (config.uniform, 3))
    return np.concatenate([points[:config.surface], near, far, uniform]), normals[:config.surface]


def prepare_subject(arrays: dict, meta: dict, anny: AnnyBody, renderer: Renderer, config: PrepareConfig,
                    seed: int) -> dict[str, np.ndarray]:
    """Cache arrays of one recon item (see the module docstring)."""
    rng = np.random.default_rng(seed)
    body_count = int(arrays["part_counts"][0])
    avatar = make_body_avatar(meta["phenotype"], meta["subject_id"], anny)
    canonical_body = arrays["canonical_vertices"][:body_count]
    if np.abs(avatar.body.vertices - canonical_body).max() > BODY_MATCH_TOLERANCE_M:
        raise ValueError(f"{meta['subject_id']}: rebuilt body differs from the set's canonical body")
    skinning = pose_skinning_matrices(avatar, arrays["smplx_global_orient"], arrays["smplx_body_pose"],
                                      arrays["smplx_transl"])
    weights = BodySkinWeights.from_avatar(avatar)
    body_faces = avatar.body.faces
    skinned_body = skin_points(torch.from_numpy(canonical_body.astype(np.float64)),
                               blend_transforms(torch.from_numpy(weights.query(canonical_body)),
                                                torch.from_numpy(skinning))).numpy()
    posed_body = arrays["posed_vertices"][:, :body_count]
    error = np.abs(skinned_body - posed_body).max()
    if error > BODY_MATCH_TOLERANCE_M:
        raise ValueError(f"{meta['subject_id']}: LBS of the rebuilt body misses the set's posed body by {error:.4f} m")

    poses, views = arrays["rgb"].shape[:2]
    source_size = arrays["rgb"].shape[2]
    size = config.image_size
    flat = lambda name: arrays[name].reshape(poses * views, *arrays[name].shape[2:])  # noqa: E731
    rgb = resize_images(flat("rgb").astype(np.float32) / 255.0, size)
    normal, mask = resize_normals(flat("normal").astype(np.float32), flat("mask"), size)
    intrinsics = np.empty((poses, views, 3, 3), np.float32)
    body_normal = np.empty((poses, views, size, size, 3), np.float16)
    body_depth = np.empty((poses, views, size, size), np.float32)
    for pose in range(poses):
        cameras = [scaled_camera(arrays["camera_intrinsics"][pose, view], arrays["camera_rotation"][pose, view],
                                 arrays["camera_translation"][pose, view], source_size, size) for view in range(views)]
        intrinsics[pose] = np.stack([camera.intrinsics for camera in cameras])
        normals, depths = render_body_prior(renderer, posed_body[pose], body_faces, cameras)
        body_normal[pose], body_depth[pose] = normals, depths

    canonical = ClothedSurface(arrays["canonical_vertices"], arrays["faces"])
    queries, surface_normals = query_points(rng, canonical, config)
    query_weights = torch.from_numpy(weights.query(queries))
    posed_queries = skin_points(torch.from_numpy(queries), blend_transforms(query_weights, torch.from_numpy(skinning)))
    sdf = np.stack([ClothedSurface(arrays["posed_vertices"][pose], arrays["faces"]).signed_distance(
        posed_queries[pose].numpy()) for pose in range(poses)])
    body_sdf, body_closest = BodyDistance(canonical_body, body_faces)(queries)
    return {
        "rgb": (rgb.reshape(poses, views, size, size, 3) * 255.0 + 0.5).astype(np.uint8),
        "normal": normal.reshape(poses, views, size, size, 3).astype(np.float16),
        "mask": mask.reshape(poses, views, size, size),
        "body_normal": body_normal, "body_depth": body_depth,
        "intrinsics": intrinsics, "rotation": arrays["camera_rotation"], "translation": arrays["camera_translation"],
        "skinning": skinning.astype(np.float32), "body_centre": posed_body.mean(axis=1).astype(np.float32),
        "body_vertices": canonical_body.astype(np.float32), "body_faces": body_faces.astype(np.int32),
        "skin_bones": avatar.body.skin_bones.astype(np.int32), "skin_weights": avatar.body.skin_weights,
        "queries": queries.astype(np.float32), "surface_normals": surface_normals.astype(np.float32),
        "sdf": sdf.astype(np.float32), "body_sdf": body_sdf.astype(np.float32),
        "body_closest": body_closest.astype(np.float32),
    }


def prepare_set(recon_dir: str | Path, config: PrepareConfig = PrepareConfig(), progress: bool = True,
                anny: AnnyBody | None = None) -> Path:
    """Write (or reuse, when present with the same config) the cache of a recon set; returns its folder."""
    config.validate()
    dataset = ReconDataset(recon_dir)
    cache = Path(recon_dir) / CACHE_DIRECTORY
    cache.mkdir(parents=True, exist_ok=True)
    header = {"version": CACHE_VERSION, "config": asdict(config), "source": dataset.index["config"]}
    header_path = cache / "cache.json"
    if header_path.is_file() and json.loads(header_path.read_text()) != header:
        for path in cache.glob("*.npz"):
            path.unlink()
    header_path.write_text(json.dumps(header, indent=1, sort_keys=True))
    missing = [item for item in range(len(dataset)) if not (cache / dataset.entries[item]["file"]).is_file()]
    if missing:
        anny = AnnyBody() if anny is None else anny
        with Renderer() as renderer:
            for item in tqdm(missing, desc="recon cache", unit="subject", disable=not progress):
                sample = dataset[item]
                arrays = prepare_subject(sample, sample["meta"], anny, renderer, config,
                                         seed=int(np.random.SeedSequence([config.seed, item]).generate_state(1)[0]))
                storage.write_npz(cache / dataset.entries[item]["file"], arrays)
    return cache


class SubjectCache:
    """The cached arrays of the subjects of one recon set (held in memory)."""

    def __init__(self, cache_dir: str | Path, subjects: list[int] | None = None):
        self.directory = Path(cache_dir)
        files = sorted(self.directory.glob("subject_*.npz"))
        if not files:
            raise FileNotFoundError(f"no cached subjects in {cache_dir} (run prepare_set first)")
        chosen = files if subjects is None else [files[index] for index in subjects]
        self.names = [path.stem for path in chosen]
        self.subjects = [storage.read_npz(path) for path in chosen]

    def __len__(self) -> int:
        return len(self.subjects)

    def frame_count(self, subject: int) -> int:
        poses, views = self.subjects[subject]["rgb"].shape[:2]
        return poses * views

    def keyframes(self, subject: int, frames: list[int], predicted: np.ndarray | None = None) -> KeyframeBatch:
        """Frames (flat pose * views + view indices) of a subject as a KeyframeBatch; normal =
        ground truth normals and masks unless `predicted` (P*V, h, w, 4) is given."""
        arrays = self.subjects[subject]
        views = arrays["rgb"].shape[1]
        pose, view = np.divmod(np.asarray(frames), views)

        def images(name: str) -> torch.Tensor:
            values = torch.from_numpy(np.asarray(arrays[name][pose, view], np.float32))
            return values[:, None] if values.ndim == 3 else values.permute(0, 3, 1, 2)

        if predicted is None:
            normal = torch.cat([images("normal"), images("mask")], dim=1)
        else:
            normal = torch.from_numpy(np.asarray(predicted[np.asarray(frames)], np.float32)).permute(0, 3, 1, 2)
        return KeyframeBatch(
            rgb=images("rgb") / 255.0, body_normal=images("body_normal"), body_depth=images("body_depth"),
            intrinsics=torch.from_numpy(arrays["intrinsics"][pose, view]),
            rotation=torch.from_numpy(arrays["rotation"][pose, view]),
            translation=torch.from_numpy(arrays["translation"][pose, view]),
            skinning=torch.from_numpy(arrays["skinning"][pose]),
            body_centre=torch.from_numpy(arrays["body_centre"][pose]), normal=normal)

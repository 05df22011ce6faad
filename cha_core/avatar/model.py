"""Avatar dataclasses (mirroring cha_msgs/AvatarModel) and the `.npz` avatar file.

A user builds an avatar once (data engine, or the reconstruction pipeline) and loads
the file in later sessions; the avatar store node publishes it on /avatar.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cha_core.body.kinematics import Skeleton

if TYPE_CHECKING:
    from cha_core.avatar.materials import Material

FILE_FORMAT_VERSION = 1


def check_triangle_mesh(vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise ValueError unless vertices are finite (N>0, 3) and faces (M>0, 3) integers indexing them."""
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"vertices must be (N>0, 3), got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("vertices contain NaN or inf")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces must be (M>0, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integers, got {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"face indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")


@dataclass
class MeshData:
    """A triangle mesh with optional skinning and labels.

    Shapes: vertices (N, 3) float32 metres; faces (M, 3) int64; normals (N, 3) or None;
    labels (N,) int32 or None with class_names; skin_bones (N, K) int64 and
    skin_weights (N, K) float32 (rows sum to 1) or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    labels: np.ndarray | None = None
    class_names: list[str] = field(default_factory=list)
    skin_bones: np.ndarray | None = None
    skin_weights: np.ndarray | None = None

    def validate(self, bone_count: int | None = None) -> None:
        """Raise ValueError with the reason if the mesh is malformed."""
        vertices, faces = self.vertices, self.faces
        check_triangle_mesh(vertices, faces)
        count = len(vertices)
        if self.normals is not None and self.normals.shape != (count, 3):
            raise ValueError(f"normals must be ({count}, 3), got {self.normals.shape}")
        if self.labels is not None and self.labels.shape != (count,):
            raise ValueError(f"labels must be ({count},), got {self.labels.shape}")
        if (self.skin_bones is None) != (self.skin_weights is None):
            raise ValueError("skin_bones and skin_weights come together")
        if self.skin_bones is not None:
            if self.skin_bones.shape != self.skin_weights.shape or self.skin_bones.shape[0] != count:
                raise ValueError(f"skin_bones {self.skin_bones.shape} and skin_weights "
                                 f"{self.skin_weights.shape} must both be ({count}, K)")
            if bone_count is not None and (self.skin_bones.min() < 0 or self.skin_bones.max() >= bone_count):
                raise ValueError(f"skin bone indices must lie in [0, {bone_count})")
            if not np.allclose(self.skin_weights.sum(axis=1), 1.0, atol=1e-3):
                raise ValueError("skin weight rows must sum to 1")


@dataclass
class GarmentData:
    """One garment: rest mesh in the canonical pose plus its cloth material (SI units)."""

    name: str
    garment_type: str
    mesh: MeshData
    layer: int = 0
    material_preset: str = "cotton"
    density: float = 0.2          # kg / m^2
    lame_mu: float = 23_600.0     # Pa
    lame_lambda: float = 44_400.0  # Pa
    bending_stiffness: float = 3.96e-5  # N m
    thickness: float = 4.7e-4     # m

    def validate_material(self) -> None:
        """Raise ValueError unless density and thickness are finite and > 0, the moduli finite and >= 0."""
        for name in ("density", "thickness", "lame_mu", "lame_lambda", "bending_stiffness"):
            value = getattr(self, name)
            positive = name in ("density", "thickness")
            if not math.isfinite(value) or value < 0 or (positive and value == 0):
                raise ValueError(f"{name} must be finite and {'> 0' if positive else '>= 0'}, got {value}")

    def material(self) -> "Material":
        """The garment's cloth material as a cha_core.garments.Material (for the physics)."""
        from cha_core.avatar.materials import Material

        return Material(self.material_preset, self.density, self.lame_mu, self.lame_lambda,
                        self.bending_stiffness, self.thickness)


@dataclass
class Avatar:
    """An animatable avatar in its canonical pose (mirrors cha_msgs/AvatarModel)."""

    avatar_id: str
    skeleton: Skeleton
    body: MeshData
    garments: list[GarmentData] = field(default_factory=list)
    body_model: str = "anny"
    shape_names: list[str] = field(default_factory=list)
    shape_values: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    canonical_pose: str = "t-pose"
    version: int = 1

    def validate(self) -> None:
        self.body.validate(self.skeleton.bone_count)
        if self.body.skin_bones is None:
            raise ValueError("the avatar body must be skinned to its skeleton")
        names = [garment.name for garment in self.garments]
        if len(set(names)) != len(names):
            raise ValueError(f"garment names must be unique, got {names}")
        for garment in self.garments:
            try:
                garment.mesh.validate(self.skeleton.bone_count)
                garment.validate_material()
            except ValueError as error:
                raise ValueError(f"garment {garment.name!r}: {error}") from error
        if len(self.shape_names) != len(self.shape_values):
            raise ValueError("shape_names and shape_values differ in length")


def _mesh_arrays(prefix: str, mesh: MeshData) -> dict[str, np.ndarray]:
    arrays = {f"{prefix}vertices": mesh.vertices.astype(np.float32),
              f"{prefix}faces": mesh.faces.astype(np.int32)}
    for key in ("normals", "labels", "skin_bones", "skin_weights"):
        value = getattr(mesh, key)
        if value is not None:
            arrays[f"{prefix}{key}"] = value
    return arrays


def _mesh_from(prefix: str, data, class_names: list[str]) -> MeshData:
    def optional(key):
        name = f"{prefix}{key}"
        return data[name] if name in data else None

    bones = optional("skin_bones")
    return MeshData(vertices=data[f"{prefix}vertices"].astype(np.float32),
                    faces=data[f"{prefix}faces"].astype(np.int64),
                    normals=optional("normals"), labels=optional("labels"), class_names=class_names,
                    skin_bones=None if bones is None else bones.astype(np.int64),
                    skin_weights=optional("skin_weights"))


def save_avatar(avatar: Avatar, path: str | Path) -> Path:
    """Write the avatar to a compressed `.npz` file and return its path."""
    avatar.validate()
    header = {
        "format_version": FILE_FORMAT_VERSION, "avatar_id": avatar.avatar_id, "version": avatar.version,
        "body_model": avatar.body_model, "shape_names": avatar.shape_names,
        "canonical_pose": avatar.canonical_pose, "bone_names": avatar.skeleton.names,
        "body_class_names": avatar.body.class_names,
        "garments": [{key: getattr(g, key) for key in (
            "name", "garment_type", "layer", "material_preset", "density", "lame_mu",
            "lame_lambda", "bending_stiffness", "thickness")} | {"class_names": g.mesh.class_names}
            for g in avatar.garments],
    }
    arrays = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
              "bone_parents": avatar.skeleton.parents.astype(np.int32),
              "bone_rest_transforms": avatar.skeleton.rest_transforms.astype(np.float64),
              "shape_values": np.asarray(avatar.shape_values, np.float32)}
    arrays |= _mesh_arrays("body_", avatar.body)
    for index, garment in enumerate(avatar.garments):
        arrays |= _mesh_arrays(f"garment{index}_", garment.mesh)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as file:
        np.savez_compressed(file, **arrays)
    return path


def load_avatar(path: str | Path) -> Avatar:
    """Read an avatar file written by save_avatar (plain arrays and a JSON header, never pickles);
    raise ValueError if it is malformed or holds an object (pickled) array."""
    with np.load(Path(path), allow_pickle=False) as data:  # a pickled array could run code: refused
        header = json.loads(bytes(data["header"]).decode())
        if header.get("format_version") != FILE_FORMAT_VERSION:
            raise ValueError(f"{path}: avatar file format {header.get('format_version')} is not "
                             f"{FILE_FORMAT_VERSION}")
        skeleton = Skeleton(header["bone_names"], data["bone_parents"], data["bone_rest_transforms"])
        garments = []
        for index, info in enumerate(header["garments"]):
            info = dict(info)
            class_names = info.pop("class_names")
            garments.append(GarmentData(mesh=_mesh_from(f"garment{index}_", data, class_names), **info))
        avatar = Avatar(avatar_id=header["avatar_id"], skeleton=skeleton,
                        body=_mesh_from("body_", data, header["body_class_names"]), garments=garments,
                        body_model=header["body_model"], shape_names=header["shape_names"],
                        shape_values=data["shape_values"], canonical_pose=header["canonical_pose"],
                        version=header["version"])
    avatar.validate()
    return avatar

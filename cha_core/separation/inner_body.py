"""Inner body (CHA Sec. III-B): the collision body under the separated garments.

The head (with the hair) comes from the reconstructed canonical mesh, because the body model
knows neither the person's hair nor their face shape; everything else comes from the body
model, because under the garments the reconstruction only shows cloth. The two oriented point
sets are merged into one closed surface by screened Poisson reconstruction (pymeshlab, one
thread), and the result is skinned with the weights of the nearest body-model surface point.

Head region: body-model vertices whose skin weight on head-group bones (neck, head, eyes, jaw,
tongue) exceeds `head_weight`; a reconstructed vertex belongs to the head when its nearest
body-model vertex does, or when it is labelled hair.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymeshlab

from cha_core.config import setting
from cha_core.progress import Progress, report
from cha_core.avatar.model import Avatar, MeshData, check_triangle_mesh
from cha_core.garments import GarmentBody
from cha_core.garments.geometry import largest_component, vertex_normals
from cha_core.garments.templates import transfer_skin_weights
from cha_core.render import CLASS_IDS


@dataclass(frozen=True)
class InnerBodyConfig:
    """head_weight: head-group skin weight above which a body vertex is head. poisson_depth: octree
    depth (body height / 2^depth is the voxel size: depth 8 ~ 7 mm). point_weight: screening
    (higher: the surface interpolates the points more tightly). threads: pymeshlab threads."""

    head_weight: float = setting(0.5, "head-group skin weight above which a body vertex belongs to the head")
    poisson_depth: int = setting(8, "octree depth of the inner body's Poisson surface (8: ~7 mm voxels)")
    point_weight: float = setting(4.0, "Poisson screening (higher: the surface follows the points more tightly)")
    threads: int = setting(1, "pymeshlab threads")

    def validate(self) -> None:
        if not 0.0 < self.head_weight < 1.0 or not 5 <= self.poisson_depth <= 12:
            raise ValueError(f"need head_weight in (0, 1) and poisson_depth in [5, 12]: {self}")
        if self.point_weight < 0 or self.threads < 1:
            raise ValueError(f"need point_weight >= 0 and threads >= 1: {self}")


def head_vertices(body: GarmentBody, vertices: np.ndarray, labels: np.ndarray | None,
                  head_weight: float) -> np.ndarray:
    """(N,) bool: which of the given canonical vertices belong to the head (see the module docstring)."""
    _, nearest = body.vertex_tree.query(np.asarray(vertices, np.float64))
    head = body.group_weight["head"][nearest] > head_weight
    if labels is not None:
        head |= np.asarray(labels) == CLASS_IDS["hair"]
    return head


def _outward_normals(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex normals of a mesh, flipped where they point into the body (reconstructions need not
    be consistently oriented)."""
    normals = vertex_normals(vertices, faces)
    _, closest, _, _ = body.query.nearest(vertices)
    _, nearest = body.vertex_tree.query(vertices)
    away = vertices - closest
    # on the body surface itself use the body's normal direction
    away = np.where(np.linalg.norm(away, axis=1, keepdims=True) > 1e-4, away, body.normals[nearest])
    flip = np.einsum("ij,ij->i", normals, away) < 0
    normals[flip] *= -1.0
    return normals


INNER_BODY_PROGRESS = {"points": 18.0, "poisson": 83.0, "skin": 100.0}
"""Percent of build_inner_body done after each of its steps: on the demo mesh the oriented points
took 0.6 s, the Poisson surface (one pymeshlab call) 2.2 s and the skin weights 0.5 s."""


def build_inner_body(avatar: Avatar, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray | None = None,
                     config: InnerBodyConfig = InnerBodyConfig(), progress: Progress | None = None) -> MeshData:
    """Merge the reconstruction's head with the body model's body.

    Args:
        avatar: the body model fitted to the person, canonical pose (avatar.body skinned).
        vertices: (V, 3) reconstructed canonical mesh, same frame; faces: (F, 3).
        labels: (V,) per-vertex classes from the joint classification, or None.
        progress: cha_core.progress callback, step "inner_body", after each step (INNER_BODY_PROGRESS).
    Returns:
        MeshData: closed triangle mesh (the largest Poisson component), float32 vertices,
        outward normals, skin_bones / skin_weights from the nearest body-model surface point.
    """
    config.validate()
    check_triangle_mesh(vertices, faces)
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if labels is not None and np.shape(labels) != (len(vertices),):
        raise ValueError(f"labels must be ({len(vertices)},), got {np.shape(labels)}")
    body = GarmentBody.from_avatar(avatar)
    head = head_vertices(body, vertices, labels, config.head_weight)
    if not head.any():
        raise ValueError("no reconstructed vertex lies in the body model's head region: "
                         "is the reconstruction in the body model's canonical frame?")
    body_keep = body.group_weight["head"] <= config.head_weight
    points = np.concatenate([vertices[head], body.vertices[body_keep]])
    normals = np.concatenate([_outward_normals(body, vertices, faces)[head], body.normals[body_keep]])
    report(progress, "inner_body", INNER_BODY_PROGRESS["points"])
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(points),
                                   v_normals_matrix=np.ascontiguousarray(normals)))
    meshes.generate_surface_reconstruction_screened_poisson(depth=config.poisson_depth,
                                                            pointweight=config.point_weight,
                                                            threads=config.threads, preclean=True)
    result = meshes.current_mesh()
    merged_vertices, merged_faces = largest_component(result.vertex_matrix().astype(np.float64),
                                                      result.face_matrix().astype(np.int64))
    report(progress, "inner_body", INNER_BODY_PROGRESS["poisson"])
    bones, weights = transfer_skin_weights(body, merged_vertices, merged_faces, diffusion_iterations=0)
    report(progress, "inner_body", INNER_BODY_PROGRESS["skin"])
    inner = MeshData(vertices=merged_vertices.astype(np.float32), faces=merged_faces,
                     normals=vertex_normals(merged_vertices, merged_faces).astype(np.float32),
                     skin_bones=bones, skin_weights=weights)
    inner.validate(avatar.skeleton.bone_count)
    return inner

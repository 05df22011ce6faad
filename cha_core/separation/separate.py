"""The cloth-separation stage end to end (CHA Sec. III-B): keyframes + reconstructed canonical
mesh -> inner body + separate garments, as an Avatar the recovery stage takes.

    separated = separate_clothing(body_avatar, vertices, faces, keyframes, Segmenter.load())
    separated.avatar        # inner body (skinned) + one raw garment per garment class found
    separated.labels        # (V,) class of every canonical vertex

Steps (seconds of each in SeparationResult.seconds):
1. skin: the canonical mesh gets the body model's skin weights (nearest body surface point);
2. segment: each keyframe image is segmented (2D network, crop around the projected mesh);
3. classify: Eq. 8 joint classification of the mesh vertices over the keyframes, cleanup;
4. inner_body: head from the reconstruction, the rest from the body model (screened Poisson);
5. garments: one garment per garment region, its type read from the body parts it covers,
   skinned from the body model, with its type's usual material.

Garment types: an upper garment reaching past `long_sleeve_arm_fraction` of the arm (shoulder to
wrist) is a long-sleeve top, one reaching past `sleeve_arm_fraction` a T-shirt, else a tank top;
a lower garment whose boundary has fewer than three loops (no separate leg openings) is a
skirt, otherwise pants when it reaches past `long_leg_fraction` of the leg (hip to ankle), else
shorts. The type sets the layer (cha_core.garments GARMENT_LAYERS) and the material preset
(the first of cha_core.data.subjects TYPICAL_PRESETS).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from cha_core.config import setting
from cha_core.avatar.model import Avatar, MeshData, check_triangle_mesh
from cha_core.body.smplx_layout import SmplxParams
from cha_core.separation.classify import (ClassifyConfig, GarmentRegion, KeyframeView, garment_regions, label_vertices,
                                          pose_into_keyframes, skin_canonical_mesh, vertex_class_scores)
from cha_core.separation.inner_body import InnerBodyConfig, build_inner_body
from cha_core.separation.segmentation import Segmenter, projected_box
from cha_core.data.subjects import TYPICAL_PRESETS
from cha_core.garments import GarmentBody, transfer_skin_weights
from cha_core.garments.geometry import boundary_loops, vertex_normals
from cha_core.avatar.materials import resolve_material
from cha_core.garments.templates import garment_with_material
from cha_core.progress import Progress, report, within
from cha_core.render import SEMANTIC_CLASSES, Camera, Renderer

SEPARATION_PROGRESS = {"skin": 13.0, "segment": 17.0, "classify": 21.0, "inner_body": 88.0, "garments": 100.0}
"""Percent done after each step in separate_clothing's progress reports (inner_body: its own steps,
garments: in equal parts per garment): on the demo mesh with five keyframes the steps took 0.74,
0.22, 0.22, 3.7 and 0.67 s."""


@dataclass
class Keyframe:
    """One keyframe: rgb (H, W, 3) uint8, its camera (H x W) and the body fit's SMPL-X parameters
    in that camera's world frame."""

    rgb: np.ndarray
    camera: Camera
    params: SmplxParams

    def validate(self) -> None:
        rgb = np.asarray(self.rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (self.camera.height, self.camera.width, 3):
            raise ValueError(f"rgb must be ({self.camera.height}, {self.camera.width}, 3) uint8 like its camera, "
                             f"got {rgb.shape} {rgb.dtype}")
        self.params.validate()


@dataclass(frozen=True)
class SeparationConfig:
    """Knobs of the separation stage.

    classify / inner_body: the joint classification and inner-body settings.
    min_component_faces: garment pieces with fewer faces are dropped.
    sleeve_arm_fraction, long_sleeve_arm_fraction, long_leg_fraction: garment-type thresholds
        (module docstring), fractions of the arm and leg length. On the templates a tank top's
        straps reach 0.15 of the arm, T-shirt sleeves 0.26-0.38, long sleeves 0.77-0.97.
    """

    classify: ClassifyConfig = setting(factory=ClassifyConfig, description="the joint classification (Eq. 8)")
    inner_body: InnerBodyConfig = setting(factory=InnerBodyConfig, description="the inner body")
    min_component_faces: int = setting(20, "garment pieces with fewer faces are dropped")
    sleeve_arm_fraction: float = setting(0.2, "a top reaching this fraction of the arm has sleeves")
    long_sleeve_arm_fraction: float = setting(0.6, "... this fraction: long sleeves")
    long_leg_fraction: float = setting(0.6, "a bottom reaching this fraction of the leg is long")

    def validate(self) -> None:
        self.classify.validate()
        self.inner_body.validate()
        if self.min_component_faces < 1:
            raise ValueError(f"min_component_faces must be >= 1, got {self.min_component_faces}")
        if not 0 < self.sleeve_arm_fraction < self.long_sleeve_arm_fraction < 1 or not 0 < self.long_leg_fraction < 1:
            raise ValueError(f"need 0 < sleeve_arm_fraction < long_sleeve_arm_fraction < 1 and "
                             f"long_leg_fraction in (0, 1): {self}")


@dataclass
class SeparationResult:
    """avatar: inner body + raw garments (canonical pose, the body avatar's skeleton);
    labels: (V,) int64 SEMANTIC_CLASSES id per canonical vertex; regions: the garment regions
    cut from the canonical mesh (vertex and face indices into it); seconds: per step."""

    avatar: Avatar
    labels: np.ndarray
    regions: list[GarmentRegion]
    seconds: dict[str, float]


def garment_type_of(region: GarmentRegion, body: GarmentBody, config: SeparationConfig = SeparationConfig()) -> str:
    """The garment type (cha_core.garments GARMENT_TYPES) of a garment region, from the body
    parts it covers (module docstring)."""
    if region.class_name == "dress":
        return "dress"
    _, nearest = body.vertex_tree.query(np.asarray(region.mesh.vertices, np.float64))
    if region.class_name == "upper_garment":
        on_arm = body.group_weight["arm"][nearest] > 0.5
        reach = float(body.arm_coord[nearest][on_arm].max()) if on_arm.any() else 0.0
        if reach >= config.long_sleeve_arm_fraction:
            return "longsleeve"
        return "tshirt" if reach >= config.sleeve_arm_fraction else "tanktop"
    if region.class_name == "lower_garment":
        if len(boundary_loops(np.asarray(region.mesh.faces, np.int64))) < 3:
            return "skirt"
        on_leg = body.group_weight["leg"][nearest] > 0.5
        reach = float(body.leg_coord[nearest][on_leg].max()) if on_leg.any() else 0.0
        return "pants" if reach >= config.long_leg_fraction else "shorts"
    raise ValueError(f"{region.class_name!r} is not a garment class")


def keyframes_from_arrays(images: np.ndarray, cameras: list[Camera], global_orient: np.ndarray,
                          body_pose: np.ndarray, transl: np.ndarray) -> list[Keyframe]:
    """Keyframes from stacked arrays: images (F, H, W, 3) uint8, F cameras, global_orient (F, 3),
    body_pose (F, 21, 3) axis-angle rad, transl (F, 3) m (e.g. a KeyframeSet's reconstruction inputs)."""
    if not len(images) == len(cameras) == len(global_orient) == len(body_pose) == len(transl):
        raise ValueError(f"need one camera and pose per image: {len(images)} images, {len(cameras)} cameras, "
                         f"{len(global_orient)} / {len(body_pose)} / {len(transl)} poses")
    return [Keyframe(np.asarray(rgb), camera, SmplxParams(global_orient=np.asarray(orient, np.float32),
                                                          body_pose=np.asarray(pose, np.float32),
                                                          transl=np.asarray(offset, np.float32)))
            for rgb, camera, orient, pose, offset in zip(images, cameras, global_orient, body_pose, transl)]


def separate_clothing(body_avatar: Avatar, vertices: np.ndarray, faces: np.ndarray, keyframes: list[Keyframe],
                      segmenter: Segmenter, renderer: Renderer | None = None,
                      config: SeparationConfig = SeparationConfig(), progress: Progress | None = None
                      ) -> SeparationResult:
    """Inner body and garments of a reconstructed canonical mesh.

    Args:
        body_avatar: the body model fitted to the person (canonical pose, skinned body); its
            garments, if any, are ignored.
        vertices: (V, 3) canonical clothed mesh in body_avatar's canonical frame; faces (F, 3).
        keyframes: the frames the mesh was reconstructed from (at least one).
        segmenter: the 2D clothing segmentation network.
        renderer: a Renderer to reuse for the visibility tests (one is made otherwise).
        progress: cha_core.progress callback, after each step and each garment (SEPARATION_PROGRESS).
    Returns:
        SeparationResult; avatar.garments is empty when no garment class was found.
    """
    config.validate()
    check_triangle_mesh(vertices, faces)
    if not keyframes:
        raise ValueError("need at least one keyframe")
    for keyframe in keyframes:
        keyframe.validate()
    vertices, faces = np.asarray(vertices, np.float32), np.asarray(faces, np.int64)
    body_only = replace(body_avatar, garments=[])
    body_only.validate()
    seconds: dict[str, float] = {}
    started = time.perf_counter()
    skinned = skin_canonical_mesh(body_only, vertices, faces)
    posed = pose_into_keyframes(skinned, [keyframe.params for keyframe in keyframes])
    seconds["skin"] = time.perf_counter() - started
    report(progress, "skin", SEPARATION_PROGRESS["skin"])

    started = time.perf_counter()
    boxes = [projected_box(points, keyframe.camera) for points, keyframe in zip(posed, keyframes)]
    probabilities = segmenter.predict_batch([keyframe.rgb for keyframe in keyframes], boxes)
    seconds["segment"] = time.perf_counter() - started
    report(progress, "segment", SEPARATION_PROGRESS["segment"])

    started = time.perf_counter()
    views = [KeyframeView(points, keyframe.camera, probability)
             for points, keyframe, probability in zip(posed, keyframes, probabilities)]
    scores, weights = vertex_class_scores(faces, views, renderer, config.classify)
    labels = label_vertices(scores, weights, vertices, faces, config.classify)
    regions = garment_regions(vertices, faces, labels, min_component_faces=config.min_component_faces)
    seconds["classify"] = time.perf_counter() - started
    report(progress, "classify", SEPARATION_PROGRESS["classify"])

    started = time.perf_counter()
    inner = build_inner_body(body_only, vertices, faces, labels, config.inner_body,
                             within(progress, SEPARATION_PROGRESS["classify"], SEPARATION_PROGRESS["inner_body"]))
    seconds["inner_body"] = time.perf_counter() - started

    started = time.perf_counter()
    body = GarmentBody.from_avatar(body_only)
    garments = []
    garment_progress = within(progress, SEPARATION_PROGRESS["inner_body"], SEPARATION_PROGRESS["garments"])
    for done, region in enumerate(regions, start=1):
        garment_type = garment_type_of(region, body, config)
        region_vertices = np.asarray(region.mesh.vertices, np.float64)
        region_faces = np.asarray(region.mesh.faces, np.int64)
        bones, skin = transfer_skin_weights(body, region_vertices, region_faces)
        mesh = MeshData(vertices=region_vertices.astype(np.float32), faces=region_faces,
                        normals=vertex_normals(region_vertices, region_faces).astype(np.float32),
                        labels=np.full(len(region_vertices), region.class_id, np.int32),
                        class_names=list(SEMANTIC_CLASSES), skin_bones=bones, skin_weights=skin)
        material = resolve_material(TYPICAL_PRESETS[garment_type][0])
        garments.append(garment_with_material(garment_type, garment_type, mesh, material))
        report(garment_progress, "garments", 100.0 * done / len(regions))
    seconds["garments"] = time.perf_counter() - started
    report(progress, "garments", SEPARATION_PROGRESS["garments"])

    avatar = replace(body_only, body=inner, garments=sorted(garments, key=lambda garment: garment.layer))
    avatar.validate()
    return SeparationResult(avatar, labels, regions, seconds)

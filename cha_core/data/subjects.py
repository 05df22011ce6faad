"""Clothed subjects for the synthetic data engine: body phenotype, outfit, materials, appearance.

make_subject(seed) draws everything from one seed, so the same seed always gives the same
subject (the data sets, the preview and the demo bag build subjects this way):

* phenotype: anny's 6 values uniform in [0, 1], except age in SubjectConfig.age_range
  (anny's age anchors are newborn -1/3, baby 0, child 1/3, young 2/3, old 1: adults only);
* outfit: a dress (dress_probability) or a top over a bottom, each with a sampled
  GarmentSize; the top is built over the bottom (layer 1 over layer 0);
* materials: HOOD-range samples around a preset typical of the garment type;
* appearance: render.AppearanceSampler (garment colours and patterns, skin, light, background).

Body vertices are labelled skin, hair (the scalp: a short-hair cap on the bare head) or
shoes (the feet); garments by their type (upper_garment, lower_garment, dress).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cha_core.avatar.model import Avatar, GarmentData
from cha_core.body.anny_backend import AnnyBody
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.body.smplx_adapter import smplx_joint_positions
from cha_core.body.smplx_layout import NUM_BODY_JOINTS, SMPLX_BODY_JOINTS, SmplxParams
from cha_core.garments import GarmentBody, GarmentSize, make_garment, sample_material, sample_size
from cha_core.render import CLASS_IDS, SEMANTIC_CLASSES, Appearance, AppearanceSampler, Mesh

GARMENT_CLASS = {"tshirt": "upper_garment", "longsleeve": "upper_garment", "tanktop": "upper_garment",
                 "pants": "lower_garment", "shorts": "lower_garment", "skirt": "lower_garment",
                 "dress": "dress"}
"""SEMANTIC_CLASSES name of each garment type."""

TYPICAL_PRESETS = {"tshirt": ("jersey", "cotton"), "longsleeve": ("jersey", "cotton"),
                   "tanktop": ("jersey", "cotton", "silk"), "pants": ("denim", "cotton"),
                   "shorts": ("denim", "cotton"), "skirt": ("cotton", "silk", "denim"),
                   "dress": ("silk", "cotton", "jersey")}
"""Material presets a garment type is drawn around (sample_material(rng, preset))."""

A_POSE_SHOULDER_RAD = 0.84
"""SMPL-X shoulder rotation (about the body's forward axis) that lowers the T-pose arms to
about anny's rest A-pose (arms ~48 deg below horizontal)."""


@dataclass(frozen=True)
class SubjectConfig:
    """What make_subject draws from.

    age_range: anny age values (2/3 young adult .. 1 old).
    dress_probability: chance of a dress instead of top + bottom.
    tops, bottoms: garment types to choose from.
    """

    age_range: tuple[float, float] = (2.0 / 3.0, 1.0)
    dress_probability: float = 0.25
    tops: tuple[str, ...] = ("tshirt", "longsleeve", "tanktop")
    bottoms: tuple[str, ...] = ("pants", "shorts", "skirt")


@dataclass
class Subject:
    """A clothed avatar with its sampled description.

    avatar: body + garments in the canonical A-pose (garments skinned, layered).
    body_labels: (N_body,) uint8 SEMANTIC_CLASSES ids of the body vertices.
    garment_labels: one SEMANTIC_CLASSES id per garment.
    sizes: the GarmentSize of each garment.
    appearance: renderer materials, light and background.
    """

    subject_id: str
    seed: int
    phenotype: dict[str, float]
    avatar: Avatar
    body_labels: np.ndarray
    garment_labels: list[int]
    sizes: list[GarmentSize]
    appearance: Appearance
    meta: dict = field(default_factory=dict)

    @property
    def part_counts(self) -> list[int]:
        """Vertices of the body, then of each garment (the order of every merged array)."""
        return [len(self.avatar.body.vertices)] + [len(g.mesh.vertices) for g in self.avatar.garments]

    def vertex_labels(self) -> np.ndarray:
        """(V,) uint8 labels of the merged body + garments vertices."""
        parts = [self.body_labels] + [np.full(len(g.mesh.vertices), label, np.uint8)
                                      for g, label in zip(self.avatar.garments, self.garment_labels)]
        return np.concatenate(parts).astype(np.uint8)

    def merged_faces(self) -> np.ndarray:
        """(F, 3) int32 faces of the merged body + garments mesh."""
        meshes = [self.avatar.body] + [g.mesh for g in self.avatar.garments]
        offsets = np.cumsum([0] + self.part_counts[:-1])
        return np.concatenate([mesh.faces + offset for mesh, offset in zip(meshes, offsets)]).astype(np.int32)

    def canonical_vertices(self) -> np.ndarray:
        """(V, 3) float32 merged vertices in the canonical A-pose."""
        return np.concatenate([self.avatar.body.vertices] + [g.mesh.vertices for g in self.avatar.garments]
                              ).astype(np.float32)

    def scene(self, parts: list[np.ndarray]) -> list[Mesh]:
        """Renderer meshes for posed parts [body (N_body, 3), garment (N_g, 3), ...].

        Patterns follow the cloth: texture coordinates are the canonical positions.
        """
        meshes = [self.avatar.body] + [g.mesh for g in self.avatar.garments]
        if len(parts) != len(meshes):
            raise ValueError(f"expected {len(meshes)} parts (body + garments), got {len(parts)}")
        labels = [self.body_labels.astype(np.int64)] + list(self.garment_labels)
        return [Mesh(vertices=np.asarray(part, np.float32), faces=mesh.faces, labels=label,
                     texcoords=mesh.vertices, two_sided=index > 0)
                for index, (part, mesh, label) in enumerate(zip(parts, meshes, labels))]


def sample_phenotype(rng: np.random.Generator, names: list[str],
                     age_range: tuple[float, float] = SubjectConfig.age_range) -> dict[str, float]:
    """Uniform anny phenotype over [0, 1] per name, age within age_range."""
    phenotype = {name: float(rng.uniform(0.0, 1.0)) for name in names}
    if "age" in phenotype:
        phenotype["age"] = float(rng.uniform(*age_range))
    return phenotype


def sample_outfit(rng: np.random.Generator, config: SubjectConfig = SubjectConfig()) -> tuple[str, ...]:
    """Garment types worn, innermost first: (dress,) or (bottom, top)."""
    if rng.uniform() < config.dress_probability:
        return ("dress",)
    return (str(rng.choice(config.bottoms)), str(rng.choice(config.tops)))


def body_vertex_labels(body: GarmentBody) -> np.ndarray:
    """(N,) uint8 labels of a canonical body: shoes on the feet, hair on the scalp, skin elsewhere.

    Feet: vertices whose skin weight is mostly on foot/toe bones. Scalp: head-dominated
    vertices above the head joint by more than 9 cm (crown), or above it and behind its
    centre (back of the head), which leaves the face, ears and neck as skin.
    """
    names = body.skeleton.names
    foot = [index for index, name in enumerate(names) if name.startswith(("foot", "toe"))]
    labels = np.full(len(body.vertices), CLASS_IDS["skin"], np.uint8)
    labels[body.weights[:, foot].sum(axis=1) > 0.5] = CLASS_IDS["shoes"]
    head_joint = body.skeleton.rest_transforms[body.skeleton.index("head"), :3, 3]
    relative = body.vertices - head_joint
    up, forward = relative @ body.up, relative @ body.forward
    scalp = (body.group_weight["head"] > 0.5) & ((up > 0.09) | ((up > 0.0) & (forward < -0.03)))
    labels[scalp] = CLASS_IDS["hair"]
    return labels


def make_subject(seed: int, subject_id: str | None = None, config: SubjectConfig = SubjectConfig(),
                 outfit: tuple[str, ...] | None = None, anny: AnnyBody | None = None) -> Subject:
    """Build one clothed subject from a seed (a few seconds: body, then each garment ~1-2 s).

    Args:
        seed: all random choices come from np.random.default_rng(seed).
        subject_id: avatar id (default "subject-<seed>").
        config: ranges to draw from.
        outfit: garment types to wear, innermost first (None: sample_outfit).
        anny: a loaded AnnyBody to reuse.
    """
    rng = np.random.default_rng(seed)
    anny = AnnyBody() if anny is None else anny
    subject_id = subject_id or f"subject-{seed}"
    phenotype = sample_phenotype(rng, anny.shape_names, config.age_range)
    outfit = sample_outfit(rng, config) if outfit is None else tuple(outfit)
    avatar = make_body_avatar(phenotype, subject_id, anny)
    body = GarmentBody.from_avatar(avatar)
    garments: list[GarmentData] = []
    sizes = []
    for garment_type in outfit:
        size = sample_size(rng)
        preset = str(rng.choice(TYPICAL_PRESETS[garment_type]))
        material = sample_material(rng, preset)
        garments.append(make_garment(garment_type, body, size, material=material, inner=list(garments),
                                     name=f"{garment_type}-{len(garments)}"))
        sizes.append(size)
    body_labels = body_vertex_labels(body)
    garment_labels = [CLASS_IDS[GARMENT_CLASS[garment_type]] for garment_type in outfit]
    # the avatar file carries the labels too (MeshData.labels in SEMANTIC_CLASSES terms)
    avatar.body.labels, avatar.body.class_names = body_labels.astype(np.int32), list(SEMANTIC_CLASSES)
    for garment, label in zip(garments, garment_labels):
        garment.mesh.labels = np.full(len(garment.mesh.vertices), label, np.int32)
        garment.mesh.class_names = list(SEMANTIC_CLASSES)
    avatar.garments = garments
    avatar.validate()
    appearance = AppearanceSampler(int(rng.integers(2**31))).sample()
    meta = {"subject_id": subject_id, "seed": int(seed), "phenotype": phenotype, "outfit": list(outfit),
            "sizes": [vars(size) for size in sizes],
            "materials": [{"preset": g.material_preset, "density": g.density, "lame_mu": g.lame_mu,
                           "lame_lambda": g.lame_lambda, "bending_stiffness": g.bending_stiffness,
                           "thickness": g.thickness} for g in garments]}
    return Subject(subject_id=subject_id, seed=int(seed), phenotype=phenotype, avatar=avatar,
                   body_labels=body_labels, garment_labels=garment_labels,
                   sizes=sizes, appearance=appearance, meta=meta)


def a_pose_params() -> SmplxParams:
    """SMPL-X parameters of an A-pose (the T-pose with the shoulders lowered), pelvis at the origin."""
    params = SmplxParams()
    left = SMPLX_BODY_JOINTS.index("left_shoulder") - 1
    right = SMPLX_BODY_JOINTS.index("right_shoulder") - 1
    params.body_pose[left] = (0.0, 0.0, -A_POSE_SHOULDER_RAD)
    params.body_pose[right] = (0.0, 0.0, A_POSE_SHOULDER_RAD)
    params.validate()
    return params


def tpose_joints(avatar: Avatar) -> np.ndarray:
    """(22, 3) SMPL-X joint positions of the avatar's skeleton at the zero SMPL-X pose (its T-pose),
    the target_rest_joints that retarget a motion clip to this body."""
    zeros = torch.zeros(1, 1 + NUM_BODY_JOINTS, 3, dtype=torch.float64)
    return smplx_joint_positions(avatar.skeleton, zeros[:, 0], zeros[:, 1:])[0].numpy().copy()

"""Multi-frame joint classification of the canonical mesh's vertices (CHA Eq. 8) and garment regions.

Every canonical vertex is skinned into each keyframe (the keyframe's body parameters drive the
avatar's skeleton), projected with the keyframe's camera, and its class probabilities are read
bilinearly from that frame's segmentation. The per-frame evidence is weighted by visibility:

    S_v(c) = sum_f  vis_f(v) |cos θ_f(v)|^p  P_f(c | π_f(x_v^f)),      label_v = argmax_c S_v(c)

where θ is the angle between the posed vertex normal and the direction to the camera (|cos|:
reconstructed meshes do not promise a consistent orientation, and cloth is seen from inside
too), views at grazing angles below `min_cosine` are dropped, background probability is no
evidence (a mesh vertex is never background: near silhouettes its pixel mixes with it), and vis is the renderer's
depth test of the posed canonical mesh itself (cha_core.render.vertex_visibility: a vertex
behind another part of the mesh gets no evidence from that frame).

Cleanup (label_vertices): vertices no frame saw take the labels of their observed neighbours
(flood fill over the mesh graph, nearest observed vertex for whole unseen components); a few
rounds of majority vote over each vertex's 1-ring smooth the boundaries; same-label islands
smaller than `min_region_vertices` are merged into the label around them. garment_regions()
then cuts one trimesh per garment class present.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from cha_core.config import setting
from cha_core.avatar.model import Avatar, MeshData, check_triangle_mesh
from cha_core.body.smplx_layout import SmplxParams
from cha_core.drive.poser import AvatarPoser
from cha_core.garments import GarmentBody
from cha_core.garments.geometry import adjacency
from cha_core.garments.templates import transfer_skin_weights
from cha_core.render import CLASS_IDS, SEMANTIC_CLASSES, Camera, Mesh, Renderer, vertex_normals, vertex_visibility

CLASS_COUNT = len(SEMANTIC_CLASSES)
GARMENT_CLASSES = (CLASS_IDS["upper_garment"], CLASS_IDS["lower_garment"], CLASS_IDS["dress"])
UNOBSERVED = -1


@dataclass(frozen=True)
class ClassifyConfig:
    """Knobs of the joint classification and the cleanup.

    angle_power: p in the visibility weight |cos θ|^p (0: every visible view counts alike).
    min_cosine: views with |cos θ| below this give no evidence (grazing silhouettes).
    depth_tolerance: metres a vertex may lie behind the rendered depth and still count as seen.
    smoothing_iterations: rounds of 1-ring majority vote.
    min_region_vertices: same-label islands smaller than this are merged into their surroundings.
    exclusive_outfit: a dress and a separate top + bottom are alternative outfits: the one fewer
        vertices vote for loses its classes (see exclusive_outfit_scores).
    """

    angle_power: float = setting(1.0, "p of the view weight |cos θ|^p in Eq. 8 (0: every visible view alike)")
    min_cosine: float = setting(0.05, "views with |cos θ| below this give no evidence (grazing silhouettes)")
    depth_tolerance: float = setting(0.01, "a vertex this far behind the rendered depth still counts as seen, m")
    smoothing_iterations: int = setting(2, "rounds of 1-ring majority vote")
    min_region_vertices: int = setting(40, "same-label islands smaller than this merge into their surroundings")
    exclusive_outfit: bool = setting(True, "a dress and separates exclude each other: the outfit fewer vertices "
                                           "vote for loses its classes")

    def validate(self) -> None:
        if self.angle_power < 0 or not 0 <= self.min_cosine < 1 or self.depth_tolerance < 0:
            raise ValueError(f"need angle_power >= 0, min_cosine in [0, 1), depth_tolerance >= 0: {self}")
        if self.smoothing_iterations < 0 or self.min_region_vertices < 0:
            raise ValueError(f"need smoothing_iterations >= 0 and min_region_vertices >= 0: {self}")


@dataclass
class KeyframeView:
    """One keyframe for the classification.

    posed_vertices: (V, 3) the canonical mesh skinned into this frame (world frame, metres).
    camera: the frame's camera.
    probabilities: (C, H, W) class probabilities of the frame's image (C = CLASS_COUNT,
        H x W the camera's image size), e.g. Segmenter.predict or a one-hot label map.
    """

    posed_vertices: np.ndarray
    camera: Camera
    probabilities: np.ndarray

    def validate(self, vertex_count: int) -> None:
        if np.shape(self.posed_vertices) != (vertex_count, 3):
            raise ValueError(f"posed_vertices must be ({vertex_count}, 3), got {np.shape(self.posed_vertices)}")
        if not np.all(np.isfinite(self.posed_vertices)):
            raise ValueError("posed_vertices contain NaN or inf")
        expected = (CLASS_COUNT, self.camera.height, self.camera.width)
        if np.shape(self.probabilities) != expected:
            raise ValueError(f"probabilities must be {expected} (classes, camera height, width), "
                             f"got {np.shape(self.probabilities)}")
        if not np.all(np.isfinite(self.probabilities)):
            raise ValueError("probabilities contain NaN or inf")


def one_hot_probabilities(labels: np.ndarray) -> np.ndarray:
    """(H, W) class ids -> (CLASS_COUNT, H, W) float32 one-hot probabilities."""
    labels = np.asarray(labels)
    if labels.ndim != 2 or labels.size == 0 or labels.min() < 0 or labels.max() >= CLASS_COUNT:
        raise ValueError(f"labels must be a non-empty (H, W) map of ids in [0, {CLASS_COUNT}), got {labels.shape}")
    return (np.arange(CLASS_COUNT)[:, None, None] == labels[None]).astype(np.float32)


def sample_bilinear(probabilities: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (C, H, W) map at pixel positions (N, 2) = (u, v), pixel centres at
    integers (camera.py); positions are clamped to the image. Returns (N, C) float64."""
    channels, height, width = probabilities.shape
    u = np.clip(pixels[:, 0], 0.0, width - 1.0)
    v = np.clip(pixels[:, 1], 0.0, height - 1.0)
    left, top = np.minimum(np.floor(u).astype(np.int64), width - 2), np.minimum(np.floor(v).astype(np.int64), height - 2)
    left, top = np.maximum(left, 0), np.maximum(top, 0)
    du, dv = (u - left)[:, None], (v - top)[:, None]
    flat = probabilities.reshape(channels, -1).T.astype(np.float64)

    def at(row, column):
        return flat[row * width + np.minimum(column, width - 1)]

    bottom = np.minimum(top + 1, height - 1)
    return ((1 - dv) * ((1 - du) * at(top, left) + du * at(top, left + 1))
            + dv * ((1 - du) * at(bottom, left) + du * at(bottom, left + 1)))


def view_evidence(faces: np.ndarray, view: KeyframeView, renderer: Renderer,
                  config: ClassifyConfig = ClassifyConfig()) -> tuple[np.ndarray, np.ndarray]:
    """One keyframe's weighted class evidence: (V, C) float64 scores and (V,) float64 weights."""
    vertices = np.asarray(view.posed_vertices, np.float32)
    camera = view.camera
    output = renderer.render([Mesh(vertices=vertices, faces=faces, labels=CLASS_IDS["skin"], two_sided=True)],
                             camera, channels=("depth", "ids"))
    visible = vertex_visibility(vertices, faces, 0, camera, output.depth, output.mesh_ids, output.face_ids,
                                config.depth_tolerance)
    normals = vertex_normals(vertices, faces).astype(np.float64)
    to_camera = camera.center[None] - vertices.astype(np.float64)
    distance = np.linalg.norm(to_camera, axis=1)
    cosine = np.abs(np.einsum("ij,ij->i", normals, to_camera)) / np.maximum(distance, 1e-9)
    weight = np.where(visible & (cosine >= config.min_cosine), cosine ** config.angle_power, 0.0)
    pixels, _ = camera.project(vertices)
    seen = weight > 0
    scores = np.zeros((len(vertices), CLASS_COUNT))
    if seen.any():
        sampled = sample_bilinear(view.probabilities, pixels[seen])
        sampled[:, CLASS_IDS["background"]] = 0.0  # a mesh vertex is never background (silhouette pixels)
        scores[seen] = weight[seen, None] * sampled
    return scores, weight


def vertex_class_scores(faces: np.ndarray, views: list[KeyframeView], renderer: Renderer | None = None,
                        config: ClassifyConfig = ClassifyConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8's sums over keyframes: (V, C) float64 scores S_v(c) and (V,) total visibility weight.

    Args:
        faces: (F, 3) int faces of the canonical mesh (shared by every posed copy).
        views: keyframes, each with the mesh posed into it.
        renderer: a Renderer to reuse (one is made and released otherwise).
    """
    config.validate()
    if not views:
        raise ValueError("need at least one keyframe")
    faces = np.asarray(faces, np.int64)
    vertex_count = len(views[0].posed_vertices)
    for view in views:
        view.validate(vertex_count)
    check_triangle_mesh(views[0].posed_vertices, faces)
    own_renderer = renderer is None
    renderer = Renderer() if own_renderer else renderer
    try:
        scores, weights = np.zeros((vertex_count, CLASS_COUNT)), np.zeros(vertex_count)
        for view in views:
            view_scores, view_weights = view_evidence(faces, view, renderer, config)
            scores += view_scores
            weights += view_weights
    finally:
        if own_renderer:
            renderer.release()
    return scores, weights


def exclusive_outfit_scores(scores: np.ndarray) -> np.ndarray:
    """Scores (V, C) with the losing outfit's classes zeroed.

    Where top and bottom meet, a segmentation network often calls a band of pixels "dress"; a
    person wears either a dress or separates, so when fewer vertices vote dress than upper +
    lower garment the dress class is dropped; otherwise the lower garment is (a top may be worn
    over a dress, trousers under it are rarely seen). Vertices left without evidence are filled
    from their neighbours like unseen ones.
    """
    best = np.where(scores.sum(axis=1) > 0, scores.argmax(axis=1), UNOBSERVED)
    dress_votes = int(np.sum(best == CLASS_IDS["dress"]))
    separates_votes = int(np.sum((best == CLASS_IDS["upper_garment"]) | (best == CLASS_IDS["lower_garment"])))
    if dress_votes == 0:
        return scores
    scores = scores.copy()
    scores[:, CLASS_IDS["dress"] if dress_votes < separates_votes else CLASS_IDS["lower_garment"]] = 0.0
    return scores


def _fill_unobserved(labels: np.ndarray, neighbours: sparse.csr_matrix, vertices: np.ndarray) -> np.ndarray:
    """Give UNOBSERVED vertices the majority label of their labelled neighbours, ring by ring; a
    component without any observed vertex takes, per vertex, the nearest observed vertex's label."""
    labels = labels.copy()
    while True:
        missing = labels == UNOBSERVED
        if not missing.any():
            return labels
        known = ~missing
        one_hot = np.zeros((len(labels), CLASS_COUNT))
        one_hot[np.flatnonzero(known), labels[known]] = 1.0
        counts = neighbours[missing] @ one_hot
        reachable = counts.sum(axis=1) > 0
        if not reachable.any():
            break
        rows = np.flatnonzero(missing)[reachable]
        labels[rows] = counts[reachable].argmax(axis=1)
    observed = np.flatnonzero(labels != UNOBSERVED)
    missing = np.flatnonzero(labels == UNOBSERVED)
    _, nearest = cKDTree(vertices[observed]).query(vertices[missing])
    labels[missing] = labels[observed[nearest]]
    return labels


def _majority_vote(labels: np.ndarray, neighbours: sparse.csr_matrix, iterations: int) -> np.ndarray:
    """Rounds of 1-ring majority vote; a vertex keeps its label on ties (own vote counts 1.5)."""
    rows = np.arange(len(labels))
    for _ in range(iterations):
        one_hot = np.zeros((len(labels), CLASS_COUNT))
        one_hot[rows, labels] = 1.0
        votes = neighbours @ one_hot + 1.5 * one_hot
        updated = votes.argmax(axis=1)
        if np.array_equal(updated, labels):
            break
        labels = updated
    return labels


def _merge_small_islands(labels: np.ndarray, edges: np.ndarray, min_vertices: int, rounds: int = 4) -> np.ndarray:
    """Relabel connected same-label regions smaller than min_vertices with the label most frequent
    across their border; regions with no border (a whole mesh component) stay."""
    labels = labels.copy()
    count = len(labels)
    for _ in range(rounds):
        same = labels[edges[:, 0]] == labels[edges[:, 1]]
        graph = sparse.csr_matrix((np.ones(int(same.sum())), (edges[same, 0], edges[same, 1])), shape=(count, count))
        region_count, region = connected_components(graph, directed=False)
        size = np.bincount(region, minlength=region_count)
        small = size[region] < min_vertices
        border = ~same & small[edges[:, 0]]
        if not border.any():
            break
        votes = np.zeros((region_count, CLASS_COUNT))
        np.add.at(votes, (region[edges[border, 0]], labels[edges[border, 1]]), 1.0)
        has_border = votes.sum(axis=1) > 0
        change = small & has_border[region]
        if not change.any():
            break
        labels[change] = votes[region[change]].argmax(axis=1)
    return labels


def label_vertices(scores: np.ndarray, weights: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                   config: ClassifyConfig = ClassifyConfig()) -> np.ndarray:
    """Per-vertex labels from Eq. 8's scores, filled, smoothed and cleaned (see the module docstring).

    Args:
        scores: (V, C) summed evidence; weights: (V,) summed visibility weight (0: never seen).
        vertices: (V, 3) canonical positions (for unseen components); faces: (F, 3).
    Returns:
        (V,) int64 SEMANTIC_CLASSES ids.
    """
    config.validate()
    scores, weights = np.asarray(scores, np.float64), np.asarray(weights, np.float64)
    count = len(vertices)
    if scores.shape != (count, CLASS_COUNT) or weights.shape != (count,):
        raise ValueError(f"scores must be ({count}, {CLASS_COUNT}) and weights ({count},), "
                         f"got {scores.shape} and {weights.shape}")
    if not (np.all(np.isfinite(scores)) and np.all(np.isfinite(weights))):
        raise ValueError("scores or weights contain NaN or inf")
    if config.exclusive_outfit:
        scores = exclusive_outfit_scores(scores)
    observed = (weights > 0) & (scores.sum(axis=1) > 0)
    if not observed.any():
        raise ValueError("no keyframe saw any vertex: nothing to label")
    check_triangle_mesh(vertices, faces)
    faces = np.asarray(faces, np.int64)
    neighbours = adjacency(count, faces)
    labels = np.where(observed, scores.argmax(axis=1), UNOBSERVED)
    labels = _fill_unobserved(labels, neighbours, np.asarray(vertices, np.float64))
    labels = _majority_vote(labels, neighbours, config.smoothing_iterations)
    if config.min_region_vertices > 1:
        upper = sparse.triu(neighbours, k=1).tocoo()
        labels = _merge_small_islands(labels, np.stack([upper.row, upper.col], axis=1), config.min_region_vertices)
    return labels.astype(np.int64)


@dataclass
class GarmentRegion:
    """One garment cut from the labelled canonical mesh.

    class_id / class_name: its SEMANTIC_CLASSES class; mesh: the submesh (trimesh, vertices in the
    canonical frame); vertex_indices (N_g,) / face_indices (F_g,): where its vertices and faces
    come from in the canonical mesh; components: connected pieces kept.
    """

    class_id: int
    class_name: str
    mesh: trimesh.Trimesh
    vertex_indices: np.ndarray
    face_indices: np.ndarray
    components: int


def face_labels(labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) label of each face: the one at least two of its corners share, else its first corner's."""
    corner = np.asarray(labels)[np.asarray(faces)]
    return np.where(corner[:, 1] == corner[:, 2], corner[:, 1], corner[:, 0])


def garment_regions(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                    classes: tuple[int, ...] = GARMENT_CLASSES, min_component_faces: int = 20) -> list[GarmentRegion]:
    """One GarmentRegion per garment class with faces, dropping pieces under min_component_faces faces."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    per_face = face_labels(labels, faces)
    regions = []
    for class_id in classes:
        chosen = np.flatnonzero(per_face == class_id)
        if len(chosen) == 0:
            continue
        used, local = np.unique(faces[chosen], return_inverse=True)
        local = local.reshape(-1, 3)
        piece_count, piece = connected_components(adjacency(len(used), local), directed=False)
        face_piece = piece[local[:, 0]]
        keep_piece = np.bincount(face_piece, minlength=piece_count) >= min_component_faces
        chosen = chosen[keep_piece[face_piece]]
        if len(chosen) == 0:
            continue
        used, local = np.unique(faces[chosen], return_inverse=True)
        mesh = trimesh.Trimesh(vertices[used], local.reshape(-1, 3), process=False)
        regions.append(GarmentRegion(int(class_id), SEMANTIC_CLASSES[class_id], mesh, used, chosen,
                                     int(keep_piece.sum())))
    return regions


def classify_mesh(vertices: np.ndarray, faces: np.ndarray, views: list[KeyframeView],
                  renderer: Renderer | None = None, config: ClassifyConfig = ClassifyConfig()
                  ) -> tuple[np.ndarray, list[GarmentRegion]]:
    """Eq. 8 and cleanup in one call: (V,) labels and the garment regions of the canonical mesh."""
    scores, weights = vertex_class_scores(faces, views, renderer, config)
    labels = label_vertices(scores, weights, vertices, faces, config)
    return labels, garment_regions(vertices, faces, labels)


def skin_canonical_mesh(avatar: Avatar, vertices: np.ndarray, faces: np.ndarray) -> Avatar:
    """An avatar whose body is the given canonical mesh (e.g. the reconstruction), skinned with the
    weights of the nearest point of `avatar`'s body surface, on `avatar`'s skeleton."""
    vertices, faces = np.asarray(vertices, np.float32), np.asarray(faces, np.int64)
    bones, skin = transfer_skin_weights(GarmentBody.from_avatar(avatar), vertices, faces, diffusion_iterations=0)
    body = MeshData(vertices=vertices, faces=faces, skin_bones=bones, skin_weights=skin)
    return Avatar(avatar_id=f"{avatar.avatar_id}-canonical-mesh", skeleton=avatar.skeleton, body=body,
                  body_model=avatar.body_model, shape_names=list(avatar.shape_names),
                  shape_values=np.asarray(avatar.shape_values), canonical_pose=avatar.canonical_pose)


def pose_into_keyframes(avatar: Avatar, params: list[SmplxParams]) -> list[np.ndarray]:
    """(V, 3) float32 posed copies of the avatar's body and garments (merged, in that order), one per
    keyframe's SMPL-X parameters."""
    poser = AvatarPoser(avatar)
    return [np.concatenate([body, *garments]).astype(np.float32)
            for body, garments in (poser.pose(frame) for frame in params)]

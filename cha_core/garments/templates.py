"""Garment templates built on the canonical body: T-shirt, long-sleeve top, tank top, pants,
shorts, skirt and dress.

Fitted parts (tops, pants, the dress bodice) are cut out of the body surface along smooth
level sets (bone-group coverage, hem/sleeve/neck cuts; sleeveless tops and the dress add
two shoulder straps, so they have neck, two armholes and hem as boundaries), offset along
smoothed normals by the ease (limited where another body part is near, e.g. between the
thighs), remeshed to near-uniform triangles and pushed out to a minimum clearance from the
body and from inner garments. The push moves smooth patches (never single vertices), and
the pushed surface is remeshed again with its boundary cleaned (short boundary edges
collapsed, flat triangles flipped, thin boundary faces removed), so layering over pants
keeps the triangles well shaped. Skirts (and the dress skirt) are lofted rings hanging from
the waist whose radius covers every body cross-section above them. Skin weights come from
the nearest body surface point and are diffused over the garment.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from cha_core.avatar.model import Avatar, GarmentData, MeshData
from cha_core.body.kinematics import Skeleton
from cha_core.garments import geometry
from cha_core.avatar.materials import Material, resolve_material

GARMENT_TYPES = ("tshirt", "longsleeve", "tanktop", "pants", "shorts", "skirt", "dress")
GARMENT_LAYERS = {"tshirt": 1, "longsleeve": 1, "tanktop": 1, "pants": 0, "shorts": 0,
                  "skirt": 0, "dress": 0}
TARGET_VERTEX_COUNT = 4500  # remeshing picks the edge length that gives about this many vertices
EDGE_LENGTH_RANGE_M = (0.008, 0.02)
MIN_CLEARANCE_M = 0.004    # every garment vertex at least this far outside the body
LAYER_GAP_M = 0.004        # outer layer at least this far outside an inner garment
_LOFT_SPACING_M = 0.012    # ring spacing of lofted skirts before the final remesh


@dataclass(frozen=True)
class GarmentSize:
    """Fit of a garment.

    ease_m: gap between body and cloth (0.005 tight .. 0.04 loose), metres.
    length: hem length relative to the type's default (1.0), e.g. top hem drop below the
        waist, leg length of pants/shorts, waist-to-hem length of skirts and dresses.
    sleeve_length: sleeve length relative to the type's default (tops with sleeves).
    flare: extra skirt radius per metre below the waist (skirt and dress only).
    """

    ease_m: float = 0.015
    length: float = 1.0
    sleeve_length: float = 1.0
    flare: float = 0.12

    def validate(self) -> None:
        if not 0.0 <= self.ease_m <= 0.08:
            raise ValueError(f"ease_m must lie in [0, 0.08] m, got {self.ease_m}")
        if not 0.3 <= self.length <= 1.5 or not 0.3 <= self.sleeve_length <= 1.5:
            raise ValueError(f"length and sleeve_length must lie in [0.3, 1.5], got "
                             f"{self.length}, {self.sleeve_length}")
        if not 0.0 <= self.flare <= 0.6:
            raise ValueError(f"flare must lie in [0, 0.6], got {self.flare}")


def sample_size(rng: np.random.Generator) -> GarmentSize:
    """Random fit: ease log-uniform 5 mm-4 cm, lengths 0.8-1.2, flare 0-0.3."""
    return GarmentSize(ease_m=float(np.exp(rng.uniform(np.log(0.005), np.log(0.04)))),
                       length=float(rng.uniform(0.8, 1.2)), sleeve_length=float(rng.uniform(0.8, 1.2)),
                       flare=float(rng.uniform(0.0, 0.3)))


def _bone_group(name: str) -> tuple[str, str]:
    """(group, side) of an anny bone: groups torso/head/arm/leg, side 'L', 'R' or ''."""
    side = name[-1] if name[-2:] in (".L", ".R") else ""
    stem = name.split(".")[0]
    if stem.startswith(("neck", "head", "eye", "jaw", "tongue")):
        return "head", side
    if stem.startswith(("shoulder", "upperarm", "lowerarm", "wrist", "finger", "metacarpal")):
        return "arm", side
    if stem.startswith(("upperleg", "lowerleg", "foot", "toe")):
        return "leg", side
    return "torso", side


class GarmentBody:
    """Body data the templates need, prepared once per body (reuse it for many garments).

    Args:
        mesh: canonical body mesh with skin_bones/skin_weights.
        skeleton: the body skeleton (anny bone names) in the same canonical pose.
    """

    def __init__(self, mesh: MeshData, skeleton: Skeleton):
        mesh.validate(skeleton.bone_count)
        if mesh.skin_bones is None:
            raise ValueError("the body mesh must carry skin weights")
        self.mesh, self.skeleton = mesh, skeleton
        self.vertices = mesh.vertices.astype(np.float64)
        self.faces = mesh.faces.astype(np.int64)
        self.query = geometry.SurfaceQuery(self.vertices, self.faces)
        self.vertex_tree = cKDTree(self.vertices)
        self.normals = geometry.vertex_normals(self.vertices, self.faces)
        count = len(self.vertices)
        self.weights = np.zeros((count, skeleton.bone_count), np.float32)
        np.add.at(self.weights, (np.repeat(np.arange(count), mesh.skin_bones.shape[1]),
                                 mesh.skin_bones.ravel()), mesh.skin_weights.ravel())
        groups = [_bone_group(name) for name in skeleton.names]
        self.group_weight = {}
        for group in ("torso", "head", "arm", "leg"):
            members = [index for index, (g, _) in enumerate(groups) if g == group]
            self.group_weight[group] = self.weights[:, members].sum(axis=1).astype(np.float64)

        heads = skeleton.rest_transforms[:, :3, 3]
        joint = {name: heads[skeleton.index(name)] for name in (
            "root", "spine03", "neck01", "upperarm01.L", "upperarm01.R", "wrist.L", "wrist.R",
            "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R")}
        self.joint = joint
        hip_mid = 0.5 * (joint["upperleg01.L"] + joint["upperleg01.R"])
        up = joint["neck01"] - hip_mid
        self.up = up / np.linalg.norm(up)
        lateral = joint["upperleg01.L"] - joint["upperleg01.R"]
        lateral -= lateral.dot(self.up) * self.up
        self.lateral = lateral / np.linalg.norm(lateral)       # towards the body's left
        self.forward = np.cross(self.lateral, self.up)          # anny faces -y with z up
        self.centre = hip_mid
        self.height = (self.vertices - self.centre) @ self.up
        side_coord = (self.vertices - self.centre) @ self.lateral
        self.is_left = side_coord > 0
        self.arm_coord = self._segment_coord("upperarm01", "wrist")
        self.leg_coord = self._segment_coord("upperleg01", "foot")

        def h(point):
            return float((point - self.centre) @ self.up)

        self.neck_height = h(joint["neck01"])
        self.waist_height = 0.5 * (h(joint["root"]) + h(joint["spine03"]))
        self.knee_height = 0.5 * (h(joint["lowerleg01.L"]) + h(joint["lowerleg01.R"]))
        self.ankle_height = 0.5 * (h(joint["foot.L"]) + h(joint["foot.R"]))
        midline = np.abs(side_coord) < 0.01
        trunk = midline & (self.group_weight["head"] < 0.5) & (self.height < self.waist_height)
        self.crotch_height = float(self.height[trunk].min())

    def _segment_coord(self, start: str, end: str) -> np.ndarray:
        """(N,) position of each vertex along its side's start->end bone segment (0 start, 1 end)."""
        coord = np.zeros(len(self.vertices))
        for side, mask in (("L", self.is_left), ("R", ~self.is_left)):
            a, b = self.joint[f"{start}.{side}"], self.joint[f"{end}.{side}"]
            axis = b - a
            coord[mask] = (self.vertices[mask] - a) @ axis / max(axis @ axis, 1e-12)
        return coord

    @classmethod
    def from_avatar(cls, avatar: Avatar) -> "GarmentBody":
        return cls(avatar.body, avatar.skeleton)


def _region_fields(body: GarmentBody, garment_type: str, size: GarmentSize) -> list[np.ndarray]:
    """Per-vertex fields (metres-like scale) whose union (any >= 0) is the part of the body the
    garment covers: the main panel, plus the shoulder straps of sleeveless tops and the dress."""
    g = body.group_weight
    height = body.height
    arm_length = np.linalg.norm(body.joint["wrist.L"] - body.joint["upperarm01.L"])
    leg_length = np.linalg.norm(body.joint["foot.L"] - body.joint["upperleg01.L"])
    coverage_scale = 0.05

    def neck_cut(front_drop: float) -> np.ndarray:
        relative = body.vertices - body.joint["neck01"]
        front = (np.clip(relative @ body.forward / 0.08, 0.0, 1.0)
                 * np.clip(1.0 - np.abs(relative @ body.lateral) / 0.08, 0.0, 1.0))
        return body.neck_height - 0.015 - front_drop * front - height

    if garment_type in ("tshirt", "longsleeve", "tanktop", "dress"):
        waist_to_crotch = body.waist_height - body.crotch_height
        if garment_type == "dress":
            hem = body.waist_height
        else:
            hem = body.waist_height - min(0.75 * size.length, 0.95) * waist_to_crotch
        terms = [height - hem]
        if garment_type in ("tshirt", "longsleeve"):
            sleeve = 0.3 if garment_type == "tshirt" else 0.92
            sleeve_end = min(sleeve * size.sleeve_length, 0.95)
            # the sleeve cut only bites where the arm bones dominate (the A-pose arm axis
            # runs down past the torso)
            arm_side = coverage_scale * (g["torso"] - g["arm"])
            terms += [coverage_scale * (g["torso"] + g["arm"] - 0.5),
                      np.maximum((sleeve_end - body.arm_coord) * arm_length, arm_side), neck_cut(0.035)]
            return [np.min(terms, axis=0)]
        terms += [coverage_scale * (g["torso"] - 0.35), neck_cut(0.09)]
        return [np.min(terms, axis=0), _strap_field(body)]
    if garment_type in ("pants", "shorts"):
        leg_end = min((0.9 if garment_type == "pants" else 0.35) * size.length, 0.93)
        return [np.min([coverage_scale * (g["torso"] + g["leg"] - 0.5), body.waist_height - height,
                        (leg_end - body.leg_coord) * leg_length], axis=0)]
    raise ValueError(f"unknown garment type {garment_type!r}; types are {GARMENT_TYPES}")


def _strap_field(body: GarmentBody, half_width: float = 0.035) -> np.ndarray:
    """Field >= 0 on two shoulder straps (sleeveless tops and the dress bodice).

    Each strap is a band of the given half width (metres) around the lateral line half-way
    between the side of the neck and the shoulder joint, running over the shoulder top from
    the chest to the back. It is bounded by geometry only (skin weights over the trapezius
    belong to the neck or the arm, depending on the body): below the top of the neck, above
    the armpits.
    """
    relative = body.vertices - body.centre
    lateral = np.abs(relative @ body.lateral)
    shoulder = 0.5 * abs(float((body.joint["upperarm01.L"] - body.joint["upperarm01.R"]) @ body.lateral))
    neck_slab = ((body.height > body.neck_height + 0.03) & (body.height < body.neck_height + 0.06)
                 & (lateral < shoulder))
    neck_side = float(np.percentile(lateral[neck_slab], 95)) if neck_slab.any() else 0.4 * shoulder
    centre = 0.5 * (neck_side + shoulder)
    armpit_height = float((body.joint["upperarm01.L"] - body.centre) @ body.up) - 0.1
    return np.min([half_width - np.abs(lateral - centre), body.neck_height + 0.05 - body.height,
                   body.height - armpit_height], axis=0)


def _cut_region(body: GarmentBody, fields: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Cut the body surface where any field is >= 0. Each field is smoothed on its own, so a
    narrow band (a strap) is not eaten by the large values of its neighbour's cut."""
    smoothed = np.max([geometry.smooth_field(field, body.faces, iterations=4) for field in fields], axis=0)
    vertices, faces = geometry.cut_by_level_set(body.vertices, body.faces, smoothed)
    vertices, faces = geometry.largest_component(vertices, faces)
    return geometry.smooth_boundary(vertices, faces), faces


def _free_offset(body: GarmentBody, points: np.ndarray, normals: np.ndarray, wanted: np.ndarray
                 ) -> np.ndarray:
    """Largest offset <= wanted before another body part comes nearer than the source point.

    Shapes: points, normals (P, 3), wanted (P,). Samples the normal ray at 8 steps and stops
    where the nearest body vertex of the offset point jumps away from the source (another
    limb is closer: the half-way point of the gap); 80 % of that is kept.
    """
    admissible = wanted.copy()
    blocked = np.zeros(len(points), bool)
    for fraction in np.linspace(0.125, 1.0, 8):
        step = fraction * wanted
        _, nearest = body.vertex_tree.query(points + step[:, None] * normals)
        jump = np.linalg.norm(body.vertices[nearest] - points, axis=1)
        newly = ~blocked & (jump > np.maximum(0.015, 1.2 * step))
        admissible[newly] = 0.8 * (fraction - 0.125) * wanted[newly]
        blocked |= newly
    return admissible


def _layer_thickness(body: GarmentBody, points: np.ndarray, inner: list[GarmentData]) -> np.ndarray:
    """(P,) distance of the inner garments from the body near each body point (0 where uncovered)."""
    thickness = np.zeros(len(points))
    for garment in inner:
        cloth = garment.mesh.vertices.astype(np.float64)
        distance, anchor, _, _ = body.query.nearest(cloth)
        near = cKDTree(anchor).query_ball_point(points, r=0.02)
        for index, members in enumerate(near):
            if members:
                thickness[index] = max(thickness[index], float(distance[members].max()))
    return thickness


def _offset_surface(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray, ease: float,
                    inner: list[GarmentData]) -> np.ndarray:
    """Offset body-surface vertices along smoothed normals by clearance + ease (limited by free space)."""
    _, _, face, bary = body.query.nearest(vertices)
    normals = geometry.smooth_field(body.query.normal_at(face, bary), faces, iterations=8)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    wanted = np.full(len(vertices), MIN_CLEARANCE_M + 0.002 + ease)
    offset = _free_offset(body, vertices, normals, wanted)
    offset = np.maximum(offset, MIN_CLEARANCE_M + 0.002)
    if inner:
        offset = np.maximum(offset, _layer_thickness(body, vertices, inner) + LAYER_GAP_M + 0.003)
    offset = geometry.smooth_field(offset, faces, iterations=6)
    return vertices + offset[:, None] * normals


def enforce_clearance(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray,
                       inner: list[GarmentData], rounds: int = 4) -> np.ndarray:
    """Push the garment out to MIN_CLEARANCE_M from the body and LAYER_GAP_M from inner garments.

    Each round measures the deficit per vertex, grows it into a smooth bump over the garment
    (geometry.spread_peaks) and moves vertices along the smoothed push direction, so a patch
    moves together and no single vertex is pulled out of its fan (which makes slivers).
    """
    vertices = vertices.copy()
    inner_queries = []
    for garment in inner:
        cloth_vertices = garment.mesh.vertices.astype(np.float64)
        rim = np.concatenate(geometry.boundary_loops(garment.mesh.faces))
        inner_queries.append((geometry.SurfaceQuery(cloth_vertices, garment.mesh.faces),
                              cKDTree(cloth_vertices[rim])))
    for _ in range(rounds):
        distance, _, face, bary = body.query.nearest(vertices)
        deficit = np.maximum(MIN_CLEARANCE_M + 0.0005 - distance, 0.0)
        direction = body.query.normal_at(face, bary)
        for query, rim_tree in inner_queries:
            distance, closest, face, bary = query.nearest(vertices)
            rim_distance, _ = rim_tree.query(closest)
            layer_deficit = np.where(rim_distance > 0.012, LAYER_GAP_M + 0.0005 - distance, 0.0)
            wins = layer_deficit > deficit
            deficit = np.where(wins, layer_deficit, deficit)
            direction[wins] = query.normal_at(face[wins], bary[wins])
        if not (deficit > 0).any():
            break
        magnitude = geometry.spread_peaks(deficit, faces, iterations=4)
        direction = geometry.smooth_field(direction * np.maximum(deficit, 1e-6)[:, None], faces, 4)
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        vertices += magnitude[:, None] * direction
    return vertices


def _radial_frame(body: GarmentBody, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angle (P,), radius (P,) and height (P,) of points around the body's vertical axis."""
    relative = points - body.centre
    x, y = relative @ body.lateral, relative @ body.forward
    return np.arctan2(y, x), np.hypot(x, y), relative @ body.up


def _skirt_profile(body: GarmentBody, heights: np.ndarray, waist_height: float, ease: float,
                   flare: float, bins: int = 180) -> np.ndarray:
    """(K, bins) ring radius per angle bin for ring heights (K,) descending from the waist.

    Each ring clears every trunk/leg cross-section between the waist and itself (the cloth
    hangs free), plus clearance, the ease (ramped in over the hips) and the flare.
    """
    trunk = (body.group_weight["arm"] + body.group_weight["head"]) < 0.5
    angle, radius, height = _radial_frame(body, body.vertices[trunk])
    bin_index = ((angle + np.pi) / (2 * np.pi) * bins).astype(np.int64) % bins
    profile = np.zeros((len(heights), bins))
    for ring, ring_height in enumerate(heights):
        band = (height <= waist_height + 0.01) & (height >= ring_height - 0.015)
        extent = np.zeros(bins)
        np.maximum.at(extent, bin_index[band], radius[band])
        # bins no body vertex falls in (sparse mesh over the belly) take their neighbours' radius
        filled = extent > 0
        if filled.any() and not filled.all():
            centres = np.arange(bins)
            extent = np.interp(centres, centres[filled], extent[filled], period=bins)
        # dilate then smooth around the ring so the smooth radius still covers every bin
        dilated = np.max([np.roll(extent, shift) for shift in range(-5, 6)], axis=0)
        smooth = np.mean([np.roll(dilated, shift) for shift in range(-4, 5)], axis=0)
        drop = waist_height - ring_height
        profile[ring] = (smooth + MIN_CLEARANCE_M + 0.003 + ease * min(1.0, drop / 0.12)
                         + flare * drop)
    return profile


def _loft_skirt(body: GarmentBody, top_ring: np.ndarray | None, waist_height: float,
                hem_height: float, size: GarmentSize) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rings from the waist down to the hem.

    top_ring: (n, 3) existing waist loop to continue (dress bodice), or None to start at the
    body's waist cross-section. Returns (vertices, faces, top ring indices) with ring 0 first.
    """
    ring_count = max(2, int(np.ceil((waist_height - hem_height) / _LOFT_SPACING_M)) + 1)
    heights = np.linspace(waist_height, hem_height, ring_count)
    bins = 180
    profile = _skirt_profile(body, heights, waist_height, size.ease_m, size.flare, bins)
    if top_ring is None:
        circumference = 2 * np.pi * profile[0].mean()
        count = int(np.ceil(circumference / _LOFT_SPACING_M))
        angles = np.linspace(-np.pi, np.pi, count, endpoint=False)
        start_radius = None
    else:
        angles, start_radius, _ = _radial_frame(body, top_ring)
    grid = np.linspace(-np.pi, np.pi, bins, endpoint=False) + np.pi / bins
    rings = []
    for ring in range(ring_count):
        radius = np.interp(angles, grid, profile[ring], period=2 * np.pi)
        if start_radius is not None:
            blend = min(1.0, ring / 4.0)
            radius = np.maximum((1 - blend) * start_radius + blend * radius, start_radius)
        points = (body.centre + heights[ring] * body.up
                  + radius[:, None] * (np.cos(angles)[:, None] * body.lateral
                                       + np.sin(angles)[:, None] * body.forward))
        rings.append(points)
    if top_ring is not None:
        rings[0] = top_ring
    count = len(angles)
    vertices = np.concatenate(rings)
    faces = []
    for ring in range(ring_count - 1):
        for i in range(count):
            a, b = ring * count + i, ring * count + (i + 1) % count
            c, d = a + count, b + count
            faces += [(a, c, b), (b, c, d)]
    faces = np.asarray(faces, np.int64)
    normals = geometry.face_normals(vertices, faces)
    outward = vertices[faces].mean(axis=1) - body.centre
    outward -= (outward @ body.up)[:, None] * body.up
    if np.einsum("ij,ij->i", normals, outward).mean() < 0:
        faces = faces[:, ::-1]
    return vertices, faces, np.arange(count)


def _target_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Edge length of an equilateral mesh of the same area with TARGET_VERTEX_COUNT vertices."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    # an equilateral mesh has about two triangles of area sqrt(3)/4 L^2 per vertex
    length = np.sqrt(area / (TARGET_VERTEX_COUNT * np.sqrt(3) / 2))
    return float(np.clip(length, *EDGE_LENGTH_RANGE_M))


def _skirt_heights(body: GarmentBody, garment_type: str, size: GarmentSize) -> tuple[float, float]:
    waist = body.waist_height
    default_hem = body.knee_height + (0.08 if garment_type == "skirt" else 0.0)
    hem = waist - size.length * (waist - default_hem)
    return waist, max(hem, body.ankle_height + 0.05)


def _build_surface(body: GarmentBody, garment_type: str, size: GarmentSize,
                   inner: list[GarmentData]) -> tuple[np.ndarray, np.ndarray]:
    if garment_type == "skirt":
        waist, hem = _skirt_heights(body, garment_type, size)
        vertices, faces, _ = _loft_skirt(body, None, waist, hem, size)
    else:
        vertices, faces = _cut_region(body, _region_fields(body, garment_type, size))
        vertices = _offset_surface(body, vertices, faces, size.ease_m, inner)
        if garment_type == "dress":
            vertices, faces = geometry.isotropic_remesh(vertices, faces, _LOFT_SPACING_M, iterations=3)
            _, _, loop_heights = _radial_frame(body, vertices)
            loops = geometry.boundary_loops(faces)
            waist_loop = min(loops, key=lambda loop: loop_heights[loop].mean())
            waist, hem = _skirt_heights(body, garment_type, size)
            waist = float(loop_heights[waist_loop].mean())
            skirt_vertices, skirt_faces, top = _loft_skirt(body, vertices[waist_loop], waist, hem, size)
            remap = np.arange(len(skirt_vertices)) + len(vertices) - len(top)
            remap[top] = waist_loop
            vertices = np.concatenate([vertices, skirt_vertices[len(top):]])
            skirt_faces = remap[skirt_faces]
            # the loft faces must run against the bodice's winding along the shared loop
            edge = (int(waist_loop[0]), int(waist_loop[1]))
            directed = {tuple(pair) for pair in np.concatenate(
                [skirt_faces[:, [0, 1]], skirt_faces[:, [1, 2]], skirt_faces[:, [2, 0]]])}
            if edge in directed:
                skirt_faces = skirt_faces[:, ::-1]
            faces = np.concatenate([faces, skirt_faces])
    edge_length = _target_edge_length(vertices, faces)
    vertices, faces = geometry.isotropic_remesh(vertices, faces, edge_length)
    vertices = enforce_clearance(body, vertices, faces, inner)
    # the pushes bend the surface where layers meet: remesh the pushed surface again (it
    # stays on it), even the triangles out, then push the little that moved back out.
    # The remesher keeps short boundary edges, the odd needle and flat triangles along the
    # boundary; they are collapsed and flipped away before and after it.
    vertices, faces = geometry.collapse_short_edges(vertices, faces, 0.5 * edge_length)
    faces = geometry.flip_obtuse_edges(vertices, faces)
    vertices, faces = geometry.isotropic_remesh(vertices, faces, edge_length, iterations=3)
    vertices = geometry.relax(vertices, faces)
    # last, so that no smoothing step can squash a repaired triangle again
    vertices, faces = geometry.collapse_short_edges(vertices, faces, 0.5 * edge_length)
    faces = geometry.flip_obtuse_edges(vertices, faces)
    vertices, faces = geometry.remove_boundary_slivers(vertices, faces)
    vertices = enforce_clearance(body, vertices, faces, inner)
    return vertices, faces


def transfer_skin_weights(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray,
                          diffusion_iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Skin weights of the nearest body surface point, diffused over the garment.

    Returns skin_bones (P, K) int64 and skin_weights (P, K) float32 (rows sum to 1), K as the body's.
    """
    _, _, face, bary = body.query.nearest(vertices)
    dense = np.einsum("pk,pkb->pb", bary, body.weights[body.faces[face]])
    dense = geometry.smooth_field(dense, faces, iterations=diffusion_iterations)
    count = body.mesh.skin_bones.shape[1]
    bones = np.argsort(-dense, axis=1)[:, :count]
    weights = np.take_along_axis(dense, bones, axis=1).clip(min=0.0)
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-12)
    return bones.astype(np.int64), weights.astype(np.float32)


def make_garment(garment_type: str, body: Avatar | GarmentBody, size: GarmentSize | None = None,
                 material: str | Material = "cotton", rng: np.random.Generator | None = None,
                 inner: list[GarmentData] | None = None, name: str | None = None) -> GarmentData:
    """Build one garment on the canonical body.

    Args:
        garment_type: one of GARMENT_TYPES.
        body: the avatar (its canonical body mesh, skin and skeleton) or a prepared GarmentBody.
        size: fit; None samples one from rng (or uses the default GarmentSize without rng).
        material: preset name, a Material, or "random" to sample the HOOD ranges from rng.
        rng: random generator for "random" material / sampled size; deterministic otherwise.
        inner: garments this one is worn over (kept at least LAYER_GAP_M outside them).
        name: garment name (default: the type).
    Returns:
        GarmentData with the rest mesh (vertices float32, normals, skin weights), material and layer.
    """
    from cha_core.avatar.materials import sample_material

    if garment_type not in GARMENT_TYPES:
        raise ValueError(f"unknown garment type {garment_type!r}; types are {GARMENT_TYPES}")
    if size is None:
        size = sample_size(rng) if rng is not None else GarmentSize()
    size.validate()
    if isinstance(material, str) and material == "random":
        if rng is None:
            raise ValueError("material 'random' needs an rng")
        cloth = sample_material(rng)
    else:
        cloth = resolve_material(material)
    prepared = body if isinstance(body, GarmentBody) else GarmentBody.from_avatar(body)
    inner = list(inner or [])
    vertices, faces = _build_surface(prepared, garment_type, size, inner)
    bones, weights = transfer_skin_weights(prepared, vertices, faces)
    mesh = MeshData(vertices=vertices.astype(np.float32), faces=faces,
                    normals=geometry.vertex_normals(vertices, faces).astype(np.float32),
                    skin_bones=bones, skin_weights=weights)
    mesh.validate(prepared.skeleton.bone_count)
    return garment_with_material(name or garment_type, garment_type, mesh, cloth)


def garment_with_material(name: str, garment_type: str, mesh: MeshData, material: Material,
                          layer: int | None = None) -> GarmentData:
    """GarmentData carrying the material's parameters; layer defaults to GARMENT_LAYERS[garment_type]."""
    return GarmentData(name=name, garment_type=garment_type, mesh=mesh,
                       layer=GARMENT_LAYERS[garment_type] if layer is None else layer,
                       material_preset=material.name, density=material.density, lame_mu=material.lame_mu,
                       lame_lambda=material.lame_lambda, bending_stiffness=material.bending_stiffness,
                       thickness=material.thickness)


def push_out_of_body(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray, inner: list[GarmentData]
                     ) -> np.ndarray:
    """enforce_clearance's smooth pushes, then any vertex still nearer the body than
    MIN_CLEARANCE_M is projected out along the body normal. Returns (P, 3) float64."""
    vertices = enforce_clearance(body, np.asarray(vertices, np.float64), faces, inner)
    distance, closest, face, bary = body.query.nearest(vertices)
    near = distance < MIN_CLEARANCE_M
    vertices[near] = closest[near] + MIN_CLEARANCE_M * body.query.normal_at(face[near], bary[near])
    return vertices


def reskin_garment(garment: GarmentData, body: GarmentBody, vertices: np.ndarray, faces: np.ndarray
                   ) -> GarmentData:
    """The garment with a new rest mesh (P, 3) / (F, 3), normals recomputed and re-skinned from the
    body; a garment labelled with a single class keeps that label."""
    bones, weights = transfer_skin_weights(body, vertices, faces)
    mesh = MeshData(vertices=np.asarray(vertices, np.float32), faces=np.asarray(faces, np.int64),
                    normals=geometry.vertex_normals(vertices, faces).astype(np.float32),
                    labels=None, class_names=list(garment.mesh.class_names),
                    skin_bones=bones, skin_weights=weights)
    if garment.mesh.labels is not None and len(np.unique(garment.mesh.labels)) == 1:
        mesh.labels = np.full(len(vertices), garment.mesh.labels[0], garment.mesh.labels.dtype)
    mesh.validate(body.skeleton.bone_count)
    return replace(garment, mesh=mesh)

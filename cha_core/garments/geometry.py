"""Mesh utilities for garment templates: closest points, signed distance, level-set cuts,
boundary loops, smoothing and isotropic remeshing.

All arrays are numpy; vertices (N, 3) float64 metres, faces (M, 3) int64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymeshlab
from scipy import sparse
from scipy.spatial import cKDTree

_EPS = 1e-12


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) unit face normals (zero for degenerate faces)."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return normal / np.maximum(length, _EPS)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) area-weighted unit vertex normals."""
    tri = vertices[faces]
    weighted = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], weighted)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), _EPS)


def adjacency(vertex_count: int, faces: np.ndarray) -> sparse.csr_matrix:
    """(N, N) symmetric 0/1 vertex adjacency matrix."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    matrix = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(vertex_count, vertex_count))
    matrix.data[:] = 1.0
    return matrix


def smooth_field(values: np.ndarray, faces: np.ndarray, iterations: int, keep: float = 0.5) -> np.ndarray:
    """Laplacian smoothing of a per-vertex field (N,) or (N, C): x <- keep x + (1-keep) mean(nbrs)."""
    neighbours = adjacency(len(values), faces)
    degree = np.maximum(np.asarray(neighbours.sum(axis=1)).ravel(), 1.0)
    averaging = sparse.diags(1.0 / degree) @ neighbours
    result = values.astype(np.float64)
    for _ in range(iterations):
        result = keep * result + (1.0 - keep) * (averaging @ result)
    return result


def edges_with_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) and how many faces use each (E,)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return unique, counts


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Closed boundary loops as ordered vertex index arrays (follows the faces' winding)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges, counts = edges_with_counts(faces)
    boundary = {tuple(edge) for edge in edges[counts == 1]}
    successor = {}
    for start, end in directed:
        if (min(start, end), max(start, end)) in boundary:
            successor[int(start)] = int(end)
    loops, visited = [], set()
    for first in sorted(successor):
        if first in visited:
            continue
        loop, current = [], first
        while current not in visited:
            visited.add(current)
            loop.append(current)
            current = successor.get(current, first)
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the connected component with the most faces; drop unused vertices."""
    from scipy.sparse.csgraph import connected_components

    _, labels = connected_components(adjacency(len(vertices), faces), directed=False)
    face_labels = labels[faces[:, 0]]
    keep = faces[face_labels == np.bincount(face_labels).argmax()]
    return compact(vertices, keep)


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove vertices that no face references and reindex the faces."""
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def cut_by_level_set(vertices: np.ndarray, faces: np.ndarray, field: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of a triangle mesh where the per-vertex field is >= 0.

    The field is interpolated linearly along edges, so the cut follows its zero level set
    exactly (crossing faces are split into one or two triangles). Returns the new
    (vertices, faces); slivers along the cut are left for the remesher.
    """
    field = np.where(np.abs(field) < 1e-9, 1e-9, field)  # no vertex exactly on the level set
    inside = field > 0
    count_inside = inside[faces].sum(axis=1)
    kept = [faces[count_inside == 3]]
    crossing = faces[(count_inside == 1) | (count_inside == 2)]
    # One new vertex per crossing edge, shared between its two faces.
    edge_index: dict[tuple[int, int], int] = {}
    new_points = []

    def crossing_point(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in edge_index:
            t = field[a] / (field[a] - field[b])
            new_points.append(vertices[a] + t * (vertices[b] - vertices[a]))
            edge_index[key] = len(vertices) + len(new_points) - 1
        return edge_index[key]

    extra = []
    for face in crossing:
        flags = inside[face]
        # rotate so the odd-one-out vertex comes first, keeping the winding
        odd = int(np.flatnonzero(flags != (flags.sum() == 2))[0])
        a, b, c = (int(face[(odd + k) % 3]) for k in range(3))
        ab, ac = crossing_point(a, b), crossing_point(a, c)
        if inside[a]:      # one vertex inside: a small triangle
            extra.append((a, ab, ac))
        else:              # two inside: a quad (ab, b, c, ac)
            extra.append((ab, b, c))
            extra.append((ab, c, ac))
    all_vertices = np.concatenate([vertices, np.asarray(new_points).reshape(-1, 3)])
    all_faces = np.concatenate(kept + [np.asarray(extra, dtype=np.int64).reshape(-1, 3)])
    return compact(all_vertices, all_faces)


def isotropic_remesh(vertices: np.ndarray, faces: np.ndarray, edge_length: float,
                     iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Near-uniform triangles of the given edge length (MeshLab explicit isotropic remeshing)."""
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(vertices, np.float64),
                                   np.ascontiguousarray(faces, np.int32)))
    meshes.meshing_isotropic_explicit_remeshing(
        iterations=iterations, targetlen=pymeshlab.PureValue(edge_length), featuredeg=180.0,
        checksurfdist=False)
    meshes.meshing_remove_unreferenced_vertices()
    result = meshes.current_mesh()
    return result.vertex_matrix().astype(np.float64), result.face_matrix().astype(np.int64)


def relax(vertices: np.ndarray, faces: np.ndarray, iterations: int = 3, step: float = 0.5,
          guard_deg: float = 20.0) -> np.ndarray:
    """Tangential Laplacian relaxation: interior vertices move towards their neighbours' mean
    within their tangent plane, boundary vertices slide along the boundary (the chord of their
    two boundary neighbours) towards their midpoint. Evens out triangle shapes without moving
    the surface or the boundary curve much; sliding only along the chord keeps boundary 'ears'
    (a vertex with a single face) from being flattened into slivers. No step makes a face's
    minimum angle drop below guard_deg (degrees) where it was above."""
    vertices = vertices.astype(np.float64).copy()
    neighbours = adjacency(len(vertices), faces)
    degree = np.maximum(np.asarray(neighbours.sum(axis=1)).ravel(), 1.0)
    averaging = sparse.diags(1.0 / degree) @ neighbours
    loops = boundary_loops(faces)
    for _ in range(iterations):
        normals = vertex_normals(vertices, faces)
        move = averaging @ vertices - vertices
        move -= np.einsum("ij,ij->i", move, normals)[:, None] * normals
        for loop in loops:
            previous, following = vertices[np.roll(loop, 1)], vertices[np.roll(loop, -1)]
            chord = following - previous
            chord /= np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), _EPS)
            towards_mid = 0.5 * (previous + following) - vertices[loop]
            move[loop] = np.einsum("ij,ij->i", towards_mid, chord)[:, None] * chord
        proposed = vertices + step * move
        # a Laplacian step can squash a triangle next to an irregular vertex: keep the old
        # position of every vertex of a face that would get thinner than guard_deg
        before = _face_min_angles(vertices, faces)
        for _ in range(3):
            worse = _face_min_angles(proposed, faces) < np.minimum(before, guard_deg)
            if not worse.any():
                break
            reverted = np.unique(faces[worse])
            proposed[reverted] = vertices[reverted]
        vertices = proposed
    return vertices


def smooth_boundary(vertices: np.ndarray, faces: np.ndarray, iterations: int = 4, step: float = 0.5
                    ) -> np.ndarray:
    """Laplacian smoothing of the boundary curves only: each boundary vertex moves towards the
    midpoint of its two loop neighbours. Rounds off the notches a level-set cut makes where it
    crosses a crease of the surface (a hem over the gluteal cleft); interior vertices stay."""
    vertices = vertices.astype(np.float64).copy()
    loops = boundary_loops(faces)
    for _ in range(iterations):
        for loop in loops:
            midpoint = 0.5 * (vertices[np.roll(loop, 1)] + vertices[np.roll(loop, -1)])
            vertices[loop] += step * (midpoint - vertices[loop])
    return vertices


def spread_peaks(values: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """Non-negative per-vertex field (N,) grown into a smooth bump around each peak.

    Laplacian smoothing (as smooth_field, keep 0.5) that never drops below the input: peaks
    keep their value and their neighbourhood follows over about `iterations` rings, so a
    displacement of this magnitude moves whole patches instead of single vertices.
    """
    neighbours = adjacency(len(values), faces)
    degree = np.maximum(np.asarray(neighbours.sum(axis=1)).ravel(), 1.0)
    averaging = sparse.diags(1.0 / degree) @ neighbours
    floor = values.astype(np.float64)
    result = floor.copy()
    for _ in range(iterations):
        result = np.maximum(floor, 0.5 * result + 0.5 * (averaging @ result))
    return result


def collapse_short_edges(vertices: np.ndarray, faces: np.ndarray, min_length: float,
                         passes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Merge the two ends of edges shorter than min_length.

    Level-set cuts leave arbitrarily short segments on the boundary, and the remesher leaves
    an occasional needle triangle; both keep short edges. A boundary edge collapses to its
    midpoint when its ends share exactly one neighbour; an interior edge when its ends share
    exactly two (the link conditions that keep the mesh manifold), into the boundary end if
    one end is on the boundary (the boundary curve keeps its shape), never when both are.
    No other collapse of the same pass may touch either end's neighbourhood; up to `passes`
    passes while edges collapse.
    """
    for _ in range(passes):
        vertices = vertices.copy()
        edges, counts = edges_with_counts(faces)
        on_boundary = np.zeros(len(vertices), bool)
        on_boundary[edges[counts == 1].ravel()] = True
        length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
        neighbours = adjacency(len(vertices), faces).tolil().rows
        touched = np.zeros(len(vertices), bool)
        target = np.arange(len(vertices))
        for index in np.argsort(length):
            if length[index] >= min_length:
                break
            a, b = (int(x) for x in edges[index])
            if touched[a] or touched[b]:
                continue
            shared = len(set(neighbours[a]) & set(neighbours[b]))
            if counts[index] == 1:
                if shared != 1:
                    continue
                merged = 0.5 * (vertices[a] + vertices[b])
            else:
                if shared != 2 or (on_boundary[a] and on_boundary[b]):
                    continue
                if on_boundary[b]:
                    a, b = b, a
                merged = vertices[a] if on_boundary[a] else 0.5 * (vertices[a] + vertices[b])
            for vertex in (a, b, *neighbours[a], *neighbours[b]):
                touched[vertex] = True
            vertices[a] = merged
            target[b] = a
        if (target == np.arange(len(vertices))).all():
            break
        faces = target[faces]
        keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
        vertices, faces = compact(vertices, faces[keep])
    return vertices, faces


def flip_obtuse_edges(vertices: np.ndarray, faces: np.ndarray, max_angle_deg: float = 120.0,
                      passes: int = 2) -> np.ndarray:
    """Flip the interior edge opposite each angle above max_angle_deg when that raises the
    smaller of the two triangles' minimum angles and folds neither (Delaunay-style repair of
    the flat triangles a remesher leaves next to boundaries). Returns the new faces."""
    faces = faces.copy()
    for _ in range(passes):
        angles = corner_angles(vertices, faces)
        obtuse = np.flatnonzero(angles.max(axis=1) > max_angle_deg)
        if not len(obtuse):
            break
        directed = {}
        for index, face in enumerate(faces):
            for corner in range(3):
                directed[(int(face[corner]), int(face[(corner + 1) % 3]))] = index
        edges = {tuple(sorted(key)) for key in directed}
        locked = np.zeros(len(faces), bool)
        flipped = False
        for index in obtuse:
            corner = int(angles[index].argmax())
            c, a, b = (int(faces[index][(corner + k) % 3]) for k in range(3))
            other = directed.get((b, a))
            if other is None or locked[index] or locked[other]:
                continue
            d = next(int(x) for x in faces[other] if x != a and x != b)
            if tuple(sorted((c, d))) in edges:
                continue
            old = np.array([[a, b, c], faces[other]])
            new = np.array([[a, d, c], [d, b, c]])
            before = _face_min_angles(vertices, old).min()
            after = _face_min_angles(vertices, new).min()
            old_normal = face_normals(vertices, old).sum(axis=0)
            new_normals = face_normals(vertices, new)
            if after <= before or (new_normals @ old_normal).min() <= 0.5 * np.linalg.norm(old_normal):
                continue
            faces[index], faces[other] = new
            locked[[index, other]] = True
            edges.discard(tuple(sorted((a, b))))
            edges.add(tuple(sorted((c, d))))
            flipped = True
        if not flipped:
            break
    return faces


def corner_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) corner angles of each face in degrees (atan2 of |u x v| and u.v: exact near 0 and 180)."""
    tri = vertices[faces]
    angles = []
    for corner in range(3):
        u = tri[:, (corner + 1) % 3] - tri[:, corner]
        v = tri[:, (corner + 2) % 3] - tri[:, corner]
        angles.append(np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.einsum("ij,ij->i", u, v)))
    return np.degrees(np.stack(angles, axis=1))


def _face_min_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) smallest corner angle of each face, degrees."""
    return corner_angles(vertices, faces).min(axis=1)


def remove_boundary_slivers(vertices: np.ndarray, faces: np.ndarray, min_angle_deg: float = 10.0,
                            passes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Delete thin faces on the boundary (min angle below min_angle_deg).

    An 'ear' (two boundary edges) is always removed; a face with one boundary edge only when
    its third vertex is interior, so removing it keeps every vertex manifold (the boundary
    then runs around that vertex); faces sharing a vertex wait for the next pass. Repeats
    while faces are removed, at most `passes` times.
    """
    for _ in range(passes):
        edges, counts = edges_with_counts(faces)
        boundary_edges = edges[counts == 1]
        on_boundary = np.zeros(len(vertices), bool)
        on_boundary[boundary_edges.ravel()] = True
        key = boundary_edges[:, 0] * len(vertices) + boundary_edges[:, 1]
        boundary_count = np.zeros(len(faces), np.int64)
        opposite_interior = np.zeros(len(faces), bool)
        for corner in range(3):
            a, b = faces[:, corner], faces[:, (corner + 1) % 3]
            is_boundary = np.isin(np.minimum(a, b) * len(vertices) + np.maximum(a, b), key)
            boundary_count += is_boundary
            opposite_interior |= is_boundary & ~on_boundary[faces[:, (corner + 2) % 3]]
        thin = _face_min_angles(vertices, faces) < min_angle_deg
        candidates = np.flatnonzero(thin & ((boundary_count >= 2) | ((boundary_count == 1) & opposite_interior)))
        if not len(candidates):
            break
        # one removal per vertex and pass: neighbouring removals could leave a bow-tie vertex
        remove = np.zeros(len(faces), bool)
        touched = np.zeros(len(vertices), bool)
        for face in candidates:
            if not touched[faces[face]].any():
                remove[face] = True
                touched[faces[face]] = True
        vertices, faces = compact(vertices, faces[~remove])
    return vertices, faces


def closest_point_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on triangle (a, b, c) to each point (Ericson, Real-Time Collision Detection 5.1.5).

    Shapes: points, a, b, c (P, 3). Returns closest points (P, 3) and barycentrics (P, 3).
    """
    ab, ac, ap = b - a, c - a, points - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = points - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = points - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denominator = va + vb + vc
    v = vb / np.where(np.abs(denominator) < _EPS, _EPS, denominator)
    w = vc / np.where(np.abs(denominator) < _EPS, _EPS, denominator)
    bary = np.stack([1.0 - v - w, v, w], axis=1)

    def set_where(mask, values):
        bary[mask] = values[mask] if values.ndim == 2 else values

    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.where(np.abs(d1 - d3) < _EPS, _EPS, d1 - d3)
    set_where(edge_ab, np.stack([1 - t, t, np.zeros_like(t)], 1))
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.where(np.abs(d2 - d6) < _EPS, _EPS, d2 - d6)
    set_where(edge_ac, np.stack([1 - t, np.zeros_like(t), t], 1))
    edge_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t = (d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) < _EPS, _EPS, (d4 - d3) + (d5 - d6))
    set_where(edge_bc, np.stack([np.zeros_like(t), 1 - t, t], 1))
    set_where((d1 <= 0) & (d2 <= 0), np.array([1.0, 0.0, 0.0]))
    set_where((d3 >= 0) & (d4 <= d3), np.array([0.0, 1.0, 0.0]))
    set_where((d6 >= 0) & (d5 <= d6), np.array([0.0, 0.0, 1.0]))
    closest = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return closest, bary


@dataclass
class SurfaceQuery:
    """Nearest-surface queries against a fixed triangle mesh.

    Candidate faces come from a KD-tree over face centroids (the `candidates` nearest);
    the exact closest point is taken among them. The sign uses the barycentric blend of
    vertex normals at the closest point (positive outside for outward-wound meshes).
    """

    vertices: np.ndarray
    faces: np.ndarray
    candidates: int = 24

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, np.float64)
        self.faces = np.asarray(self.faces, np.int64)
        self._tree = cKDTree(self.vertices[self.faces].mean(axis=1))
        self._normals = vertex_normals(self.vertices, self.faces)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For points (P, 3): signed distance (P,), closest point (P, 3), face index (P,),
        barycentrics (P, 3)."""
        points = np.asarray(points, np.float64)
        count = min(self.candidates, len(self.faces))
        _, candidate = self._tree.query(points, k=count)
        candidate = candidate.reshape(len(points), count)
        flat = candidate.ravel()
        repeated = np.repeat(points, count, axis=0)
        tri = self.vertices[self.faces[flat]]
        closest, bary = closest_point_on_triangles(repeated, tri[:, 0], tri[:, 1], tri[:, 2])
        distance = np.linalg.norm(repeated - closest, axis=1).reshape(len(points), count)
        best = distance.argmin(axis=1)
        rows = np.arange(len(points))
        pick = rows * count + best
        face = candidate[rows, best]
        closest, bary = closest[pick], bary[pick]
        normal = np.einsum("pk,pkj->pj", bary, self._normals[self.faces[face]])
        sign = np.where(np.einsum("ij,ij->i", points - closest, normal) < 0, -1.0, 1.0)
        return sign * distance[rows, best], closest, face, bary

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        return self.nearest(points)[0]

    def normal_at(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        normal = np.einsum("pk,pkj->pj", bary, self._normals[self.faces[face]])
        return normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), _EPS)


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Min area, min angle (degrees) and edge-length spread of a triangle mesh."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    edges, _ = edges_with_counts(faces)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return {"min_area": float(area.min()), "min_angle_deg": float(corner_angles(vertices, faces).min()),
            "edge_mean": float(length.mean()), "edge_cv": float(length.std() / max(length.mean(), _EPS))}

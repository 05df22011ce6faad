"""Clothing editing on canonical avatars (CHA Fig. 10): virtual try-on, resizing, material change.

Every edit is a pure function: it returns a new Avatar (the inputs are not modified) whose
`version` is one above the edited avatar's, so the dynamics node (which keys its state on
avatar id + version) restarts the garments from the new rest shapes without retraining.

- `swap_garment` (try-on): a garment of avatar A is carried onto avatar B through the two
  canonical bodies. Each garment vertex is written in the local frame (interpolated normal,
  face-edge tangent) of its nearest point on A's body; the same face and barycentrics on B's
  body give the anchor and frame it is rebuilt in (both bodies must share the body model's
  topology, as every anny body does); the displacement is smoothed over the garment and the
  triangles relaxed. Distances to the body (the ease) are kept in metres, so the garment fits
  B as it fitted A. The result is re-skinned from B's body, pushed out of B's
  body (and outside inner garments) and replaces B's garment of the same class (upper, lower;
  a dress replaces both) or is added; the garments stay ordered inner layer first.
- `resize_garment`: `looser_m` moves the cloth along the body normal (metres; negative is
  tighter, never closer than the clearance), `longer_m` extends the hem along the garment's
  hem direction by new rings of triangles so the hem drops that much along the body's vertical
  axis (metres; negative trims the garment with a horizontal cut, clean boundary, manifold).
- `change_material`: a MATERIAL_PRESETS name and/or explicit parameters, validated against the
  HOOD ranges (cha_core.garments.HOOD_RANGES).

After each geometric edit the edited garment and every garment worn over it are pushed out to
the clearance MIN_CLEARANCE_M (4 mm) from the body and LAYER_GAP_M (4 mm) from inner layers,
as the garment templates are built.
"""
from __future__ import annotations

import copy
from dataclasses import fields, replace

import numpy as np

from cha_core.avatar.model import Avatar
from cha_core.data.subjects import GARMENT_CLASS
from cha_core.garments import MATERIAL_PRESETS, GarmentBody, Material
from cha_core.garments import geometry
from cha_core.garments.templates import push_out_of_body, reskin_garment

MATERIAL_PARAMETERS = tuple(f.name for f in fields(Material) if f.name != "name")
"""Material fields that change_material accepts: density kg/m^2, lame_mu Pa, lame_lambda Pa,
bending_stiffness N m, thickness m."""

HEM_BAND_M = 0.08
"""Boundary loops whose mean height lies within this of the lowest loop's are hems (both legs)."""
MAX_RESIZE_M = 0.3
"""Largest |looser_m| and |longer_m| resize_garment accepts (m)."""


def find_garment(avatar: Avatar, garment: str) -> int:
    """Index of the garment named `garment`, or of the only garment of that type.

    Raises ValueError listing the avatar's garments when there is no (unique) match.
    """
    names = [g.name for g in avatar.garments]
    if garment in names:
        return names.index(garment)
    typed = [index for index, g in enumerate(avatar.garments) if g.garment_type == garment]
    if len(typed) == 1:
        return typed[0]
    what = "several garments of type" if typed else "no garment"
    raise ValueError(f"avatar {avatar.avatar_id!r} has {what} {garment!r}; its garments are "
                     f"{[f'{g.name} ({g.garment_type})' for g in avatar.garments] or 'none'}")


def _edited_copy(avatar: Avatar) -> Avatar:
    avatar.validate()
    edited = copy.deepcopy(avatar)
    edited.version = int(avatar.version) + 1
    return edited


def _conflicts(new_type: str, old_type: str) -> bool:
    """Whether a swapped-in garment replaces a worn one: same class, or either is a dress."""
    new, old = GARMENT_CLASS.get(new_type), GARMENT_CLASS.get(old_type)
    return new is not None and old is not None and (new == old or "dress" in (new, old))


def _check_finite(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def _surface_frames(query: geometry.SurfaceQuery, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(P, 3, 3) orthonormal frames (rows: tangent, bitangent, normal) at surface points given by
    face (P,) and barycentrics (P, 3): the interpolated vertex normal and the face's first edge."""
    normal = query.normal_at(face, bary)
    corners = query.vertices[query.faces[face]]
    tangent = corners[:, 1] - corners[:, 0]
    tangent -= np.einsum("ij,ij->i", tangent, normal)[:, None] * normal
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return np.stack([tangent, np.cross(normal, tangent), normal], axis=1)


def transfer_positions(points: np.ndarray, source: GarmentBody, target: GarmentBody) -> np.ndarray:
    """Carry points (P, 3) near the source body to the target body (same mesh topology).

    Each point keeps its coordinates in the local frame of its nearest source-surface point;
    the frame is rebuilt at the same face and barycentrics on the target. Returns (P, 3) float64.
    """
    if not np.array_equal(source.faces, target.faces):
        raise ValueError(f"the two avatars' bodies have different meshes ({len(source.vertices)} vs "
                         f"{len(target.vertices)} vertices): try-on needs one body model's topology")
    points = np.asarray(points, np.float64)
    _, closest, face, bary = source.query.nearest(points)
    local = np.einsum("pij,pj->pi", _surface_frames(source.query, face, bary), points - closest)
    anchor = np.einsum("pk,pkj->pj", bary, target.vertices[target.faces[face]])
    return anchor + np.einsum("pij,pi->pj", _surface_frames(target.query, face, bary), local)


def _settle(avatar: Avatar, body: GarmentBody, edited: int, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Put the edited garment's new surface on the avatar (clear of the body and inner layers),
    then push every garment worn over it back outside its inner layers."""
    garments = avatar.garments
    layer = garments[edited].layer
    inner = [g for index, g in enumerate(garments) if g.layer < layer and index != edited]
    garments[edited] = reskin_garment(garments[edited], body, push_out_of_body(body, vertices, faces, inner), faces)
    for index, garment in enumerate(garments):
        if garment.layer > layer:
            below = [g for g in garments if g.layer < garment.layer]
            moved = push_out_of_body(body, garment.mesh.vertices, garment.mesh.faces, below)
            garments[index] = reskin_garment(garment, body, moved, garment.mesh.faces)
    avatar.garments = sorted(garments, key=lambda g: g.layer)
    avatar.validate()


def swap_garment(source: Avatar, garment: str, target: Avatar, name: str | None = None,
                 smoothing_iterations: int = 10) -> Avatar:
    """Virtual try-on: avatar `target` wearing `source`'s garment (name or unique type).

    The garment replaces target's garments of the same class (upper/lower; a dress replaces
    both, and is replaced by either) or is added. `name` renames it (default: its name, made
    unique). smoothing_iterations: Laplacian smoothing passes over the garment of the
    displacement transfer_positions gives (0 = none). Cloth far from the body (a skirt between
    the legs) has nearest points on different limbs, and very different bodies stretch the
    triangles unevenly; smoothing the displacement (about one ring per pass) and a tangential
    relaxation keep the triangles well shaped (on a small-to-large swap the minimum angle stays
    above half the source's). Returns a new Avatar with target's id and version + 1.
    """
    source.validate()
    if not 0 <= smoothing_iterations <= 100:
        raise ValueError(f"smoothing_iterations must lie in [0, 100], got {smoothing_iterations}")
    worn = source.garments[find_garment(source, garment)]
    result = _edited_copy(target)
    source_body, target_body = GarmentBody.from_avatar(source), GarmentBody.from_avatar(result)
    rest = worn.mesh.vertices.astype(np.float64)
    displacement = transfer_positions(rest, source_body, target_body) - rest
    if smoothing_iterations:
        displacement = geometry.smooth_field(displacement, worn.mesh.faces, iterations=smoothing_iterations)
    vertices = geometry.relax(rest + displacement, worn.mesh.faces)
    kept = [g for g in result.garments if not _conflicts(worn.garment_type, g.garment_type)]
    new_name = name or worn.name
    taken = {g.name for g in kept}
    suffix = 1
    while new_name in taken:
        new_name, suffix = f"{name or worn.name}-{suffix}", suffix + 1
    result.garments = kept + [replace(copy.deepcopy(worn), name=new_name)]
    _settle(result, target_body, len(kept), vertices, worn.mesh.faces)
    return result


def _boundary_heights(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray
                      ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """(hem loops, other loops, vertex heights along the body's up axis)."""
    height = (vertices - body.centre) @ body.up
    loops = geometry.boundary_loops(faces)
    if not loops:
        raise ValueError("the garment has no boundary: no hem to lengthen or shorten")
    means = np.array([height[loop].mean() for loop in loops])
    is_hem = means < means.min() + HEM_BAND_M
    return ([loop for loop, hem in zip(loops, is_hem) if hem],
            [loop for loop, hem in zip(loops, is_hem) if not hem], height)


def hem_height(avatar: Avatar, garment: str) -> float:
    """Mean height (m, along the body's up axis from the hip centre) of the garment's hem loops."""
    mesh = avatar.garments[find_garment(avatar, garment)].mesh
    body = GarmentBody.from_avatar(avatar)
    hems, _, height = _boundary_heights(body, mesh.vertices.astype(np.float64), mesh.faces)
    return float(np.mean(np.concatenate([height[loop] for loop in hems])))


def _lengthen(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray, length: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Extend every hem loop by rings of new triangles until it lies `length` m lower."""
    hems, _, height = _boundary_heights(body, vertices, faces)
    floor = float(body.height.min()) + 0.02
    lowest = min(float(height[loop].min()) for loop in hems)
    if lowest - length < floor:
        raise ValueError(f"longer by {length} m puts the hem {lowest - length - floor + 0.02:+.3f} m from the "
                         f"soles (at most {max(lowest - floor, 0.0):.3f} m longer)")
    neighbours = geometry.adjacency(len(vertices), faces)
    new_vertices, new_faces = [vertices], [faces]
    count = len(vertices)
    for loop in hems:
        on_loop = np.zeros(len(vertices), bool)
        on_loop[loop] = True
        inside = np.unique(neighbours[loop].indices)
        inside = inside[~on_loop[inside]]
        direction = vertices[loop].mean(axis=0) - vertices[inside].mean(axis=0) if len(inside) else -body.up
        direction /= max(np.linalg.norm(direction), 1e-12)
        if direction @ body.up > -0.5:  # a hem that does not point down: extend straight down
            direction = -body.up
        edge = np.linalg.norm(vertices[loop] - vertices[np.roll(loop, 1)], axis=1).mean()
        rings = max(1, int(np.ceil(length / max(edge, 1e-4))))
        step = direction * (length / rings) / -(direction @ body.up)
        loop_edges = np.stack([loop, np.roll(loop, -1)], axis=1)  # boundary_loops follows the winding
        previous = np.arange(len(vertices))
        for ring in range(1, rings + 1):
            current = np.full(len(vertices), -1, np.int64)
            current[loop] = count + np.arange(len(loop))
            new_vertices.append(vertices[loop] + ring * step)
            count += len(loop)
            u, v = previous[loop_edges[:, 0]], previous[loop_edges[:, 1]]
            u2, v2 = current[loop_edges[:, 0]], current[loop_edges[:, 1]]
            # a boundary edge u->v lies in its face in that direction: the new faces run v->u
            new_faces += [np.stack([v, u, u2], axis=1), np.stack([v, u2, v2], axis=1)]
            previous = np.where(current >= 0, current, previous)
    return np.concatenate(new_vertices), np.concatenate(new_faces)


def _shorten(body: GarmentBody, vertices: np.ndarray, faces: np.ndarray, length: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Cut the garment along the horizontal plane `length` m above the mean hem height."""
    hems, others, height = _boundary_heights(body, vertices, faces)
    hem_level = float(np.mean(np.concatenate([height[loop] for loop in hems])))
    ceiling = min([float(height[loop].min()) for loop in others] + [float(height.max())]) - 0.03
    if hem_level + length > ceiling:
        raise ValueError(f"shorter by {length} m cuts past the garment's other openings or top "
                         f"(at most {max(ceiling - hem_level, 0.0):.3f} m shorter)")
    edge = float(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1).mean())
    vertices, faces = geometry.cut_by_level_set(vertices, faces, height - (hem_level + length))
    vertices, faces = geometry.largest_component(vertices, faces)
    vertices, faces = geometry.collapse_short_edges(vertices, faces, 0.4 * edge)
    vertices, faces = geometry.remove_boundary_slivers(vertices, faces)
    return geometry.compact(vertices, faces)


def resize_garment(avatar: Avatar, garment: str, looser_m: float = 0.0, longer_m: float = 0.0) -> Avatar:
    """Resize one garment of the avatar.

    Args:
        looser_m: metres the cloth moves away from the body along the (smoothed) body normal;
            negative is tighter, down to the clearance MIN_CLEARANCE_M. |looser_m| <= 0.3.
        longer_m: metres the hem moves down along the body's vertical axis (new rows of triangles
            along the hem direction); negative trims the garment by a horizontal cut that high
            above the hem. |longer_m| <= 0.3; limited by the soles and the garment's other openings.
    Returns:
        A new Avatar (version + 1); raises ValueError for bad amounts or names.
    """
    looser_m, longer_m = _check_finite("looser_m", looser_m), _check_finite("longer_m", longer_m)
    for knob, value in (("looser_m", looser_m), ("longer_m", longer_m)):
        if abs(value) > MAX_RESIZE_M:
            raise ValueError(f"{knob} must lie in [-{MAX_RESIZE_M}, {MAX_RESIZE_M}] m, got {value}")
    result = _edited_copy(avatar)
    index = find_garment(result, garment)
    body = GarmentBody.from_avatar(result)
    mesh = result.garments[index].mesh
    vertices, faces = mesh.vertices.astype(np.float64), mesh.faces.astype(np.int64)
    if looser_m != 0.0:
        _, _, face, bary = body.query.nearest(vertices)
        direction = geometry.smooth_field(body.query.normal_at(face, bary), faces, iterations=4)
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        vertices = vertices + looser_m * direction
    if longer_m > 0.0:
        vertices, faces = _lengthen(body, vertices, faces, longer_m)
    elif longer_m < 0.0:
        vertices, faces = _shorten(body, vertices, faces, -longer_m)
    _settle(result, body, index, vertices, faces)
    return result


def change_material(avatar: Avatar, garment: str, preset: str | None = None, **parameters: float) -> Avatar:
    """The avatar with one garment's cloth material replaced.

    Args:
        preset: a MATERIAL_PRESETS name (jersey, cotton, denim, silk) to start from; None keeps
            the garment's current material as the base.
        parameters: explicit values overriding the base (MATERIAL_PARAMETERS: density kg/m^2,
            lame_mu Pa, lame_lambda Pa, bending_stiffness N m, thickness m).
    Raises ValueError for an unknown preset or parameter, or a value outside the HOOD ranges.
    """
    unknown = sorted(set(parameters) - set(MATERIAL_PARAMETERS))
    if unknown:
        raise ValueError(f"unknown material parameter(s) {unknown}; known are {list(MATERIAL_PARAMETERS)}")
    if preset is None and not parameters:
        raise ValueError("change_material needs a preset or parameters")
    if preset is not None and preset not in MATERIAL_PRESETS:
        raise ValueError(f"unknown material preset {preset!r}; presets are {sorted(MATERIAL_PRESETS)}")
    values = {key: _check_finite(key, value) for key, value in parameters.items()}
    result = _edited_copy(avatar)
    index = find_garment(result, garment)
    base = MATERIAL_PRESETS[preset] if preset is not None else result.garments[index].material()
    material = replace(base, name="custom" if values else base.name, **values)
    material.validate()
    result.garments[index] = replace(result.garments[index], material_preset=material.name,
                                     **{key: getattr(material, key) for key in MATERIAL_PARAMETERS})
    return result


def describe_garments(avatar: Avatar) -> list[dict]:
    """Per garment: name, type, layer, vertex/face counts, material and fit (body distance in m:
    mean and min; hem height in m along the body's up axis from the hip centre)."""
    body = GarmentBody.from_avatar(avatar)
    rows = []
    for garment in avatar.garments:
        vertices = garment.mesh.vertices.astype(np.float64)
        distance = body.query.signed_distance(vertices)
        hems, _, height = _boundary_heights(body, vertices, garment.mesh.faces)
        rows.append({"name": garment.name, "type": garment.garment_type, "layer": garment.layer,
                     "vertices": len(vertices), "faces": len(garment.mesh.faces),
                     "material": garment.material_preset,
                     **{key: getattr(garment, key) for key in MATERIAL_PARAMETERS},
                     "mean_body_distance_m": float(distance.mean()), "min_body_distance_m": float(distance.min()),
                     "hem_height_m": float(np.mean(np.concatenate([height[loop] for loop in hems])))})
    return rows


EDIT_OPS = {"swap": {"garment", "from", "name"}, "resize": {"garment", "looser_m", "longer_m"},
            "material": {"garment", "preset"} | set(MATERIAL_PARAMETERS)}
"""Edit commands apply_edit accepts: op name -> allowed keys (besides "op")."""


def apply_edit(avatar: Avatar, command: dict, load_source=None) -> Avatar:
    """Apply one edit command (a dict, e.g. parsed from JSON) to the avatar.

    Commands: {"op": "material", "garment": G, "preset": P, <material parameters>...};
    {"op": "resize", "garment": G, "looser_m": m, "longer_m": m};
    {"op": "swap", "garment": G, "from": PATH, "name": N?} puts garment G of the avatar saved at
    PATH onto `avatar` (load_source(PATH) -> Avatar reads it; default cha_core.avatar.load_avatar).
    Raises ValueError naming what is wrong with the command.
    """
    if not isinstance(command, dict):
        raise ValueError(f"an edit command is a mapping with an 'op', got {type(command).__name__}")
    op = command.get("op")
    if op not in EDIT_OPS:
        raise ValueError(f"unknown edit op {op!r}; ops are {sorted(EDIT_OPS)}")
    arguments = {key: value for key, value in command.items() if key != "op"}
    unknown = sorted(set(arguments) - EDIT_OPS[op])
    if unknown:
        raise ValueError(f"edit op {op!r} does not take {unknown}; it takes {sorted(EDIT_OPS[op])}")
    garment = arguments.pop("garment", None)
    if not isinstance(garment, str) or not garment:
        raise ValueError(f"edit op {op!r} needs a 'garment' name")
    numbers = {key: value for key, value in arguments.items() if key not in ("from", "name", "preset")}
    for key, value in numbers.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{key} must be a number, got {value!r}")
    if op == "material":
        return change_material(avatar, garment, arguments.pop("preset", None), **numbers)
    if op == "resize":
        return resize_garment(avatar, garment, **numbers)
    path = arguments.get("from")
    if not isinstance(path, str) or not path:
        raise ValueError("edit op 'swap' needs 'from': the avatar file to take the garment from")
    if load_source is None:
        from cha_core.avatar.model import load_avatar as load_source
    name = arguments.get("name")
    if name is not None and (not isinstance(name, str) or not name):
        raise ValueError(f"'name' must be a non-empty string, got {name!r}")
    return swap_garment(load_source(path), garment, avatar, name=name)

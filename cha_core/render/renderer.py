"""Rasteriser for clothed-body scenes: moderngl on a headless EGL context (Mesa llvmpipe on CPU).

One draw pass writes every channel into three render targets: shaded RGB; camera-frame
normal; depth, class label, mesh index + 1 and triangle index + 1 (float32, exact integers
below 2^24). Per-vertex visibility then
compares each vertex with the depth and mesh-index buffers.

Conventions (see camera.py): image row j is pixel v = j; normals are unit vectors in the
camera frame (x right, y down, z forward), turned towards the camera on back faces (two-
sided: cloth shows its inside); depth is camera-frame z in metres, 0 on background pixels;
labels are SEMANTIC_CLASSES ids, 0 on background.
"""
from __future__ import annotations

from dataclasses import dataclass

import moderngl
import numpy as np

from cha_core.render.appearance import Appearance
from cha_core.render.camera import PINHOLE, Camera
from cha_core.render.scene import SEMANTIC_CLASSES, Mesh, vertex_normals

CHANNELS: tuple[str, ...] = ("rgb", "normal", "depth", "labels", "ids", "visibility")
"""What render() can return; ``ids`` are mesh_ids and face_ids, ``labels`` include mask."""

_CLASS_COUNT = len(SEMANTIC_CLASSES)
_FLOATS_PER_VERTEX = 13  # position 3, normal 3, colour 3, texcoord 3, label 1

_MESH_VERTEX_SHADER = """
#version 450
uniform mat3 u_rotation;
uniform vec3 u_translation;
uniform mat4 u_projection;
in vec3 in_position;
in vec3 in_normal;
in vec3 in_color;
in vec3 in_texcoord;
in float in_label;
out vec3 v_camera_position;
out vec3 v_normal;
out vec3 v_color;
out vec3 v_texcoord;
flat out int v_label;
void main() {
    vec3 camera_position = u_rotation * in_position + u_translation;
    v_camera_position = camera_position;
    v_normal = u_rotation * in_normal;
    v_color = in_color;
    v_texcoord = in_texcoord;
    v_label = int(in_label + 0.5);
    gl_Position = u_projection * vec4(camera_position, 1.0);
}
"""

_NOISE_GLSL = """
float hash31(vec3 p) {
    uvec3 q = uvec3(ivec3(floor(p)) + ivec3(1 << 20));
    uint h = q.x * 1597334677u ^ q.y * 3812015801u ^ q.z * 2912667907u;
    h = (h ^ (h >> 16)) * 2246822519u;
    h ^= h >> 13;
    return float(h & 0x00ffffffu) / 16777215.0;
}
float value_noise(vec3 p) {
    vec3 cell = floor(p);
    vec3 f = fract(p);
    vec3 w = f * f * (3.0 - 2.0 * f);
    float n000 = hash31(cell), n100 = hash31(cell + vec3(1, 0, 0));
    float n010 = hash31(cell + vec3(0, 1, 0)), n110 = hash31(cell + vec3(1, 1, 0));
    float n001 = hash31(cell + vec3(0, 0, 1)), n101 = hash31(cell + vec3(1, 0, 1));
    float n011 = hash31(cell + vec3(0, 1, 1)), n111 = hash31(cell + vec3(1, 1, 1));
    return mix(mix(mix(n000, n100, w.x), mix(n010, n110, w.x), w.y),
               mix(mix(n001, n101, w.x), mix(n011, n111, w.x), w.y), w.z);
}
"""

_MESH_FRAGMENT_SHADER = """
#version 450
#define CLASS_COUNT %d
uniform vec3 u_base_color[CLASS_COUNT];
uniform vec3 u_pattern_color[CLASS_COUNT];
uniform int u_pattern[CLASS_COUNT];
uniform float u_pattern_frequency[CLASS_COUNT];
uniform vec3 u_pattern_direction[CLASS_COUNT];
uniform bool u_vertex_colors;
uniform bool u_orthographic;
uniform vec3 u_light_direction;
uniform float u_light_intensity;
uniform float u_ambient;
uniform float u_specular;
uniform float u_shininess;
uniform float u_mesh_index;
in vec3 v_camera_position;
in vec3 v_normal;
in vec3 v_color;
in vec3 v_texcoord;
flat in int v_label;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec4 out_normal;
layout(location = 2) out vec4 out_data;
%s
float pattern_mask(int label) {
    int pattern = u_pattern[label];
    vec3 p = v_texcoord * u_pattern_frequency[label];
    if (pattern == 1) return step(0.5, fract(dot(p, u_pattern_direction[label])));
    if (pattern == 2) return mod(floor(p.x) + floor(p.y) + floor(p.z), 2.0);
    if (pattern == 3) return 0.65 * value_noise(p) + 0.35 * value_noise(2.7 * p + 11.0);
    return 0.0;
}
void main() {
    int label = clamp(v_label, 0, CLASS_COUNT - 1);
    float normal_length = length(v_normal);
    vec3 normal = normal_length > 1e-12 ? v_normal / normal_length : vec3(0.0, 0.0, -1.0);
    if (!gl_FrontFacing) normal = -normal;
    vec3 base = u_vertex_colors ? v_color : u_base_color[label];
    vec3 albedo = mix(base, u_pattern_color[label], pattern_mask(label));
    vec3 to_light = normalize(u_light_direction);
    vec3 to_eye = u_orthographic ? vec3(0.0, 0.0, -1.0) : -normalize(v_camera_position);
    float diffuse = max(dot(normal, to_light), 0.0);
    float specular = diffuse > 0.0 ? pow(max(dot(normal, normalize(to_light + to_eye)), 0.0), u_shininess) : 0.0;
    vec3 shaded = albedo * (u_ambient + u_light_intensity * diffuse) + u_specular * u_light_intensity * specular;
    out_color = vec4(clamp(shaded, 0.0, 1.0), 1.0);
    out_normal = vec4(normal, 0.0);
    out_data = vec4(v_camera_position.z, float(label), u_mesh_index + 1.0, float(gl_PrimitiveID + 1));
}
""" % (_CLASS_COUNT, _NOISE_GLSL)

_BACKGROUND_VERTEX_SHADER = """
#version 450
out vec2 v_ndc;
void main() {
    vec2 corner = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    v_ndc = corner * 2.0 - 1.0;
    gl_Position = vec4(v_ndc, 0.0, 1.0);
}
"""

_BACKGROUND_FRAGMENT_SHADER = """
#version 450
uniform vec3 u_top_color;
uniform vec3 u_bottom_color;
uniform float u_noise_amplitude;
uniform float u_noise_frequency;
uniform vec2 u_noise_offset;
uniform vec2 u_aspect;
in vec2 v_ndc;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec4 out_normal;
layout(location = 2) out vec4 out_data;
%s
void main() {
    float down = 0.5 * (v_ndc.y + 1.0);
    vec3 color = mix(u_top_color, u_bottom_color, down);
    vec2 p = (0.5 * (v_ndc + 1.0)) * u_aspect * u_noise_frequency + u_noise_offset;
    if (u_noise_amplitude > 0.0) color += u_noise_amplitude * (value_noise(vec3(p, 0.5)) - 0.5);
    out_color = vec4(clamp(color, 0.0, 1.0), 1.0);
    out_normal = vec4(0.0);
    out_data = vec4(0.0);
}
""" % _NOISE_GLSL


@dataclass
class RenderOutput:
    """Channels of one rendered frame (H, W image rows top to bottom).

    rgb (H, W, 3) uint8; normal (H, W, 3) float32 camera-frame unit normals, (0, 0, 0) on
    background; depth (H, W) float32 camera z in metres, 0 on background; labels (H, W) uint8
    SEMANTIC_CLASSES ids; mask (H, W) bool (labels > 0, i.e. any mesh); mesh_ids (H, W) int32
    index into the mesh list, -1 on background; face_ids (H, W) int32 triangle index within
    that mesh, -1 on background; visibility: one (N_i,) bool array per mesh. A channel not
    requested is None.
    """

    rgb: np.ndarray | None = None
    normal: np.ndarray | None = None
    depth: np.ndarray | None = None
    labels: np.ndarray | None = None
    mask: np.ndarray | None = None
    mesh_ids: np.ndarray | None = None
    face_ids: np.ndarray | None = None
    visibility: list[np.ndarray] | None = None


def normal_to_color(normal: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Normal map (H, W, 3) in [-1, 1] -> uint8 colour image (n + 1) / 2 * 255.

    Pixels outside mask (H, W) bool, if given, become black.
    """
    if normal.ndim != 3 or normal.shape[2] != 3:
        raise ValueError(f"normal must be (H, W, 3), got {normal.shape}")
    color = np.clip((normal + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)
    if mask is not None:
        color[~mask] = 0
    return color


def vertex_visibility(vertices: np.ndarray, faces: np.ndarray, mesh_index: int, camera: Camera,
                      depth: np.ndarray, mesh_ids: np.ndarray, face_ids: np.ndarray,
                      tolerance: float = 0.01) -> np.ndarray:
    """Which vertices of one mesh the camera sees.

    A vertex is visible when (a) one of the 2x2 pixels around its projection shows the same
    mesh at a depth no nearer than the vertex's own depth minus ``tolerance`` (metres), or
    (b) a triangle it belongs to covers some pixel. (a) catches vertices whose triangles are
    smaller than a pixel; (b) catches vertices near the silhouette, where the surface depth
    changes by more than the tolerance within a pixel. Requiring the same mesh makes a body
    vertex under a garment occluded even when the garment is within tolerance.

    Args:
        vertices: (N, 3) world positions.
        faces: (M, 3) triangle vertex indices.
        mesh_index: index of this mesh in the rendered list.
        camera: the camera the buffers were rendered with.
        depth: (H, W) float32 depth buffer (0 on background).
        mesh_ids: (H, W) int32 mesh index buffer (-1 on background).
        face_ids: (H, W) int32 triangle index buffer (-1 on background).
        tolerance: metres.
    Returns:
        (N,) bool.
    """
    height, width = depth.shape
    if mesh_ids.shape != depth.shape or face_ids.shape != depth.shape:
        raise ValueError(f"depth {depth.shape}, mesh_ids {mesh_ids.shape} and face_ids "
                         f"{face_ids.shape} must have one shape")
    pixels, vertex_depth = camera.project(vertices)
    finite = np.all(np.isfinite(pixels), axis=1)
    pixels = np.where(finite[:, None], pixels, -10.0)
    left = np.floor(pixels[:, 0]).astype(np.int64)
    top = np.floor(pixels[:, 1]).astype(np.int64)
    visible = np.zeros(len(vertices), dtype=bool)
    in_range = finite & (vertex_depth > camera.near) & (vertex_depth < camera.far)
    for dx in (0, 1):
        for dy in (0, 1):
            column, row = left + dx, top + dy
            inside = in_range & (column >= 0) & (column < width) & (row >= 0) & (row < height)
            column_in, row_in = np.where(inside, column, 0), np.where(inside, row, 0)
            same_mesh = mesh_ids[row_in, column_in] == mesh_index
            unoccluded = depth[row_in, column_in] >= vertex_depth - tolerance
            visible |= inside & same_mesh & unoccluded
    faces = np.asarray(faces)
    face_seen = np.zeros(len(faces), dtype=bool)
    face_seen[face_ids[mesh_ids == mesh_index]] = True
    visible[faces[face_seen].ravel()] = True
    return visible


class Renderer:
    """Headless renderer owning one EGL OpenGL context, reused across frames.

    Example:
        renderer = Renderer()
        output = renderer.render([Mesh(vertices, faces, labels=1)], orbit_camera((0, 1, 0), 0.0, 3.0))
    """

    def __init__(self, backend: str = "egl") -> None:
        self.ctx = moderngl.create_standalone_context(backend=backend, require=450)
        self.mesh_program = self.ctx.program(vertex_shader=_MESH_VERTEX_SHADER,
                                             fragment_shader=_MESH_FRAGMENT_SHADER)
        self.background_program = self.ctx.program(vertex_shader=_BACKGROUND_VERTEX_SHADER,
                                                   fragment_shader=_BACKGROUND_FRAGMENT_SHADER)
        self.background_vao = self.ctx.vertex_array(self.background_program, [])
        self._targets: dict[tuple[int, int], moderngl.Framebuffer] = {}
        self._slots: list[tuple[moderngl.Buffer, moderngl.Buffer, moderngl.VertexArray]] = []

    def release(self) -> None:
        """Free the GL objects and the context."""
        self.ctx.release()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()

    def _framebuffer(self, width: int, height: int) -> moderngl.Framebuffer:
        key = (width, height)
        if key not in self._targets:
            size = (width, height)
            self._targets[key] = self.ctx.framebuffer(
                color_attachments=[self.ctx.texture(size, 4, dtype="f1"),
                                   self.ctx.texture(size, 4, dtype="f4"),
                                   self.ctx.texture(size, 4, dtype="f4")],
                depth_attachment=self.ctx.depth_renderbuffer(size))
        return self._targets[key]

    def _upload(self, slot: int, vertex_data: np.ndarray, faces: np.ndarray) -> moderngl.VertexArray:
        vertex_bytes, index_bytes = vertex_data.nbytes, faces.nbytes
        if slot < len(self._slots):
            vbo, ibo, vao = self._slots[slot]
            if vbo.size >= vertex_bytes and ibo.size >= index_bytes:
                vbo.write(vertex_data)
                ibo.write(faces)
                return vao
            vao.release()
            vbo.release()
            ibo.release()
        # Room to grow so that slightly larger meshes next frame reuse the buffers.
        vbo = self.ctx.buffer(reserve=int(vertex_bytes * 1.25) + 64)
        ibo = self.ctx.buffer(reserve=int(index_bytes * 1.25) + 64)
        vbo.write(vertex_data)
        ibo.write(faces)
        vao = self.ctx.vertex_array(
            self.mesh_program,
            [(vbo, "3f 3f 3f 3f 1f", "in_position", "in_normal", "in_color", "in_texcoord", "in_label")],
            index_buffer=ibo, index_element_size=4)
        if slot < len(self._slots):
            self._slots[slot] = (vbo, ibo, vao)
        else:
            self._slots.append((vbo, ibo, vao))
        return vao

    @staticmethod
    def _vertex_data(mesh: Mesh) -> np.ndarray:
        vertices = np.asarray(mesh.vertices, dtype=np.float32)
        count = len(vertices)
        data = np.empty((count, _FLOATS_PER_VERTEX), dtype=np.float32)
        data[:, 0:3] = vertices
        data[:, 3:6] = vertex_normals(vertices, np.asarray(mesh.faces)) if mesh.normals is None else mesh.normals
        data[:, 6:9] = 0.0 if mesh.colors is None else mesh.colors
        if mesh.texcoords is None:
            data[:, 9:12] = vertices
        else:
            texcoords = np.asarray(mesh.texcoords, dtype=np.float32)
            data[:, 9:9 + texcoords.shape[1]] = texcoords
            data[:, 9 + texcoords.shape[1]:12] = 0.0
        data[:, 12] = mesh.labels
        return data

    def _set_materials(self, appearance: Appearance, mesh: Mesh) -> None:
        materials = appearance.materials if mesh.material is None else (mesh.material,) * _CLASS_COUNT
        program = self.mesh_program
        program["u_base_color"].write(np.array([m.base_color for m in materials], dtype=np.float32))
        program["u_pattern_color"].write(np.array([m.pattern_color for m in materials], dtype=np.float32))
        program["u_pattern"].write(np.array([m.pattern_code for m in materials], dtype=np.int32))
        program["u_pattern_frequency"].write(np.array([m.pattern_frequency for m in materials], dtype=np.float32))
        program["u_pattern_direction"].write(np.array([m.pattern_direction for m in materials], dtype=np.float32))
        program["u_vertex_colors"].value = mesh.colors is not None

    def render(self, meshes: list[Mesh], camera: Camera, appearance: Appearance | None = None,
               channels: tuple[str, ...] = CHANNELS, visibility_tolerance: float = 0.01) -> RenderOutput:
        """Draw the meshes seen by the camera and read back the requested channels.

        Args:
            meshes: scene meshes in the world frame (validated here).
            camera: pinhole or weak-perspective camera; its width/height set the image size.
            appearance: materials, light and background (None: Appearance() defaults).
            channels: subset of CHANNELS; visibility needs the depth and ids buffers but
                returns only what was asked for.
            visibility_tolerance: metres, see vertex_visibility.
        Returns:
            RenderOutput with the requested channels, the others None.
        """
        unknown = set(channels) - set(CHANNELS)
        if unknown:
            raise ValueError(f"unknown channels {sorted(unknown)}; choose from {CHANNELS}")
        for mesh in meshes:
            mesh.validate()
        # Make this context current: several Renderers (or threads) may take turns.
        with self.ctx:
            return self._draw(meshes, camera, appearance or Appearance(), channels, visibility_tolerance)

    def _draw(self, meshes: list[Mesh], camera: Camera, appearance: Appearance, channels: tuple[str, ...],
              visibility_tolerance: float) -> RenderOutput:
        width, height = camera.width, camera.height
        framebuffer = self._framebuffer(width, height)
        framebuffer.use()
        framebuffer.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)

        background = appearance.background
        ctx = self.ctx
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        program = self.background_program
        program["u_top_color"].value = tuple(background.top_color)
        program["u_bottom_color"].value = tuple(background.bottom_color)
        program["u_noise_amplitude"].value = background.noise_amplitude
        program["u_noise_frequency"].value = background.noise_frequency
        program["u_noise_offset"].value = tuple(background.noise_offset)
        program["u_aspect"].value = (width / height, 1.0)
        self.background_vao.render(moderngl.TRIANGLES, vertices=3)

        ctx.enable(moderngl.DEPTH_TEST)
        # The projection flips the image vertically: outside faces arrive clockwise.
        ctx.front_face = "cw"
        ctx.cull_face = "back"
        program = self.mesh_program
        program["u_rotation"].write(np.asarray(camera.rotation, dtype=np.float32).T.copy())
        program["u_translation"].value = tuple(float(v) for v in camera.translation)
        program["u_projection"].write(camera.projection_matrix().astype(np.float32).T.copy())
        program["u_orthographic"].value = camera.model != PINHOLE
        light = appearance.light
        program["u_light_direction"].value = tuple(light.direction)
        program["u_light_intensity"].value = light.intensity
        program["u_ambient"].value = light.ambient
        program["u_specular"].value = light.specular
        program["u_shininess"].value = light.shininess
        for index, mesh in enumerate(meshes):
            faces = np.ascontiguousarray(mesh.faces, dtype=np.uint32)
            vao = self._upload(index, self._vertex_data(mesh), faces)
            self._set_materials(appearance, mesh)
            program["u_mesh_index"].value = float(index)
            if mesh.two_sided:
                ctx.disable(moderngl.CULL_FACE)
            else:
                ctx.enable(moderngl.CULL_FACE)
            vao.render(moderngl.TRIANGLES, vertices=faces.size)
        return self._read(framebuffer, meshes, camera, channels, visibility_tolerance)

    def _read(self, framebuffer: moderngl.Framebuffer, meshes: list[Mesh], camera: Camera,
              channels: tuple[str, ...], visibility_tolerance: float) -> RenderOutput:
        height, width = camera.height, camera.width

        def read(attachment: int, components: int, dtype: type, gl_dtype: str) -> np.ndarray:
            shape = (height, width) if components == 1 else (height, width, components)
            array = np.empty(shape, dtype=dtype)
            framebuffer.read_into(array, components=components, attachment=attachment, dtype=gl_dtype)
            return array

        output = RenderOutput()
        if "rgb" in channels:
            output.rgb = read(0, 3, np.uint8, "f1")
        if "normal" in channels:
            output.normal = read(1, 3, np.float32, "f4")
        if "depth" in channels or "visibility" in channels:
            depth = read(2, 1, np.float32, "f4")
            if "depth" in channels:
                output.depth = depth
        if any(c in channels for c in ("labels", "ids", "visibility")):
            data = read(2, 4, np.float32, "f4")
            mesh_ids = data[:, :, 2].astype(np.int32) - 1
            face_ids = data[:, :, 3].astype(np.int32) - 1
            if "labels" in channels:
                output.labels = data[:, :, 1].astype(np.uint8)
                output.mask = mesh_ids >= 0
            if "ids" in channels:
                output.mesh_ids = mesh_ids
                output.face_ids = face_ids
            if "visibility" in channels:
                output.visibility = [vertex_visibility(mesh.vertices, mesh.faces, index, camera, depth,
                                                       mesh_ids, face_ids, visibility_tolerance)
                                     for index, mesh in enumerate(meshes)]
        return output

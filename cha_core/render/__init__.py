"""CPU rendering of clothed bodies (moderngl + EGL, Mesa llvmpipe): RGB, normals, depth, labels, visibility.

Scene: a list of Mesh (world frame, metres, y up) with per-vertex or per-mesh class labels
(SEMANTIC_CLASSES) and colours, optional texture coordinates for the procedural patterns.
Camera: pinhole (K, world-to-camera R, t; OpenCV axes x right, y down, z forward) or weak
perspective ([s, tx, ty] as in cha_msgs/BodyParams, orthographic); orbit_camera() builds
one looking at a point from a yaw angle and distance. Renderer.render() draws everything in
one pass and returns a RenderOutput: rgb uint8, camera-frame unit normals, depth (camera z,
metres, 0 on background), labels (0 on background), mask, mesh/face ids and per-vertex
visibility. AppearanceSampler(seed) draws garment materials, skin/hair tones, light and
background deterministically.
"""
from cha_core.render.appearance import (Appearance, AppearanceSampler, AppearanceSamplerConfig, Background,
                                        Light)
from cha_core.render.camera import PINHOLE, WEAK_PERSPECTIVE, Camera, look_at, orbit_camera
from cha_core.render.renderer import CHANNELS, Renderer, RenderOutput, normal_to_color, vertex_visibility
from cha_core.render.scene import CLASS_IDS, PATTERNS, SEMANTIC_CLASSES, Material, Mesh, vertex_normals

__all__ = [
    "Appearance", "AppearanceSampler", "AppearanceSamplerConfig", "Background", "Light",
    "PINHOLE", "WEAK_PERSPECTIVE", "Camera", "look_at", "orbit_camera",
    "CHANNELS", "Renderer", "RenderOutput", "normal_to_color", "vertex_visibility",
    "CLASS_IDS", "PATTERNS", "SEMANTIC_CLASSES", "Material", "Mesh", "vertex_normals",
]

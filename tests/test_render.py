"""Renderer tests: analytic depth/normals/silhouettes, camera models, labels, visibility, seeds."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cha_core.render import (CLASS_IDS, SEMANTIC_CLASSES, WEAK_PERSPECTIVE, Appearance, AppearanceSampler,
                             Background, Camera, Material, Mesh, Renderer, look_at, normal_to_color,
                             orbit_camera, vertex_normals)

SIZE = 512
DISTANCE = 3.0
RADIUS = 0.5


@pytest.fixture(scope="module")
def renderer():
    try:
        instance = Renderer()
    except Exception as error:  # moderngl raises plain Exception when EGL is missing
        pytest.skip(f"no headless EGL OpenGL 4.5 context (apt libegl1 libegl-mesa0 libgl1-mesa-dri): {error}")
    with instance:
        yield instance


@pytest.fixture(scope="module")
def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces)


def pixel_rays(camera: Camera) -> np.ndarray:
    """(H, W, 3) unit ray directions in the camera frame through each pixel centre."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    K = np.asarray(camera.intrinsics)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def test_cube_depth_and_silhouette_match_analytic(renderer):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.unmerge_vertices()  # own vertices per face: flat normals
    camera = orbit_camera((0.0, 0.0, 0.0), 0.0, DISTANCE, SIZE, SIZE)
    out = renderer.render([Mesh(box.vertices, box.faces, labels=CLASS_IDS["upper_garment"])], camera)
    centre = SIZE // 2
    # The front face (z = 0.5) lies 2.5 m in front of the camera at z = 3.
    assert abs(out.depth[centre, centre] - 2.5) < 1e-3
    K = camera.intrinsics
    half_width = K[0, 0] * 0.5 / 2.5
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    inside = (np.abs(u - K[0, 2]) < half_width) & (np.abs(v - K[1, 2]) < half_width)
    assert np.all(np.abs(out.depth[inside] - 2.5) < 1e-3)
    mismatch = np.count_nonzero(out.mask != inside)
    assert mismatch <= 8  # the square's edges fall between pixel centres: no ties
    assert np.all(out.depth[~out.mask] == 0.0)
    assert set(np.unique(out.labels[out.mask])) == {CLASS_IDS["upper_garment"]}
    assert np.all(out.labels[~out.mask] == 0)
    # Front face normal is world +z, i.e. camera -z.
    assert np.allclose(out.normal[inside], (0.0, 0.0, -1.0), atol=1e-4)
    front_faces = np.flatnonzero(box.face_normals[:, 2] > 0.99)
    assert out.mesh_ids[centre, centre] == 0 and out.face_ids[centre, centre] in front_faces
    assert np.all(out.face_ids[~out.mask] == -1)
    assert all(a.flags.writeable and a.flags.c_contiguous for a in (out.rgb, out.normal, out.depth, out.labels))


def test_sphere_depth_and_normals_match_analytic(renderer, sphere):
    vertices, faces = sphere
    camera = orbit_camera((0.0, 0.0, 0.0), 0.0, DISTANCE, SIZE, SIZE)
    out = renderer.render([Mesh(vertices, faces, labels=CLASS_IDS["skin"])], camera)
    assert abs(out.depth[SIZE // 2, SIZE // 2] - (DISTANCE - RADIUS)) < 1e-3

    rays = pixel_rays(camera)
    centre = np.array([0.0, 0.0, DISTANCE])  # sphere centre in the camera frame
    along = rays @ centre
    discriminant = along ** 2 - (centre @ centre - RADIUS ** 2)
    hits = discriminant > 0
    # Compare away from the silhouette, where a pixel may straddle the polygon edge.
    interior = hits & (discriminant > 0.05 * RADIUS ** 2) & out.mask
    assert np.count_nonzero(interior) > 0.8 * np.count_nonzero(hits)
    distance = along - np.sqrt(np.where(hits, discriminant, 0.0))
    points = rays * distance[..., None]
    analytic_normals = (points - centre) / RADIUS
    analytic_depth = points[..., 2]
    errors = np.degrees(angle_between(out.normal[interior].astype(np.float64), analytic_normals[interior]))
    assert errors.mean() < 2.0
    assert np.abs(out.depth[interior] - analytic_depth[interior]).max() < 1e-3
    assert np.allclose(np.linalg.norm(out.normal[out.mask], axis=1), 1.0, atol=1e-3)
    # Silhouette agrees with the analytic disc up to the border pixels.
    assert np.count_nonzero(out.mask != hits) < 0.002 * np.count_nonzero(hits)


def test_camera_models_follow_the_documented_formulas():
    rotation, translation = look_at((0.4, 1.2, 2.5), (0.1, 0.9, 0.0))
    points = np.array([[0.1, 0.9, 0.0], [0.3, 1.1, 0.2], [-0.2, 0.5, -0.1]])
    camera_points = points @ rotation.T + translation
    K = np.array([[600.0, 2.0, 250.0], [0.0, 620.0, 260.0], [0.0, 0.0, 1.0]])
    pinhole = Camera(512, 512, rotation, translation, intrinsics=K)
    pixels, depth = pinhole.project(points)
    x, y, z = camera_points.T
    assert np.allclose(pixels[:, 0], 600.0 * x / z + 2.0 * y / z + 250.0)
    assert np.allclose(pixels[:, 1], 620.0 * y / z + 260.0)
    assert np.allclose(depth, z)

    scale, tx, ty = 0.9, 0.05, -0.1
    weak = Camera(400, 400, rotation, translation, WEAK_PERSPECTIVE, weak_perspective=np.array([scale, tx, ty]))
    normalised = weak.normalised_coordinates(points)
    assert np.allclose(normalised, np.stack([scale * (x + tx), scale * (y + ty)], axis=1))
    pixels, depth = weak.project(points)
    assert np.allclose(pixels, (normalised + 1.0) * 200.0 - 0.5)
    assert np.allclose(depth, z)
    # Camera frame is OpenCV: the world up direction maps to image up (-y).
    assert rotation[1] @ np.array([0.0, 1.0, 0.0]) < 0
    assert np.allclose(pinhole.center, (0.4, 1.2, 2.5))


def test_orbit_cameras_agree_near_the_target():
    target = np.array([0.0, 1.0, 0.0])
    pinhole = orbit_camera(target, 0.7, 4.0, 256, 256)
    weak = orbit_camera(target, 0.7, 4.0, 256, 256, model=WEAK_PERSPECTIVE)
    assert np.allclose(pinhole.center, target + 4.0 * np.array([np.sin(0.7), 0.0, np.cos(0.7)]))
    nearby = target + np.array([[0.0, 0.0, 0.0], [0.02, 0.01, 0.0], [0.0, -0.02, 0.01]])
    pinhole_pixels, _ = pinhole.project(nearby)
    weak_pixels, _ = weak.project(nearby)
    assert np.allclose(pinhole_pixels[0], (127.5, 127.5))
    assert np.abs(pinhole_pixels - weak_pixels).max() < 0.05


@pytest.mark.parametrize("model", ["pinhole", WEAK_PERSPECTIVE])
def test_rendered_sphere_lands_where_the_camera_projects_it(renderer, sphere, model):
    vertices, faces = sphere
    centre = np.array([0.3, 1.1, -0.2])
    small = vertices * 0.2 + centre.astype(np.float32)  # radius 0.1 m
    camera = orbit_camera((0.0, 1.0, 0.0), 0.4, DISTANCE, SIZE, SIZE, elevation=0.1, model=model)
    out = renderer.render([Mesh(small, faces)], camera)
    rows, columns = np.nonzero(out.mask)
    expected, centre_depth = camera.project(centre[None])
    assert abs(columns.mean() - expected[0, 0]) < 0.3 and abs(rows.mean() - expected[0, 1]) < 0.3
    if model == WEAK_PERSPECTIVE:
        # Orthographic: the disc radius is s * r * W / 2 pixels, the nearest point r in front of the centre.
        radius_pixels = camera.weak_perspective[0] * 0.1 * SIZE / 2.0
        assert abs(np.sqrt(len(rows) / np.pi) - radius_pixels) < 0.5
        assert abs(out.depth[out.mask].min() - (centre_depth[0] - 0.1)) < 1e-3


def test_per_vertex_labels_and_two_meshes(renderer, sphere):
    vertices, faces = sphere
    labels = np.where(vertices[:, 1] > 0.0, CLASS_IDS["hair"], CLASS_IDS["skin"]).astype(np.uint8)
    head = Mesh(vertices * 0.5 + np.float32([0.0, 0.6, 0.0]), faces, labels=labels)
    box = trimesh.creation.box(extents=(0.8, 0.6, 0.4))
    torso = Mesh(box.vertices, box.faces, labels=CLASS_IDS["dress"])
    camera = orbit_camera((0.0, 0.3, 0.0), 0.0, DISTANCE, SIZE, SIZE)
    out = renderer.render([head, torso], camera)
    assert set(np.unique(out.labels)) == {0, CLASS_IDS["skin"], CLASS_IDS["hair"], CLASS_IDS["dress"]}
    assert np.array_equal(out.mask, out.labels > 0)
    assert np.array_equal(out.mask, out.depth > 0)
    head_rows = np.nonzero(out.mesh_ids == 0)[0]
    torso_rows = np.nonzero(out.mesh_ids == 1)[0]
    assert head_rows.mean() < torso_rows.mean()  # the head is above the torso in the image
    hair_rows = np.nonzero(out.labels == CLASS_IDS["hair"])[0]
    skin_rows = np.nonzero(out.labels == CLASS_IDS["skin"])[0]
    assert hair_rows.mean() < skin_rows.mean()
    assert np.all(np.isin(out.labels[out.mesh_ids == 1], [CLASS_IDS["dress"]]))


def test_visibility_front_back_and_occlusion(renderer, sphere):
    vertices, faces = sphere
    camera = orbit_camera((0.0, 0.0, 0.0), 0.3, DISTANCE, SIZE, SIZE)
    out = renderer.render([Mesh(vertices, faces)], camera)
    to_camera = camera.center - vertices
    to_camera /= np.linalg.norm(to_camera, axis=1, keepdims=True)
    facing = np.sum(vertices / RADIUS * to_camera, axis=1)
    # Exactly visible: the normal has a positive component towards the camera.
    visible = out.visibility[0]
    assert np.all(visible[facing > 0.05])
    assert not np.any(visible[facing < -0.05])

    # A concentric shell 5 mm larger (a garment within the depth tolerance) hides the body.
    body = Mesh(vertices, faces, labels=CLASS_IDS["skin"])
    shell = Mesh(vertices * np.float32((RADIUS + 0.005) / RADIUS), faces, labels=CLASS_IDS["upper_garment"])
    out = renderer.render([body, shell], camera)
    assert not np.any(out.visibility[0])
    assert np.count_nonzero(out.visibility[1]) > 0.35 * len(vertices)
    assert set(np.unique(out.labels)) == {0, CLASS_IDS["upper_garment"]}


def test_back_faces_show_normals_towards_the_camera(renderer):
    quad = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])  # counter-clockwise seen from +z
    for yaw in (0.0, np.pi):
        camera = orbit_camera((0.0, 0.0, 0.0), yaw, 2.0, 128, 128)
        out = renderer.render([Mesh(quad, faces)], camera)
        assert np.count_nonzero(out.mask) > 1000
        assert np.allclose(out.normal[out.mask], (0.0, 0.0, -1.0), atol=1e-4)
        one_sided = renderer.render([Mesh(quad, faces, two_sided=False)], camera)
        assert np.array_equal(one_sided.mask, out.mask if yaw == 0.0 else np.zeros_like(out.mask))


def test_background_gradient_and_empty_scene(renderer):
    background = Background(top_color=(1.0, 0.0, 0.0), bottom_color=(0.0, 0.0, 1.0))
    camera = orbit_camera((0.0, 0.0, 0.0), 0.0, 2.0, 64, 64)
    out = renderer.render([], camera, Appearance(background=background))
    assert not out.mask.any() and np.all(out.depth == 0) and np.all(out.normal == 0)
    assert out.rgb[0, 32, 0] > 240 and out.rgb[0, 32, 2] < 15
    assert out.rgb[63, 32, 2] > 240 and out.rgb[63, 32, 0] < 15


def test_appearance_sampling_and_rendering_are_deterministic(renderer, sphere):
    vertices, faces = sphere
    assert AppearanceSampler(5).sample() == AppearanceSampler(5).sample()
    sampler = AppearanceSampler(5)
    first, second = sampler.sample(), sampler.sample()
    assert first != second
    assert all(m.pattern in ("plain", "stripes", "checks", "noise") for m in first.materials)
    meshes = [Mesh(vertices, faces, labels=CLASS_IDS["upper_garment"])]
    camera = orbit_camera((0.0, 0.0, 0.0), 0.0, DISTANCE, 128, 128)
    image_a = renderer.render(meshes, camera, AppearanceSampler(11).sample(), channels=("rgb",)).rgb
    image_b = renderer.render(meshes, camera, AppearanceSampler(11).sample(), channels=("rgb",)).rgb
    image_c = renderer.render(meshes, camera, AppearanceSampler(12).sample(), channels=("rgb",)).rgb
    assert np.array_equal(image_a, image_b)
    assert np.abs(image_a.astype(int) - image_c).mean() > 5.0


def test_patterns_and_vertex_colors_change_the_image(renderer, sphere):
    vertices, faces = sphere
    camera = orbit_camera((0.0, 0.0, 0.0), 0.0, DISTANCE, 128, 128)
    plain = Material(base_color=(0.8, 0.8, 0.8))
    striped = Material(base_color=(0.8, 0.8, 0.8), pattern="stripes", pattern_color=(0.0, 0.0, 0.0),
                       pattern_frequency=8.0)
    out_plain = renderer.render([Mesh(vertices, faces, material=plain)], camera)
    out_striped = renderer.render([Mesh(vertices, faces, material=striped)], camera)
    dark = out_striped.rgb[out_striped.mask].max(axis=1) < 30
    assert 0.2 < dark.mean() < 0.8
    assert np.all(out_plain.rgb[out_plain.mask].max(axis=1) > 30)
    red = Mesh(vertices, faces, colors=np.tile(np.float32([1.0, 0.0, 0.0]), (len(vertices), 1)), material=plain)
    rgb = renderer.render([red], camera).rgb[out_plain.mask].astype(int)
    assert np.all(rgb[:, 1] <= rgb[:, 0])  # albedo (1, 0, 0): only the white specular adds green


def test_normal_to_color_and_vertex_normals():
    normal = np.array([[[0.0, 0.0, -1.0], [1.0, -1.0, 0.0]]], dtype=np.float32)
    assert np.array_equal(normal_to_color(normal), [[[128, 128, 0], [255, 0, 128]]])
    assert np.array_equal(normal_to_color(normal, np.array([[True, False]])), [[[128, 128, 0], [0, 0, 0]]])
    sphere = trimesh.creation.icosphere(subdivisions=3)
    normals = vertex_normals(sphere.vertices, sphere.faces)
    assert np.degrees(angle_between(normals.astype(np.float64), sphere.vertices)).max() < 1.0


def test_two_renderers_take_turns(renderer, sphere):
    vertices, faces = sphere
    camera = orbit_camera((0.0, 0.0, 0.0), 0.0, DISTANCE, 96, 96)
    small = orbit_camera((0.0, 0.0, 0.0), 0.0, 2.0 * DISTANCE, 96, 96)
    with Renderer() as other:
        first = renderer.render([Mesh(vertices, faces)], camera)
        second = other.render([Mesh(vertices, faces)], small)
        again = renderer.render([Mesh(vertices, faces)], camera)
    assert np.array_equal(first.depth, again.depth)
    assert np.count_nonzero(second.mask) < 0.4 * np.count_nonzero(first.mask)


def test_invalid_inputs_raise(renderer):
    vertices = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="face indices"):
        Mesh(vertices, np.array([[0, 1, 3]])).validate()
    with pytest.raises(ValueError, match="labels"):
        Mesh(vertices, np.array([[0, 1, 2]]), labels=len(SEMANTIC_CLASSES)).validate()
    with pytest.raises(ValueError, match="pattern"):
        Material(pattern="tartan")
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(64, 64, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="channels"):
        renderer.render([], orbit_camera((0, 0, 0), 0.0, 2.0, 32, 32), channels=("albedo",))

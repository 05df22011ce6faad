"""cha_ros.rerun_scene without ROS: build progress text, intrinsics scaling, rate decimation, and the
level of detail the viewer logs (cha_core.drive.mesh_lod)."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import arm_frame, make_arm_avatar, rrd_rows

from cha_core.drive.mesh_lod import cluster_lod
from cha_ros.rerun_scene import SceneSettings, build_progress, due, mb_per_minute, scaled_intrinsics


def test_build_progress_reads_the_percent_the_build_nodes_report():
    assert build_progress({"stage": "recon", "progress": "40"}) == "recon 40 %"
    assert build_progress({"stage": "recovery", "progress": "75 %"}) == "recovery 75 %"
    assert build_progress({"stage": "recon", "progress": "140"}) is None
    assert build_progress({"stage": "recon"}) is None
    assert build_progress({"progress": "50"}) is None
    assert build_progress({"stage": "recon", "progress": "half"}) is None
    assert build_progress({"stage": "recon", "progress": "nan"}) is None


def test_intrinsics_follow_the_shown_image_size():
    intrinsics = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(scaled_intrinsics(intrinsics, (640, 480), (320, 240)),
                               [[250.0, 0.0, 160.0], [0.0, 250.0, 120.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="positive"):
        scaled_intrinsics(intrinsics, (0, 480), (320, 240))


def test_rate_decimation_by_stamp():
    assert due(0, None, 10.0) and due(5, 0, 0.0)
    assert not due(89_000_000, 0, 10.0) and due(99_999_999, 0, 10.0)
    assert due(0, 500_000_000, 10.0)  # a stamp going back (the next pass of a bag) starts over
    assert mb_per_minute(3_000_000, 30.0) == pytest.approx(6.0) and mb_per_minute(10, 0.0) == 0.0
    with pytest.raises(ValueError, match="mesh_max_vertices"):
        SceneSettings(mesh_max_vertices=50)


def _grid(side: int) -> tuple[np.ndarray, np.ndarray]:
    """A side x side vertex grid on the unit square (z = a gentle bump), two triangles per cell."""
    u, v = np.meshgrid(np.linspace(0, 1, side), np.linspace(0, 1, side))
    vertices = np.stack([u.ravel(), v.ravel(), 0.1 * np.sin(np.pi * u.ravel()) * np.sin(np.pi * v.ravel())], axis=1)
    index = np.arange(side * side).reshape(side, side)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def test_cluster_lod_keeps_a_vertex_subset_within_the_budget():
    vertices, faces = _grid(60)
    lod = cluster_lod(vertices, faces, 400)
    assert 300 <= len(lod.vertex_indices) <= 400  # the finest grid that fits, not a much coarser one
    assert len(np.unique(lod.vertex_indices)) == len(lod.vertex_indices)
    assert lod.faces.min() >= 0 and lod.faces.max() < len(lod.vertex_indices)
    coarse = vertices[lod.vertex_indices]
    corners = coarse[lod.faces]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    assert np.all(areas > 0) and areas.sum() == pytest.approx(1.0, rel=0.05)  # the square, no holes or folds
    assert len(np.unique(np.sort(lod.faces, axis=1), axis=0)) == len(lod.faces)
    whole = cluster_lod(vertices, faces, len(vertices))
    np.testing.assert_array_equal(whole.vertex_indices, np.arange(len(vertices)))
    with pytest.raises(ValueError, match="max_vertices"):
        cluster_lod(vertices, faces, 2)


def test_scene_logs_the_level_of_detail_at_the_mesh_rate(tmp_path):
    import rerun as rr

    from cha_ros.conversions import avatar_to_msg
    from cha_ros.rerun_scene import RerunScene

    avatar = make_arm_avatar()
    output = tmp_path / "scene.rrd"
    recording = rr.RecordingStream("test_scene")
    recording.save(str(output))
    scene = RerunScene(recording, SceneSettings(mesh_max_vertices=100, mesh_rate_hz=10.0, log_images=False))
    scene.avatar(avatar_to_msg(avatar))
    frames = [arm_frame(avatar, index) for index in range(10)]  # 30 Hz stamps
    for msg in frames:
        scene.avatar_frame(msg)
    recording.flush()
    recording.disconnect()
    assert scene.logged_frames == 10 and scene.logged_meshes == 4  # frames 0, 3, 6, 9
    lod = scene.models[("arm", 1)].lods[0]
    assert len(lod.vertex_indices) < len(avatar.body.vertices)
    positions = rrd_rows(output, "/world/avatar/body", "Mesh3D:vertex_positions")
    assert len(positions) == 4
    np.testing.assert_allclose(np.array(positions[1]), np.array(frames[3].body_vertices).reshape(-1, 3)[
        lod.vertex_indices], atol=1e-6)
    assert len(rrd_rows(output, "/timings/hps", "Scalars:scalars")) == 10

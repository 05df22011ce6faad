"""Helpers of `cha bench cloth --part segmentation`: body yaw seen by a camera, keyframe choice."""
import numpy as np

from cha_bench.separation import BenchFrame, camera_yaw, choose_keyframes
from cha_core.render import orbit_camera


def test_camera_yaw_of_orbit_views():
    """A body in the rest orientation (facing +z) seen from yaw 0 faces the camera; from the
    side and the back the yaw turns by 90 and 180 degrees."""
    front = orbit_camera((0, 1, 0), 0.0, 3.0)
    side = orbit_camera((0, 1, 0), np.pi / 2, 3.0)
    back = orbit_camera((0, 1, 0), np.pi, 3.0)
    rest = np.zeros(3)
    assert abs(camera_yaw(rest, front)) < 1e-9
    assert abs(abs(camera_yaw(rest, side)) - np.pi / 2) < 1e-9
    assert abs(abs(camera_yaw(rest, back)) - np.pi) < 1e-9
    # turning the body by +30 degrees about the vertical changes the yaw by 30 degrees
    turned = camera_yaw(np.array([0.0, np.deg2rad(30.0), 0.0]), front)
    assert abs(abs(turned) - np.deg2rad(30.0)) < 1e-9


def test_keyframes_cover_the_yaw_circle():
    camera = orbit_camera((0, 1, 0), 0.0, 3.0)
    yaws = np.deg2rad(np.arange(0, 360, 15) - 180 + 7.0)
    frames = [BenchFrame(0, camera, np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8), float(y))
              for y in yaws]
    for count in (1, 3, 5):
        chosen = choose_keyframes(frames, count)
        assert len(chosen) == count and len(set(chosen)) == count
        if count > 1:
            angles = np.sort(yaws[chosen])
            gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
            assert gaps.max() <= 2 * np.pi / count + np.deg2rad(15.0) + 1e-9

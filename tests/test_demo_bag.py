"""`cha data demo` regenerates the shipped bags/demo (so the embedded default never drifts from the code)."""
from __future__ import annotations

import numpy as np

from tests.conftest import REPO


def test_regenerated_demo_matches_the_shipped_bag(tmp_path):
    from cha_core.avatar import load_avatar
    from cha_core.data.demo_scene import DemoConfig
    from cha_ros.bag import BagReader
    from cha_ros.conversions import avatar_frame_vertices, body_params_from_msg, image_to_array
    from cha_ros.demo_bag import write_demo_bag

    write_demo_bag(tmp_path / "demo", tmp_path / "avatar.npz", DemoConfig())
    shipped, fresh = BagReader(REPO / "bags" / "demo"), BagReader(tmp_path / "demo")
    assert shipped.topics() == fresh.topics()
    for old, new in zip(shipped.messages(), fresh.messages(), strict=True):
        assert old[:3] == new[:3], "same topic, type and log time"
        old_msg, new_msg = BagReader.deserialize(old[1], old[3]), BagReader.deserialize(new[1], new[3])
        if old[0] == "/camera/image_raw":
            np.testing.assert_array_equal(image_to_array(old_msg), image_to_array(new_msg))
        elif old[0] == "/recorded/body_params":
            np.testing.assert_allclose(body_params_from_msg(old_msg).body_pose, body_params_from_msg(new_msg).body_pose,
                                       atol=1e-6)
        elif old[0] == "/gt/avatar_frame":
            np.testing.assert_allclose(avatar_frame_vertices(old_msg)[0], avatar_frame_vertices(new_msg)[0], atol=1e-5)
    shipped_avatar, fresh_avatar = load_avatar(REPO / "bags" / "demo_avatar.npz"), load_avatar(tmp_path / "avatar.npz")
    for old, new in zip(shipped_avatar.garments, fresh_avatar.garments, strict=True):
        np.testing.assert_allclose(old.mesh.vertices, new.mesh.vertices, atol=1e-6)

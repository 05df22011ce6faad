"""`cha data demo` regenerates the shipped bags/demo (so the embedded default never drifts from the code).

Poses and the body regenerate exactly. The garments' remeshing (collapse, flip and sliver
decisions) is discontinuous in its input: float differences between library builds flip a few
local decisions, so a garment may differ from the shipped one by a few vertices near one spot
(measured: T-shirt 4,323 vs 4,325 vertices, 2.8 % of them moved, by up to 6.8 mm), and its
silhouette by a few pixels. The bounds below allow that and nothing a changed recipe would give."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from helpers import REPO

MOVED_BY_REMESHING_M = 1e-5
"""A garment vertex farther than this from every shipped vertex was placed by a different remeshing decision."""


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
            changed = np.any(image_to_array(old_msg) != image_to_array(new_msg), axis=2)
            assert changed.mean() < 0.005, f"{changed.sum()} pixels of the image at {old[2]} changed"
        elif old[0] == "/recorded/body_params":
            np.testing.assert_allclose(body_params_from_msg(old_msg).body_pose, body_params_from_msg(new_msg).body_pose,
                                       atol=1e-6)
        elif old[0] == "/gt/avatar_frame":
            np.testing.assert_allclose(avatar_frame_vertices(old_msg)[0], avatar_frame_vertices(new_msg)[0], atol=1e-5)
    shipped_avatar, fresh_avatar = load_avatar(REPO / "bags" / "demo_avatar.npz"), load_avatar(tmp_path / "avatar.npz")
    np.testing.assert_array_equal(shipped_avatar.body.vertices, fresh_avatar.body.vertices)
    for old, new in zip(shipped_avatar.garments, fresh_avatar.garments, strict=True):
        assert (old.name, old.garment_type, old.material_preset) == (new.name, new.garment_type, new.material_preset)
        assert abs(len(new.mesh.vertices) - len(old.mesh.vertices)) <= 0.01 * len(old.mesh.vertices)
        for source, target in ((old, new), (new, old)):
            distance = cKDTree(target.mesh.vertices).query(source.mesh.vertices)[0]
            assert np.mean(distance > MOVED_BY_REMESHING_M) < 0.05 and distance.max() < 0.01, old.name

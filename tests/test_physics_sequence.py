"""The reference solver over a body sequence (the dynamics sets' physics ground truth)."""
import numpy as np
import pytest

from cha_core.body.smplx_layout import SmplxParams

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_simulated_shorts_follow_the_body_without_penetration():
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.drive.poser import AvatarPoser
    from cha_core.garments import make_garment
    from cha_core.metrics import collision_rate_gaps
    from cha_core.physics.sequence import simulate_reference

    avatar = make_body_avatar(None, "sequence-test")
    avatar.garments = [make_garment("shorts", avatar)]
    params = [SmplxParams() for _ in range(3)]
    for frame, item in enumerate(params):
        item.body_pose[0] = [-0.15 * frame, 0.0, 0.0]   # left hip swings forward
    poser = AvatarPoser(avatar)
    body = np.stack([poser.pose(item)[0] for item in params])
    simulated = simulate_reference(avatar, 0, params, body, fps=30.0)
    assert simulated.shape == (3, len(avatar.garments[0].mesh.vertices), 3)
    assert np.all(np.isfinite(simulated))
    np.testing.assert_allclose(simulated[0], poser.pose(params[0])[1][0], atol=1e-6)
    skinned_last = poser.pose(params[-1])[1][0]
    assert np.abs(simulated[-1] - skinned_last).mean() < 0.02, "the cloth moves with the body"
    assert collision_rate_gaps(simulated[-1], body[-1], avatar.body.faces) < 1.0


def test_bad_garment_index_is_rejected():
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.physics.sequence import simulate_reference

    avatar = make_body_avatar(None, "sequence-test")
    with pytest.raises(ValueError, match="garment_index"):
        simulate_reference(avatar, 0, [SmplxParams()], np.zeros((1, 3, 3)), 30.0)

"""The saved-avatar graph (config/graph_saved_avatar.yaml) on the demo bag, each node in its own process, then a replay of the
recorded session through the same graph and the same network solver: every image gives a complete
frame, the simulated garments are finite, stay out of the body and move differently from skinning,
and the replay gives the same body and garments.

Both runs play paced (bag_player pace_after/pace_topic): each camera image waits, at most
PACE_TIMEOUT_S, for the avatar frame of the one before, so every frame is processed however slow
or loaded the machine is (a live graph drops the frames it cannot keep up with instead; how many
it keeps is `cha demo`'s latency table, not a test), at the best quality tier."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO

DEMO_BAG = REPO / "bags" / "demo"
INPUT_TOPICS = "[/camera/image_raw,/camera/camera_info,/recorded/body_params]"
PACE_TIMEOUT_S = 60.0
RATE = 4.0  # paced: the graph sets the speed; the bag's (or the recorded session's) timing only spaces the frames
# Paced, the graph sets the speed, so there is no deadline to keep: the best tier on every frame (a live graph's
# deadline controller picks tiers from wall-clock times, which a replay cannot repeat).
FIXED_TIER = "full+global"
pytestmark = [pytest.mark.ros, pytest.mark.slow]


def launch(bag: Path, out: Path, env: dict[str, str], extra: list[str] = ()) -> subprocess.CompletedProcess:
    command = [str(REPO / ".venv/bin/cha"), "launch", str(REPO / "config/graph_saved_avatar.yaml"), "--bag", str(bag),
               "--timeout", "900", "--set", f"recorder.output={out / 'session'}",
               "--set", f"rerun_bridge.output={out / 'demo.rrd'}", "--set", "bag_player.pace_after=/camera/image_raw",
               "--set", "bag_player.pace_topic=/avatar_frame", "--set", f"bag_player.pace_timeout_s={PACE_TIMEOUT_S}",
               "--set", f"bag_player.rate={RATE}", "--set", f"dynamics.deadline.fixed_tier={FIXED_TIER}", *extra]
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=1000)


def read_frames(session: Path, with_effects: bool = False) -> dict:
    """{stamp: (body, garments)} of every recorded avatar frame (with_effects: (body, garments, effects))."""
    from cha_ros.bag import BagReader
    from cha_ros.conversions import avatar_frame_vertices, stamp_to_ns

    frames = {}
    for _, type_name, _, raw in BagReader(session).messages(["/avatar_frame"]):
        msg = BagReader.deserialize(type_name, raw)
        vertices = avatar_frame_vertices(msg)
        frames[stamp_to_ns(msg.header.stamp)] = (*vertices, list(msg.effects)) if with_effects else vertices
    return frames


def input_stamps(bag: Path, topic: str) -> list[int]:
    from cha_ros.conversions import header_stamp_ns
    from cha_ros.bag import BagReader

    return [header_stamp_ns(raw) for _, _, _, raw in BagReader(bag).messages([topic])]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    import os

    env = dict(os.environ, ROS_DOMAIN_ID=str(os.getpid() % 200 + 20), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    first, second = tmp_path_factory.mktemp("first"), tmp_path_factory.mktemp("replay")
    result = launch(DEMO_BAG, first, env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    replay = launch(first / "session", second, env, ["--set", f"bag_player.topics={INPUT_TOPICS}"])
    assert replay.returncode == 0, replay.stdout[-3000:] + replay.stderr[-3000:]
    return first, second, result.stdout


def skinned_frames(avatar) -> dict:
    """{stamp: (body, garments)} of the avatar skinned to the bag's recorded body parameters."""
    from cha_core.drive.poser import AvatarPoser
    from cha_ros.bag import BagReader
    from cha_ros.conversions import body_params_from_msg, stamp_to_ns

    poser = AvatarPoser(avatar)
    frames = {}
    for _, type_name, _, raw in BagReader(DEMO_BAG).messages(["/recorded/body_params"]):
        msg = BagReader.deserialize(type_name, raw)
        frames[stamp_to_ns(msg.header.stamp)] = poser.pose(body_params_from_msg(msg))
    return frames


def test_graph_streams_complete_finite_frames(demo_run):
    from cha_core.avatar import load_avatar

    first, second, _ = demo_run
    images = input_stamps(DEMO_BAG, "/camera/image_raw")
    avatar = load_avatar(REPO / "bags" / "demo_avatar.npz")
    for session in (first / "session", second / "session"):
        frames = read_frames(session)
        assert set(frames) == set(images), "paced: one frame per camera image, with its stamp"
        for body, garments in frames.values():
            assert body.shape == avatar.body.vertices.shape
            assert [g.shape for g in garments] == [g.mesh.vertices.shape for g in avatar.garments]
            assert np.all(np.isfinite(body)) and all(np.all(np.isfinite(g)) for g in garments)
    # The body stands in front of the camera (optical frame: z forward) at a plausible distance.
    depths = np.array([body[:, 2].mean() for body, _ in read_frames(first / "session").values()])
    assert np.all((depths > 2.0) & (depths < 7.0))


def test_simulated_garments_move_differently_from_skinning_and_stay_out_of_the_body(demo_run):
    from cha_core.avatar import load_avatar
    from cha_core.garments.geometry import SurfaceQuery

    first, _, _ = demo_run
    avatar = load_avatar(REPO / "bags" / "demo_avatar.npz")
    simulated = read_frames(first / "session", with_effects=True)
    skinned = skinned_frames(avatar)
    stamps = sorted(simulated)[1::4]  # the first frame starts from the skinned pose
    offsets, inside, inside_skinned = [], [], []
    for stamp in stamps:
        body, garments, effects = simulated[stamp]
        assert effects[0] == "solver: network+global"
        np.testing.assert_allclose(body, skinned[stamp][0], atol=1e-4)  # the node poses the body as the poser does
        surface = SurfaceQuery(body, avatar.body.faces)
        for garment, skin in zip(garments, skinned[stamp][1]):
            offsets.append(np.linalg.norm(garment - skin, axis=1).mean())
            inside.append((surface.signed_distance(garment) < 0).mean())
            inside_skinned.append((surface.signed_distance(skin) < 0).mean())
    # The shipped network lags the turning body and over-stretches (issue #5 open): its median
    # mean offset from skinning measured 0.09-0.10 m on bags/demo; 0.15 m still catches a garment
    # flying off, which the runtime's 0.5 m restart guard alone would allow.
    assert 0.002 < np.median(offsets) < 0.15, f"garments {np.median(offsets):.4f} m from the skinned ones"
    assert np.mean(inside) < 0.01 and np.mean(inside) <= np.mean(inside_skinned) + 0.002, \
        f"{100 * np.mean(inside):.2f} % of garment vertices inside the body (skinning: {100 * np.mean(inside_skinned):.2f} %)"


def test_rerun_recording_written(demo_run):
    from helpers import rrd_rows

    from cha_ros.rerun_scene import AVATAR

    first, _, _ = demo_run
    positions = rrd_rows(first / "demo.rrd", f"/{AVATAR}/body", "Mesh3D:vertex_positions")
    assert len(positions) >= 5 and all(len(frame) > 100 for frame in positions), "the avatar's body meshes"


def test_replayed_session_gives_the_same_body_and_garments(demo_run):
    """Replaying the recorded inputs through the network solver: the same frames in the same order
    (paced), one torch thread in the dynamics node, so the same float operations: bit-identical."""
    first, second, _ = demo_run
    original, replayed = read_frames(first / "session"), read_frames(second / "session")
    assert sorted(original) == sorted(replayed)
    for stamp in sorted(original):
        (body, garments), (body_again, garments_again) = original[stamp], replayed[stamp]
        np.testing.assert_array_equal(body, body_again)
        for garment, garment_again in zip(garments, garments_again, strict=True):
            np.testing.assert_array_equal(garment, garment_again)

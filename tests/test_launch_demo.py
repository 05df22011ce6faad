"""The saved-avatar graph (config/graph_saved_avatar.yaml) on the demo bag, each node in its own process, then a replay of the
recorded session through the same graph with the skinning solver: frames arrive complete, the
simulated garments are finite, stay out of the body and move differently from skinning, and
replay is deterministic."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO

DEMO_BAG = REPO / "bags" / "demo"
INPUT_TOPICS = "[/camera/image_raw,/camera/camera_info,/recorded/body_params]"
# Half speed: on 2 shared cores newest-frame-only streams drop frames when a stage falls behind,
# which is right for a live graph but would make the frame counts below depend on machine load.
RATE = 0.5
pytestmark = [pytest.mark.ros, pytest.mark.slow]


def launch(bag: Path, out: Path, env: dict[str, str], extra: list[str] = ()) -> subprocess.CompletedProcess:
    command = [str(REPO / ".venv/bin/cha"), "launch", str(REPO / "config/graph_saved_avatar.yaml"), "--bag", str(bag),
               "--timeout", "150", "--set", f"recorder.output={out / 'session'}",
               "--set", f"rerun_bridge.output={out / 'demo.rrd'}", "--set", f"bag_player.rate={RATE}", *extra]
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=200)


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


def dynamics_statuses(session: Path) -> list[tuple[int, str]]:
    from cha_ros.bag import BagReader

    statuses = []
    for _, type_name, _, raw in BagReader(session).messages(["/diagnostics"]):
        statuses += [(s.level, s.message) for s in BagReader.deserialize(type_name, raw).status
                     if s.name.endswith("/dynamics")]
    return statuses


def input_stamps(bag: Path, topic: str) -> list[int]:
    from cha_ros.latency import header_stamp_ns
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
    replay = launch(first / "session", second, env, ["--set", f"bag_player.topics={INPUT_TOPICS}",
                                                     "--set", "dynamics.solver=skinning"])
    assert replay.returncode == 0, replay.stdout[-3000:] + replay.stderr[-3000:]
    return first, second, result.stdout


def test_graph_streams_complete_finite_frames(demo_run):
    from cha_core.avatar import load_avatar

    first, second, _ = demo_run
    images = input_stamps(DEMO_BAG, "/camera/image_raw")
    avatar = load_avatar(REPO / "bags" / "demo_avatar.npz")
    simulated, skinned = read_frames(first / "session"), read_frames(second / "session")
    # Skinning keeps up with the replay; the network drops frames (newest only) when it cannot, and says so.
    assert len(skinned) >= 0.9 * len(images), f"{len(skinned)} of {len(images)} skinned frames arrived"
    assert len(simulated) >= 15, f"only {len(simulated)} simulated frames"
    if len(simulated) < 0.9 * len(images):
        from diagnostic_msgs.msg import DiagnosticStatus

        assert any(level == DiagnosticStatus.WARN and "falling behind" in message
                   for level, message in dynamics_statuses(first / "session"))
    for frames in (simulated, skinned):
        assert set(frames) <= set(images), "every frame carries the stamp of a camera image"
        for body, garments in frames.values():
            assert body.shape == avatar.body.vertices.shape
            assert [g.shape for g in garments] == [g.mesh.vertices.shape for g in avatar.garments]
            assert np.all(np.isfinite(body)) and all(np.all(np.isfinite(g)) for g in garments)
    # The body stands in front of the camera (optical frame: z forward) at a plausible distance.
    depths = np.array([body[:, 2].mean() for body, _ in simulated.values()])
    assert np.all((depths > 2.0) & (depths < 7.0))


def test_simulated_garments_move_differently_from_skinning_and_stay_out_of_the_body(demo_run):
    from cha_core.avatar import load_avatar
    from cha_core.garments.geometry import SurfaceQuery

    first, second, _ = demo_run
    faces = load_avatar(REPO / "bags" / "demo_avatar.npz").body.faces
    simulated = read_frames(first / "session", with_effects=True)
    skinned = read_frames(second / "session")
    common = sorted(set(simulated) & set(skinned))[1:]  # the first frame starts from the skinned pose
    assert len(common) >= 10
    offsets, inside, inside_skinned = [], [], []
    for stamp in common[::2]:
        body, garments, effects = simulated[stamp]
        assert effects[0] == "solver: network+global"
        surface = SurfaceQuery(body, faces)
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


def test_keyframes_cover_the_turn(demo_run):
    from cha_ros.bag import BagReader

    first, _, _ = demo_run
    keyframe_sets = [BagReader.deserialize(t, raw) for _, t, _, raw in BagReader(first / "session").messages(["/keyframes"])]
    assert keyframe_sets, "the frame selector published a KeyframeSet"
    latest = keyframe_sets[-1]
    assert len(latest.images) == 5 and len(latest.body_params) == 5
    assert latest.max_gap < np.deg2rad(90.0)


def test_rerun_recording_written(demo_run):
    first, _, _ = demo_run
    recording = first / "demo.rrd"
    assert recording.exists() and recording.stat().st_size > 1_000_000


def test_replayed_session_gives_the_same_frames(demo_run):
    first, second, _ = demo_run
    original, replayed = read_frames(first / "session"), read_frames(second / "session")
    common = sorted(set(original) & set(replayed))
    # The replay (skinning) keeps >= 90 % of the frames, the simulated run far fewer: most of those are in it.
    assert len(common) >= 0.7 * len(original)
    worst = max(float(np.abs(original[s][0] - replayed[s][0]).max()) for s in common)
    assert worst < 1e-6, f"replayed body vertices differ by up to {worst} m"

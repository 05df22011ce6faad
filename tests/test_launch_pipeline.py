"""The whole pipeline (config/graph_demo.yaml, what `cha demo` runs) on bags/demo, each node in its
own process: pass 1 selects the keyframes and the avatar is built from them (reconstructor ->
segmenter -> recovery), the avatar store saves it, pass 2 animates it. Each stage's output is
checked in the recorded session, against the demo subject's ground truth where the bag has it."""
from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest
import trimesh

from helpers import REPO

DEMO_BAG = REPO / "bags" / "demo"
DEMO_AVATAR = REPO / "bags" / "demo_avatar.npz"
# Pass 1 (keyframes, then the avatar is built) at half speed: the frame selector sees most frames
# on 2 loaded cores. Pass 2 is paced (bag_player pace_after/pace_topic): each camera image waits,
# at most PACE_TIMEOUT_S, for the avatar frame of the one before, so every frame is animated
# however slow the machine (how many a live graph keeps is `cha demo`'s latency table), at the best
# quality tier (paced, there is no deadline to keep).
RATE = 0.5
PACE_TIMEOUT_S = 60.0
pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    from cha_ros.bag import BagReader

    out = tmp_path_factory.mktemp("pipeline")
    env = dict(os.environ, ROS_DOMAIN_ID=str(os.getpid() % 200 + 20), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    command = [str(REPO / ".venv/bin/cha"), "launch", str(REPO / "config/graph_demo.yaml"), "--bag", str(DEMO_BAG),
               "--timeout", "700", "--set", f"recorder.output={out / 'session'}",
               "--set", f"rerun_bridge.output={out / 'demo.rrd'}", "--set", f"avatar_store.save_dir={out / 'avatars'}",
               "--set", f"bag_player.rate={RATE}", "--set", "bag_player.pace_after=/camera/image_raw",
               "--set", "bag_player.pace_topic=/avatar_frame", "--set", "bag_player.pace_from_pass=2",
               "--set", f"bag_player.pace_timeout_s={PACE_TIMEOUT_S}", "--set", "dynamics.deadline.fixed_tier=full+global"]
    result = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=800)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-3000:]
    messages: dict[str, list] = {}
    for topic, type_name, _, raw in BagReader(out / "session").messages():
        if topic != "/camera/image_raw":
            messages.setdefault(topic, []).append(BagReader.deserialize(type_name, raw))
    return out, messages, result.stdout


@pytest.fixture(scope="module")
def accuracy(pipeline_run):
    """The built avatar against the bag's ground truth (cha_ros.accuracy, as `cha demo` prints it)."""
    from cha_ros.accuracy import avatar_accuracy

    out, _, _ = pipeline_run
    return avatar_accuracy(out / "session", DEMO_BAG)


def test_keyframes_and_one_canonical_mesh_around_the_clothed_body(pipeline_run):
    from cha_core.avatar import load_avatar
    from cha_ros.conversions import mesh_from_msg

    _, messages, _ = pipeline_run
    # one build: pass 2 replays the same frames, and no set covers the yaw 15° better than the first
    assert len(messages["/keyframes"]) == 1 and len(messages["/keyframes"][0].images) == 5
    assert len(messages["/canonical_mesh"]) == 1
    mesh = mesh_from_msg(messages["/canonical_mesh"][0])
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight and len(mesh.vertices) > 10_000
    truth = load_avatar(DEMO_AVATAR)
    clothed = np.concatenate([truth.body.vertices] + [g.mesh.vertices for g in truth.garments])
    np.testing.assert_allclose(mesh.vertices.min(axis=0), clothed.min(axis=0), atol=0.03)
    np.testing.assert_allclose(mesh.vertices.max(axis=0), clothed.max(axis=0), atol=0.03)


def test_segmenter_finds_the_tshirt_and_pants(pipeline_run):
    from cha_core.render import CLASS_IDS
    from cha_ros.conversions import avatar_from_msg, mesh_from_msg

    _, messages, _ = pipeline_run
    labelled = mesh_from_msg(messages["/labelled_mesh"][-1])
    shares = np.bincount(labelled.labels, minlength=len(labelled.class_names)) / len(labelled.labels)
    assert shares[CLASS_IDS["upper_garment"]] > 0.15 and shares[CLASS_IDS["lower_garment"]] > 0.15
    assert shares[CLASS_IDS["dress"]] == 0.0
    segmented = avatar_from_msg(messages["/segmented_avatar"][-1])
    assert [(g.garment_type, g.layer) for g in segmented.garments] == [("pants", 0), ("tshirt", 1)]
    assert trimesh.Trimesh(segmented.body.vertices, segmented.body.faces, process=False).is_watertight


def test_recovered_avatar_is_saved_clear_of_the_body_and_near_the_true_garments(pipeline_run, accuracy):
    from cha_core.avatar import load_avatar
    from cha_core.garments.geometry import SurfaceQuery
    from cha_ros.conversions import avatar_from_msg

    out, messages, _ = pipeline_run
    avatar = avatar_from_msg(messages["/avatar"][-1])
    assert avatar.avatar_id == "reconstructed-1"
    saved = load_avatar(out / "avatars" / "reconstructed-1_v1.npz")
    for garment, stored in zip(avatar.garments, saved.garments):
        np.testing.assert_array_equal(garment.mesh.vertices, stored.mesh.vertices)
    body = SurfaceQuery(avatar.body.vertices.astype(np.float64), avatar.body.faces)
    for garment in avatar.garments:
        assert len(garment.mesh.vertices) <= 3000
        assert body.signed_distance(garment.mesh.vertices.astype(np.float64)).min() > 0.0, garment.name
    # measured on bags/demo: pants 8.7 mm, T-shirt 10.3 mm mean from the true garments
    assert set(accuracy.canonical_mm) == {"pants", "tshirt"}
    assert all(mean < 20.0 for mean, _ in accuracy.canonical_mm.values()), accuracy.table()


def test_pass_two_animates_the_reconstructed_avatar_near_the_ground_truth(pipeline_run, accuracy):
    from cha_ros.bag import BagReader
    from cha_ros.conversions import avatar_frame_vertices, avatar_from_msg, stamp_to_ns
    from cha_ros.conversions import header_stamp_ns

    _, messages, _ = pipeline_run
    avatar = avatar_from_msg(messages["/avatar"][-1])
    frames = {stamp_to_ns(m.header.stamp): avatar_frame_vertices(m) for m in messages["/avatar_frame"]
              if m.avatar_id == avatar.avatar_id}
    images = {header_stamp_ns(raw) for _, _, _, raw in BagReader(DEMO_BAG).messages(["/camera/image_raw"])}
    assert set(frames) == images, "paced pass 2: one animated frame per camera image"
    previews = [m for m in messages["/avatar_frame"] if m.avatar_id.startswith("preview:")]
    assert previews, "pass 1: the body streams (preview) while the avatar is built"
    assert all(len(m.garment_vertices) == 0 for m in previews)
    for body, garments in frames.values():
        assert body.shape == avatar.body.vertices.shape and np.isfinite(body).all()
        assert all(np.isfinite(garment).all() for garment in garments)
    truth = {header_stamp_ns(raw) for _, _, _, raw in BagReader(DEMO_BAG).messages(["/gt/avatar_frame"])}
    assert [stamp for stamp, _ in accuracy.animated_mm] == sorted(truth)  # every ground-truth frame scored
    animated = [value for _, value in accuracy.animated_mm]
    # measured 9 mm on the first frame growing to 40-70 mm: the shipped network drifts (issue #5)
    assert np.median(animated) < 60.0, f"animated garments {np.median(animated):.1f} mm from the true ones"

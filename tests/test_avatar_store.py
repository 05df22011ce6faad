"""avatar_store node in-process: load -> latched publish, save new versions, bad files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import make_arm_avatar, spin_until
from rclpy.node import Node
from rclpy.parameter import Parameter

from cha_core.avatar import load_avatar, save_avatar
from cha_ros.avatar_store import AvatarStore, avatar_file_name
from cha_ros.conversions import avatar_from_msg, avatar_to_msg, get_message
from cha_ros.node_tools import LATCHED

AvatarModel = get_message("cha_msgs/AvatarModel")




def _store(rclpy_context, executor, **parameters):
    node = AvatarStore(context=rclpy_context, parameter_overrides=[
        Parameter(name, value=value) for name, value in parameters.items()])
    executor.add_node(node)
    return node


def _probe(rclpy_context, executor):
    node = Node("probe", context=rclpy_context)
    executor.add_node(node)
    return node


def _diagnostic_errors(probe):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    errors = []
    probe.create_subscription(DiagnosticArray, "/diagnostics", lambda msg: errors.extend(
        s.message for s in msg.status if s.level == DiagnosticStatus.ERROR and "avatar_store" in s.name), 10)
    return errors


def test_loaded_avatar_is_latched_for_late_subscribers(rclpy_context, executor, tmp_path):
    avatar = make_arm_avatar()
    path = save_avatar(avatar, tmp_path / "arm.npz")
    _store(rclpy_context, executor, load=str(path))
    executor.spin_once(timeout_sec=0.2)
    received = []
    probe = _probe(rclpy_context, executor)
    probe.create_subscription(AvatarModel, "avatar", received.append, LATCHED)
    assert spin_until(executor, lambda: received), "late subscriber did not get the latched avatar"
    got = avatar_from_msg(received[0])
    assert got.avatar_id == "arm" and got.version == 1
    np.testing.assert_allclose(got.body.vertices, avatar.body.vertices)
    np.testing.assert_array_equal(got.body.faces, avatar.body.faces)
    assert [g.name for g in got.garments] == ["sleeve"]


def test_every_new_avatar_version_is_saved(rclpy_context, executor, tmp_path):
    store = _store(rclpy_context, executor, save_dir=str(tmp_path / "saved"))
    probe = _probe(rclpy_context, executor)
    publisher = probe.create_publisher(AvatarModel, "avatar", LATCHED)
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0)
    avatar = make_arm_avatar()
    avatar.avatar_id = "user/7"
    for version in (1, 1, 2):
        avatar.version = version
        avatar.body.vertices = avatar.body.vertices * 1.01
        publisher.publish(avatar_to_msg(avatar))
        assert spin_until(executor, lambda: (avatar.avatar_id, version) in store.saved)
    files = sorted(p.name for p in (tmp_path / "saved").iterdir())
    assert files == ["user_7_v1.npz", "user_7_v2.npz"]
    saved = load_avatar(tmp_path / "saved" / "user_7_v2.npz")
    assert saved.version == 2
    np.testing.assert_allclose(saved.body.vertices, avatar.body.vertices, rtol=1e-6)
    assert avatar_file_name("a b", 3) == "a_b_v3.npz"


@pytest.mark.parametrize(("content", "reason"), [(None, "No such file"), (b"not a zip file", "not a complete .npz"),
                                                 ("truncated", "truncated"), ("foreign", "KeyError")])
def test_missing_or_corrupt_file_reports_an_error_and_keeps_running(rclpy_context, executor, tmp_path, content,
                                                                    reason):
    path = tmp_path / "avatar.npz"
    if content == "truncated":
        whole = save_avatar(make_arm_avatar(), tmp_path / "whole.npz").read_bytes()
        path.write_bytes(whole[: len(whole) // 2])
    elif content == "foreign":
        np.savez(path, weights=np.zeros(3))
    elif content is not None:
        path.write_bytes(content)
    store = _store(rclpy_context, executor, load=str(path), save_dir=str(tmp_path / "saved"))
    probe = _probe(rclpy_context, executor)
    errors = _diagnostic_errors(probe)
    assert spin_until(executor, lambda: errors), "no ERROR diagnostic for a bad avatar file"
    assert "cannot load" in errors[0] and str(path) in errors[0] and reason in errors[0]
    assert store.diagnostics.dropped == 1
    # Still serving: a good avatar published by someone else is saved.
    publisher = probe.create_publisher(AvatarModel, "avatar", LATCHED)
    publisher.publish(avatar_to_msg(make_arm_avatar()))
    assert spin_until(executor, lambda: ("arm", 1) in store.saved)


def _edit_publisher(probe, executor, store):
    from std_msgs.msg import String

    publisher = probe.create_publisher(String, "avatar_edit", 10)
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0)

    def send(text):
        publisher.publish(String(data=text))
    return send


def test_an_edit_command_publishes_the_edited_avatar_as_a_new_version(rclpy_context, executor, tmp_path):
    path = save_avatar(make_arm_avatar(), tmp_path / "arm.npz")
    store = _store(rclpy_context, executor, load=str(path), save_dir=str(tmp_path / "saved"))
    probe = _probe(rclpy_context, executor)
    received = []
    probe.create_subscription(AvatarModel, "avatar", received.append, LATCHED)
    assert spin_until(executor, lambda: received)
    send = _edit_publisher(probe, executor, store)
    send('{"op": "material", "garment": "sleeve", "preset": "denim"}')
    assert spin_until(executor, lambda: any(msg.version == 2 for msg in received))
    edited = avatar_from_msg([msg for msg in received if msg.version == 2][0])
    assert edited.avatar_id == "arm" and edited.garments[0].material_preset == "denim"
    assert edited.garments[0].lame_mu == pytest.approx(55_000.0)
    # YAML works too, and edits chain on the current avatar; each new version is saved
    send("{op: material, garment: sleeve, density: 0.3}")
    assert spin_until(executor, lambda: ("arm", 3) in store.saved)
    saved = load_avatar(store.saved[("arm", 3)])
    assert saved.garments[0].material_preset == "custom" and saved.garments[0].density == pytest.approx(0.3)
    assert saved.garments[0].lame_mu == pytest.approx(55_000.0)
    assert store.edits_applied == 2 and store.diagnostics.dropped == 0


@pytest.mark.parametrize(("command", "reason"), [
    ("{not json", "not JSON/YAML"), ('"material"', "must be a mapping"),
    ('{"op": "paint", "garment": "sleeve"}', "unknown edit op 'paint'"),
    ('{"op": "material", "garment": "hat", "preset": "silk"}', "no garment 'hat'"),
    ('{"op": "material", "garment": "sleeve", "density": 9}', "outside"),
    ('{"op": "swap", "garment": "sleeve", "from": "nonexistent.npz"}', "cannot load"),
    ('{"op": "swap", "garment": "sleeve", "from": "/etc/passwd"}', "'/etc/passwd' is outside the store directory"),
    ('{"op": "swap", "garment": "sleeve", "from": "../arm.npz"}', "'../arm.npz' is outside the store directory"),
    ('{"op": ["lol", "lol"], "garment": "sleeve"}', "must be strings or numbers"),
    ("a: &a [lol, lol]\nb: &b [*a, *a, *a]\nop: *b", "aliases (*name) are not allowed"),
    ("[" * 5000 + "]" * 5000, "brackets nested 5000 deep"),
    ("x" * 10_001, "more than 10000"),
])
def test_a_bad_edit_command_is_reported_and_ignored(rclpy_context, executor, tmp_path, command, reason):
    path = save_avatar(make_arm_avatar(), tmp_path / "arm.npz")
    store = _store(rclpy_context, executor, load=str(path))
    probe = _probe(rclpy_context, executor)
    errors = _diagnostic_errors(probe)
    send = _edit_publisher(probe, executor, store)
    send(command)
    assert spin_until(executor, lambda: errors), "no ERROR diagnostic for a bad edit command"
    assert "dropped edit" in errors[-1] and reason in errors[-1]
    assert store.current.version == 1 and store.diagnostics.dropped == 1
    send('{"op": "material", "garment": "sleeve", "preset": "silk"}')  # still serving
    assert spin_until(executor, lambda: store.current.version == 2)


def test_an_edit_before_any_avatar_is_dropped(rclpy_context, executor):
    store = _store(rclpy_context, executor)
    probe = _probe(rclpy_context, executor)
    errors = _diagnostic_errors(probe)
    _edit_publisher(probe, executor, store)('{"op": "material", "garment": "sleeve", "preset": "silk"}')
    assert spin_until(executor, lambda: errors) and "no avatar to edit yet" in errors[-1]


def test_the_dynamics_node_switches_to_the_edited_avatar(rclpy_context, executor, tmp_path):
    from cha_ros.dynamics_node import DynamicsNode
    from helpers import REPO

    store = _store(rclpy_context, executor, load=str(REPO / "bags" / "demo_avatar.npz"))
    dynamics = DynamicsNode(context=rclpy_context, parameter_overrides=[
        Parameter("solver", value="skinning"), Parameter("up", value=[0.0, 1.0, 0.0])])
    executor.add_node(dynamics)
    assert spin_until(executor, lambda: dynamics.avatar_key == ("demo_subject", 1), timeout=30.0)
    probe = _probe(rclpy_context, executor)
    _edit_publisher(probe, executor, store)('{"op": "resize", "garment": "pants", "looser_m": 0.01}')
    assert spin_until(executor, lambda: dynamics.avatar_key == ("demo_subject", 2), timeout=30.0)
    assert store.diagnostics.dropped == 0


def test_store_dir_confines_load_and_save_dir(rclpy_context, tmp_path):
    with pytest.raises(ValueError, match="is outside the store directory"):
        AvatarStore(context=rclpy_context, parameter_overrides=[
            Parameter("store_dir", value=str(tmp_path / "store")), Parameter("load", value=str(tmp_path / "arm.npz"))])


def test_an_avatar_file_with_a_pickled_array_is_refused(tmp_path):
    from cha_ros.avatar_store import read_avatar_file

    whole = np.load(save_avatar(make_arm_avatar(), tmp_path / "arm.npz"))
    arrays = {key: whole[key] for key in whole.files}
    arrays["shape_values"] = np.array([{"payload": "would be unpickled"}], dtype=object)
    np.savez(tmp_path / "pickled.npz", **arrays)
    with pytest.raises(ValueError, match="allow_pickle=False"):
        read_avatar_file(tmp_path / "pickled.npz")
    assert read_avatar_file(Path(__file__).resolve().parent.parent / "bags/demo_avatar.npz").avatar_id

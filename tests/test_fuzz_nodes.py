"""A fixed-seed sample of `cha bench fuzz` (cha_bench.fuzz_messages) in the suite: every
deserializing node of the demo graphs (in-process, so an exception escaping a callback fails
the test with its traceback) gets 64 hostile messages across its topics (512 in all), drops
them with a reason on /diagnostics, and keeps serving."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("cha_msgs")

from rclpy.parameter import Parameter  # noqa: E402

from cha_bench.fuzz import PRELOAD_AVATAR, Fuzzer, drive  # noqa: E402
from cha_bench.fuzz_messages import NODE_TOPICS  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DEMO_AVATAR = REPO / "bags" / "demo_avatar.npz"
MESSAGES_PER_NODE = 64
SEED = 2026


def node_under_test(label: str, context, tmp_path: Path):
    """(node, node name) with its outputs under tmp_path."""
    if label == "hps (replay)":
        from cha_ros.hps_node import HpsNode as node_class
        parameters = {"backend": "replay"}
    elif label == "frame_selector":
        from cha_ros.selection_node import FrameSelectorNode as node_class
        parameters = {}
    elif label == "reconstructor":
        from cha_ros.recon_node import ReconstructorNode as node_class
        parameters = {"body_avatar": str(DEMO_AVATAR), "extraction.resolution": 64}
    elif label == "segmenter":
        from cha_ros.separation_node import SegmenterNode as node_class
        parameters = {"body_avatar": str(DEMO_AVATAR), "inner_body.poisson_depth": 6}
    elif label == "recovery":
        from cha_ros.recovery_node import RecoveryNode as node_class
        parameters = {"target_vertex_count": 200, "recovery.max_iterations": 2}
    elif label == "avatar_store":
        from cha_ros.avatar_store import AvatarStore as node_class
        store = tmp_path / "store"
        store.mkdir()
        shutil.copy(DEMO_AVATAR, store / "demo_avatar.npz")
        parameters = {"load": str(store / "demo_avatar.npz"), "save_dir": str(store)}
    elif label == "dynamics":
        from cha_ros.dynamics_node import DynamicsNode as node_class
        # Skinning keeps the sample short; `cha bench fuzz` runs the graph's network+global solver.
        parameters = {"solver": "skinning", "marker_rate_hz": 0.0}
    else:
        from cha_ros.rerun_bridge import RerunBridge as node_class
        parameters = {"output": str(tmp_path / "fuzz.rrd")}
    return node_class(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])


@pytest.mark.parametrize("label", [label for label in NODE_TOPICS if label != "hps (mediapipe)"])
def test_hostile_messages_are_dropped_with_a_reason_and_the_node_keeps_serving(label, rclpy_context, tmp_path,
                                                                               one_torch_thread):
    node = node_under_test(label, rclpy_context, tmp_path)
    # A longer verdict wait than the bench's: on a loaded machine a message the node has not
    # taken yet would otherwise be replaced in its depth-1 queue by the next one.
    fuzzer = Fuzzer(rclpy_context, node.get_name(), NODE_TOPICS[label], verdict_s=0.1)
    fuzzer.executor.add_node(node)
    try:
        assert fuzzer.wait_ready(30.0), f"{label} did not subscribe and report on /diagnostics"
        if label in PRELOAD_AVATAR:
            assert fuzzer.preload_avatar(PRELOAD_AVATAR[label], 60.0)
        assert drive(fuzzer, label, MESSAGES_PER_NODE, SEED) == MESSAGES_PER_NODE
        fuzzer.spin_until(lambda: False, 1.0)  # late verdicts (an image waiting for its parameters)
        # Hostile messages are refused, each one reported with its reason, and none is dropped
        # silently: the node's counter equals the drops reported on /diagnostics.
        assert 0 < fuzzer.dropped <= MESSAGES_PER_NODE
        assert sum(fuzzer.reasons.values()) == fuzzer.dropped
        assert all(reason.strip() for reason in fuzzer.reasons)
        fuzzer.last_report = None
        assert fuzzer.spin_until(lambda: fuzzer.last_report is not None, 3.0), f"{label} stopped reporting"
        if label == "avatar_store":
            store = (tmp_path / "store").resolve()
            assert all(path.resolve().parent == store for path in node.saved.values())
            assert {path.name for path in tmp_path.iterdir()} == {"store"}
    finally:
        fuzzer.close()
        fuzzer.executor.remove_node(node)
        node.destroy_node()
        fuzzer.executor.shutdown()

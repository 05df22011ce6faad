"""Every node declares its stage config's settings as ROS parameters, with the dataclass defaults
and descriptions (cha_core.config: one source per default), and a parameter file overrides them."""
from __future__ import annotations

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("cha_msgs")

from cha_core.config import flat_settings  # noqa: E402
from cha_core.dynamics.runtime import AnimatorConfig  # noqa: E402
from cha_core.hps.mediapipe_backend import HpsConfig  # noqa: E402
from cha_core.recon.surface import ExtractionConfig  # noqa: E402
from cha_core.recovery import AvatarRecoveryConfig  # noqa: E402
from cha_core.selection.streaming import SelectorConfig  # noqa: E402
from cha_core.separation import SeparationConfig  # noqa: E402
from cha_core.stream import StreamConfig  # noqa: E402
from cha_ros.dynamics_node import DynamicsNode  # noqa: E402
from cha_ros.hps_node import HpsNode  # noqa: E402
from cha_ros.recon_node import ReconstructorNode  # noqa: E402
from cha_ros.recovery_node import RecoveryNode  # noqa: E402
from cha_ros.selection_node import FrameSelectorNode  # noqa: E402
from cha_ros.separation_node import SegmenterNode  # noqa: E402
from cha_ros.stream_sender import StreamSender  # noqa: E402

NODES = {
    # node class: (config class, parameter prefix, settings the node sets itself, override, where it lands)
    "hps": (HpsNode, HpsConfig, "mediapipe.", (), ("mediapipe.fit.warm_iterations", 5), None),
    "frame_selector": (FrameSelectorNode, SelectorConfig, "", (), ("num_keyframes", 7),
                       lambda node: node.selector.config.num_keyframes),
    "reconstructor": (ReconstructorNode, ExtractionConfig, "extraction.", (), ("extraction.resolution", 64),
                      lambda node: node.reconstructor.extraction.resolution),
    "segmenter": (SegmenterNode, SeparationConfig, "", (), ("inner_body.poisson_depth", 7),
                  lambda node: node.config.inner_body.poisson_depth),
    "recovery": (RecoveryNode, AvatarRecoveryConfig, "", ("recovery.material",), ("recovery.max_iterations", 12),
                 lambda node: node.config.recovery.max_iterations),
    "stream_sender": (StreamSender, StreamConfig, "", (), ("keyframe_interval", 10),
                      lambda node: node.config.keyframe_interval),
    "dynamics": (DynamicsNode, AnimatorConfig, "", ("checkpoint",), ("global_opt.iterations", 3),
                 lambda node: node.animator.config.global_opt.iterations),
}


@pytest.mark.parametrize("name", sorted(NODES))
def test_node_declares_its_config_and_a_parameter_file_overrides_it(ros_env, tmp_path, name):
    import rclpy
    from rclpy.context import Context

    node_class, config_class, prefix, skipped, (key, value), landed = NODES[name]
    path = tmp_path / "params.yaml"
    path.write_text(f"/**:\n  ros__parameters:\n    {key}: {value}\n")
    context = Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(path)])
    try:
        node = node_class(context=context)
        declared = {item.name: item for item in node.describe_parameters(node.list_parameters([], 0).names)}
        settings = [item for item in flat_settings(config_class) if item.name not in skipped]
        assert settings and all(item.description for item in settings)
        for item in settings:
            parameter = prefix + item.name
            assert parameter in declared, f"{name} does not declare {parameter}"
            assert declared[parameter].description == item.description
            expected = value if parameter == key else item.default
            assert node.get_parameter(parameter).value == pytest.approx(expected), parameter
        if landed is not None:
            assert landed(node) == value
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_cha_params_lists_a_nodes_parameters_and_writes_a_parameter_file(ros_env, capsys):
    import yaml

    from cha_ros.params_cli import describe, main

    rows = {name: (kind, value, description) for name, kind, value, description in describe("selection")}
    description = SelectorConfig.__dataclass_fields__["num_keyframes"].metadata["description"]
    assert rows["num_keyframes"] == ("int", 5, description)
    assert main(["selection", "--yaml"]) == 0
    written = yaml.safe_load(capsys.readouterr().out)["/**"]["ros__parameters"]
    assert written == {name: value for name, (_, value, _) in rows.items()}
    with pytest.raises(ValueError, match="no node module"):
        describe("no_such_stage")

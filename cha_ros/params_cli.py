"""`cha params NODE`: every parameter of a node with its default and description, as the node
declares them (stage settings come from the cha_core dataclass configs; parameter files and
`--set` only override). NODE is a node module (cha_ros.dynamics_node) or its short name
(dynamics, hps, selection, recon, separation, recovery, avatar_store, rerun_bridge, ...).

    cha params dynamics            # name, type, default, description
    cha params recovery --yaml     # a parameter file of every default, to copy and edit
"""
from __future__ import annotations

import argparse
import importlib
import inspect

import yaml

HIDDEN = ("use_sim_time", "start_type_description_service")


def node_class(name: str):
    """The rclpy Node subclass defined in module `name`, `cha_ros.<name>` or `cha_ros.<name>_node`."""
    from rclpy.node import Node

    candidates = [name] if "." in name else [f"cha_ros.{name}_node", f"cha_ros.{name}"]
    for module_name in candidates:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as error:
            if error.name != module_name:
                raise
            continue
        classes = [value for value in vars(module).values()
                   if inspect.isclass(value) and issubclass(value, Node) and value.__module__ == module.__name__]
        if len(classes) == 1:
            return classes[0]
    raise ValueError(f"no node module {' or '.join(candidates)}")


def describe(name: str) -> list[tuple[str, str, object, str]]:
    """(parameter, type, default, description) of every parameter node `name` declares."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, args=[])
    try:
        node = node_class(name)(context=context)
        try:
            names = sorted(set(node.list_parameters([], 0).names) - set(HIDDEN))
            return [(parameter.name, type(value).__name__, value, descriptor.description)
                    for parameter, descriptor in zip(node.get_parameters(names), node.describe_parameters(names))
                    for value in [parameter.value]]
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha params", description=__doc__.split("\n")[0])
    parser.add_argument("node", help="node module or short name, e.g. dynamics")
    parser.add_argument("--yaml", action="store_true", help="print a parameter file of every default")
    args = parser.parse_args(argv)
    rows = describe(args.node)
    if args.yaml:
        values = {name: list(value) if isinstance(value, (list, tuple)) else value for name, _, value, _ in rows}
        print(yaml.safe_dump({"/**": {"ros__parameters": values}}, sort_keys=False), end="")
        return 0
    width = max(len(name) for name, *_ in rows)
    for name, kind, value, description in rows:
        print(f"{name:<{width}}  {kind:<6} {value!s:<20} {description}")
    return 0

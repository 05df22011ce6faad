"""The `cha` command: one entry point for running, recording, training and benchmarks.

Each sub-command lives in its own module and exposes main(argv) -> int.
"""
from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("cha_ros.demo", "replay bags/demo through the graph: out/demo.rrd, session bag, latency table"),
    "launch": ("cha_ros.launcher", "start a node graph from a graph YAML (own launcher)"),
    "params": ("cha_ros.params_cli", "a node's parameters with defaults and descriptions: cha params dynamics"),
    "play": ("cha_ros.bag_player", "replay a bag at its recorded timing (publishes /clock)"),
    "record": ("cha_ros.recorder", "record topics into a rosbag2 MCAP directory"),
    "data": ("cha_ros.data_cli", "generate data: cha data {demo,recon,seg,dynamics,preview}"),
    "train": ("cha_ros.train_cli", "train a network: cha train {dynamics}"),
    "motion": ("cha_ros.motion_cli", "motion clips: cha motion {list,errors}"),
    "edit": ("cha_ros.edit_cli", "clothing editing: cha edit {list,swap,resize,material}"),
    "bench": ("cha_bench.cli", "benchmarks: cha bench {latency,render,hps,...}"),
}


def dispatch(table: dict[str, tuple[str, str]], argv: list[str], usage: str) -> int:
    """Run table[argv[0]]'s module main(argv[1:]); print the table for no, -h or an unknown name."""
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in table:
        print(f"usage: {usage}\n")
        for name, (_, help_text) in table.items():
            print(f"  {name:<12} {help_text}")
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    module_name, _ = table[argv[0]]
    return int(importlib.import_module(module_name).main(argv[1:]) or 0)


def main(argv: list[str] | None = None) -> int:
    return dispatch(COMMANDS, sys.argv[1:] if argv is None else argv, "cha <command> [options]")


if __name__ == "__main__":
    sys.exit(main())

"""The live graphs `cha bench latency`, `soak` and `faults` run: a graph file of config/ with its
input turned into a live source (see live_graph)."""
from __future__ import annotations

from pathlib import Path

import yaml

from cha_bench.common import REPO_ROOT
from cha_ros import launcher

GRAPHS = {"saved": "config/graph_saved_avatar.yaml", "build": "config/graph_demo.yaml"}
DEMO_BAG = REPO_ROOT / "bags/demo"
CAMERA_WAIT_S = 120.0
"""The camera waits this long for its subscribers: hps loads MediaPipe first (tens of seconds on loaded cores)."""


def live_graph(seconds: float, out: Path, graph: str = "saved", video: Path | None = None, rate_hz: float = 30.0,
               max_size: int = 512) -> dict:
    """GRAPHS[graph] as a live graph: without video the nodes `cha launch --bag bags/demo` starts (the
    bag's recorded body parameters replayed) with the bag player turned into a looping, restamping
    live source; with video the nodes of a live camera (MediaPipe hps) and the `camera` node
    playing it in a loop at rate_hz, its longer side at most max_size px. Outputs go under out."""
    spec = yaml.safe_load((REPO_ROOT / GRAPHS[graph]).read_text())
    player = next(node for node in spec["nodes"] if node["name"] == "bag_player")
    nodes = []
    for node in spec["nodes"]:
        if not launcher.node_runs(node.get("when", "always"), bag=video is None):
            continue
        node = dict(node, when="always", params=dict(node.get("params") or {}))
        params = node["params"]
        if node["name"] == "bag_player":
            params.update(bag=str(DEMO_BAG), loop=True, restamp=True, publish_clock=False, duration_s=seconds)
            params.pop("replay_after_topic", None)  # a live camera does not wait for the avatar
        if node["name"] == "recorder":
            params["output"] = str(out / "latency_session")
        if node["name"] == "rerun_bridge":
            params["output"] = str(out / "latency.rrd")
        if node["name"] == "avatar_store" and "save_dir" in params:
            params["save_dir"] = str(out / "latency_avatars")
        nodes.append(node)
    if video is not None:
        # the player's list, less the recorded parameters a camera does not publish
        wait_for = [entry for entry in player["params"]["wait_for_subscribers"] if not entry.startswith("/recorded/")]
        nodes.insert(0, {"name": "camera", "module": "cha_ros.video_source", "exit_ends_graph": True,
                         "params": {"video": str(video), "rate_hz": rate_hz, "loop": True, "duration_s": seconds,
                                    "max_size": max_size, "wait_for_subscribers": wait_for,
                                    "wait_timeout_s": CAMERA_WAIT_S}})
    return dict(spec, nodes=nodes)

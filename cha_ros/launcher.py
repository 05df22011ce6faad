"""`cha launch GRAPH.yaml`: starts a node graph, one process per node (no launch_ros here).

Graph YAML format:

    camera_topic: /camera/image     # optional: the image topic the graph's nodes use
    grace_s: 2.0                    # optional: wait after an exit_ends_graph node ends
    nodes:
      - name: body_estimator        # node name (-r __node:=NAME), also the log prefix
        module: cha_ros.body_node   # run as: python -m MODULE --ros-args ...
        namespace: /cha             # optional, appended to --namespace
        params_files: [body.yaml]   # optional, relative to config/ (or absolute)
        params: {rate: 30.0}        # optional, inline: -p key:=value
        remaps: {in: /camera/image} # optional: -r from:=to
        required: true              # default true: a non-zero exit stops the graph (exit 1)
        exit_ends_graph: false      # true: exit 0 ends the graph (after grace_s) with exit 0
        respawn: false              # true: restart the node whenever it exits (killed, crashed or
                                    # done), as ros2 launch does; an exit_ends_graph node's exit 0
                                    # still ends the graph. A respawning node never fails the graph.
        respawn_delay_s: 0.0        # wait this long before each restart
        nice: 0                     # 0-19, added to the launcher's niceness (nice(1)): a lower CPU
                                    # priority, e.g. for the avatar build beside the per-frame stream
        when: always                # always | bag (only with --bag) | camera (only without --bag)
                                    # | recorded_body (--bag whose bag has recorded body parameters)
                                    # | estimated_body (no --bag, or a bag without them)

Parameter values may use ${bag}, ${camera_topic} and ${namespace}, replaced by the command
line values. With --bag, nodes with `when: bag` run (when the graph has none, a bag_player
node replaying the bag is added) and every node gets use_sim_time:=true. A bag "has
recorded body parameters" when one of its topics has type cha_msgs/msg/BodyParams (most users'
bags hold camera topics only); the launcher prints which case it found. With
--camera-topic T every node gets the remap camera_topic:=T. --set node.param=value
overrides a parameter of one node (repeatable). Exit codes: 0 when the graph ended normally
or by Ctrl-C/SIGTERM, 1 when a required node failed, 124 when --timeout expired.

The environment defaults to the Fast DDS profile config/fastdds.xml (loopback and shared
memory only) with ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, or LOCALHOST with another profile
(both only when not set already; see graph_environment).

Paths: the graph file and --bag are taken relative to the current directory (the graph also as
a name in config/); the nodes run in the repository, so relative paths inside the graph, its
params files and --set values (bags/demo_avatar.npz, out/demo.rrd) resolve against the repo,
and `cha launch` works from any directory.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import yaml

REPO = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO / "config"
PROFILE = CONFIG_DIR / "fastdds.xml"
WHEN_VALUES = ("always", "bag", "camera", "recorded_body", "estimated_body")
BODY_PARAMS_TYPE = "cha_msgs/msg/BodyParams"
COLOURS = ("\033[36m", "\033[32m", "\033[33m", "\033[35m", "\033[34m", "\033[91m", "\033[92m", "\033[96m")
RESET = "\033[0m"
STOP_GRACE_S = 5.0
TERM_GRACE_S = 2.0


@dataclass
class ProcessSpec:
    """One process of a graph: its command line and what its exit means."""

    name: str
    argv: list[str]
    required: bool = True
    exit_ends_graph: bool = False
    respawn: bool = False
    respawn_delay_s: float = 0.0
    nice: int = 0
    """Niceness added to the process (0-19); run as `nice -n N argv...`, see ProcessGraph."""

    def __post_init__(self) -> None:
        if isinstance(self.nice, bool) or not isinstance(self.nice, int) or not 0 <= self.nice <= 19:
            raise ValueError(f"node {self.name}: nice must be an integer in 0..19, got {self.nice!r}")


@dataclass
class RunResult:
    exit_code: int
    reason: str
    returncodes: dict[str, int | None] = field(default_factory=dict)
    killed: list[str] = field(default_factory=list)


class ProcessGraph:
    """Runs processes, each in its own session, prefixes their output and applies the
    required / exit_ends_graph rules. Knows nothing about ROS.

    A spec's `nice` runs it through nice(1), which execs it (the same pid) at the lower priority
    from its first instruction, so every thread it starts inherits it. Not a preexec_fn calling
    os.nice: Python documents preexec_fn as unsafe while other threads run (the output pumps here
    do), and not os.nice inside the node: Linux niceness is per thread, and DDS and torch threads
    started before that call would keep the normal priority."""

    def __init__(self, specs: list[ProcessSpec], env: dict[str, str] | None = None,
                 output: IO[str] | None = None, log_dir: Path | None = None,
                 colour: bool | None = None, grace_s: float = 2.0, stop_grace_s: float = STOP_GRACE_S,
                 cwd: Path | None = None):
        names = [spec.name for spec in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"process names must be unique: {names}")
        self.specs = specs
        self.env = env
        self.cwd = cwd
        self.output = output or sys.stdout
        self.log_dir = log_dir
        self.colour = self.output.isatty() if colour is None else colour
        self.grace_s = grace_s
        self.stop_grace_s = stop_grace_s
        self.processes: dict[str, subprocess.Popen] = {}
        self.start_times: dict[str, list[float]] = {name: [] for name in names}
        """time.monotonic() of every start of each process (respawns included)."""
        self._started: list[subprocess.Popen] = []
        self._readers: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._stop_requested = threading.Event()
        self._width = max((len(name) for name in names), default=0)

    def request_stop(self) -> None:
        """Thread- and signal-safe: ask run() to stop all processes."""
        self._stop_requested.set()

    def _prefix(self, index: int, name: str) -> str:
        label = f"[{name}]".ljust(self._width + 2)
        return f"{COLOURS[index % len(COLOURS)]}{label}{RESET} " if self.colour else f"{label} "

    def _pump(self, index: int, name: str, stream: IO[bytes], log_mode: str) -> None:
        prefix = self._prefix(index, name)
        log_file = open(self.log_dir / f"{name}.log", log_mode) if self.log_dir else None
        try:
            for raw_line in iter(stream.readline, b""):
                line = raw_line.decode(errors="replace").rstrip("\n")
                with self._lock:
                    self.output.write(prefix + line + "\n")
                    self.output.flush()
                if log_file:
                    log_file.write(line + "\n")
                    log_file.flush()
        finally:
            stream.close()
            if log_file:
                log_file.close()

    def say(self, text: str) -> None:
        with self._lock:
            self.output.write(f"[launch] {text}\n")
            self.output.flush()

    def start(self) -> None:
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        for index in range(len(self.specs)):
            self._start_one(index)

    def _start_one(self, index: int) -> None:
        spec = self.specs[index]
        restart = bool(self.start_times[spec.name])
        argv = (["nice", "-n", str(spec.nice)] if spec.nice else []) + spec.argv
        process = subprocess.Popen(argv, env=self.env, cwd=self.cwd, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   start_new_session=True)
        self.start_times[spec.name].append(time.monotonic())
        self.processes[spec.name] = process
        self._started.append(process)
        reader = threading.Thread(target=self._pump, args=(index, spec.name, process.stdout, "a" if restart else "w"),
                                  daemon=True)
        reader.start()
        self._readers.append(reader)
        self.say(f"{'respawned' if restart else 'started'} {spec.name} (pid {process.pid})")

    def stop(self) -> list[str]:
        """SIGINT every live process group, wait up to stop_grace_s; SIGTERM the rest (a process
        started with SIGINT ignored, e.g. from a background shell job, still stops), wait up to
        TERM_GRACE_S; SIGKILL what is left. Returns the names that had to be killed."""
        live = {name: p for name, p in self.processes.items() if p.poll() is None}
        for signum, grace_s in ((signal.SIGINT, self.stop_grace_s), (signal.SIGTERM, TERM_GRACE_S)):
            pending = {name: p for name, p in live.items() if p.poll() is None}
            if signum == signal.SIGTERM and pending:
                self.say(f"{', '.join(pending)} did not stop within {self.stop_grace_s:.0f} s of SIGINT: SIGTERM")
            for process in pending.values():
                _signal_group(process, signum)
            deadline = time.monotonic() + grace_s
            for process in pending.values():
                try:
                    process.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        killed = [name for name, p in live.items() if p.poll() is None]
        for name in killed:
            self.say(f"{name} did not stop on SIGTERM either: SIGKILL")
            _signal_group(live[name], signal.SIGKILL)
            live[name].wait()
        # Children of a node that outlived it (same process group) go too.
        for process in self._started:
            _signal_group(process, signal.SIGKILL)
        for reader in self._readers:
            reader.join(timeout=1.0)
        return killed

    def run(self, timeout_s: float | None = None, poll_s: float = 0.05) -> RunResult:
        """Start, supervise until the graph ends, stop. Blocks."""
        self.start()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        reported: set[str] = set()
        respawn_at: dict[int, float] = {}
        ending_at = None
        result = None
        try:
            while result is None:
                if self._stop_requested.wait(poll_s):
                    result = RunResult(0, "stopped by signal")
                    break
                now = time.monotonic()
                for index, spec in enumerate(self.specs):
                    if index in respawn_at:
                        if now >= respawn_at[index] and ending_at is None:
                            del respawn_at[index]
                            self._start_one(index)
                        continue
                    code = self.processes[spec.name].poll()
                    if code is None or spec.name in reported:
                        continue
                    if spec.respawn and not (code == 0 and spec.exit_ends_graph) and ending_at is None:
                        self.say(f"{spec.name} exited with code {code}: respawn in {spec.respawn_delay_s:g} s")
                        respawn_at[index] = now + spec.respawn_delay_s
                        continue
                    reported.add(spec.name)
                    self.say(f"{spec.name} exited with code {code}")
                    if code != 0 and spec.required:
                        result = RunResult(1, f"required node {spec.name} failed (code {code})")
                        break
                    if code == 0 and spec.exit_ends_graph and ending_at is None:
                        ending_at = now + self.grace_s
                if result is None and len(reported) == len(self.specs):
                    result = RunResult(0, "all nodes exited")
                elif result is None and ending_at is not None and now >= ending_at:
                    result = RunResult(0, "graph ended")
                elif result is None and deadline is not None and now >= deadline:
                    result = RunResult(124, f"timeout of {timeout_s} s reached")
        finally:
            killed = self.stop()
        result.killed = killed
        result.returncodes = {name: p.returncode for name, p in self.processes.items()}
        self.say(f"{result.reason}: exit {result.exit_code}")
        return result


def _signal_group(process: subprocess.Popen, signum: int) -> None:
    try:
        os.killpg(process.pid, signum)
    except (ProcessLookupError, PermissionError):
        pass


# --- graph files -------------------------------------------------------------------------------

def _ros_value(value) -> str:
    """A parameter value as `-p name:=VALUE` text (YAML, as rcl parses it)."""
    if isinstance(value, str):
        return value
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _substitute(value, variables: dict[str, str]):
    if isinstance(value, str):
        for key, replacement in variables.items():
            value = value.replace("${" + key + "}", replacement)
        return value
    if isinstance(value, list):
        return [_substitute(item, variables) for item in value]
    if isinstance(value, dict):
        return {key: _substitute(item, variables) for key, item in value.items()}
    return value


def _join_namespace(outer: str, inner: str) -> str:
    parts = [part.strip("/") for part in (outer, inner) if part and part.strip("/")]
    return "/" + "/".join(parts)


def default_bag_player(bag: str) -> dict:
    return {"name": "bag_player", "module": "cha_ros.bag_player", "when": "bag",
            "params": {"bag": bag}, "exit_ends_graph": True}


def recorded_body_topics(bag: str) -> list[str]:
    """Topics of a bag that carry recorded body parameters (cha_msgs/msg/BodyParams)."""
    from cha_ros.bag import BagReader

    return sorted(topic for topic, (type_name, _) in BagReader(bag).topics().items() if type_name == BODY_PARAMS_TYPE)


def node_runs(when: str, bag: bool, recorded_body: bool = True) -> bool:
    """Whether a node with this `when` runs in a graph launched with (bag) or without a bag;
    recorded_body: the bag has recorded body parameters."""
    replayed = bag and recorded_body
    return {"always": True, "bag": bag, "camera": not bag, "recorded_body": replayed,
            "estimated_body": not replayed}[when]


def build_specs(graph: dict, bag: str | None = None, camera_topic: str | None = None,
                namespace: str = "", overrides: list[str] = (),
                python: str = sys.executable, config_dir: Path = CONFIG_DIR,
                recorded_body: bool = True) -> list[ProcessSpec]:
    """Process specs of a parsed graph for one mode (bag replay or live camera).

    recorded_body: whether the bag has recorded body parameters (selects `when: recorded_body`
    over `when: estimated_body` nodes; ignored without a bag).
    """
    nodes = list(graph.get("nodes") or [])
    if not nodes:
        raise ValueError("graph has no nodes")
    if bag and not any(node.get("when") == "bag" for node in nodes):
        nodes.append(default_bag_player(bag))
    per_node: dict[str, dict[str, str]] = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        node_name, dot, param = key.partition(".")
        if not sep or not dot or not param:
            raise ValueError(f"--set expects node.param=value, got {item!r}")
        per_node.setdefault(node_name, {})[param] = value
    variables = {"bag": bag or "", "camera_topic": camera_topic or graph.get("camera_topic", ""),
                 "namespace": namespace}
    specs = []
    for node in nodes:
        for key in ("name", "module"):
            if not node.get(key):
                raise ValueError(f"graph node without {key}: {node}")
        when = node.get("when", "always")
        if when not in WHEN_VALUES:
            raise ValueError(f"node {node['name']}: when must be one of {WHEN_VALUES}, got {when!r}")
        if not node_runs(when, bool(bag), recorded_body):
            continue
        argv = [python, "-m", node["module"], "--ros-args", "-r", f"__node:={node['name']}"]
        node_namespace = _join_namespace(namespace, node.get("namespace", ""))
        if node_namespace != "/":
            argv += ["-r", f"__ns:={node_namespace}"]
        for params_file in node.get("params_files") or []:
            path = Path(params_file) if Path(params_file).is_absolute() else config_dir / params_file
            if not path.exists():
                raise FileNotFoundError(f"node {node['name']}: params file {path} not found")
            argv += ["--params-file", str(path)]
        params = dict(_substitute(node.get("params") or {}, variables))
        if bag:
            params["use_sim_time"] = True
        for name, value in params.items():
            argv += ["-p", f"{name}:={_ros_value(value)}"]
        for name, value in per_node.get(node["name"], {}).items():
            argv += ["-p", f"{name}:={value}"]
        remaps = dict(_substitute(node.get("remaps") or {}, variables))
        if camera_topic and graph.get("camera_topic"):
            remaps[graph["camera_topic"]] = camera_topic
        for source, target in remaps.items():
            argv += ["-r", f"{source}:={target}"]
        respawn_delay_s = float(node.get("respawn_delay_s", 0.0))
        if not respawn_delay_s >= 0.0:
            raise ValueError(f"node {node['name']}: respawn_delay_s must be >= 0, got {respawn_delay_s}")
        specs.append(ProcessSpec(node["name"], argv, required=bool(node.get("required", True)),
                                 exit_ends_graph=bool(node.get("exit_ends_graph", False)),
                                 respawn=bool(node.get("respawn", False)), respawn_delay_s=respawn_delay_s,
                                 nice=node.get("nice", 0)))
    unknown = set(per_node) - {spec.name for spec in specs}
    if unknown:
        raise ValueError(f"--set names nodes not in the graph: {sorted(unknown)}")
    return specs


def graph_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The nodes' environment: the Fast DDS profile config/fastdds.xml unless one is set, which
    keeps every DDS socket on 127.0.0.1 (and the discovery multicast group joined on lo only).
    With that profile the discovery range defaults to SUBNET: rmw_fastrtps's LOCALHOST range
    adds two UDP sockets bound to 0.0.0.0 and to the host's address next to the profile's
    transports (measured with psutil, tests/test_launcher.py). With another profile it
    defaults to LOCALHOST."""
    env = dict(os.environ if base is None else base)
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(PROFILE))
    own_profile = Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).resolve() == PROFILE
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET" if own_profile else "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    python_path = [str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])
    env["PYTHONPATH"] = os.pathsep.join(python_path)
    return env


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha launch", description="start a CHA-ROS node graph")
    parser.add_argument("graph", help="graph YAML (path, or a name in config/)")
    parser.add_argument("--bag", help="replay this bag instead of a live camera (sim time)")
    parser.add_argument("--camera-topic", help="live camera image topic to use")
    parser.add_argument("--namespace", default="", help="namespace for all nodes")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE",
                        help="override one node parameter (repeatable)")
    parser.add_argument("--log-dir", type=Path, help="also write each node's output to DIR/NAME.log")
    parser.add_argument("--timeout", type=float, help="stop the graph after S seconds (exit 124)")
    options = parser.parse_args(sys.argv[1:] if argv is None else argv)

    graph_path = Path(options.graph)
    if not graph_path.exists() and (CONFIG_DIR / options.graph).exists():
        graph_path = CONFIG_DIR / options.graph
    try:
        graph = yaml.safe_load(graph_path.read_text()) or {}
        bag = str(Path(options.bag).resolve()) if options.bag else None
        recorded = recorded_body_topics(bag) if bag else []
        if bag:
            print(f"cha launch: {options.bag} " + (f"has recorded body parameters ({', '.join(recorded)}): "
                                                   "they are replayed" if recorded else
                                                   "has no recorded body parameters (camera topics only): "
                                                   "the body is estimated from the images"), flush=True)
        specs = build_specs(graph, bag=bag, camera_topic=options.camera_topic,
                            namespace=options.namespace, overrides=options.overrides,
                            recorded_body=bool(recorded))
    except (OSError, ValueError, yaml.YAMLError) as error:
        print(f"cha launch: {error}", file=sys.stderr)
        return 2
    runner = ProcessGraph(specs, env=graph_environment(), log_dir=options.log_dir,
                          grace_s=float(graph.get("grace_s", 2.0)), cwd=REPO)
    previous = {signum: signal.signal(signum, lambda *_: runner.request_stop())
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        return runner.run(timeout_s=options.timeout).exit_code
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


if __name__ == "__main__":
    sys.exit(main())

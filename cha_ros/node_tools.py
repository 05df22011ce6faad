"""Shared pieces of every CHA-ROS node: QoS profiles, parameter declaration,
/diagnostics reporting, dropping bad messages, and main()."""
from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, TypeVar

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cha_core.config import config_from_dict, flat_settings

REPO = Path(__file__).resolve().parent.parent
T = TypeVar("T")

NEWEST_ONLY = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
"""Per-frame streams: keep only the newest frame (no queue growth)."""

SENSOR_STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                           reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.VOLATILE)
"""Live camera input from drivers that publish best effort."""

LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""Models and keyframe sets: late or restarted nodes still get the last one."""

RELIABLE_QUEUE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)
"""Recording and replay of every message (nothing dropped while matching)."""


def declare(node: Node, name: str, default, description: str):
    """Declare a parameter with a description and return its value."""
    return node.declare_parameter(name, default, ParameterDescriptor(description=description)).value


def declare_config(node: Node, config_type: type[T], prefix: str = "", skip: tuple[str, ...] = ()) -> T:
    """Declare every setting of a stage config (cha_core.config.flat_settings: dotted names,
    the dataclass defaults and descriptions) as a parameter `prefix + name`, and return the
    config built from the parameter values (parameter files only override the defaults).
    Settings named in `skip` stay at their defaults (the node sets them itself)."""
    values = {item.name: declare(node, prefix + item.name, item.default, item.description)
              for item in flat_settings(config_type) if item.name not in skip}
    return config_from_dict(config_type, values)


def repo_path(path: str | Path) -> str:
    """A path given relative to the repository (parameter files name repo files so) made absolute;
    absolute paths and "" pass unchanged."""
    return str(path) if not path or Path(path).is_absolute() else str(REPO / path)


def declare_torch_threads(node: Node, default: int = 1) -> int:
    """Declare `torch_threads` and apply it (torch.set_num_threads; 0 keeps torch's default).

    One thread by default: the graph's nodes share the machine's cores, and torch's default (one
    thread per core) in several processes at once oversubscribes them (the recovery stage's
    T-shirt took 58 s in the demo graph with torch's default, 20 s alone with one thread, on two
    loaded cores)."""
    threads = declare(node, "torch_threads", default,
                      "torch intra-op threads (0 = torch's default; 1: the graph's nodes share the cores)")
    if threads < 0:
        raise ValueError(f"torch_threads must be >= 0, got {threads}")
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
    return threads


class Diagnostics:
    """Publishes a node's status on /diagnostics: at 1 Hz and at once on an error.

    `drop(reason)` logs why a message was dropped, counts it and reports ERROR;
    `ok(**values)` records the latest healthy state.
    """

    def __init__(self, node: Node, period_s: float = 1.0, keep_reasons: int = 5):
        self._node = node
        self._publisher = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._level = DiagnosticStatus.OK
        self._message = "starting"
        self._values: dict[str, str] = {}
        self._dropped = 0
        self._recent_reasons: deque[str] = deque(maxlen=keep_reasons)
        self._last_error_time = 0.0
        self._publish_lock = threading.Lock()   # worker threads report too: reports leave in the order taken
        node.create_timer(period_s, self.publish)

    @property
    def dropped(self) -> int:
        return self._dropped

    def ok(self, message: str = "running", **values) -> None:
        if time.monotonic() - self._last_error_time > 5.0:
            self._level, self._message = DiagnosticStatus.OK, message
        self._values.update({key: str(value) for key, value in values.items()})

    def warn(self, message: str) -> None:
        self._node.get_logger().warning(message)
        self._level, self._message = DiagnosticStatus.WARN, message
        self.publish()

    def drop(self, what: str, reason: str) -> None:
        self._dropped += 1
        self._recent_reasons.append(f"{what}: {reason}")
        self._last_error_time = time.monotonic()
        self._level, self._message = DiagnosticStatus.ERROR, f"dropped {what}: {reason}"
        self._node.get_logger().error(f"dropped {what}: {reason}")
        self.publish()

    def publish(self) -> None:
        with self._publish_lock:
            values = dict(self._values, dropped=str(self._dropped))
            for index, reason in enumerate(self._recent_reasons):
                values[f"recent_drop_{index}"] = reason
            status = DiagnosticStatus(level=self._level, name=self._node.get_fully_qualified_name(),
                                      message=self._message, hardware_id="cha_ros",
                                      values=[KeyValue(key=k, value=v) for k, v in values.items()])
            array = DiagnosticArray(status=[status])
            array.header.stamp = self._node.get_clock().now().to_msg()
            self._publisher.publish(array)


class BuildProgress:
    """The progress callback (cha_core.progress) of a long stage function, reported on /diagnostics.

    Each call sets the status message "building: <stage> <percent> %" and the values `stage`,
    `step` and `progress` (whole percent, 0-100, rounded down so that 100 means done). It publishes
    at most once per `period_s` (and always at 100), so a call per SDF chunk or Newton iteration
    costs a clock read; the 1 Hz report in between repeats the latest value.
    """

    def __init__(self, diagnostics: Diagnostics, stage: str, period_s: float = 0.25):
        self._diagnostics, self.stage, self._period_s = diagnostics, stage, period_s
        self._last_publish = -math.inf

    def __call__(self, step: str, percent: float) -> None:
        percent = int(min(max(percent, 0.0), 100.0))
        self._diagnostics.ok(f"building: {self.stage} {percent} %", stage=self.stage, step=step, progress=percent)
        now = time.monotonic()
        if percent == 100 or now - self._last_publish >= self._period_s:
            self._last_publish = now
            self._diagnostics.publish()


def guarded(diagnostics: Diagnostics, what: str, callback: Callable) -> Callable:
    """Wrap a subscription callback: a ValueError drops the message with its reason."""

    def wrapper(msg):
        try:
            return callback(msg)
        except ValueError as error:
            diagnostics.drop(what, str(error))
        return None

    return wrapper


class LatestWorker:
    """Runs slow work (seconds to minutes) off the executor thread, on the newest input only.

    `submit(item)` queues an item; one submitted while another waits replaces it, so a run
    always starts on the newest. An item waits `settle_s` unreplaced before it starts (a burst
    of quickly improving inputs runs once). The thread first enters `context()` (e.g. a
    Renderer, whose GL context belongs to the thread) and calls `work(resource, item)` for each
    item; an exception from work or context goes to `on_error(error)` and the thread goes on
    (a failed context ends it). `stop()` ends the thread after the current run.
    """

    def __init__(self, name: str, work: Callable[[Any, Any], None], on_error: Callable[[Exception], None],
                 settle_s: float = 0.0, context: Callable[[], contextlib.AbstractContextManager] | None = None):
        if not settle_s >= 0.0:
            raise ValueError(f"settle_s must be >= 0, got {settle_s}")
        self._work, self._on_error, self._settle_s = work, on_error, settle_s
        self._context = context or contextlib.nullcontext
        self._wake = threading.Condition()
        self._pending: tuple[Any, float] | None = None
        self._stopping = False
        self.busy = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def stopping(self) -> bool:
        return self._stopping

    @property
    def pending(self):
        """The item waiting to run (None when none waits)."""
        with self._wake:
            return None if self._pending is None else self._pending[0]

    def submit(self, item) -> bool:
        """Queue item (newest wins); True when it replaced an item still waiting."""
        with self._wake:
            replaced = self._pending is not None
            self._pending = (item, time.monotonic())
            self._wake.notify()
        return replaced

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify()

    def _next(self):
        with self._wake:
            while not self._stopping:
                if self._pending is None:
                    self._wake.wait()
                    continue
                item, submitted = self._pending
                remaining = submitted + self._settle_s - time.monotonic()
                if remaining > 0:
                    self._wake.wait(remaining)
                    continue
                self._pending = None
                self.busy = True
                return item
        return None

    def _run(self) -> None:
        try:
            with self._context() as resource:
                while (item := self._next()) is not None:
                    try:
                        self._work(resource, item)
                    except Exception as error:  # noqa: BLE001 - a failed run must not end the worker
                        self._on_error(error)
                    finally:
                        self.busy = False
        except Exception as error:  # noqa: BLE001 - e.g. no GL context: reported, the node stays up
            self._on_error(error)


def run_node(node_class: type[Node], argv: list[str] | None = None) -> int:
    """Standard main(): init, spin until Ctrl-C/SIGTERM or shutdown, clean up."""
    argv = sys.argv if argv is None else argv
    rclpy.init(args=argv)
    node = None
    try:
        node = node_class()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # A signal can shut the context down while a callback publishes; that is a normal stop.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0

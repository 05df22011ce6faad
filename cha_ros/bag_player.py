"""Node `bag_player`: replays a bag (cha_ros.bag format) at its recorded timing.

Messages are published as the recorded CDR bytes (nothing is deserialized), except camera images
the recorder stored only compressed: a sensor_msgs/CompressedImage topic `<topic>/compressed`
without a raw `<topic>` in the bag is decoded and published as sensor_msgs/Image on `<topic>`, so
every node replays a compressed bag as it would the raw one. Topics recorded
as latched are published reliable + transient_local, the others reliable with a queue of 100.
With publish_clock the bag time goes out on /clock, so nodes with use_sim_time follow the bag.

Paced playback (pace_after + pace_topic): before each message on pace_after (and at the end of
a pass) the player waits, at most pace_timeout_s, for the graph's output on pace_topic with the
header stamp of the previous pace_after message (e.g. the /avatar_frame of the previous camera
image: that frame's other messages, in any order, are out by then), and goes on with the bag's
timing from there. Every input is then processed on any machine, however loaded: what tests and
deterministic replays need (a live graph on newest-only streams drops the frames it cannot keep
up with instead).

    python -m cha_ros.bag_player --ros-args -p bag:=bags/run1 -p rate:=2.0
"""
from __future__ import annotations

import argparse
import struct
import sys
import time
from dataclasses import dataclass

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CompressedImage
from rosgraph_msgs.msg import Clock

from cha_ros.bag import BagReader
from cha_ros.conversions import get_message, header_stamp_ns, ns_to_stamp
from cha_ros.image_codec import COMPRESSED_SUFFIX, COMPRESSED_TYPE, RAW_TYPE, decompress_image
from cha_ros.node_tools import LATCHED, RELIABLE_QUEUE, declare

CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
CLOCK_PERIOD_S = 0.05


def declare_string_list(node: Node, name: str, description: str) -> list[str]:
    """A string-list parameter whose default is empty (rclpy cannot infer a type from [])."""
    value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY,
                                   ParameterDescriptor(description=description)).value
    return [item for item in (value or []) if item]


@dataclass
class PlaybackSchedule:
    """Maps bag log times to monotonic wall times for a playback rate (> 0)."""

    rate: float
    first_log_time_ns: int
    wall_start_s: float

    def __post_init__(self):
        if not self.rate > 0.0:
            raise ValueError(f"rate must be > 0, got {self.rate}")

    def due_s(self, log_time_ns: int) -> float:
        return self.wall_start_s + (log_time_ns - self.first_log_time_ns) * 1e-9 / self.rate

    def bag_time_ns(self, wall_s: float) -> int:
        return self.first_log_time_ns + int((wall_s - self.wall_start_s) * self.rate * 1e9)


def has_leading_header(type_name: str) -> bool:
    """True if the message type starts with a std_msgs/Header (its stamp can be rewritten in place)."""
    fields = get_message(type_name).get_fields_and_field_types()
    return next(iter(fields.items()), (None, None)) == ("header", "std_msgs/Header")


def decoded_image_topics(bag_topics: dict[str, tuple[str, str]]) -> dict[str, str]:
    """{`<topic>/compressed`: `<topic>`} for the bag's compressed image topics that have no raw twin."""
    return {topic: topic[:-len(COMPRESSED_SUFFIX)] for topic, (type_name, _) in bag_topics.items()
            if type_name == COMPRESSED_TYPE and topic.endswith(COMPRESSED_SUFFIX)
            and topic[:-len(COMPRESSED_SUFFIX)] not in bag_topics}


def decode_image_cdr(data: bytes) -> bytes:
    """CDR of the sensor_msgs/Image that a CDR sensor_msgs/CompressedImage decodes to."""
    return serialize_message(decompress_image(deserialize_message(bytes(data), CompressedImage)))


def restamp_cdr(data: bytes, stamp_ns: int) -> bytes:
    """Rewrite header.stamp of a CDR message that starts with a std_msgs/Header.

    Layout: 4 bytes of encapsulation (byte 1: 0 big endian, 1 little endian), then
    int32 sec and uint32 nanosec.
    """
    if len(data) < 12:
        raise ValueError(f"CDR message of {len(data)} bytes has no header stamp")
    order = "<" if data[1] & 1 else ">"
    patched = bytearray(data)
    struct.pack_into(f"{order}iI", patched, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    return bytes(patched)


class BagPlayer(Node):
    def __init__(self):
        super().__init__("bag_player")
        self.bag_path = declare(self, "bag", "", "bag directory or .mcap file to replay")
        self.rate = float(declare(self, "rate", 1.0, "playback speed factor (2.0 = twice as fast)"))
        self.loop = declare(self, "loop", False, "restart at the end of the bag, forever")
        self.passes = declare(self, "passes", 1, "times the bag is played (loop: forever)")
        self.replay_after_topic = declare(self, "replay_after_topic", "",
                                          "before each pass after the first, wait for a message on this latched "
                                          "topic (e.g. /avatar: pass 1 builds the avatar, pass 2 animates it)")
        self.replay_wait_timeout_s = float(declare(self, "replay_wait_timeout_s", 600.0,
                                                   "longest wait for replay_after_topic, s (then play anyway)"))
        self.replay_delay_s = float(declare(self, "replay_delay_s", 0.0,
                                            "seconds between the replay_after_topic message and the next pass "
                                            "(time for its consumers to get ready)"))
        self.start_delay_s = float(declare(self, "start_delay_s", 1.0,
                                           "seconds to wait after creating publishers (matching)"))
        self.publish_clock = declare(self, "publish_clock", True, "publish the bag time on /clock")
        self.exit_on_end = declare(self, "exit_on_end", True, "exit with code 0 at the end of the bag")
        self.duration_s = float(declare(self, "duration_s", 0.0,
                                        "stop playing after this many seconds (0 = play to the end, or "
                                        "forever with loop)"))
        self.restamp = declare(self, "restamp", False,
                               "live-camera mode: header stamps become the wall-clock time at which the "
                               "message is due (same original stamp -> same new stamp on every topic); "
                               "use with publish_clock false")
        self.wait_timeout_s = float(declare(self, "wait_timeout_s", 10.0,
                                            "longest wait for the wait_for_subscribers topics, s"))
        self.pace_after = declare(self, "pace_after", "",
                                  "paced playback: before each message on this played topic, wait for pace_topic's "
                                  "output for the previous one")
        self.pace_topic = declare(self, "pace_topic", "",
                                  "paced playback: the output topic (leading std_msgs/Header) whose message with "
                                  "the stamp of a pace_after message is waited for")
        self.pace_timeout_s = float(declare(self, "pace_timeout_s", 30.0,
                                            "longest wait for one paced output, s (then play on)"))
        self.pace_from_pass = declare(self, "pace_from_pass", 1,
                                      "first pass that is paced (2: pass 1 builds the avatar, pass 2 animates it)")
        selected = declare_string_list(self, "topics", "topics to replay (empty = all)")
        self.wait_for = declare_string_list(self, "wait_for_subscribers",
                                            "topics (`topic` or `topic:count`) that need subscribers before playback starts")
        if not self.bag_path:
            raise ValueError("parameter 'bag' is required")
        if not self.rate > 0.0:
            raise ValueError(f"rate must be > 0, got {self.rate}")
        if self.passes < 1 or self.replay_delay_s < 0:
            raise ValueError(f"need passes >= 1 and replay_delay_s >= 0, got {self.passes}, {self.replay_delay_s}")
        if bool(self.pace_after) != bool(self.pace_topic) or not self.pace_timeout_s > 0 or self.pace_from_pass < 1:
            raise ValueError("paced playback needs both pace_after and pace_topic, pace_timeout_s > 0 and "
                             f"pace_from_pass >= 1; got {self.pace_after!r}, {self.pace_topic!r}, "
                             f"{self.pace_timeout_s}, {self.pace_from_pass}")
        self.replay_signal_received = False
        self.paced_stamps: set[int] = set()
        self.pace_subscription = None
        self.reader = BagReader(self.bag_path)
        bag_topics = self.reader.topics()
        missing = [topic for topic in selected if topic not in bag_topics and
                   topic + COMPRESSED_SUFFIX not in bag_topics]
        if missing:
            self.get_logger().warning(f"topics not in the bag: {missing}")
        # Decoded compressed images go out under the raw name: the names selected and paced by.
        self.decoded = decoded_image_topics(bag_topics)
        self.published_names = {topic: self.decoded.get(topic, topic) for topic in bag_topics}
        self.topics = {t: v for t, v in bag_topics.items() if not selected or self.published_names[t] in selected}
        if self.publish_clock:
            self.topics.pop("/clock", None)  # the player's own /clock replaces a recorded one
        self.publishers_by_topic = {
            topic: self.create_publisher(get_message(RAW_TYPE if topic in self.decoded else type_name),
                                         self.published_names[topic], LATCHED if qos == "latched" else RELIABLE_QUEUE)
            for topic, (type_name, qos) in self.topics.items()}
        self.clock_publisher = self.create_publisher(Clock, "/clock", CLOCK_QOS) if self.publish_clock else None
        self.restamped_topics = {topic for topic, (type_name, _) in self.topics.items()
                                 if self.restamp and has_leading_header(type_name)}
        self.total = self._message_total()
        self.get_logger().info(f"bag {self.bag_path}: {len(self.topics)} topics, "
                               f"{self.total if self.total is not None else '?'} messages, rate {self.rate}")

    def _message_total(self) -> int | None:
        counts = self.reader.message_counts()
        if counts is None:
            return None
        return sum(count for topic, count in counts.items() if topic in self.topics)

    def _wait(self, until_s: float, schedule: PlaybackSchedule | None = None) -> None:
        """Spin (services, clock) until the monotonic time `until_s`."""
        while True:
            remaining = until_s - time.monotonic()
            if remaining <= 0.0:
                return
            rclpy.spin_once(self, timeout_sec=min(remaining, CLOCK_PERIOD_S))
            if schedule is not None and self.clock_publisher is not None:
                self._publish_clock(schedule.bag_time_ns(min(time.monotonic(), until_s)))

    def _publish_clock(self, bag_time_ns: int) -> None:
        self.clock_publisher.publish(Clock(clock=ns_to_stamp(bag_time_ns)))

    def wait_for_subscribers(self) -> None:
        """Wait (bounded) until each `topic[:count]` of wait_for_subscribers has enough subscribers.

        Any topic of the graph may be named, not only played ones: waiting for the recorder
        and viewer to subscribe to a pipeline's outputs keeps them from missing its first frames.
        """
        deadline = time.monotonic() + self.wait_timeout_s
        for entry in self.wait_for:
            topic, _, count = entry.partition(":")
            wanted = int(count) if count else 1
            while self.count_subscribers(topic) < wanted and time.monotonic() < deadline:
                rclpy.spin_once(self, timeout_sec=0.05)
            if self.count_subscribers(topic) < wanted:
                self.get_logger().warning(f"{topic}: {self.count_subscribers(topic)} of {wanted} subscribers "
                                          f"after {self.wait_timeout_s:.0f} s; starting anyway")

    def wait_for_replay_signal(self) -> None:
        """Block (spinning) until a message is on replay_after_topic or the wait times out."""
        deadline = time.monotonic() + self.replay_wait_timeout_s
        topic = self.resolve_topic_name(self.replay_after_topic)
        self.get_logger().info(f"waiting up to {self.replay_wait_timeout_s:.0f} s for a message on {topic} "
                               "before the next pass")
        type_name = self._topic_type(topic, deadline)
        if type_name is not None:
            subscription = self.create_subscription(get_message(type_name), topic, self._on_replay_signal,
                                                    LATCHED, raw=True)
            while not self.replay_signal_received and time.monotonic() < deadline:
                rclpy.spin_once(self, timeout_sec=0.1)
            self.destroy_subscription(subscription)
        if self.replay_signal_received:
            self.get_logger().info(f"{topic} arrived: next pass in {self.replay_delay_s:.1f} s")
            self._wait(time.monotonic() + self.replay_delay_s)
        else:
            self.get_logger().warning(f"no message on {topic} after {self.replay_wait_timeout_s:.0f} s; playing anyway")
        self.replay_signal_received = False

    def _on_replay_signal(self, _) -> None:
        self.replay_signal_received = True

    def _topic_type(self, topic: str, deadline_s: float) -> str | None:
        """The type name of a graph topic, once discovered (spinning until the monotonic deadline)."""
        while True:
            type_name = next((types[0] for name, types in self.get_topic_names_and_types() if name == topic), None)
            if type_name is not None or time.monotonic() >= deadline_s:
                return type_name
            rclpy.spin_once(self, timeout_sec=0.1)

    def subscribe_pace_topic(self) -> None:
        """Subscribe to pace_topic once it has a publisher (at most pace_timeout_s)."""
        topic = self.resolve_topic_name(self.pace_topic)
        type_name = self._topic_type(topic, time.monotonic() + self.pace_timeout_s)
        if type_name is None:
            self.get_logger().warning(f"pace_topic {topic} has no publisher after {self.pace_timeout_s:.0f} s: "
                                      "playing unpaced")
            return
        self.pace_subscription = self.create_subscription(
            get_message(type_name), topic, lambda data: self.paced_stamps.add(header_stamp_ns(data)),
            RELIABLE_QUEUE, raw=True)

    def wait_for_paced_output(self, stamp_ns: int) -> float:
        """Spin until pace_topic carries a message stamped stamp_ns (at most pace_timeout_s);
        returns the seconds waited. The clock stands still meanwhile."""
        started = time.monotonic()
        while stamp_ns not in self.paced_stamps and time.monotonic() < started + self.pace_timeout_s:
            rclpy.spin_once(self, timeout_sec=0.01)
        if stamp_ns not in self.paced_stamps:
            self.get_logger().warning(f"no {self.pace_topic} stamped {stamp_ns} after {self.pace_timeout_s:.0f} s; "
                                      "playing on")
        self.paced_stamps.discard(stamp_ns)
        return time.monotonic() - started

    def play_once(self, deadline_s: float, paced: bool = False) -> int:
        """Publish the bag once (until the monotonic deadline); returns the number of messages published.
        paced: wait for pace_topic's output for each pace_after message (see the module docstring)."""
        schedule = None
        published = 0
        paced_stamp = None
        last_report = time.monotonic()
        paced = paced and self.pace_subscription is not None
        if paced:
            # a pass repeats the stamps of the one before: only outputs of this pass count (an earlier
            # pass's output for the same stamp, e.g. the body preview while the avatar was built, does not)
            self.paced_stamps.clear()
        for topic, _, log_time_ns, data in self.reader.messages(list(self.topics)):
            if time.monotonic() >= deadline_s:
                break
            if schedule is None:
                schedule = PlaybackSchedule(self.rate, log_time_ns, time.monotonic())
                wall_offset_ns = time.time_ns() - int(schedule.wall_start_s * 1e9)
            self._wait(schedule.due_s(log_time_ns), schedule)
            if topic in self.decoded:
                data = decode_image_cdr(data)
            if paced and self.published_names[topic] == self.pace_after and paced_stamp is not None:
                schedule.wall_start_s += self.wait_for_paced_output(paced_stamp)
            if self.clock_publisher is not None:
                self._publish_clock(log_time_ns)
            if topic in self.restamped_topics:
                due_s = schedule.due_s(header_stamp_ns(data))
                data = restamp_cdr(data, int(due_s * 1e9) + wall_offset_ns)
            self.publishers_by_topic[topic].publish(bytes(data))
            published += 1
            if paced and self.published_names[topic] == self.pace_after:
                paced_stamp = header_stamp_ns(data)
            if time.monotonic() - last_report >= 2.0:
                last_report = time.monotonic()
                share = f" ({100.0 * published / self.total:.0f}%)" if self.total else ""
                self.get_logger().info(f"played {published} messages{share}, "
                                       f"bag time {(log_time_ns - schedule.first_log_time_ns) * 1e-9:.1f} s")
        if paced_stamp is not None:
            self.wait_for_paced_output(paced_stamp)
        return published

    def run(self) -> int:
        self.wait_for_subscribers()
        if self.pace_topic:
            self.subscribe_pace_topic()
        self._wait(time.monotonic() + self.start_delay_s)
        deadline_s = time.monotonic() + self.duration_s if self.duration_s > 0 else float("inf")
        played = 0
        while True:
            published = self.play_once(deadline_s, paced=bool(self.pace_topic) and played + 1 >= self.pace_from_pass)
            played += 1
            self.get_logger().info(f"end of bag (pass {played}): {published} messages published")
            if (not self.loop and played >= self.passes) or time.monotonic() >= deadline_s:
                break
            if self.replay_after_topic:
                self.wait_for_replay_signal()
        # Reliable messages still in flight when the process exits are lost: let them go out.
        self._wait(time.monotonic() + 0.5)
        if not self.exit_on_end:
            rclpy.spin(self)
        return 0


def cli_arguments(argv: list[str]) -> list[str]:
    """`cha play BAG [--rate R] [--loop] [--topics T ...] [--no-clock]` -> ROS arguments."""
    parser = argparse.ArgumentParser(prog="cha play", description="replay a bag")
    parser.add_argument("bag", nargs="?", help="bag directory or .mcap file")
    parser.add_argument("--rate", type=float, help="playback speed factor")
    parser.add_argument("--loop", action="store_true", help="restart at the end")
    parser.add_argument("--topics", nargs="+", help="topics to replay (default all)")
    parser.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    options = parser.parse_args(remove_ros_args(["cha play", *argv])[1:])
    overrides = []
    if options.bag:
        overrides += ["-p", f"bag:={options.bag}"]
    if options.rate is not None:
        overrides += ["-p", f"rate:={options.rate}"]
    if options.loop:
        overrides += ["-p", "loop:=true"]
    if options.topics:
        overrides += ["-p", f"topics:=[{','.join(options.topics)}]"]
    if options.no_clock:
        overrides += ["-p", "publish_clock:=false"]
    return [*argv, "--ros-args", *overrides] if overrides else list(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of `python -m cha_ros.bag_player` and `cha play` (argv without program name)."""
    argv = sys.argv[1:] if argv is None else argv
    rclpy.init(args=["bag_player", *cli_arguments(argv)])
    node = None
    try:
        node = BagPlayer()
        return node.run()
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    except (ValueError, FileNotFoundError) as error:
        print(f"bag_player: {error}", file=sys.stderr)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())

"""Node `recorder`: records topics into a bag (cha_ros.bag format) without deserializing.

Subscriptions are raw (CDR bytes straight into the bag), reliable with a queue of 100;
topics whose publishers offer transient_local are subscribed transient_local and stored as
latched. With an empty `topics` list every discovered topic is recorded; discovery repeats
every second. SIGINT/SIGTERM close the bag; a SIGKILL leaves it readable up to its last chunk.

Camera images (`images`): 'compressed' (default) records each sensor_msgs/Image topic as
sensor_msgs/CompressedImage (JPEG of `jpeg_quality`) on `<topic>/compressed`, which the bag
player replays decoded on `<topic>`; 'raw' records the Image bytes; 'both' does both. Images
JPEG cannot hold (depth, 16-bit) are recorded raw whatever the setting.

    python -m cha_ros.recorder --ros-args -p output:=bags/run1 -p "topics:=[/camera/image]"
"""
from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import Image

from cha_ros.bag import BagWriter
from cha_ros.bag_player import declare_string_list
from cha_ros.conversions import get_message
from cha_ros.image_codec import COMPRESSED_SUFFIX, COMPRESSED_TYPE, RAW_TYPE, compress_image
from cha_ros.node_tools import declare, run_node

DEFAULT_EXCLUDE = ("/rosout", "/parameter_events")
IMAGE_MODES = ("raw", "compressed", "both")
JPEG_QUALITY = 90
"""Default quality of recorded images (high: replayed bags feed the pipeline again); a 512x512 frame of
the real test video takes ~17 kB, raw 786 kB (`cha bench viewer`)."""


def recording_qos(offered: list[QoSProfile]) -> tuple[QoSProfile, str]:
    """Subscription QoS matching every offered profile, and the bag's qos kind for the topic.

    Reliable unless a publisher is best effort (a reliable reader cannot match it);
    transient_local when a publisher offers it, so a latched message sent before the
    recorder started is recorded too.
    """
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered)
    latched = any(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                     reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
    return qos, "latched" if latched else "default"


class Recorder(Node):
    def __init__(self, **node_options):
        super().__init__("recorder", **node_options)
        output = declare(self, "output", "", "bag directory to create")
        self.wanted = declare_string_list(self, "topics", "topics to record (empty = all discovered)")
        self.exclude = set(declare_string_list(self, "exclude", "topics never recorded")) | set(DEFAULT_EXCLUDE)
        self.max_duration_s = float(declare(self, "max_duration_s", 0.0,
                                            "stop after this many seconds (0 = unlimited)"))
        log_clock = declare(self, "log_clock", "ros",
                            "time written as each message's log time: 'ros' (the node clock, bag time "
                            "under use_sim_time) or 'system' (wall-clock receive time, for latency analysis)")
        self.images = declare(self, "images", "compressed",
                              "camera images (sensor_msgs/Image topics): 'compressed' (JPEG on <topic>/compressed), "
                              "'raw' or 'both'")
        self.jpeg_quality = declare(self, "jpeg_quality", JPEG_QUALITY, "JPEG quality of compressed images, 1..100")
        if self.images not in IMAGE_MODES or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"images must be one of {IMAGE_MODES} and jpeg_quality in 1..100, got "
                             f"{self.images!r}, {self.jpeg_quality}")
        if log_clock not in ("ros", "system"):
            raise ValueError(f"log_clock must be 'ros' or 'system', got {log_clock!r}")
        self.log_clock = self.get_clock() if log_clock == "ros" else Clock(clock_type=ClockType.SYSTEM_TIME)
        if not output:
            raise ValueError("parameter 'output' is required")
        self.bag = BagWriter(output)
        self.subscriptions_by_topic = {}
        self.compressed_topics: dict[str, str] = {}  # <topic>/compressed -> qos kind
        self.kinds: dict[str, str] = {}
        self.started = time.monotonic()
        # Steady clock: with use_sim_time the ROS clock stands still until a player publishes /clock.
        self.create_timer(1.0, self.discover, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.discover()
        self.get_logger().info(f"recording to {output}: "
                               f"{', '.join(self.wanted) if self.wanted else 'all topics'}")

    def discover(self) -> None:
        if self.max_duration_s > 0.0 and time.monotonic() - self.started >= self.max_duration_s:
            self.get_logger().info(f"max_duration_s {self.max_duration_s} reached")
            self.bag.close()
            rclpy.try_shutdown(context=self.context)
            return
        self.bag.flush_if_due()
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscriptions_by_topic or topic in self.exclude or topic in self.compressed_topics:
                continue
            if self.wanted and topic not in self.wanted:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            self.subscribe(topic, types[0], [info.qos_profile for info in publishers])

    def subscribe(self, topic: str, type_name: str, offered: list[QoSProfile]) -> None:
        compress = self.images != "raw" and type_name in (RAW_TYPE, "sensor_msgs/Image")
        try:
            message_type = get_message(type_name)
            qos, kind = recording_qos(offered)
            self.kinds[topic] = kind
            if compress:
                self.bag.add_topic(topic + COMPRESSED_SUFFIX, COMPRESSED_TYPE, kind)
                self.compressed_topics[topic + COMPRESSED_SUFFIX] = kind
            if not compress or self.images == "both":
                self.bag.add_topic(topic, type_name, kind)
        except (ImportError, AttributeError, KeyError, ValueError) as error:
            self.get_logger().error(f"cannot record {topic} ({type_name}): {error}")
            self.exclude.add(topic)
            return
        callback = self.on_image if compress else self.on_message
        self.subscriptions_by_topic[topic] = self.create_subscription(
            message_type, topic, lambda data, topic=topic: callback(topic, data), qos, raw=True)
        recorded = {"raw": topic, "compressed": topic + COMPRESSED_SUFFIX,
                    "both": f"{topic} and {topic + COMPRESSED_SUFFIX}"}[self.images if compress else "raw"]
        self.get_logger().info(f"recording {recorded} [{type_name}{', JPEG' if compress else ''}] ({kind})")

    def on_message(self, topic: str, data: bytes) -> None:
        self.bag.write(topic, data, self.log_clock.now().nanoseconds)

    def on_image(self, topic: str, data: bytes) -> None:
        """A camera image as JPEG on <topic>/compressed (and raw with images 'both'); raw where JPEG
        cannot hold its encoding."""
        log_time_ns = self.log_clock.now().nanoseconds
        try:
            compressed = compress_image(deserialize_message(data, Image), self.jpeg_quality)
        except ValueError as error:
            if topic not in self.bag.topics:
                self.get_logger().warning(f"{topic}: {error}; recording it raw")
                self.bag.add_topic(topic, RAW_TYPE, self.kinds[topic])
            self.bag.write(topic, data, log_time_ns)
            return
        self.bag.write(topic + COMPRESSED_SUFFIX, serialize_message(compressed), log_time_ns)
        if self.images == "both":
            self.bag.write(topic, data, log_time_ns)

    def destroy_node(self):
        self.bag.close()
        summary = f"closed {self.bag.path}: {self.bag.message_count} messages"
        if self.context.ok():
            self.get_logger().info(summary)
        else:  # after Ctrl-C the context is gone and rosout with it
            print(f"[recorder] {summary}", file=sys.stderr)
        return super().destroy_node()


def cli_arguments(argv: list[str]) -> list[str]:
    """`cha record OUTPUT [--topics T ...] [--exclude T ...] [--max-duration S] [--images MODE]` -> ROS arguments."""
    parser = argparse.ArgumentParser(prog="cha record", description="record topics into a bag")
    parser.add_argument("output", nargs="?", help="bag directory to create")
    parser.add_argument("--topics", nargs="+", help="topics to record (default all)")
    parser.add_argument("--exclude", nargs="+", help="topics not to record")
    parser.add_argument("--max-duration", type=float, help="stop after this many seconds")
    parser.add_argument("--images", choices=IMAGE_MODES,
                        help="camera images as JPEG (compressed, the default), raw, or both")
    options = parser.parse_args(remove_ros_args(["cha record", *argv])[1:])
    overrides = []
    if options.output:
        overrides += ["-p", f"output:={options.output}"]
    if options.topics:
        overrides += ["-p", f"topics:=[{','.join(options.topics)}]"]
    if options.exclude:
        overrides += ["-p", f"exclude:=[{','.join(options.exclude)}]"]
    if options.max_duration is not None:
        overrides += ["-p", f"max_duration_s:={options.max_duration}"]
    if options.images:
        overrides += ["-p", f"images:={options.images}"]
    return [*argv, "--ros-args", *overrides] if overrides else list(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of `python -m cha_ros.recorder` and `cha record` (argv without program name)."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        return run_node(Recorder, ["recorder", *cli_arguments(argv)])
    except (ValueError, FileExistsError) as error:
        print(f"recorder: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""``ros2 run craft_sim bag_recorder``: record episodes into rosbag2 bags (``ros2 bag
record`` is not on PyPI).

    ros2 run craft_sim bag_recorder --ros-args -p out_dir:=runs/bags -p storage:=mcap

Subscribes with ``raw=True`` (the serialized bytes are written as they came, never
re-serialized) to the topics of an episode, with the QoS their publishers offer
(``interface.TOPICS``): ``observation``, ``observation_image``, ``state_layout``,
``episode_goal`` (latched), ``episode_result``, ``action``, ``waypoint`` and
``reference_trajectory``. Writes one bag per episode, ``<out_dir>/episode_<id>`` (6
digits), split on the episode id of the messages (``craft_sim.recording.EpisodeBags``), or with
``-p per_episode:=false`` one bag for the whole run, ``<out_dir>/run_<date>_<time>``.
Timestamps are the reception times.

SIGINT and SIGTERM finish the bags that are open (closed and renamed into place) before
the node exits with status 0: a bag folder is always complete; an unfinished one (the
process was SIGKILLed) is ``<name>.partial``. See docs/ros.md, "Bags".
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable
from typing import Any

import rclpy
from case_msgs.msg import EpisodeGoal, ReferenceTrajectory
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions

from ..bags import STORAGES, TopicQos
from ..recording import (EpisodeBags, Message, RunBag, cdr_episode_id, cdr_stamp,
                         state_episode_id, unique_bag_path)
from .interface import TOPICS
from .params import ConfigError, ConfigUpdater, declare_config, startup_param

# Messages whose CDR bytes have a std_msgs/Header and then the uint32 episode_id.
WITH_EPISODE_ID = ("observation", "action", "waypoint", "episode_result")
READER_DEPTH = 10_000  # messages each subscription can hold before the recorder takes them
# The topics of an episode (relative names: a namespace applies).
EPISODE_TOPICS = ("episode_goal", "observation", "observation_image", "state_layout",
                  "action", "waypoint", "reference_trajectory", "episode_result")


@dataclass(frozen=True)
class RecorderConfig:
    # The bags and subscriptions are made at start-up: every parameter is read-only.
    out_dir: str = startup_param("runs/bags", "folder of the bags (created if missing)")
    storage: str = startup_param("mcap", "bag storage: 'mcap' or 'sqlite3'")
    per_episode: bool = startup_param(True, "one bag per episode (else one bag for the "
                                            "whole run)")
    topics: tuple[str, ...] = startup_param((), "topics to record (names of "
                                                "interface.TOPICS); empty: the episode topics")
    prefix: str = startup_param("episode", "per-episode bag names: <prefix>_<episode id>")
    close_delay: float = startup_param(0.5, "seconds between an episode's result and the "
                                            "closing of its bag (messages still on their way)")
    pending_timeout: float = startup_param(5.0, "seconds a message waits for its episode's "
                                                "goal (or its observation) before it is "
                                                "dropped")

    def __post_init__(self) -> None:
        if self.storage not in STORAGES:
            raise ValueError(f"parameter storage must be one of {list(STORAGES)}, got "
                             f"{self.storage!r}")
        if not self.out_dir:
            raise ValueError("parameter out_dir must not be empty")
        unknown = [t for t in self.topics if t not in TOPICS]
        if unknown:
            raise ValueError(f"parameter topics: unknown topics {unknown}; known: "
                             f"{sorted(TOPICS)}")
        if self.per_episode and self.topics and "episode_goal" not in self.topics:
            raise ValueError("parameter topics must include episode_goal with per_episode "
                             "(the goal opens each episode's bag)")
        if not self.prefix or "/" in self.prefix:
            raise ValueError(f"parameter prefix must be a non-empty name without '/', got "
                             f"{self.prefix!r}")
        for name in ("close_delay", "pending_timeout"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"parameter {name} must be >= 0, got {getattr(self, name)}")


def reader_qos(qos: QoSProfile) -> QoSProfile:
    """The publisher's reliability and durability, with a deep history (READER_DEPTH): a
    recorder that falls behind for a moment (a busy machine) loses nothing, while the
    publisher's own history (the depth of interface.TOPICS) is what a late start gets."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH,
                      reliability=qos.reliability, durability=qos.durability)


def topic_qos(qos: QoSProfile) -> TopicQos:
    return TopicQos(depth=int(qos.depth),
                    reliable=qos.reliability == ReliabilityPolicy.RELIABLE,
                    transient_local=qos.durability == DurabilityPolicy.TRANSIENT_LOCAL,
                    keep_all=qos.history == HistoryPolicy.KEEP_ALL)


def type_name(msg_type: type) -> str:
    """'case_msgs/msg/Observation' of a generated message class."""
    module = msg_type.__module__.split(".")  # e.g. case_msgs.msg._observation
    return f"{module[0]}/{module[1]}/{msg_type.__name__}"


class Recorder(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("bag_recorder", **kwargs)
        self.config = c = declare_config(self, RecorderConfig)
        out = Path(c.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        log = self.get_logger().info
        if c.per_episode:
            self.bags: Any = EpisodeBags(out, c.storage, c.prefix, c.close_delay,
                                         c.pending_timeout, log=log)
        else:
            name = time.strftime("run_%Y%m%d_%H%M%S")
            self.bags = RunBag(unique_bag_path(out, name), c.storage, log=log)
        self.subscriptions_by_topic: dict[str, tuple[str, str, TopicQos]] = {}
        for topic in c.topics or EPISODE_TOPICS:
            msg_type, qos = TOPICS[topic][0], TOPICS[topic][1]
            sub = self.create_subscription(
                msg_type, topic,
                lambda data, info, t=topic: self._on_raw(t, data, info), reader_qos(qos),
                raw=True)
            self.subscriptions_by_topic[topic] = (sub.topic_name, type_name(msg_type),
                                                  topic_qos(qos))
        self.write_failures = 0
        # Every parameter is start-up only: the updater refuses each change, naming it.
        ConfigUpdater(self, RecorderConfig, lambda: self.config, lambda config: None)
        self.create_timer(0.1, self._tick)
        self.get_logger().info(
            f"recording {sorted(self.subscriptions_by_topic)} to {out} ({c.storage}, "
            + ("one bag per episode)" if c.per_episode else f"one bag: {self.bags.path})"))

    def _on_raw(self, topic: str, data: bytes, info: Any) -> None:
        name, msgtype, qos = self.subscriptions_by_topic[topic]
        stamp = int(info.get("received_timestamp") or 0) if isinstance(info, dict) else 0
        m = Message(name, msgtype, bytes(data), stamp or time.time_ns(), qos)
        if isinstance(self.bags, RunBag):
            self._write(topic, self.bags.data, m)
            return
        try:
            route = self._read(topic, m)
        except Exception as e:  # an undecodable message: kept out of the bags, logged
            self.get_logger().warning(f"{topic}: cannot read the message ({e}); not recorded",
                                      throttle_duration_sec=2.0)
            return
        self._write(topic, route, m)

    def _write(self, topic: str, take: Any, m: Message) -> None:
        """A failed write (disk full, a bag removed under us) loses that message, logged;
        the recorder carries on with the next one."""
        try:
            take(m)
        except OSError as e:
            self.write_failures += 1
            self.get_logger().error(f"{topic}: cannot write to the bag ({e}); "
                                    f"{self.write_failures} messages lost so far",
                                    throttle_duration_sec=2.0)

    def _tick(self) -> None:
        try:
            self.bags.tick()
        except OSError as e:
            self.get_logger().error(f"cannot finish a bag ({e})", throttle_duration_sec=2.0)

    def _read(self, topic: str, m: Message) -> Callable[[Message], None]:
        """Fill in what routing needs (episode id, link, stamp); the EpisodeBags method that
        takes the message. Per step only the header stamp and the episode id are read, from
        the CDR bytes; the rare goal and reference are deserialized."""
        if topic == "episode_goal":
            g = deserialize_message(m.data, EpisodeGoal)
            m.episode_id = int(g.episode_id)
            stamp = (int(g.header.stamp.sec), int(g.header.stamp.nanosec))
            tasks = tuple(sorted(g.tasks))
            return lambda m: self.bags.goal(m, stamp, tasks)
        if topic in ("observation_image", "human_view"):  # the observation's stamp
            m.link = cdr_stamp(m.data)[0]
        elif topic == "state_layout":
            m.episode_id = state_episode_id(m.data)
        elif topic == "reference_trajectory":
            m.tasks = tuple(sorted(deserialize_message(m.data, ReferenceTrajectory).tasks))
            m.stamp = cdr_stamp(m.data)[0]
        elif topic in WITH_EPISODE_ID:  # a header, then the episode_id
            m.episode_id = cdr_episode_id(m.data)
            if topic == "observation":
                m.link = cdr_stamp(m.data)[0]
            m.is_result = topic == "episode_result"
        else:  # e.g. the counters: whatever episode is running
            return self.bags.newest
        return self.bags.data

    def finish(self) -> list[Path]:
        return self.bags.close_all()


def main(args: list[str] | None = None) -> int:
    # Our own SIGINT/SIGTERM handlers: they only ask the loop to stop, so that the open bags
    # are finished; a second signal while finishing changes nothing.
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        try:
            node = Recorder()
        except (ConfigError, OSError) as e:
            print(f"bag_recorder: refused: {e}", file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            while stop["signal"] is None and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
        except ExternalShutdownException:
            pass
        return 0
    finally:
        if node is not None:
            bags = node.finish()
            why = signal.Signals(stop["signal"]).name if stop["signal"] else "shutdown"
            print(f"bag_recorder: {why}: finished {len(bags)} bag(s)"
                  + "".join(f"\n  {b}" for b in bags), flush=True)
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())

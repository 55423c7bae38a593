"""``ros2 run craft_sim bag_recorder``: record episodes into rosbag2 bags (``ros2 bag
record`` is not on PyPI).

    ros2 run craft_sim bag_recorder --ros-args -p out_dir:=runs/bags -p storage:=mcap

Subscribes with ``raw=True`` (the serialized bytes are written as they came, never
re-serialized) to the topics of an episode, with the QoS their publishers offer
(``interface.subscribe``: they match a publisher with default QoS too):
``craft/observation``, ``craft/observation_image``, ``craft/state``,
``craft/episode_goal`` (latched), ``craft/episode_result``, ``craft/action``,
``craft/waypoint`` and ``craft/reference_trajectory``. Writes one bag per episode,
``<out_dir>/episode_<id>`` (6 digits), split on the episode id of the messages
(``craft_sim.data.recording.EpisodeBags``), or with
``-p per_episode:=false`` one bag for the whole run, ``<out_dir>/run_<date>_<time>``.
Timestamps are the reception times. Every message is deserialized by rosbags
(``craft_sim.data.recording.read_routing``) for its ``episode_id`` and step; one that does not
deserialize is counted and logged, not recorded. A bag holds the messages of its
episode's simulator (the participant of its goal, which opens the bag only once a step of
the episode from that participant has come) and of its agent; another participant's are
counted and logged, not recorded, and so are oversized messages. A bag is closed when
its episode is complete (the result and every step it names), or when nothing more of it
has come for ``complete_timeout``, with a warning naming what is missing; every drop is
counted and logged. Health: a ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` once a second
(and at once when the level changes): OK, WARN after a drop, an unreadable message or an
incomplete bag, ERROR after a failed write (each for ``HEALTH_HOLD`` s), with every counter.

SIGINT and SIGTERM first take what is still queued (at most ``DRAIN_SECONDS``), then
finish the bags that are open (closed and renamed into place) before the node exits with
status 0: a bag folder is always complete; an unfinished one (the
process was SIGKILLed) is ``<name>.partial``. See docs/ros.md, "Bags".
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..data.bags import STORAGES, TopicQos
from ..data.recording import EpisodeBags, Message, RunBag, unique_bag_path
from .plumbing.diagnostics import (DIAGNOSTICS_PERIOD, ERROR, HEALTH_HOLD, OK, WARN,
                                   counters_publisher, publish_counters,
                                   diagnostics_publisher, health_status, publish_health)
from .plumbing.interface import EPISODE_GOAL, EPISODE_TOPICS, TOPICS, subscribe
from .plumbing.params import ConfigError, ConfigUpdater, declare_config, param
from .plumbing.participant import participant_of, same_participant

READER_DEPTH = 10_000  # messages each subscription can hold before the recorder takes them
DRAIN_SECONDS = 3.0  # at most this long, at a stop, to take what is still queued
# Counters whose increase means something was lost (WARN), or could not be written (ERROR).
LOSSES = ("unreadable", "dropped_stale", "dropped_no_goal", "dropped_unlinked",
          "bags_incomplete", "dropped_foreign", "unconfirmed_goals", "refused_oversize",
          "dropped_overflow", "refused_bags")
FAILURES = ("write_failures",)


@dataclass(frozen=True)
class RecorderConfig:
    # The bags and subscriptions are made at start-up: every parameter is read-only.
    out_dir: str = param("runs/bags", "folder of the bags (created if missing)",
                         read_only=True)
    storage: str = param("mcap", "bag storage: 'mcap' or 'sqlite3'", read_only=True)
    per_episode: bool = param(True, "one bag per episode (else one bag for the whole run)",
                              read_only=True)
    topics: tuple[str, ...] = param((), "topics to record (names of interface.TOPICS); "
                                        "empty: the episode topics", read_only=True)
    prefix: str = param("episode", "per-episode bag names: <prefix>_<episode id>",
                        read_only=True)
    close_delay: float = param(0.5, "seconds between an episode's completeness (its result "
                                    "and every step it names are in) and the closing of its "
                                    "bag (extra messages still on their way)", read_only=True)
    complete_timeout: float = param(10.0, "seconds without a message of an episode that has "
                                          "ended (its result, or a newer goal) but is not "
                                          "complete, before its bag is closed incomplete "
                                          "(with a warning)", read_only=True)
    pending_timeout: float = param(5.0, "seconds a message waits for its episode's goal (or "
                                        "its observation) before it is dropped",
                                   read_only=True)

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
        if self.per_episode and self.topics and EPISODE_GOAL not in self.topics:
            raise ValueError(f"parameter topics must include {EPISODE_GOAL} with per_episode "
                             "(the goal opens each episode's bag)")
        if not self.prefix or "/" in self.prefix:
            raise ValueError(f"parameter prefix must be a non-empty name without '/', got "
                             f"{self.prefix!r}")
        for name in ("close_delay", "complete_timeout", "pending_timeout"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"parameter {name} must be >= 0, got {getattr(self, name)}")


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
        log, warn = self.get_logger().info, self.get_logger().warning
        topics = c.topics or EPISODE_TOPICS
        self.subscriptions_by_topic: dict[str, tuple[str, str, TopicQos]] = {}
        self._alive_seen: dict[bytes, tuple[float, bool]] = {}  # participant -> (when, alive)
        for topic in topics:
            msg_type, qos = TOPICS[topic].type, TOPICS[topic].qos
            sub = subscribe(self, topic, lambda data, info, t=topic: self._on_raw(t, data, info),
                            depth=READER_DEPTH, raw=True)[0]
            self.subscriptions_by_topic[topic] = (sub.topic_name, type_name(msg_type),
                                                  topic_qos(qos))
        if c.per_episode:
            self.bags: Any = EpisodeBags(out, c.storage, c.prefix, c.close_delay,
                                         c.pending_timeout, c.complete_timeout, log=log,
                                         warn=warn, expect=self._has_publisher,
                                         topics=tuple(topics), same_source=same_participant,
                                         alive=self._alive)
        else:
            name = time.strftime("run_%Y%m%d_%H%M%S")
            self.bags = RunBag(unique_bag_path(out, name), c.storage, log=log, warn=warn)
        self.write_failures = 0
        self.received = 0
        # Every parameter is start-up only: the updater refuses each change, naming it.
        ConfigUpdater(self, RecorderConfig, lambda: self.config, lambda config: None)
        self._health_pub = diagnostics_publisher(self)
        self._counters_pub = counters_publisher(self)  # ~/counters, as every node has
        self._health: dict[str, Any] = {"level": 0, "seen": {}, "since": {}}
        self.create_timer(0.1, self._tick)
        self.create_timer(DIAGNOSTICS_PERIOD, self.publish_health)
        self.get_logger().info(
            f"recording {sorted(self.subscriptions_by_topic)} to {out} ({c.storage}, "
            + ("one bag per episode)" if c.per_episode else f"one bag: {self.bags.path})"))

    def _alive(self, source: bytes) -> bool:
        """Whether the participant `source` publishes one of the recorded topics (asked
        of the graph at most twice a second per participant: a flood asks once)."""
        now = time.monotonic()
        seen = self._alive_seen.get(source)
        if seen is None or now - seen[0] >= 0.5:
            alive = any(same_participant(bytes(p.endpoint_gid), source)
                        for name, _, _ in self.subscriptions_by_topic.values()
                        for p in self.get_publishers_info_by_topic(name))
            seen = self._alive_seen[source] = (now, alive)
            while len(self._alive_seen) > 64:
                del self._alive_seen[next(iter(self._alive_seen))]
        return seen[1]

    def _has_publisher(self, topic: str) -> bool:
        sub = self.subscriptions_by_topic.get(topic)
        return sub is not None and self.count_publishers(sub[0]) > 0

    def _on_raw(self, topic: str, data: bytes, info: Any) -> None:
        self.received += 1
        name, msgtype, qos = self.subscriptions_by_topic[topic]
        stamp = int(info.get("received_timestamp") or 0) if isinstance(info, dict) else 0
        m = Message(name, msgtype, bytes(data), stamp or time.time_ns(), qos, kind=topic,
                    source=participant_of(info if isinstance(info, dict) else None))
        self._write(topic, self.bags.add, m)

    def _write(self, topic: str, take: Callable[[Message], None], m: Message) -> None:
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
            self.write_failures += 1
            self.get_logger().error(f"cannot finish a bag ({e})", throttle_duration_sec=2.0)
        if self.health()[0] != self._health["level"]:
            self.publish_health()

    # --- health ----------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        out = {k: int(v) for k, v in self.bags.counts.items()}
        for k in ("messages", *LOSSES):
            out.setdefault(k, 0)
        out["write_failures"] = self.write_failures
        out["received"] = self.received
        out["open_bags"] = len(self.bags.bags)
        return out

    def health(self) -> tuple[int, str]:
        """(level, message): ERROR for HEALTH_HOLD s after a failed write, WARN for as long
        after a loss (a drop, an unreadable message, an incomplete bag), else OK."""
        counts, now, h = self.counts(), time.monotonic(), self._health
        for k in (*LOSSES, *FAILURES):
            if counts[k] > h["seen"].get(k, 0):
                h["since"][k] = now
            h["seen"][k] = counts[k]
        recent = [k for k, t in h["since"].items() if now - t < HEALTH_HOLD]
        if any(k in FAILURES for k in recent):
            level = ERROR
        else:
            level = WARN if recent else OK
        what = ", ".join(f"{k} {counts[k]}" for k in recent)
        message = (f"{what} (in the last {HEALTH_HOLD:g} s)" if recent else
                   f"recording: {counts['open_bags']} open bag(s), "
                   f"{len(self.bags.finished)} finished, {counts['messages']} messages")
        return level, message

    def publish_health(self) -> None:
        level, message = self.health()
        self._health["level"] = level
        counts = self.counts()
        publish_health(self, self._health_pub, [health_status(
            f"{self.get_name()}: bags", counts, level, message,
            [("out_dir", self.config.out_dir)])])
        publish_counters(self, self._counters_pub, counts,
                         message if level != OK else "")

    def drain(self, executor: Any, limit: float = DRAIN_SECONDS) -> int:
        """Take what is still queued for the recorder (at a stop) until nothing has come
        for 0.15 s or `limit` s have passed; the number of messages taken."""
        start, quiet = self.received, 0
        deadline = time.monotonic() + limit
        while quiet < 3 and time.monotonic() < deadline:
            before = self.received
            executor.spin_once(timeout_sec=0.05)
            quiet = quiet + 1 if self.received == before else 0
        return self.received - start

    def finish(self) -> list[Path]:
        bags = self.bags.close_all()
        self.publish_health()
        return bags


def main(args: list[str] | None = None) -> int:
    # Our own SIGINT/SIGTERM handlers: they only ask the loop to stop, so that what is
    # queued is taken and the open bags are finished; a second signal changes nothing.
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    executor = None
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
            if rclpy.ok():
                node.drain(executor)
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
            # After a stop signal only the exit is left: a later one of a burst must not
            # kill the process (-2) once its bags are finished.
            signal.signal(s, signal.SIG_IGN if stop["signal"] is not None else h)


if __name__ == "__main__":
    sys.exit(main())

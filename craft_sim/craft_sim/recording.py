"""What the bag recorder does, without ROS: which bag each serialized message goes to, and
when a bag is finished (``EpisodeBags``: one bag per episode; ``RunBag``: one bag for the
whole run). The node (``ros/recorder.py``) only hands over raw messages with the episode id
it read from them; this module imports no rclpy and no message package.

Per-episode splitting. A bag is opened by the episode's ``episode_goal`` (the simulator
publishes it before anything else of the episode, latched) and gets every message whose
episode id is that episode's. Messages can reach the recorder in another order than they
were published when they travel on different topics, so:

- a message of an episode whose goal has not arrived yet waits (``pending_timeout``) for
  it; the goal then takes it along (a message that is still waiting when the time is up,
  or whose episode is older than the newest goal, is dropped and counted);
- messages that carry no episode id are linked to one: ``observation_image`` by the
  header stamp it shares with its ``observation``; ``reference_trajectory`` by its header
  stamp and task list: the episode with the same tasks whose goal stamp is the latest one
  not after it (the policy publishes it after the goal and before the episode's first
  action; the stamps are the nodes' clocks, one machine's system time). An image that
  cannot be linked within ``pending_timeout`` goes to the newest open episode, a reference
  that no goal fits is dropped;
- a bag is closed ``close_delay`` seconds after its ``episode_result`` (what is still on
  its way gets in), or when a newer episode's goal has been there that long, or at exit;
- a goal with the id of an open episode but another stamp is a restarted simulator: the
  old bag is closed and a new one opened (bag names get a suffix ``_1``, ``_2``, ... when
  the name is taken).
"""

from __future__ import annotations

import json
import struct
import time
from collections import Counter
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .bags import PARTIAL, BagWriter, TopicQos

# --- reading what routing needs straight from the CDR bytes ----------------------------------
def cdr_stamp(data: bytes) -> tuple[tuple[int, int], int]:
    """((sec, nanosec), offset after the header) of a serialized message that starts with a
    std_msgs/Header (CDR: a 4-byte encapsulation header, then stamp.sec int32,
    stamp.nanosec uint32, frame_id as uint32 length + bytes with the NUL)."""
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError("not a CDR message with a header")
    e = "<" if data[1] == 1 else ">"
    sec, nanosec, n = struct.unpack_from(e + "iII", data, 4)
    end = 16 + n
    if end > len(data):
        raise ValueError("truncated CDR header")
    return (sec, nanosec), end


def cdr_episode_id(data: bytes) -> int:
    """The uint32 right after the header (episode_id of Observation, Action, Waypoint,
    EpisodeGoal and EpisodeResult)."""
    _, end = cdr_stamp(data)
    at = 4 + ((end - 4 + 3) & ~3)  # aligned to 4, counted from after the encapsulation
    if at + 4 > len(data):
        raise ValueError("truncated CDR message: no episode_id")
    return struct.unpack_from("<I" if data[1] == 1 else ">I", data, at)[0]


def cdr_string(data: bytes) -> str:
    """The text of a serialized std_msgs/String."""
    if len(data) < 8 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError("not a CDR std_msgs/String")
    (n,) = struct.unpack_from("<I" if data[1] == 1 else ">I", data, 4)
    if 8 + n > len(data) or n == 0:
        raise ValueError("truncated CDR string")
    return data[8:8 + n - 1].decode()


def state_episode_id(data: bytes) -> int:
    """episode_id of a serialized state_layout (std_msgs/String with the state JSON)."""
    try:
        value = json.loads(cdr_string(data))["episode_id"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise ValueError(f"state_layout without an episode_id ({e})") from None
    if not isinstance(value, int):
        raise ValueError(f"state_layout episode_id is {value!r}")
    return value


@dataclass
class Message:
    topic: str
    msgtype: str
    data: bytes
    timestamp: int  # ns
    qos: TopicQos | None = None
    episode_id: int | None = None
    link: Hashable | None = None  # e.g. the header stamp an observation shares with its image
    # Routing by time: the message belongs to the episode with these tasks whose goal stamp
    # is the latest one <= stamp (both (sec, nanosec)).
    tasks: tuple[str, ...] | None = None
    stamp: tuple[int, int] | None = None
    is_result: bool = False  # the episode's result: its bag closes close_delay later
    arrived: float = 0.0  # monotonic


@dataclass
class _Open:
    writer: BagWriter
    episode_id: int
    goal_stamp: tuple[int, int]
    tasks: tuple[str, ...]
    opened: float
    ended: float | None = None  # when its result came (or a newer goal)


def unique_bag_path(out_dir: Path, name: str) -> Path:
    path = out_dir / name
    i = 0
    while path.exists() or path.with_name(path.name + PARTIAL).exists():
        i += 1
        path = out_dir / f"{name}_{i}"
    return path


@dataclass
class EpisodeBags:
    out_dir: Path
    storage: str = "mcap"
    prefix: str = "episode"
    close_delay: float = 0.5
    pending_timeout: float = 5.0
    log: Callable[[str], None] = print
    clock: Callable[[], float] = time.monotonic
    bags: dict[int, _Open] = field(default_factory=dict)
    finished: list[Path] = field(default_factory=list)
    counts: Counter = field(default_factory=Counter)
    _pending: list[Message] = field(default_factory=list)  # episode not opened yet
    _unlinked: list[Message] = field(default_factory=list)  # no episode id
    _links: dict[Hashable, int] = field(default_factory=dict)
    _newest: int | None = None
    # (goal stamp, tasks, episode id) of the recent episodes, for routing by time.
    _goals: list[tuple[tuple[int, int], tuple[str, ...], _Open]] = field(default_factory=list)

    # --- input ---------------------------------------------------------------------------
    def goal(self, m: Message, stamp: tuple[int, int], tasks: tuple[str, ...]) -> None:
        """The goal of episode m.episode_id, with its header stamp and task list."""
        m.arrived = self.clock()
        e = m.episode_id
        assert e is not None
        current = self.bags.get(e)
        if current is not None:
            if current.goal_stamp == stamp:
                self.counts["duplicate_goals"] += 1
                return
            self.log(f"episode {e}: a new goal with another stamp (the simulator restarted?);"
                     " closing its old bag")
            self._close(e)
        now = m.arrived
        for other in self.bags.values():  # older episodes end when a new one starts
            if other.ended is None:
                other.ended = now
        path = unique_bag_path(self.out_dir, f"{self.prefix}_{e:06d}")
        writer = BagWriter(path, self.storage, custom_data={
            "episode_id": str(e), "tasks": ",".join(tasks), "recorder": "craft_sim bag_recorder"})
        self.bags[e] = _Open(writer, e, stamp, tuple(tasks), now)
        self._newest = e
        self._goals = self._goals[-63:] + [(stamp, tuple(tasks), self.bags[e])]
        self.counts["bags_opened"] += 1
        self._write(self.bags[e], m)
        waiting, self._pending = self._pending, []
        for p in waiting:
            if p.episode_id == e:
                self._write(self.bags[e], p)
            elif p.episode_id is not None and p.episode_id < e:
                self.counts["dropped_stale"] += 1
            else:
                self._pending.append(p)
        self._retry_unlinked()

    def data(self, m: Message) -> None:
        m.arrived = self.clock()
        if m.episode_id is None:
            if m.link is not None and m.link in self._links:
                m.episode_id = self._links[m.link]
            else:
                target = self._by_stamp(m)
                if target is None:
                    self._unlinked.append(m)
                elif target.writer.closed:
                    self.counts["dropped_stale"] += 1
                else:
                    self._write(target, m)
                return
        elif m.link is not None:
            self._links[m.link] = m.episode_id
            while len(self._links) > 256:
                del self._links[next(iter(self._links))]
        entry = self.bags.get(m.episode_id)
        if entry is not None:
            self._write(entry, m)
        elif self._newest is None or m.episode_id > self._newest:
            self._pending.append(m)
        else:
            self.counts["dropped_stale"] += 1
        if m.link is not None and self._unlinked:
            self._retry_unlinked()

    def newest(self, m: Message) -> None:
        """A message of no particular episode (e.g. counters): into the newest open bag."""
        m.arrived = self.clock()
        if self._newest is not None and self._newest in self.bags:
            self._write(self.bags[self._newest], m)
        else:
            self.counts["dropped_unlinked"] += 1

    # --- time ----------------------------------------------------------------------------
    def tick(self) -> None:
        """Close finished bags; give up on messages that waited too long."""
        now = self.clock()
        for e in [e for e, o in self.bags.items()
                  if o.ended is not None and now - o.ended >= self.close_delay]:
            self._close(e)
        old = [p for p in self._pending if now - p.arrived >= self.pending_timeout]
        if old:
            self._pending = [p for p in self._pending if now - p.arrived < self.pending_timeout]
            self.counts["dropped_no_goal"] += len(old)
            self.log(f"dropped {len(old)} message(s) of episodes whose goal never came "
                     f"(episodes {sorted({p.episode_id for p in old})})")
        late = [m for m in self._unlinked if now - m.arrived >= self.pending_timeout]
        if late:
            self._unlinked = [m for m in self._unlinked
                              if now - m.arrived < self.pending_timeout]
            for m in late:
                self._fallback(m)

    def close_all(self) -> list[Path]:
        """Finish every open bag (at exit); returns the bags finished by this call."""
        for m in self._unlinked:
            self._fallback(m)
        self._unlinked = []
        if self._pending:
            self.counts["dropped_no_goal"] += len(self._pending)
            self._pending = []
        before = len(self.finished)
        for e in list(self.bags):
            self._close(e)
        return self.finished[before:]

    # --- helpers -------------------------------------------------------------------------
    def _write(self, entry: _Open, m: Message) -> None:
        w = entry.writer
        if not w.has_topic(m.topic):
            w.add_topic(m.topic, m.msgtype, m.qos)
        w.write(m.topic, m.data, m.timestamp)
        if m.is_result and entry.ended is None:
            entry.ended = self.clock()
        self.counts["messages"] += 1

    def _by_stamp(self, m: Message) -> _Open | None:
        """The episode's bag (open or closed) a message with tasks and a stamp belongs to;
        None while no goal fits (yet)."""
        if m.tasks is None or m.stamp is None:
            return None
        fits = [g for g in self._goals if g[1] == m.tasks and g[0] <= m.stamp]
        return max(fits, key=lambda g: g[0])[2] if fits else None

    def _retry_unlinked(self) -> None:
        waiting, self._unlinked = self._unlinked, []
        for m in waiting:
            if (m.link is not None and m.link in self._links) or self._by_stamp(m) is not None:
                self.data(m)
            else:
                self._unlinked.append(m)

    def _fallback(self, m: Message) -> None:
        if m.stamp is not None:  # routed by time, and no goal fits: it is not this run's
            self.counts["dropped_unlinked"] += 1
        elif self._newest is not None and self._newest in self.bags:
            self.counts["unlinked_to_newest"] += 1
            self._write(self.bags[self._newest], m)
        else:
            self.counts["dropped_unlinked"] += 1

    def _close(self, e: int) -> None:
        entry = self.bags.pop(e)
        path = entry.writer.close()
        self.finished.append(path)
        self.counts["bags_closed"] += 1
        self.log(f"bag {path}: episode {e}, {entry.writer.message_count} messages")


@dataclass
class RunBag:
    """Everything of a run in one bag (opened at once, finished at exit)."""

    path: Path
    storage: str = "mcap"
    log: Callable[[str], None] = print
    counts: Counter = field(default_factory=Counter)
    finished: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.writer = BagWriter(self.path, self.storage,
                                custom_data={"recorder": "craft_sim bag_recorder"})

    def goal(self, m: Message, stamp: Any = None, tasks: Any = None) -> None:
        self.data(m)

    def data(self, m: Message) -> None:
        w = self.writer
        if not w.has_topic(m.topic):
            w.add_topic(m.topic, m.msgtype, m.qos)
        w.write(m.topic, m.data, m.timestamp)
        self.counts["messages"] += 1

    def newest(self, m: Message) -> None:
        self.data(m)

    def tick(self) -> None:
        pass

    def close_all(self) -> list[Path]:
        if self.writer.closed:
            return []
        path = self.writer.close()
        self.finished.append(path)
        self.log(f"bag {path}: {self.writer.message_count} messages")
        return [path]

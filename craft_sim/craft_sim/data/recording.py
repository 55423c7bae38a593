"""What the bag recorder does, without ROS: which bag each serialized message goes to, and
when a bag is finished (``EpisodeBags``: one bag per episode; ``RunBag``: one bag for the
whole run). The node (``ros/recorder.py``) hands over the raw bytes with their topic and
type; this module imports no rclpy and no message package: ``read_routing`` lets rosbags
deserialize each message (the typestore of craft_sim.data.bags, the installed case_msgs) and
reads what routing needs from the message object (no hand-written CDR parsing). A message
that does not deserialize is not recorded: it is counted (``unreadable``) and logged.

Per-episode splitting. A bag is opened by the episode's goal (the simulator publishes it
before anything else of the episode, latched) once a message of the simulator's for that
episode (its observation, state or result: the goal's publisher's participant, the
``source`` the node hands over) has come too, and gets every message whose episode id is
that episode's and that comes from its simulator (goal, observations, states, result) or
its agent (actions, waypoints, reference: one participant, that of the first of them). So
a goal that only a forger (another participant) publishes, without the episode's steps,
opens no bag: it waits in memory (at most ``GOALS_PER_SOURCE`` per participant, of at most
``MAX_SOURCES`` participants, the oldest dropped) and is counted (``unconfirmed_goals``)
when it is dropped, a newer episode of its participant opens, or the recorder stops; a
message of another participant than its episode's is counted (``dropped_foreign``). A
forger that also forges the steps gets bags, at most ``MAX_OPEN_BAGS`` of one participant
open at once (more: ``refused_bags``). Memory is bounded too: a message larger than any
legitimate one of its topic (``MAX_BYTES``) is refused before it is read
(``refused_oversize``), and what waits for its episode holds at most ``HELD_BYTES`` (more:
``dropped_overflow``).

Messages reach the recorder in another order than they were published:
they travel on different topics, and a busy recorder's executor hands over one message per
topic and turn, so a short topic (the next goal, the result) overtakes a long queue of
per-step messages. So:

- a message of an episode whose bag is not open yet waits (``pending_timeout``, or as long
  as the episode's goal waits for its first step) for it; the bag then takes it along;
- a message that carries no episode id is linked to one: an image (``observation_image``)
  by the header stamp it shares with its ``observation``; a message with tasks (none of
  the interface's: the reference trajectory has its episode id) by its header stamp and
  task list: the episode with the same tasks whose goal stamp is the latest one not after
  it. An image that cannot be linked within ``pending_timeout`` goes to the newest open
  episode, a message with tasks that no goal fits is dropped;
- a bag closes when its episode is **complete**: its result is in and so is every step the
  result names (``result.steps`` = N: observation, observation_image and state of
  steps 0..N, action and waypoint of steps 0..N-1, and, when N > 0, the reference
  trajectory), for each of those topics that is recorded and has a publisher (``expect``)
  or already brought a message of the episode; ``close_delay`` after that (extra messages
  still on their way get in). An episode that does not complete (its result never came,
  a publisher went away) closes when nothing more of it has come for ``complete_timeout``
  since its result (or since a newer episode's goal), with a warning naming what is
  missing; at exit (``close_all``) every open bag is closed, and an incomplete one is
  named the same way;
- a goal with the id of an open episode but another stamp, followed by a step of its
  participant, is a restarted simulator when the open episode's simulator no longer
  publishes (``alive``): the old bag is closed and a new one opened (bag names get a
  suffix ``_1``, ``_2``, ... when the name is taken). While it still publishes, it is a
  forger's, and its messages are foreign.

Nothing is lost silently: every message that is not written (unreadable, of a closed
episode, whose goal never came, that no episode fits, of another participant, ...) is
counted by reason in ``counts`` (``DROP_REASONS``) and logged (one line per reason and
``tick``, at most every ``DROP_LOG_PERIOD`` s per reason).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .bags import PARTIAL, BagWriter, TopicQos, typestore

# Per-step topics of an episode whose result names N steps: topic -> the steps it must
# hold, 0..N-1+extra (the simulator publishes N+1 observations, the policy answers N).
# The names are craft_sim.ros.plumbing.interface's (this module imports no ROS).
STEP_TOPICS: dict[str, int] = {"craft/observation": 1, "craft/observation_image": 1,
                               "craft/state": 1, "craft/action": 0, "craft/waypoint": 0}
ONCE_TOPICS = ("craft/reference_trajectory",)  # one message per episode
# The agent's topics (the policy's participant); an episode's other messages are its
# simulator's.
AGENT_TOPICS = ("craft/action", "craft/waypoint", "craft/reference_trajectory")
# The largest message taken from a topic, in bytes: far above any legitimate one (an
# observation's image is 33x30x3 = 2,970 bytes, a waypoint two of them; a reference at most
# 551 frames, the step limit of 16 skills being 550), far below a flood's (issue 10: 10 MB
# each); a larger one is refused before rosbags reads it.
MAX_BYTES = {"craft/reference_trajectory": 4 << 20, "craft/human_view": 16 << 20}
DEFAULT_MAX_BYTES = 256 << 10
HELD_BYTES = 64 << 20  # of messages waiting for their episode (or link), at most
GOALS_PER_SOURCE = 8  # goals that wait for their episode's first step, per participant
MAX_SOURCES = 64  # participants with goals waiting
MAX_OPEN_BAGS = 16  # per participant: one episode running, a few finishing
GOAL_TYPE = "case_msgs/msg/EpisodeGoal"
RESULT_TYPE = "case_msgs/msg/EpisodeResult"

DROP_REASONS = {
    "unreadable": "message(s) that do not deserialize",
    "dropped_stale": "message(s) of episodes whose bag is already closed",
    "dropped_no_goal": "message(s) of episodes whose goal never came",
    "dropped_unlinked": "message(s) that fit no episode",
    "dropped_foreign": "message(s) of another participant than their episode's simulator "
                       "(or agent)",
    "unconfirmed_goals": "goal(s) that no step of their publisher's episode followed",
    "refused_oversize": "message(s) larger than any legitimate one of their topic",
    "dropped_overflow": f"message(s) beyond the {HELD_BYTES >> 20} MiB that may wait for "
                        "their episode",
    "refused_bags": f"episode(s) not recorded: {MAX_OPEN_BAGS} bags of their participant "
                    "are open already",
}
DROP_LOG_PERIOD = 2.0  # s between two log lines of one reason (the counts have them all)


@dataclass
class Message:
    topic: str  # as recorded (absolute name)
    msgtype: str  # 'pkg/msg/Name'
    data: bytes
    timestamp: int  # ns
    qos: TopicQos | None = None
    kind: str = ""  # the interface's name of the topic ('craft/observation', ...)
    source: bytes = b""  # its publisher's participant (b"": not known)
    # Filled by read_routing:
    route: str = "newest"  # 'goal', 'data' (an episode's) or 'newest' (whatever runs)
    episode_id: int | None = None
    step: int | None = None
    link: Hashable | None = None  # e.g. the header stamp an observation shares with its image
    # Routing by time: the message belongs to the episode with these tasks whose goal stamp
    # is the latest one <= stamp (both (sec, nanosec)). For a goal: its stamp and tasks.
    tasks: tuple[str, ...] | None = None
    stamp: tuple[int, int] | None = None
    result_steps: int | None = None  # an episode's result: the steps it names
    arrived: float = 0.0  # monotonic


def read_routing(m: Message, store: Any = None) -> Message:
    """Deserialize `m` with rosbags and fill in what routing needs, read generically from
    the message's fields: the episode id (``episode_id``: every per-episode message of the
    interface has one), the step (``step``, or ``t`` of a Waypoint), the header stamp as
    the link between an observation and its image (the one message without an episode
    id), the stamp and tasks of a goal (and of any other message with tasks and no episode
    id), the steps a result names. ValueError (naming the topic and type) when the bytes
    are not a message of the type."""
    store = store if store is not None else typestore()
    try:
        msg = store.deserialize_cdr(m.data, m.msgtype)
    except Exception as e:  # rosbags' SerdeError, KeyError for an unknown type, ...
        raise ValueError(f"{m.topic}: not a {m.msgtype} ({type(e).__name__}: {e})") from None
    header = getattr(msg, "header", None)
    stamp = ((int(header.stamp.sec), int(header.stamp.nanosec))
             if header is not None and hasattr(header, "stamp") else None)
    if hasattr(msg, "episode_id"):
        m.route, m.episode_id = "data", int(msg.episode_id)
        step = getattr(msg, "step", getattr(msg, "t", None))
        m.step = int(step) if isinstance(step, int) else None
        if m.msgtype == GOAL_TYPE:
            m.route, m.stamp, m.tasks = "goal", stamp, tuple(sorted(msg.tasks))
        elif m.msgtype == RESULT_TYPE:
            m.result_steps, m.step = int(msg.steps), None
        elif stamp is not None and m.step is not None and hasattr(msg, "image"):
            m.link = stamp  # an observation: its image has the same stamp
        return m
    if m.msgtype == "sensor_msgs/msg/Image" and stamp is not None:
        m.route, m.link = "data", stamp  # linked to the observation with the same stamp
    elif hasattr(msg, "tasks") and stamp is not None:
        m.route, m.tasks, m.stamp = "data", tuple(sorted(msg.tasks)), stamp
    return m


@dataclass
class _Open:
    writer: BagWriter
    episode_id: int
    goal_stamp: tuple[int, int]
    tasks: tuple[str, ...]
    opened: float
    ended: float | None = None  # when its result came (or a newer goal)
    last: float = 0.0  # when its last message came
    result_steps: int | None = None
    complete_at: float | None = None
    seen: dict[str, set[int]] = field(default_factory=dict)  # topic kind -> steps
    source: bytes = b""  # the simulator's participant (its goal's)
    agent: bytes | None = None  # the agent's (of its first action, waypoint or reference)


def unique_bag_path(out_dir: Path, name: str) -> Path:
    path = out_dir / name
    i = 0
    while path.exists() or path.with_name(path.name + PARTIAL).exists():
        i += 1
        path = out_dir / f"{name}_{i}"
    return path


class _Drops:
    """Counting and logging of what is not written (one log line per reason and flush)."""

    counts: Counter
    log: Callable[[str], None]
    warn: Callable[[str], None] | None
    _dropped: dict[str, list]
    _drops_logged: dict[str, float]

    def _drop(self, reason: str, m: Message, detail: str = "") -> None:
        self.counts[reason] += 1
        box = self._dropped.setdefault(reason, [0, set(), set(), ""])
        box[0] += 1
        box[1].add(m.topic)
        if m.episode_id is not None:
            box[2].add(m.episode_id)
        box[3] = detail or box[3]

    def _flush_drops(self, now: float | None = None) -> None:
        """Log what was dropped, one line per reason, at most every DROP_LOG_PERIOD s per
        reason (a flood must not flood the log); `now` None: everything, at once."""
        logged = self._drops_logged
        for reason in list(self._dropped):
            if now is not None and now - logged.get(reason, -DROP_LOG_PERIOD) < DROP_LOG_PERIOD:
                continue
            n, topics, episodes, detail = self._dropped.pop(reason)
            if now is not None:
                logged[reason] = now
            (self.warn or self.log)(
                f"{reason}: {n} {DROP_REASONS.get(reason, 'message(s)')}, not recorded "
                f"(topics {sorted(topics)}" + (f", episodes {sorted(episodes)[:20]}"
                                               if episodes else "")
                + (f"; {detail}" if detail else "") + f"); {self.counts[reason]} so far")

    def _oversize(self, m: Message) -> bool:
        """Refuse (count, log) a message larger than any legitimate one of its topic."""
        limit = MAX_BYTES.get(m.kind, DEFAULT_MAX_BYTES)
        if len(m.data) <= limit:
            return False
        self._drop("refused_oversize", m, f"{len(m.data)} bytes, at most {limit}")
        return True


@dataclass
class EpisodeBags(_Drops):
    out_dir: Path
    storage: str = "mcap"
    prefix: str = "episode"
    close_delay: float = 0.5
    pending_timeout: float = 5.0
    complete_timeout: float = 10.0
    log: Callable[[str], None] = print
    clock: Callable[[], float] = time.monotonic
    # Whether a topic (by its interface name) has a publisher now: a per-step topic that
    # nobody publishes (e.g. no policy) is not waited for.
    expect: Callable[[str], bool] = lambda kind: True
    topics: tuple[str, ...] = tuple(STEP_TOPICS) + ONCE_TOPICS  # the recorded ones
    warn: Callable[[str], None] | None = None
    store: Any = None
    bags: dict[int, _Open] = field(default_factory=dict)
    finished: list[Path] = field(default_factory=list)
    counts: Counter = field(default_factory=Counter)
    _pending: list[Message] = field(default_factory=list)  # episode not opened yet
    _unlinked: list[Message] = field(default_factory=list)  # no episode id
    _links: dict[Hashable, tuple[int, int | None]] = field(default_factory=dict)
    _newest: int | None = None
    # (goal stamp, tasks, episode) of the recent episodes, for routing by time.
    _goals: list[tuple[tuple[int, int], tuple[str, ...], _Open]] = field(default_factory=list)
    _dropped: dict[str, list] = field(default_factory=dict)
    _drops_logged: dict[str, float] = field(default_factory=dict)  # reason -> when
    # Whether two participants are one (craft_sim.ros.plumbing.participant's rule, which the
    # node hands over: this module imports no ROS).
    same_source: Callable[[bytes, bytes], bool] = lambda a, b: a == b
    max_open: int = MAX_OPEN_BAGS
    # Whether a participant still publishes (a simulator that restarted is gone): a goal
    # of an open episode's id from another participant replaces it only then.
    alive: Callable[[bytes], bool] = lambda source: False
    # participant -> episode id -> its goal, waiting for the episode's first step
    _waiting_goals: dict[bytes, dict[int, Message]] = field(default_factory=dict)
    _held_bytes: int | None = None  # of _pending and _unlinked (None: to be summed again)

    # --- input ---------------------------------------------------------------------------
    def add(self, m: Message) -> None:
        """A message as it came (topic, type, bytes, its participant): read what routing
        needs (rosbags deserializes it) and route it. An unreadable or oversized one is
        counted and logged."""
        if self._oversize(m):
            return
        try:
            read_routing(m, self.store)
        except ValueError as e:
            m.arrived = self.clock()
            self._drop("unreadable", m, str(e))
            return
        if m.route == "goal":
            assert m.stamp is not None and m.tasks is not None
            self.goal(m, m.stamp, m.tasks)
        elif m.route == "data":
            self.data(m)
        else:
            self.newest(m)

    def goal(self, m: Message, stamp: tuple[int, int], tasks: tuple[str, ...]) -> None:
        """The goal of episode m.episode_id, with its header stamp and task list: it waits
        (in memory) for a step of its episode from its participant, which opens the bag."""
        m.arrived = self.clock()
        e = m.episode_id
        assert e is not None
        current = self.bags.get(e)
        group = self._waiting_goals.pop(m.source, {})
        self._waiting_goals[m.source] = group  # the most recent participant last
        old = group.get(e)
        if (current is not None and current.goal_stamp == stamp
                and self.same_source(current.source, m.source)) or (
                old is not None and old.stamp == stamp):
            self.counts["duplicate_goals"] += 1
            return
        group.pop(e, None)
        group[e] = m
        while len(group) > GOALS_PER_SOURCE:
            self._drop("unconfirmed_goals", group.pop(next(iter(group))),
                       f"more than {GOALS_PER_SOURCE} goals of one participant wait")
        while len(self._waiting_goals) > MAX_SOURCES:
            for g in self._waiting_goals.pop(next(iter(self._waiting_goals))).values():
                self._drop("unconfirmed_goals", g, f"goals of more than {MAX_SOURCES} "
                                                   "participants wait")
        step = next((p for p in self._pending if p.episode_id == e and self._confirms(p, m)),
                    None)
        if step is not None:
            self._open(e, step.source)

    def data(self, m: Message) -> None:
        m.arrived = self.clock()
        if m.episode_id is None:
            if m.link is not None and m.link in self._links:
                m.episode_id, m.step = self._links[m.link]
            else:
                target = self._by_stamp(m)
                if target is None:
                    self._hold(self._unlinked, m)
                elif target.writer.closed:
                    self._drop("dropped_stale", m)
                else:
                    self._write(target, m)
                return
        elif m.link is not None:
            self._links[m.link] = (m.episode_id, m.step)
            while len(self._links) > 4096:
                del self._links[next(iter(self._links))]
        e = m.episode_id
        entry = self.bags.get(e)
        if entry is not None and (m.kind in AGENT_TOPICS
                                  or self.same_source(entry.source, m.source)):
            self._write(entry, m)
        elif self._open(e, m.source, m):
            self._write(self.bags[e], m)
        elif entry is not None:
            self._drop("dropped_foreign", m, "not its simulator's participant")
        elif self._newest is None or e > self._newest or self._goal_of(e, m.source):
            self._hold(self._pending, m)
        else:
            self._drop("dropped_stale", m)
        if m.link is not None and self._unlinked:
            self._retry_unlinked()

    def _confirms(self, m: Message, goal: Message) -> bool:
        """Whether `m` shows that `goal`'s episode runs: a message of the simulator's (not
        of the agent's) for it, from the goal's participant."""
        return (m.episode_id == goal.episode_id and m.kind not in AGENT_TOPICS
                and self.same_source(goal.source, m.source))

    def _goal_of(self, e: int, source: bytes) -> Message | None:
        """A waiting goal of episode e from `source`'s participant."""
        for src, group in self._waiting_goals.items():
            if e in group and self.same_source(src, source):
                return group[e]
        return None

    def _open(self, e: int, source: bytes, m: Message | None = None) -> bool:
        """Open episode e's bag, if a goal of it from `source`'s participant waits and `m`
        (None: a message already held) is a step of that episode; whether it did."""
        goal = self._goal_of(e, source)
        if goal is None or (m is not None and not self._confirms(m, goal)):
            return False
        current = self.bags.get(e)
        if (current is not None and not self.same_source(current.source, goal.source)
                and self.alive(current.source)):
            return False  # its simulator still runs: a forger's, not a restarted simulator
        group = self._waiting_goals[goal.source]
        del group[e]
        for older in [k for k in group if k < e]:  # its simulator has moved on
            self._drop("unconfirmed_goals", group.pop(older), "a newer episode of their "
                                                              "participant started")
        if e in self.bags:
            self.log(f"episode {e}: a new goal with another stamp (the simulator restarted?);"
                     " closing its old bag")
            self._close(e)
        mine = sum(1 for b in self.bags.values() if self.same_source(b.source, goal.source))
        if mine >= self.max_open:
            self._drop("refused_bags", goal, f"{mine} bags of its participant are open")
            return False
        assert goal.stamp is not None and goal.tasks is not None
        now = self.clock()
        for other in self.bags.values():  # an older episode without a result: it ended
            if other.ended is None:
                other.ended = now
        path = unique_bag_path(self.out_dir, f"{self.prefix}_{e:06d}")
        writer = BagWriter(path, self.storage, custom_data={
            "episode_id": str(e), "tasks": ",".join(goal.tasks),
            "recorder": "craft_sim bag_recorder"})
        entry = self.bags[e] = _Open(writer, e, goal.stamp, goal.tasks, now, last=now,
                                     source=goal.source)
        self._newest = e if self._newest is None else max(self._newest, e)
        self._goals = self._goals[-63:] + [(goal.stamp, goal.tasks, entry)]
        self.counts["bags_opened"] += 1
        self._write(entry, goal)
        waiting, self._pending = self._pending, []
        for p in waiting:
            if p.episode_id == e:
                self._write(entry, p)
            elif (p.episode_id is not None and p.episode_id < e
                  and self.same_source(p.source, goal.source)):
                self._drop("dropped_no_goal", p, "a newer episode started first")
            else:
                self._pending.append(p)
        self._held_bytes = None
        self._retry_unlinked()
        return True

    def _hold(self, queue: list[Message], m: Message) -> None:
        """`m` waits (for its goal, its link) in `queue`, unless HELD_BYTES are held."""
        if self._held_bytes is None:
            self._held_bytes = sum(len(p.data) for p in (*self._pending, *self._unlinked))
        if self._held_bytes + len(m.data) > HELD_BYTES:
            self._drop("dropped_overflow", m, f"{self._held_bytes} bytes wait already")
            return
        self._held_bytes += len(m.data)
        queue.append(m)

    def newest(self, m: Message) -> None:
        """A message of no particular episode (e.g. counters): into the newest open bag."""
        m.arrived = self.clock()
        if self._newest is not None and self._newest in self.bags:
            self._write(self.bags[self._newest], m)
        else:
            self._drop("dropped_unlinked", m, "no episode is open")

    # --- time ----------------------------------------------------------------------------
    def tick(self) -> None:
        """Close complete bags, and those that waited too long; give up on messages that
        waited too long for their goal; log what was dropped."""
        now = self.clock()
        for e, o in list(self.bags.items()):
            if o.complete_at is not None:
                if now - o.complete_at >= self.close_delay:
                    self._close(e)
            elif o.ended is not None and now - max(o.ended, o.last) >= self.complete_timeout:
                self._close(e, f"nothing more of it came for {self.complete_timeout:g} s")
        # A message whose goal waits for the episode's first step (a backlog: the goal came
        # long before its steps) waits as long as the goal does (HELD_BYTES bound both).
        waiting = {e for group in self._waiting_goals.values() for e in group}

        def expired(p: Message) -> bool:
            return now - p.arrived >= self.pending_timeout and p.episode_id not in waiting

        old = [p for p in self._pending if expired(p)]
        if old:
            self._pending = [p for p in self._pending if not expired(p)]
            self._held_bytes = None
            for p in old:
                self._drop("dropped_no_goal", p, f"waited {self.pending_timeout:g} s")
        late = [m for m in self._unlinked if now - m.arrived >= self.pending_timeout]
        if late:
            self._unlinked = [m for m in self._unlinked
                              if now - m.arrived < self.pending_timeout]
            self._held_bytes = None
            for m in late:
                self._fallback(m)
        self._flush_drops(now)

    def close_all(self) -> list[Path]:
        """Finish every open bag (at exit); returns the bags finished by this call."""
        for m in self._unlinked:
            self._fallback(m)
        self._unlinked = []
        for p in self._pending:
            self._drop("dropped_no_goal", p, "the recorder stopped first")
        self._pending = []
        self._held_bytes = None
        for group in self._waiting_goals.values():
            for g in group.values():
                self._drop("unconfirmed_goals", g, "the recorder stopped first")
        self._waiting_goals.clear()
        before = len(self.finished)
        for e in list(self.bags):
            self._close(e, "the recorder stopped")
        self._flush_drops()
        return self.finished[before:]

    # --- completeness --------------------------------------------------------------------
    def missing(self, entry: _Open) -> dict[str, list[int]]:
        """What the episode's bag still lacks: topic -> missing steps ([] for a
        once-per-episode topic, or when the result itself, and so N, is missing:
        the key 'episode_result')."""
        out: dict[str, list[int]] = {}
        if entry.result_steps is None:
            out["episode_result"] = []
            return out
        for kind, extra in STEP_TOPICS.items():
            seen = entry.seen.get(kind)
            if kind not in self.topics or not (seen or self.expect(kind)):
                continue
            lack = [t for t in range(entry.result_steps + extra) if not seen or t not in seen]
            if lack:
                out[kind] = lack
        for kind in ONCE_TOPICS:  # the policy publishes it before its first action
            if (entry.result_steps > 0 and kind in self.topics and not entry.seen.get(kind)
                    and self.expect(kind)):
                out[kind] = []
        return out

    # --- helpers -------------------------------------------------------------------------
    def _write(self, entry: _Open, m: Message) -> None:
        """Write `m` into its episode's bag if its participant is the episode's: the
        simulator's, or for the agent's topics the agent's (pinned by the first)."""
        if m.kind in AGENT_TOPICS:
            if entry.agent is None:
                entry.agent = m.source
            elif not self.same_source(entry.agent, m.source):
                self._drop("dropped_foreign", m, "not its agent's participant")
                return
        elif not self.same_source(entry.source, m.source):
            self._drop("dropped_foreign", m, "not its simulator's participant")
            return
        w = entry.writer
        if not w.has_topic(m.topic):
            w.add_topic(m.topic, m.msgtype, m.qos)
        w.write(m.topic, m.data, m.timestamp)
        self.counts["messages"] += 1
        entry.last = m.arrived
        if m.kind:
            entry.seen.setdefault(m.kind, set()).add(m.step if m.step is not None else -1)
        if m.result_steps is not None and entry.result_steps is None:
            entry.result_steps = m.result_steps
            entry.ended = entry.ended if entry.ended is not None else m.arrived
        if entry.result_steps is not None and entry.complete_at is None \
                and not self.missing(entry):
            entry.complete_at = m.arrived

    def _by_stamp(self, m: Message) -> _Open | None:
        """The episode's bag (open or closed) a message with tasks and a stamp belongs to;
        None while no goal fits (yet)."""
        if m.tasks is None or m.stamp is None:
            return None
        fits = [g for g in self._goals if g[1] == m.tasks and g[0] <= m.stamp]
        return max(fits, key=lambda g: g[0])[2] if fits else None

    def _retry_unlinked(self) -> None:
        waiting, self._unlinked = self._unlinked, []
        self._held_bytes = None
        for m in waiting:
            if (m.link is not None and m.link in self._links) or self._by_stamp(m) is not None:
                self.data(m)
            else:
                self._unlinked.append(m)
        self._held_bytes = None

    def _fallback(self, m: Message) -> None:
        if m.stamp is not None:  # routed by time, and no goal fits: it is not this run's
            self._drop("dropped_unlinked", m, "no goal with its tasks before its stamp")
        elif self._newest is not None and self._newest in self.bags:
            self.counts["unlinked_to_newest"] += 1
            self._write(self.bags[self._newest], m)
        else:
            self._drop("dropped_unlinked", m, "no observation with its stamp")

    def _close(self, e: int, why: str = "") -> None:
        entry = self.bags.pop(e)
        lack = self.missing(entry) if entry.complete_at is None else {}
        path = entry.writer.close()
        self.finished.append(path)
        self.counts["bags_closed"] += 1
        text = f"bag {path}: episode {e}, {entry.writer.message_count} messages"
        if not lack:
            self.log(text)
            return
        self.counts["bags_incomplete"] += 1
        self.counts["missing_messages"] += sum(len(v) or 1 for v in lack.values())
        (self.warn or self.log)(
            f"{text}, INCOMPLETE ({why or 'closed early'}): missing "
            + "; ".join(f"{k}" + (f" steps {_ranges(v)}" if v else "")
                        for k, v in lack.items()))


def _ranges(steps: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2, 5'."""
    out: list[str] = []
    for t in steps:
        if out and t == int(out[-1].rsplit("-", 1)[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{t}"
        else:
            out.append(str(t))
    return "[" + ", ".join(out) + "]"


@dataclass
class RunBag(_Drops):
    """Everything of a run in one bag (opened at once, finished at exit). Every message is
    deserialized once (read_routing) so that an unreadable one stays out of the bag."""

    path: Path
    storage: str = "mcap"
    log: Callable[[str], None] = print
    warn: Callable[[str], None] | None = None
    clock: Callable[[], float] = time.monotonic
    store: Any = None
    counts: Counter = field(default_factory=Counter)
    finished: list[Path] = field(default_factory=list)
    _dropped: dict[str, list] = field(default_factory=dict)
    _drops_logged: dict[str, float] = field(default_factory=dict)  # reason -> when

    def __post_init__(self) -> None:
        self.writer = BagWriter(self.path, self.storage,
                                custom_data={"recorder": "craft_sim bag_recorder"})
        self.bags: dict[int, _Open] = {}  # none per episode (same interface as EpisodeBags)

    def add(self, m: Message) -> None:
        if self._oversize(m):
            return
        try:
            read_routing(m, self.store)
        except ValueError as e:
            self._drop("unreadable", m, str(e))
            return
        w = self.writer
        if not w.has_topic(m.topic):
            w.add_topic(m.topic, m.msgtype, m.qos)
        w.write(m.topic, m.data, m.timestamp)
        self.counts["messages"] += 1

    def tick(self) -> None:
        self._flush_drops(self.clock())

    def close_all(self) -> list[Path]:
        self._flush_drops()
        if self.writer.closed:
            return []
        path = self.writer.close()
        self.finished.append(path)
        self.log(f"bag {path}: {self.writer.message_count} messages")
        return [path]

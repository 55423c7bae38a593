"""``ros2 run case_agent policy_node``: the agent as a ROS 2 node.

Subscribes to ``craft/episode_goal`` (latched), ``craft/observation`` and, in expert mode,
``craft/state`` (PRIVILEGED). When an episode's goal arrives it asks ``craft/get_reference``
for an expert reference of the episode's task list in another map (key
(``reference_seed`` + the episode's seed, its index), ``EpisodeGoal.seed`` and ``index``:
with reference_seed 0 the episode's own reference, as in batch evaluation, and the same in
any simulator, whatever its episode ids); at each step it computes its waypoint itself from that
reference (network mode: the agent's progress mode; expert mode: the PRIVILEGED N) and
publishes the ``craft/action`` answering the observation and, for recording, the
``craft/waypoint`` it used and the episode's ``craft/reference_trajectory`` (with its
``episode_id``). No service call per step. ``get_reference`` calls are
asynchronous with a deadline and retried every ``retry_period`` while the server is down;
a refusal (``ok=false``) is retried a few times, then the episode is given up.

Step 0 as fast as the others: once it holds the reference of a new goal, the node prepares
its policy for it (``Policy.prepare``; network mode: the reference's embeddings), unless
another episode is still being played, and publishes ``craft/agent_ready``
(case_msgs/AgentReady: the episode id and the goal's stamp); sim_node holds the episode's
first observation until then (at most its ``agent_ready_timeout``). In network mode the
sampler restarts from the episode's key at each episode, so an episode's sampled actions
do not depend on which simulator played it or what was played before.

Which episode it plays: the simulator's current one. A goal is followed once an observation
of it arrives (an observation belongs to the goal of its episode id, published by the same
process as the observation, with the latest stamp not after its own; a restarted simulator
reuses ids with new stamps; a goal of the running episode's id from another process is
counted, ``foreign_goal``, and can never take it over). Of the followed episode's process
(DDS participant) only a newer goal can take over; its older goals are then forgotten.
Another participant's episode (a second simulator, a forger, a restarted simulator) takes
over only once the followed one has had no observation for QUIET_AFTER s, and the one it
leaves is kept with its reference and steps, and taken up again when its observations
come back and the other's have stopped (counted, ``participant_switches``). An observation
of an episode without a goal, of an older one, or of another participant's while the
followed one goes on, and a goal no observation followed, are counted (``other_episode``,
``ignored_goals``) and ignored: one stray message (a second simulator, a replayed bag)
does not stall the running episode, and goals of other ids cannot evict the simulator's
goal before its first observation (of the GOALS_KEPT goals kept, the followed one and the
newest of each publisher are evicted last). A reference is fetched only for the followed
goal and the newest of its participant (its next episode, in advance); another
participant's only once the followed episode has fallen silent, for a goal of a process
that publishes observations, settled, at most once per SPECULATE_EVERY s: a flood of forged
goals gets no fetch each. Within it, each step is answered once, in order: an
observation of a step beyond the next one (``unexpected_step``) or stamped more than
``STAMP_AHEAD_LIMIT`` s after the node's clock (``future_stamp``) is counted and ignored,
since acted on it would make every real one after it stale. The observation it answered
last, republished by the simulator (the same step and stamp: no accepted action came for
its ``republish_period``, e.g. a forger held the pin), gets the same Action message again
(``resent_actions``), not a new draw; older copies are stale. Every input is decoded inside
a try; a bad one is counted and logged (throttled) and the node carries on. Counters on
``~/counters``, health on ``/diagnostics``.

Modes: ``network`` (the default: the product) runs case_agent.network_policy.NetworkPolicy
from ``checkpoint`` (default: the shipped one); ``expert`` runs
case_agent.expert_policy.ExpertPolicy, which plans with craft_sim.oneshot.expert from
``craft/state`` (a privileged teacher, for tests and data). Both behind one interface
(case_agent.policy.Policy), as in batch evaluation; the node is a thin adapter around it.
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from case_msgs.msg import Action, EpisodeGoal, Observation, ReferenceTrajectory, WorldState
from case_msgs.srv import GetReference
from craft_sim.oneshot.episode import SAMPLER_STREAM, key_seed
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing import interface as ifc
from craft_sim.ros.plumbing.calls import ServiceCaller
from craft_sim.ros.plumbing.diagnostics import CALLBACK_ERRORS, CounterBoard, guarded
from craft_sim.ros.plumbing.spin import spin_node, takes_info
from craft_sim.ros.plumbing.params import (ConfigError, ConfigUpdater, declare_config, given_value,
                                           param)
from craft_sim.ros.plumbing.profile import StepProfile
from craft_sim.ros.plumbing.participant import publisher_of, same_participant
from craft_sim.oneshot.session import Reference
from craft_sim.text import quoted
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from ..expert_policy import ExpertPolicy
from ..policy import DEFAULT_CHECKPOINT, PROGRESS_MODES, Policy

MODES = ("expert", "network")
REFERENCE_REFUSALS = 3  # get_reference answers ok=false this often: the episode is given up
GOALS_KEPT = 8  # goals remembered (the followed one, newer ones not followed yet; _evict_goals)
# s without an observation of the followed episode before another participant's episode
# (a second simulator, a restarted one, a forger) may take over: far above a step's gap,
# below sim_node's republish_period (5 s), so that a real episode left waiting comes back.
QUIET_AFTER = 2.0
# Another participant's goal has its reference fetched in advance (a restarted simulator's
# first episode: the step-0 handshake) only once it has been the newest for SETTLE s, at
# most once per SPECULATE_EVERY s: a flood of forged goals gets one fetch, not one each.
SETTLE = 0.1
SPECULATE_EVERY = 1.0
# s an observation's stamp may be ahead of this node's clock (clock skew between machines);
# one further ahead is refused: as "latest" it would make every real one after it stale.
STAMP_AHEAD_LIMIT = 5.0


@dataclass(frozen=True)
class PolicyNodeConfig:
    # The policy is built from these at start-up: read-only at run time.
    mode: str = param("network", "'network' (the CASE agent of `checkpoint`) or 'expert' "
                                 "(privileged planner on craft/state)", read_only=True)
    # The shipped checkpoint (a missing file: network mode refuses to start, saying so).
    checkpoint: str = param(str(DEFAULT_CHECKPOINT), "checkpoint of network mode",
                            read_only=True)
    # In network mode k and progress_mode default to the policy the checkpoint records
    # (recorded_policy), so that the parameters say what the node uses.
    k: int = param(4, "waypoint lookahead: I = min(p + k, T) (network mode: default the "
                      "checkpoint's, its trained k)", read_only=True)
    progress_mode: str = param("latent", "network mode: how the agent finds its progress "
                                         "('latent', 'reference' or 'oracle' = PRIVILEGED N;"
                                         " default the checkpoint's; checked in expert mode "
                                         "too)", read_only=True)
    # Sampled by default, as in every reported evaluation: argmax repeats a mistake in the
    # same state: the shipped checkpoint drops from 0.529 to 0.331 (docs/diagnostics.md).
    greedy: bool = param(False, "network mode: argmax actions (else sampled)", read_only=True)
    torch_threads: int = param(1, "network mode: torch intra-op threads (0: torch's "
                                  "default, one per core)", read_only=True)
    reference_seed: int = param(0, "the reference of the episode of key (s, i) "
                                   "(EpisodeGoal.seed, index) is that of key "
                                   "(reference_seed + s, i); 0: the episode's own (as in "
                                   "batch evaluation)")
    service_timeout: float = param(2.0, "seconds to wait for a service answer")
    retry_period: float = param(0.5, "seconds between tries while a service fails")
    frame_id: str = param("craft_world", "frame_id of the headers")

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"parameter mode must be one of {list(MODES)}, got "
                             f"{quoted(self.mode)}")
        if self.progress_mode not in PROGRESS_MODES:
            raise ValueError(f"parameter progress_mode must be one of {list(PROGRESS_MODES)}, "
                             f"got {quoted(self.progress_mode)}")
        if self.k < 0:
            raise ValueError(f"parameter k must be >= 0, got {self.k}")
        if self.torch_threads < 0:
            raise ValueError(f"parameter torch_threads must be >= 0, got {self.torch_threads}")
        if self.reference_seed < 0:
            raise ValueError(f"parameter reference_seed must be >= 0, got "
                             f"{self.reference_seed}")
        for name in ("service_timeout", "retry_period"):
            if not getattr(self, name) > 0:
                raise ValueError(f"parameter {name} must be > 0, got {getattr(self, name)}")


def recorded_policy(node: Node) -> dict[str, Any]:
    """Network mode's defaults of k and progress_mode: the policy its checkpoint records
    (case_agent.checkpoint.policy_defaults: the trained k and progress mode; latent where it
    records none). Expert mode, or a checkpoint that cannot be read (make_policy then
    says why): the dataclass's defaults. The command line's values still win."""
    if (given_value(node, "mode") or PolicyNodeConfig.mode) != "network":
        return {}
    path = given_value(node, "checkpoint") or PolicyNodeConfig.checkpoint
    try:
        from ..checkpoint import load_checkpoint, policy_defaults  # torch: network mode only

        recorded = policy_defaults(load_checkpoint(path), path)
    except (ValueError, TypeError, ImportError):
        return {}
    return {"k": recorded.k, "progress_mode": recorded.progress}


@dataclass
class Step:
    episode_id: int
    step: int
    done: bool
    image: np.ndarray
    stamp: tuple[int, int]  # of the observation's header
    source: bytes = b""  # the DDS participant that published it (b"": not known)
    received: int = 0  # time.time_ns() at the callback's start (for StepProfile)
    decoded: int = 0  # and after the message was decoded


@dataclass(eq=False)
class GoalTrack:
    """What the node tracks of one episode's goal (its reference, its observations, where
    it stands); not the one-shot episode itself (craft_sim.oneshot.episode.Episode), of which the
    node sees only the goal."""

    episode_id: int
    stamp: tuple[int, int]  # of its goal: a restarted simulator reuses ids, not stamps
    order: int  # arrival order of its goal
    tasks: tuple[str, ...]
    goal_image: np.ndarray
    expert_length: int  # PRIVILEGED N
    seed: int  # the episode's (EpisodeGoal.seed): names its reference map, seeds sampling
    index: int  # with seed the episode's key (EpisodeGoal.index)
    reference: Reference | None = None
    reference_images: list = field(default_factory=list)  # R_0..R_T as Image messages
    reference_msg: ReferenceTrajectory | None = None  # published once it is followed
    reference_pending: bool = False
    reference_tries: int = 0
    refusals: int = 0
    given_up: bool = False
    retry_at: float = 0.0
    followed: bool = False
    pending: dict[int, Step] = field(default_factory=dict)  # unanswered, by step
    last_acted: int = -1
    last_stamp: tuple[int, int] = (0, 0)  # of the last observation answered
    last_action: Action | None = None  # the message that answered it (sent again on a republish)
    begun: bool = False
    finished: bool = False  # its last observation (done) came
    announce: bool = False  # followed, "episode e: tasks ..." not logged yet
    source: bytes = b""  # the gid of the goal's publisher (b"": not known)
    arrived: float = 0.0  # time.monotonic() when the goal came
    seen_at: float = 0.0  # and when an observation of it last came
    followed_at: float = 0.0  # and when it was last followed
    first_image: np.ndarray | None = None  # U_0: to start the policy again on a return

    @property
    def sampler_seed(self) -> int:
        """The seed the network's sampler restarts from: one per key
        (craft_sim.oneshot.episode.key_seed)."""
        return key_seed(self.seed, self.index, SAMPLER_STREAM)

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.episode_id, *self.stamp)


class PolicyNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("policy_node", **kwargs)
        self.config = declare_config(self, PolicyNodeConfig, recorded_policy(self))
        c = self.config
        try:
            self.policy = make_policy(c)
        except (FileNotFoundError, ValueError, ImportError) as e:
            raise ConfigError(f"mode {c.mode}: {e}") from None
        self.counters = CounterBoard(self, (
            "observations", "actions", "episodes", "references", "bad_observation",
            "bad_goal", "bad_state", "bad_reference", "reference_failures",
            "reference_refused", "stale_answers", "expert_fallbacks", "controller_failures",
            "other_episode", "ignored_goals", "foreign_goal", "participant_switches",
            "unexpected_step", "future_stamp", "resent_actions", CALLBACK_ERRORS),
            what=f"policy ({c.mode})")
        group = ReentrantCallbackGroup()
        # Both take the message info (the publisher, see _goal_of): wrapped for every executor.
        takes_info(ifc.subscribe(self, ifc.EPISODE_GOAL, self._on_goal, callback_group=group))
        takes_info(ifc.subscribe(self, ifc.OBSERVATION, self._on_observation,
                                 callback_group=group))
        if self.policy.needs_state:
            ifc.subscribe(self, ifc.STATE, self._on_state, callback_group=group)
        self.pub_action = ifc.publisher(self, ifc.ACTION)
        self.pub_waypoint = ifc.publisher(self, ifc.WAYPOINT)
        self.pub_reference = ifc.publisher(self, ifc.REFERENCE_TRAJECTORY)
        self.pub_ready = ifc.publisher(self, ifc.AGENT_READY)
        self._prepared: GoalTrack | None = None  # the episode the policy is prepared for
        self._started: GoalTrack | None = None  # and the one it is started for (begun)
        self.get_reference = ServiceCaller(self, GetReference, ifc.GET_REFERENCE,
                                           c.service_timeout, group)
        ConfigUpdater(self, PolicyNodeConfig, lambda: self.config, self._apply_config)
        self.goals: OrderedDict[tuple[int, int, int], GoalTrack] = OrderedDict()
        self.episode: GoalTrack | None = None  # the one followed
        self._left: GoalTrack | None = None  # the one followed before another participant's
        self._speculated_at = -SPECULATE_EVERY  # the last fetch for another participant
        self.orphans: OrderedDict[int, Step] = OrderedDict()  # observations before goals
        self.states: OrderedDict[tuple[int, int], dict] = OrderedDict()
        self._order = 0
        self.create_timer(0.05, self._tick, callback_group=group)
        self.profile = StepProfile("policy_node")  # CRAFT_ROS_PROFILE: per-step timestamps
        self.get_logger().info(f"ready: mode {c.mode}, k {c.k}"
                               + (f", progress {c.progress_mode}, checkpoint {c.checkpoint}"
                                  if c.mode == "network" else ""))

    def _apply_config(self, config: PolicyNodeConfig) -> None:
        self.config = config
        self.get_reference.timeout = config.service_timeout

    # --- inputs --------------------------------------------------------------------------
    @guarded
    def _on_goal(self, msg: EpisodeGoal, info: dict) -> None:
        """A goal; `info`: rclpy's message info (its publisher, see _evict_goals)."""
        key = (int(msg.episode_id), *convert.stamp_of(msg))
        if key in self.goals:
            return  # the latched goal again
        try:
            episode_id, tasks, goal, n = convert.goal_from_msg(msg)
            if int(msg.seed) < 0:
                raise ValueError(f"EpisodeGoal.seed must be >= 0, got {int(msg.seed)}")
        except ValueError as e:
            self.counters.warn("bad_goal", f"episode {int(msg.episode_id)}: {e}")
            return
        self._order += 1
        ep = GoalTrack(episode_id, convert.stamp_of(msg), self._order, tasks, goal, n,
                       int(msg.seed), int(msg.index), source=publisher_of(info),
                       arrived=time.monotonic())
        current = self.episode
        if (current is not None and current.followed and current.episode_id == episode_id
                and not same_participant(current.source, ep.source)):
            # The running episode's id from another process: it can never be the goal of
            # the simulator's observations (_goal_of), so it is only noted here.
            self.counters.warn("foreign_goal", (
                f"a goal for the running episode {episode_id} from another participant "
                f"than its simulator: ignored (tasks {', '.join(tasks)})"))
        self.goals[key] = ep
        self._evict_goals()
        if self.episode is None:
            self._follow(ep)
        orphan = self.orphans.get(episode_id)
        if orphan is not None and orphan.stamp >= ep.stamp:
            # Its first observation came before it (another topic, another delivery).
            del self.orphans[episode_id]
            self._take(orphan)
        self._advance()

    @guarded
    def _on_observation(self, msg: Observation, info: dict) -> None:
        """An observation; `info`: rclpy's message info (its publisher, see _goal_of)."""
        received = time.time_ns()
        try:
            episode_id, step, done, image = convert.observation_from_msg(msg)
        except ValueError as e:
            self.counters.warn("bad_observation", f"episode {msg.episode_id} step {msg.step}: "
                                                  f"{e}")
            return
        self.counters.inc("observations")
        stamp = convert.stamp_of(msg)
        ahead = (stamp[0] * 1_000_000_000 + stamp[1]
                 - self.get_clock().now().nanoseconds) / 1e9
        if ahead > STAMP_AHEAD_LIMIT:
            self.counters.warn("future_stamp", (
                f"ignored the observation of episode {episode_id} step {step}: stamped "
                f"{ahead:.0f} s after this node's clock (at most {STAMP_AHEAD_LIMIT:g} s)"))
            return
        self._take(Step(episode_id, step, done, image, stamp, publisher_of(info), received,
                        time.time_ns()))
        self._advance()

    @guarded
    def _on_state(self, msg: WorldState) -> None:
        try:
            state = convert.state_from_msg(msg)
        except ValueError as e:
            self.counters.warn("bad_state", str(e))
            return
        self.states[(state["episode_id"], state["step"])] = state
        while len(self.states) > 16:
            self.states.popitem(last=False)
        self._advance()

    @guarded
    def _tick(self) -> None:
        self.get_reference.check_deadlines()
        now, ep = time.monotonic(), self.episode
        if ep is not None and self._quiet(ep, now):  # off the step path: 20 times a second
            self._resume(now)
            if self.episode is ep:
                self._speculate(now)
        self._advance()

    # --- which episode -------------------------------------------------------------------
    def _goal_of(self, obs: Step) -> GoalTrack | None:
        """The goal an observation belongs to: of its episode id and published by the same
        process (DDS participant) as the observation, the latest stamp not after the
        observation's own. So a well-formed goal of the running episode's id from another
        process (a forger, a replayed bag) never takes the episode over."""
        mine = [g for g in self.goals.values()
                if g.episode_id == obs.episode_id and g.stamp <= obs.stamp
                and same_participant(g.source, obs.source)]
        return max(mine, key=lambda g: g.stamp) if mine else None

    def _take(self, obs: Step) -> None:
        ep = self._goal_of(obs)
        current = self.episode
        if ep is None:
            self.orphans[obs.episode_id] = obs
            self.orphans.move_to_end(obs.episode_id)
            while len(self.orphans) > 4:
                self.orphans.popitem(last=False)
            self._other_episode(obs, "no goal of that episode")
            return
        now = time.monotonic()
        held = False
        if ep is not current and current is not None:
            if same_participant(ep.source, current.source):
                if ep.order < current.order:
                    self._other_episode(obs, "an older episode")
                    return
            elif not self._quiet(current, now):
                # Another participant's episode (a second simulator, a forger) while the
                # followed one goes on: kept, and taken up should the followed one fall
                # silent (_resume), never taken over from it.
                held = True
                self._other_episode(obs, f"another participant's, while episode "
                                         f"{current.episode_id} goes on (kept for when it "
                                         f"falls silent for {QUIET_AFTER:g} s)")
        ep.seen_at = now
        if ep is not current and not held:
            self._follow(ep)
        if ep.last_acted >= 0 and obs.step > ep.last_acted + 1:
            # The simulator steps only on this node's actions: a step further ahead is not
            # one of its own (acted on, it would make every real one up to it stale).
            self.counters.warn("unexpected_step", (
                f"ignored the observation of episode {obs.episode_id} step {obs.step}: the "
                f"next step is {ep.last_acted + 1}"))
            return
        if obs.done:
            ep.finished = True
            ep.pending = {t: o for t, o in ep.pending.items() if t > obs.step}
            ep.last_acted = max(ep.last_acted, obs.step)
            return
        if (obs.step == ep.last_acted and obs.stamp == ep.last_stamp
                and ep.last_action is not None and self.episode is ep):
            # The observation answered last, republished: the simulator republishes a step
            # only when no action was accepted for republish_period (lost, or refused while
            # another participant held the pin, which the republish clears). The same message
            # again, not a new draw: a sampled action stays the one recorded. Should it cross
            # an accepted one, the simulator refuses it as stale_step: no double step.
            self.pub_action.publish(ep.last_action)
            self.counters.inc("resent_actions")
            return
        if obs.step <= ep.last_acted or obs.stamp < ep.last_stamp:
            self.counters.inc("stale_answers")
            return
        ep.pending[obs.step] = obs
        while len(ep.pending) > 16:
            del ep.pending[max(ep.pending)]

    def _other_episode(self, obs: Step, why: str) -> None:
        current = self.episode
        followed = f"episode {current.episode_id}" if current is not None else "none yet"
        self.counters.warn("other_episode", (
            f"ignored the observation of episode {obs.episode_id} step {obs.step}: {why} "
            f"(following {followed})"))

    def _quiet(self, ep: GoalTrack, now: float) -> bool:
        """Whether the followed episode `ep` may give way to another participant's: no
        observation of it for QUIET_AFTER s (its simulator stopped, died or never was one),
        or it cannot be played (no reference)."""
        return ep.given_up or now - max(ep.seen_at, ep.followed_at) >= QUIET_AFTER

    def _resume(self, now: float) -> None:
        """The followed episode fell silent: follow another participant's episode whose
        observation came after its last one and waits (the simulator left when another
        process's episode took over, back with its next step or its republished one)."""
        current = self.episode
        since = max(current.seen_at, current.followed_at)
        waiting = [g for g in self.goals.values()
                   if g is not current and g.seen_at > since
                   and any(t > g.last_acted for t in g.pending)]
        if waiting:
            self._follow(max(waiting, key=lambda g: g.seen_at))

    def _speculate(self, now: float) -> None:
        """The followed episode fell silent: fetch in advance the reference of the newest
        goal of another participant that publishes observations (a restarted simulator's
        first episode, held for craft/agent_ready), once it has settled, at most once per
        SPECULATE_EVERY s (a flood of goals gets no fetch for each)."""
        current, newest = self.episode, next(reversed(self.goals.values()), None)
        if (newest is None or newest is current or newest.reference is not None
                or newest.reference_pending or newest.given_up or now < newest.retry_at
                or now - newest.arrived < SETTLE
                or now - self._speculated_at < SPECULATE_EVERY
                or same_participant(newest.source, current.source)):  # _advance's
            return
        topic = self.resolve_topic_name(ifc.OBSERVATION)
        if any(same_participant(bytes(p.endpoint_gid), newest.source)
               for p in self.get_publishers_info_by_topic(topic)):
            self._speculated_at = now
            self._request_reference(newest)

    def _follow(self, ep: GoalTrack) -> None:
        """Follow `ep` (the simulator's current episode): the goals of its participant
        before it that were never followed are counted as ignored, and its older ones
        forgotten. Another participant's (the episode followed before, left waiting) are
        kept, with their reference and their steps, to be taken up again (_resume)."""
        previous = self.episode
        for old in [g for g in self.goals.values() if g is not ep and g.order < ep.order
                    and same_participant(g.source, ep.source)]:
            if not old.followed:
                self.counters.warn("ignored_goals", (
                    f"episode {old.episode_id} (tasks {list(old.tasks)}): no observation of "
                    f"it came before episode {ep.episode_id} started"))
            self._forget(old)
        switch = previous is not None and not same_participant(previous.source, ep.source)
        if switch:
            self._left = previous
            self.counters.warn("participant_switches", (
                f"episode {previous.episode_id} fell silent: following episode "
                f"{ep.episode_id} of another participant (tasks {list(ep.tasks)}); episode "
                f"{previous.episode_id} is kept and taken up again when its steps come"))
        else:
            for k in [k for k in self.states if k[0] != ep.episode_id]:
                del self.states[k]
        if not ep.followed:
            self.counters.inc("episodes")
            # Logged, and its reference (when it came before the episode was followed)
            # published, after the first action (_act): off the path of step 0.
            ep.announce = True
        self.episode, ep.followed = ep, True
        ep.followed_at = time.monotonic()

    def _next_goals(self, ep: GoalTrack | None) -> list[GoalTrack]:
        """The goals whose reference is wanted now: the followed one and the newest of each
        publisher of its participant after it (its simulator's next episode: fetched in
        advance, so that step 0 does not wait for it); none of another participant's
        (_speculate)."""
        if ep is None:
            return list(self.goals.values())[-1:]
        newest = {g.source: g for g in self.goals.values()
                  if g.order > ep.order and same_participant(g.source, ep.source)}
        return [ep, *newest.values()]

    def _evict_goals(self) -> None:
        """At most GOALS_KEPT goals: the oldest never-followed ones go first (counted as
        ignored), but never the followed one nor the newest of each publisher (so that goals
        of other ids from another publisher, e.g. nine of them right after the simulator's,
        cannot evict the simulator's goal before its first observation comes); then, should
        every one left be the newest of its publisher, the oldest of those but the goal
        just come and the one left for another participant's."""
        newest = {g.source: g for g in self.goals.values()}  # in arrival order: the last
        protected = {id(self.episode), *(id(g) for g in newest.values())}
        last = next(reversed(self.goals.values()))
        for spare in (protected, {id(self.episode), id(last), id(self._left)}):
            for g in [g for g in self.goals.values() if id(g) not in spare]:
                if len(self.goals) <= GOALS_KEPT:
                    return
                if not g.followed:
                    self.counters.warn("ignored_goals", (
                        f"episode {g.episode_id} (tasks {list(g.tasks)}): never followed, "
                        f"forgotten (at most {GOALS_KEPT} goals kept)"))
                self._forget(g)

    def _forget(self, ep: GoalTrack) -> None:
        self.goals.pop(ep.key, None)
        if self.episode is ep:
            self.episode = None
        if self._left is ep:
            self._left = None

    # --- the step machine ----------------------------------------------------------------
    def _advance(self) -> None:
        now = time.monotonic()
        ep = self.episode
        for e in self._next_goals(ep):
            if (e.reference is None and not e.reference_pending and not e.given_up
                    and now >= e.retry_at):
                self._request_reference(e)
        if ep is None or ep.reference is None:
            return
        live = [o for t, o in ep.pending.items() if t > ep.last_acted]
        if not live:
            return
        # The first answer of an episode goes to its latest observation (a node started
        # late gets a few of the stream's past ones); then step by step.
        if ep.last_acted < 0:
            live.sort(key=lambda o: (o.stamp, o.step), reverse=True)
        else:
            live.sort(key=lambda o: o.step)
        for obs in live:
            if self.policy.needs_state:
                state = self.states.get((ep.episode_id, obs.step))
                if state is None or state["stamp"] != obs.stamp:
                    # Not arrived yet, or one of a previous simulator run with the same
                    # episode id and step (replaced when this run's state arrives).
                    continue
            self._act(ep, obs)
            return

    def _act(self, ep: GoalTrack, obs: Step) -> None:
        ref, t, k = ep.reference, obs.step, self.config.k
        started = time.time_ns()
        index: int | None
        try:
            policy = self.policy
            if self._started is not ep:
                # Not prepared before its first observation, or taken up again after
                # another participant's episode (the sampler restarts from the key's seed).
                if self._prepared is not ep:
                    self._prepare(ep)
                if ep.first_image is None:
                    ep.first_image = obs.image
                policy.start(ep.first_image[None])
                self._prepared, self._started = None, ep
                ep.begun = True
            # The expert is a privileged teacher: it plans from the simulator's state.
            states = [self.states[(ep.episode_id, t)]] if policy.needs_state else None
            actions, indices = policy.act(obs.image[None], t, states=states)
            action, index = int(actions[0]), None if indices is None else int(indices[0])
            n = policy.n_estimate(0)
            for problem in policy.problems():
                self.counters.warn("expert_fallbacks", problem)
        except Exception as e:  # noqa: BLE001 - a node logs and carries on
            # Inputs are checked on arrival, so this is a bug: keep the episode moving.
            action, index, n = ExpertPolicy.FALLBACK_ACTION, None, 0
            self.counters.warn("controller_failures", f"episode {ep.episode_id} step {t}: "
                                                      f"{type(e).__name__}: {e}")
        computed = time.time_ns()
        stamp, fid = self.get_clock().now().to_msg(), self.config.frame_id
        # The action first: the simulator waits for it; the waypoint (for recording) after.
        action_msg = convert.action_msg(ep.episode_id, t, action, stamp, fid)
        self.pub_action.publish(action_msg)
        published = time.time_ns()
        self._publish_reference(ep)  # once per episode (see _follow)
        if ep.announce:
            ep.announce = False
            self.get_logger().info(f"episode {ep.episode_id}: tasks {list(ep.tasks)}")
        if index is not None:
            images = ep.reference_images
            self.pub_waypoint.publish(convert.waypoint_msg(
                ep.episode_id, ref.reference_id, t, n, k, index, images[index],
                images[ref.T], stamp, fid))
        if self.profile.on:
            self.profile.record(e=ep.episode_id, t=t, stamp=obs.stamp[0] * 1_000_000_000
                                + obs.stamp[1], received=obs.received, decoded=obs.decoded,
                                started=started, computed=computed, published=published,
                                published_waypoint=time.time_ns())
        ep.last_acted, ep.last_stamp, ep.last_action = t, obs.stamp, action_msg
        ep.pending = {s: o for s, o in ep.pending.items() if s > t}
        self.counters.inc("actions")

    # --- the reference -------------------------------------------------------------------
    def _request_reference(self, ep: GoalTrack) -> None:
        seed = self.config.reference_seed + ep.seed
        ep.reference_pending = True
        ep.reference_tries += 1
        self.get_reference.call(GetReference.Request(tasks=list(ep.tasks), seed=seed,
                                                     index=ep.index),
                                lambda r, ep=ep: self._on_reference(ep, r),
                                lambda why, ep=ep: self._reference_failed(ep, why))

    def _reference_failed(self, ep: GoalTrack, why: str) -> None:
        ep.reference_pending = False
        if ep.key not in self.goals:
            return
        self.counters.inc("reference_failures")
        self.get_logger().warning(f"episode {ep.episode_id}: no reference yet ({why}); "
                                  f"retrying every {self.config.retry_period:g} s",
                                  throttle_duration_sec=2.0)
        ep.retry_at = time.monotonic() + self.config.retry_period

    @guarded
    def _on_reference(self, ep: GoalTrack, response: GetReference.Response) -> None:
        ep.reference_pending = False
        if ep.key not in self.goals:
            self.counters.inc("stale_answers")
            return
        problem = None
        if not response.ok:
            problem = f"get_reference refused: {response.message}"
        else:
            try:
                ref = convert.reference_from_msg(response.reference)
                if ref.tasks != ep.tasks:
                    problem = (f"get_reference answered tasks {list(ref.tasks)} for "
                               f"{list(ep.tasks)}")
                elif ref.T < 1:
                    problem = "get_reference answered a reference of one frame"
            except ValueError as e:
                problem = str(e)
        if problem is not None:
            # Deterministic in (tasks, seed): asked again a few times (the server may have
            # been restarting), then given up, instead of asked forever.
            ep.refusals += 1
            self.counters.warn("reference_refused", f"episode {ep.episode_id} (try "
                                                    f"{ep.refusals} of {REFERENCE_REFUSALS}): "
                                                    f"{problem}")
            if ep.refusals >= REFERENCE_REFUSALS:
                ep.given_up = True
                self.get_logger().error(f"episode {ep.episode_id}: no usable reference after "
                                        f"{ep.refusals} tries: this episode is not played")
            ep.retry_at = time.monotonic() + self.config.retry_period * 2 ** ep.refusals
            return
        ep.reference, ep.reference_images = ref, list(response.reference.frames)
        ep.reference_msg = response.reference
        ep.reference_msg.episode_id = ep.episode_id  # the episode it is published for
        self.counters.inc("references")
        if ep is self.episode:
            self._publish_reference(ep)
        self._ready(ep)
        if ep.reference_tries > 1:
            self.get_logger().info(f"episode {ep.episode_id}: got reference "
                                   f"{ref.reference_id} after {ep.reference_tries} tries")
        self._advance()

    def _prepare(self, ep: GoalTrack) -> None:
        """The policy's work on `ep`'s goal and reference (a batch of one); the sampler
        restarts from a seed of the episode's key. The expert length N is PRIVILEGED: the network
        uses it only in its 'oracle' mode."""
        self._started = None  # the policy's episode state is `ep`'s from here
        self.policy.prepare(ep.goal_image[None], [ep.reference.frames],
                            np.array([ep.expert_length]), sample_seed=ep.sampler_seed)
        self._prepared = ep

    def _ready(self, ep: GoalTrack) -> None:
        """Prepare the policy for `ep` (its reference just came) and tell the simulator
        that the episode's first observation can come (craft/agent_ready)."""
        current = self.episode
        # Only when no other episode is being played: a stray goal (another simulator) must
        # not take the policy from the running episode, nor another participant's from the
        # simulator's next one (those prepare at their first observation).
        if not ep.begun and (current is None or current is ep or (
                current.finished and same_participant(current.source, ep.source))):
            try:
                self._prepare(ep)
            except Exception as e:  # noqa: BLE001 - a node logs and carries on
                self._prepared = None
                self.counters.warn("controller_failures", f"episode {ep.episode_id}: "
                                   f"prepare: {type(e).__name__}: {e}")
        goal_stamp = Time(sec=ep.stamp[0], nanosec=ep.stamp[1])
        self.pub_ready.publish(convert.ready_msg(ep.episode_id, goal_stamp,
                                                 self.get_clock().now().to_msg(),
                                                 self.config.frame_id))

    def _publish_reference(self, ep: GoalTrack) -> None:
        """The followed episode's reference on reference_trajectory (once)."""
        if ep.reference_msg is not None:
            self.pub_reference.publish(ep.reference_msg)
            ep.reference_msg = None


def make_policy(config: PolicyNodeConfig) -> Policy:
    """The policy of the node's mode: the expert (torch is not loaded), or the network of
    `checkpoint` with torch's intra-op threads set to `torch_threads` (0: torch's default,
    one per core; one by default: a batch of one gains nothing from more, and on a busy
    machine more threads make each step much slower, waiting for each other)."""
    if config.mode == "expert":
        return ExpertPolicy(k=config.k)
    path = Path(config.checkpoint)
    if not path.is_file():
        raise FileNotFoundError(
            f"network mode needs a checkpoint, and {path} does not exist (train one with "
            "scripts/train.py, or pass -p checkpoint:=PATH, or use -p mode:=expert)")
    import torch  # torch and the model only in this mode

    from ..network_policy import NetworkPolicy

    if config.torch_threads > 0:
        torch.set_num_threads(config.torch_threads)
    return NetworkPolicy.from_checkpoint(path, k=config.k, progress=config.progress_mode,
                                         greedy=config.greedy)


def main(args: list[str] | None = None) -> int:
    return spin_node(PolicyNode, "policy_node", args)


if __name__ == "__main__":
    sys.exit(main())

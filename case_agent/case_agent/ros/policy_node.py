"""``ros2 run case_agent policy_node``: the agent as a ROS 2 node.

Subscribes to ``episode_goal`` (latched), ``observation`` and, in expert mode,
``state_layout`` (PRIVILEGED). At the start of an episode it asks ``get_reference`` for an
expert reference of the episode's task list in another map (seed ``reference_seed`` +
episode id); at each step it asks ``get_waypoint`` for R_I, R_T and then publishes the
``action`` answering the observation (and, for recording, the ``waypoint`` it used and the
episode's ``reference_trajectory``). Service calls are asynchronous with a deadline and
retried every ``retry_period`` while a server is down or restarting; a reference the
server no longer knows (it restarted) is asked for again. Counters on ``~/counters``.

Modes: ``expert`` plans with craft_sim.expert from ``state_layout`` (a privileged teacher,
for tests and data); ``network`` runs case_agent.agent.Agent from ``checkpoint``.
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from case_msgs.msg import Action, EpisodeGoal, Observation, ReferenceTrajectory, Waypoint
from case_msgs.srv import GetReference, GetWaypoint
from craft_sim.ros import convert
from craft_sim.ros.calls import ServiceCaller
from craft_sim.ros.diagnostics import CounterBoard
from craft_sim.ros.interface import EVENTS, qos_of
from craft_sim.ros.spin import spin_node
from craft_sim.ros.params import ConfigError, ConfigUpdater, declare_config, param
from craft_sim.session import Reference
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from std_msgs.msg import String

from ..controllers import ExpertController, NetworkController

# The shipped default checkpoint (it may not exist yet: network mode then refuses to start).
DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parents[2] / "checkpoints" / "default.pt")
MODES = ("expert", "network")


@dataclass(frozen=True)
class PolicyNodeConfig:
    # The controller is built from these at start-up: read-only at run time.
    mode: str = param("expert", "'expert' (privileged planner on state_layout) or 'network' "
                                "(the CASE agent of `checkpoint`)", read_only=True)
    checkpoint: str = param(DEFAULT_CHECKPOINT, "checkpoint of network mode", read_only=True)
    k: int = param(4, "waypoint lookahead: I = min(p + k, T)", read_only=True)
    progress_mode: str = param("latent", "network mode: how the agent finds its progress "
                                         "('latent', 'reference' or 'oracle' = PRIVILEGED N)",
                               read_only=True)
    # Sampled by default, as in every reported evaluation: argmax repeats a mistake in the
    # same state: the shipped checkpoint drops from 0.529 to 0.331 (docs/diagnostics.md).
    greedy: bool = param(False, "network mode: argmax actions (else sampled)", read_only=True)
    torch_threads: int = param(1, "network mode: torch intra-op threads (0: torch's "
                                  "default, one per core)", read_only=True)
    reference_seed: int = param(0, "the reference map of episode e has seed "
                                   "reference_seed + e")
    service_timeout: float = param(2.0, "seconds to wait for a service answer")
    retry_period: float = param(0.5, "seconds between tries while a service fails")
    frame_id: str = param("craft_world", "frame_id of the headers")

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"parameter mode must be one of {list(MODES)}, got {self.mode!r}")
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


@dataclass(eq=False)
class Episode:
    episode_id: int
    key: tuple[int, int, int]  # (episode_id, stamp): a restarted simulator reuses ids
    tasks: tuple[str, ...]
    goal_image: np.ndarray
    expert_length: int  # PRIVILEGED N
    reference: Reference | None = None
    reference_pending: bool = False
    reference_tries: int = 0
    last_acted: int = -1
    begun: bool = False


@dataclass
class Step:
    episode_id: int
    step: int
    done: bool
    image: np.ndarray
    stamp: tuple[int, int]  # of the observation's header


class PolicyNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("policy_node", **kwargs)
        self.config = declare_config(self, PolicyNodeConfig)
        c = self.config
        if c.mode == "network":
            try:
                self.controller: Any = NetworkController(c.checkpoint, c.k, c.progress_mode,
                                                         c.greedy, c.torch_threads)
            except (FileNotFoundError, ValueError, ImportError) as e:
                raise ConfigError(f"mode network: {e}") from None
        else:
            self.controller = ExpertController()
        self.counters = CounterBoard(self, (
            "observations", "actions", "episodes", "references", "bad_observation",
            "bad_goal", "bad_state", "bad_reference", "reference_failures",
            "waypoint_failures", "unknown_reference", "stale_answers", "expert_fallbacks"))
        group = ReentrantCallbackGroup()
        self.create_subscription(EpisodeGoal, "episode_goal", self._on_goal,
                                 qos_of("episode_goal"), callback_group=group)
        self.create_subscription(Observation, "observation", self._on_observation,
                                 qos_of("observation"), callback_group=group)
        if c.mode == "expert":
            self.create_subscription(String, "state_layout", self._on_state,
                                     qos_of("state_layout"), callback_group=group)
        self.pub_action = self.create_publisher(Action, "action", EVENTS)
        self.pub_waypoint = self.create_publisher(Waypoint, "waypoint", EVENTS)
        self.pub_reference = self.create_publisher(ReferenceTrajectory, "reference_trajectory",
                                                   qos_of("reference_trajectory"))
        self.get_reference = ServiceCaller(self, GetReference, "get_reference",
                                           c.service_timeout, group)
        self.get_waypoint = ServiceCaller(self, GetWaypoint, "get_waypoint", c.service_timeout,
                                          group)
        ConfigUpdater(self, PolicyNodeConfig, lambda: self.config, self._apply_config)
        self.episode: Episode | None = None
        self.obs: Step | None = None
        self.states: OrderedDict[tuple[int, int], dict] = OrderedDict()
        self.waypoint_inflight: tuple[int, int] | None = None  # (id(episode), t)
        self.retry_at = 0.0
        self.create_timer(0.05, self._tick, callback_group=group)
        self.get_logger().info(f"ready: mode {c.mode}, k {c.k}"
                               + (f", checkpoint {c.checkpoint}" if c.mode == "network" else ""))

    def _apply_config(self, config: PolicyNodeConfig) -> None:
        self.config = config
        self.get_reference.timeout = self.get_waypoint.timeout = config.service_timeout

    # --- inputs --------------------------------------------------------------------------
    def _on_goal(self, msg: EpisodeGoal) -> None:
        key = (int(msg.episode_id), int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))
        if self.episode is not None and self.episode.key == key:
            return  # the latched goal again
        try:
            episode_id, tasks, goal, n = convert.goal_from_msg(msg)
        except ValueError as e:
            self.counters.warn("bad_goal", str(e))
            return
        self.episode = Episode(episode_id, key, tasks, goal, n)
        self.waypoint_inflight = None
        self.retry_at = 0.0
        if isinstance(self.controller, ExpertController):
            self.controller.reset()
        for k in [k for k in self.states if k[0] != episode_id]:
            del self.states[k]
        self.counters.inc("episodes")
        self.get_logger().info(f"episode {episode_id}: tasks {list(tasks)}")
        self._advance()

    def _on_observation(self, msg: Observation) -> None:
        try:
            episode_id, step, done, image = convert.observation_from_msg(msg)
        except ValueError as e:
            self.counters.warn("bad_observation", f"episode {msg.episode_id} step {msg.step}: "
                                                  f"{e}")
            return
        self.counters.inc("observations")
        stamp = (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))
        self.obs = Step(episode_id, step, done, image, stamp)
        self._advance()

    def _on_state(self, msg: String) -> None:
        try:
            state = convert.state_from_msg(msg)
        except ValueError as e:
            self.counters.warn("bad_state", str(e))
            return
        self.states[(state["episode_id"], state["step"])] = state
        while len(self.states) > 16:
            self.states.popitem(last=False)
        self._advance()

    def _tick(self) -> None:
        self.get_reference.check_deadlines()
        self.get_waypoint.check_deadlines()
        self._advance()

    # --- the step machine ----------------------------------------------------------------
    def _advance(self) -> None:
        ep, now = self.episode, time.monotonic()
        if ep is None or now < self.retry_at:
            return
        if ep.reference is None:
            if not ep.reference_pending:
                self._request_reference(ep)
            return
        obs = self.obs
        if (obs is None or obs.episode_id != ep.episode_id or obs.done
                or obs.step <= ep.last_acted or self.waypoint_inflight is not None):
            return
        if self.config.mode == "expert":
            state = self.states.get((ep.episode_id, obs.step))
            if state is None or state.get("stamp", obs.stamp) != obs.stamp:
                # Not arrived yet, or one of a previous simulator run with the same episode
                # id and step (it is replaced when this run's state arrives).
                return
        if self.config.mode == "network":
            if not ep.begun:
                self.controller.begin(obs.image, ep.goal_image, ep.reference.frames,
                                      ep.expert_length)
                ep.begun = True
            n = self.controller.n_estimate(obs.step, obs.image)
        else:
            n = ep.expert_length  # the expert is a privileged teacher: it uses N
        req = GetWaypoint.Request(reference_id=ep.reference.reference_id, t=obs.step,
                                  n_estimate=max(n, 1), k=self.config.k)
        self.waypoint_inflight = (id(ep), obs.step)
        self.get_waypoint.call(
            req, lambda r, ep=ep, t=obs.step, n=req.n_estimate: self._on_waypoint(ep, t, n, r),
            lambda why, ep=ep, t=obs.step: self._waypoint_failed(ep, t, why))

    def _retry_later(self) -> None:
        self.retry_at = time.monotonic() + self.config.retry_period

    def _request_reference(self, ep: Episode) -> None:
        seed = self.config.reference_seed + ep.episode_id
        ep.reference_pending = True
        ep.reference_tries += 1
        self.get_reference.call(GetReference.Request(tasks=list(ep.tasks), seed=seed),
                                lambda r, ep=ep: self._on_reference(ep, r),
                                lambda why, ep=ep: self._reference_failed(ep, why))

    def _reference_failed(self, ep: Episode, why: str) -> None:
        ep.reference_pending = False
        if ep is not self.episode:
            return
        self.counters.inc("reference_failures")
        self.get_logger().warning(f"episode {ep.episode_id}: no reference yet ({why}); "
                                  f"retrying every {self.config.retry_period:g} s",
                                  throttle_duration_sec=2.0)
        self._retry_later()

    def _on_reference(self, ep: Episode, response: GetReference.Response) -> None:
        ep.reference_pending = False
        if ep is not self.episode:
            self.counters.inc("stale_answers")
            return
        if not response.ok:
            self.counters.warn("bad_reference", f"get_reference refused: {response.message}")
            self._retry_later()
            return
        try:
            ep.reference = convert.reference_from_msg(response.reference)
        except ValueError as e:
            self.counters.warn("bad_reference", str(e))
            self._retry_later()
            return
        self.counters.inc("references")
        self.pub_reference.publish(response.reference)
        if ep.reference_tries > 1:
            self.get_logger().info(f"episode {ep.episode_id}: got reference "
                                   f"{ep.reference.reference_id} after {ep.reference_tries} "
                                   "tries")
        self._advance()

    def _done_inflight(self, ep: Episode, t: int) -> None:
        if self.waypoint_inflight == (id(ep), t):
            self.waypoint_inflight = None

    def _waypoint_failed(self, ep: Episode, t: int, why: str) -> None:
        self._done_inflight(ep, t)
        if ep is not self.episode:
            return
        self.counters.inc("waypoint_failures")
        self.get_logger().warning(f"episode {ep.episode_id}: no waypoint ({why}); retrying "
                                  f"every {self.config.retry_period:g} s",
                                  throttle_duration_sec=2.0)
        self._retry_later()

    def _on_waypoint(self, ep: Episode, t: int, n: int, response: GetWaypoint.Response) -> None:
        self._done_inflight(ep, t)
        obs = self.obs
        if ep is not self.episode or obs is None or obs.episode_id != ep.episode_id \
                or obs.step != t or t <= ep.last_acted:
            self.counters.inc("stale_answers")
            self._advance()
            return
        if not response.ok:
            # The server no longer knows the reference (restarted, or dropped from its
            # cache): ask for it again.
            self.counters.warn("unknown_reference", f"episode {ep.episode_id}: "
                                                    f"{response.message}")
            ep.reference = None
            self._advance()
            return
        try:
            r_i = convert.image_to_obs(response.waypoint, "GetWaypoint.waypoint")
            r_t = convert.image_to_obs(response.reference_goal, "GetWaypoint.reference_goal")
        except ValueError as e:
            self.counters.warn("waypoint_failures", str(e))
            self._retry_later()
            return
        try:
            if self.config.mode == "expert":
                action, problem = self.controller.act(self.states[(ep.episode_id, t)])
                if problem:
                    self.counters.warn("expert_fallbacks", problem)
            else:
                action = self.controller.act(obs.image, t, r_i, r_t)
        except Exception as e:  # noqa: BLE001 - a node logs and carries on
            # Inputs are checked on arrival, so this is a bug: keep the episode moving.
            action = ExpertController.FALLBACK_ACTION
            self.counters.warn("controller_failures", f"episode {ep.episode_id} step {t}: "
                                                      f"{type(e).__name__}: {e}")
        stamp, fid = self.get_clock().now().to_msg(), self.config.frame_id
        self.pub_waypoint.publish(convert.waypoint_msg(
            ep.episode_id, ep.reference.reference_id, t, n, self.config.k,
            int(response.index), response.waypoint, response.reference_goal, stamp, fid))
        self.pub_action.publish(convert.action_msg(ep.episode_id, t, action, stamp, fid))
        ep.last_acted = t
        self.counters.inc("actions")


def main(args: list[str] | None = None) -> int:
    return spin_node(PolicyNode, "policy_node", args)


if __name__ == "__main__":
    sys.exit(main())

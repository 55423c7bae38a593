"""``ros2 run craft_sim sim_node``: the Craft World simulator as a ROS 2 node.

Owns one CraftEnv (through the core's ``craft_sim.oneshot.session.SimSession``). Publishes, per
step, ``craft/observation`` (case_msgs/Observation), ``craft/observation_image``
(sensor_msgs/Image), ``craft/state`` (case_msgs/WorldState, PRIVILEGED, for an expert
policy and recording) and, with ``publish_human_view``, ``craft/human_view``; per episode
the latched ``craft/episode_goal`` and ``craft/episode_result``; its counters on
``~/counters`` and its health on ``/diagnostics``. Takes ``craft/action``
(case_msgs/Action) and serves ``craft/reset_episode`` (case_msgs/ResetEpisode) and
``craft/get_episode_result`` (case_msgs/GetEpisodeResult: its own record of a finished
episode, which a runner checks an ``episode_result`` message against). Names and QoS:
``plumbing/interface.py``; see docs/ros.md.

The step-0 handshake: while a node publishes ``craft/agent_ready`` (case_msgs/AgentReady:
the policy node does), a reset publishes the goal and holds the episode's first
observation until an AgentReady naming that episode (its id and the goal's stamp) arrives,
so that the policy has its reference before the clock of step 0 starts. It never waits
longer than ``agent_ready_timeout``: then it logs, counts ``ready_timeouts`` and publishes
the observation anyway. An action for the held episode is refused (``future_step``): its
observation has not been published.

Whose actions drive the episode: its agent's, the DDS participant (the process) of the
episode's first accepted action. An AgentReady only releases the held first observation: it
pins nobody, since anyone can send one (a forger's ready, sent before the policy's, used to
pin the forger and stall every episode). An action of another participant (a forger, a
second policy) is refused and counted (``foreign_action``). A new episode clears the pin,
and so does a republished step (no accepted action for ``republish_period``): a policy
restarted in the middle of an episode takes it over, and one whose action was refused
sends it again.
"""

from __future__ import annotations

import sys
import time
from time import time_ns
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from case_msgs.msg import Action, AgentReady, EpisodeResult
from case_msgs.srv import GetEpisodeResult, ResetEpisode
from rclpy.node import Node

from ..oneshot.split import TEST, TRAIN
from ..text import quoted
from ..world.tasks import parse_tasks
from .plumbing import convert
from .plumbing.diagnostics import CALLBACK_ERRORS, CounterBoard, guarded, guarded_service
from .plumbing import interface as ifc
from .plumbing.participant import participant_of, publisher_of, same_participant
from .plumbing.spin import spin_node, takes_info
from .plumbing.params import ConfigUpdater, declare_config, param
from .plumbing.profile import StepProfile
from ..oneshot.session import EpisodeSettings, Rejected, SimSession

REJECTIONS = ("invalid_action", "no_episode", "wrong_episode", "stale_step", "future_step",
              "foreign_action")
# rclpy's EventsExecutor (craft_sim.ros.plumbing.spin): it hands a message to its callback
# up to 4 times as fast as the SingleThreadedExecutor; the callbacks that take the message
# info are wrapped for it (takes_info).
EXECUTOR = "events"
RESULT_RECORDS = 1000  # finished episodes whose results get_episode_result can answer for


@dataclass(frozen=True)
class SimNodeConfig:
    seed: int = param(0, "seed of the first episode reset with seed -1; each such reset "
                         "uses the next one", read_only=True)
    max_steps: int = param(0, "step limit of every episode; 0: the per-size limits of the "
                              "rules (90 for 1-2 skills, 160 for 4, 280 for 8, 550 for 16)")
    publish_human_view: bool = param(False, "also publish a large picture on human_view")
    default_tasks: tuple[str, ...] = param((), "task list of a reset that names none and no "
                                               "split; empty: sampled")
    default_split: str = param("", "split of a reset that names none: '', 'train' or 'test'")
    min_tasks: int = param(2, "fewest skills of a sampled task list")
    max_tasks: int = param(8, "most skills of a sampled task list")
    test_fraction: float = param(0.2, "fraction of the multisets of each size held out as "
                                      "the test split (craft_sim.oneshot.split)")
    auto_reset: bool = param(False, "start an episode at startup and a new one after each "
                                    "episode ends", read_only=True)
    max_map_tries: int = param(1000, "unsolvable maps resampled before a reset is refused")
    republish_period: float = param(5.0, "seconds without an accepted action after which the "
                                         "current step's state and observation are published "
                                         "again (the same messages: a policy started or "
                                         "restarted mid-episode gets the step, and may take "
                                         "the episode over); 0: never")
    agent_ready_timeout: float = param(2.0, "seconds an episode's first observation waits "
                                            "for craft/agent_ready naming the episode (only "
                                            "while a node publishes agent_ready); then it "
                                            "is published anyway; 0: never wait")
    frame_id: str = param("craft_world", "frame_id of the headers")

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ValueError(f"parameter seed must be >= 0, got {self.seed}")
        if self.max_steps < 0:
            raise ValueError(f"parameter max_steps must be >= 0 (0 = the per-size limits of "
                             f"the rules), got {self.max_steps}")
        if not 1 <= self.min_tasks <= self.max_tasks <= 16:
            raise ValueError(f"parameters min_tasks, max_tasks need 1 <= min_tasks <= "
                             f"max_tasks <= 16, got {self.min_tasks}, {self.max_tasks}")
        if not 0.0 <= self.test_fraction < 1.0:
            raise ValueError(f"parameter test_fraction must be in [0, 1), got "
                             f"{self.test_fraction}")
        if self.default_split not in ("", TRAIN, TEST):
            raise ValueError(f"parameter default_split must be '', {TRAIN!r} or {TEST!r}, "
                             f"got {quoted(self.default_split)}")
        if self.max_map_tries < 1:
            raise ValueError(f"parameter max_map_tries must be >= 1, got {self.max_map_tries}")
        if not self.agent_ready_timeout >= 0:
            raise ValueError(f"parameter agent_ready_timeout must be >= 0 (0: never wait), "
                             f"got {self.agent_ready_timeout}")
        if not self.republish_period >= 0:
            raise ValueError(f"parameter republish_period must be >= 0 (0: never), got "
                             f"{self.republish_period}")
        parse_tasks(self.default_tasks, "parameter default_tasks")

    def episode_settings(self) -> EpisodeSettings:
        return EpisodeSettings(
            max_steps=self.max_steps, min_tasks=self.min_tasks, max_tasks=self.max_tasks,
            default_tasks=parse_tasks(self.default_tasks), default_split=self.default_split,
            test_fraction=self.test_fraction, max_map_tries=self.max_map_tries)


class SimNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("sim_node", **kwargs)
        self.config = declare_config(self, SimNodeConfig)
        self.session = SimSession(self.config.episode_settings(), self.config.seed)
        self.counters = CounterBoard(self, ("actions", "episodes_started", "episodes_finished",
                                            "episodes_succeeded", "resets_refused",
                                            "unsolvable_maps", "republished_steps",
                                            "ready_timeouts", CALLBACK_ERRORS)
                                     + REJECTIONS,
                                     what="simulator")
        self.pub_obs = ifc.publisher(self, ifc.OBSERVATION)
        self.pub_image = ifc.publisher(self, ifc.OBSERVATION_IMAGE)
        self.pub_state = ifc.publisher(self, ifc.STATE)
        self.pub_goal = ifc.publisher(self, ifc.EPISODE_GOAL)
        self.pub_result = ifc.publisher(self, ifc.EPISODE_RESULT)
        self.pub_human = None
        takes_info(ifc.subscribe(self, ifc.ACTION, self._on_action))
        ifc.subscribe(self, ifc.AGENT_READY, self._on_ready)  # no info: a ready pins nobody
        # The held first observation (episode id, the goal's stamp, the observation) while
        # it waits for agent_ready, and the timer that ends the wait.
        self._held: tuple[int, tuple[int, int], Any] | None = None
        self._held_timer = None
        # The running episode's (id, goal stamp), and its agent: the publisher gid of its
        # first accepted action (b"": not pinned yet).
        self._episode_key: tuple[int, tuple[int, int]] | None = None
        self._agent = b""
        self._agent_by = ""
        self.create_service(ResetEpisode, ifc.RESET_EPISODE, self._on_reset,
                            qos_profile=ifc.SERVICE_QOS)
        self.records: OrderedDict[int, EpisodeResult] = OrderedDict()
        self.create_service(GetEpisodeResult, ifc.GET_EPISODE_RESULT, self._on_get_result,
                            qos_profile=ifc.SERVICE_QOS)
        ConfigUpdater(self, SimNodeConfig, lambda: self.config, self._apply_config)
        self._apply_config(self.config)
        self._auto_timer = None
        # The current step's messages (state, image, observation) while it waits for its
        # action, and when they were last published.
        self._step_msgs: tuple = ()
        self._step_published = time.monotonic()
        self.create_timer(0.25, self._republish)
        self.profile = StepProfile("sim_node")  # CRAFT_ROS_PROFILE: per-step timestamps
        self._published: dict[str, int] = {}
        if self.config.auto_reset:
            self._schedule_auto_reset()
        self.get_logger().info(
            f"ready: seed {self.config.seed}, step limit "
            f"{self.config.max_steps or 'per size'}, waiting for reset_episode"
            + (" (auto_reset)" if self.config.auto_reset else ""))

    # --- parameters ----------------------------------------------------------------------
    def _apply_config(self, config: SimNodeConfig) -> None:
        self.config = config
        self.session.configure(config.episode_settings())
        if config.publish_human_view and self.pub_human is None:
            self.pub_human = ifc.publisher(self, ifc.HUMAN_VIEW)

    # --- episodes ------------------------------------------------------------------------
    def _stamp(self):
        return self.get_clock().now().to_msg()

    @guarded_service
    def _on_reset(self, request: ResetEpisode.Request,
                  response: ResetEpisode.Response) -> ResetEpisode.Response:
        try:
            tasks = convert.tasks_from_msg(request.tasks, "ResetEpisode.tasks")
            ok, message, episode_id, limit = self._reset(tasks, int(request.seed),
                                                         request.split, int(request.index),
                                                         int(request.size))
        except ValueError as e:
            ok, message, episode_id, limit = False, str(e), self.session.episode_id, 0
            self.counters.warn("resets_refused", message)
        response.accepted, response.message, response.episode_id = ok, message, episode_id
        response.step_limit = limit
        return response

    @guarded_service
    def _on_get_result(self, request: GetEpisodeResult.Request,
                       response: GetEpisodeResult.Response) -> GetEpisodeResult.Response:
        eid = int(request.episode_id)
        record = self.records.get(eid)
        response.found = record is not None
        if record is not None:
            response.result, response.message = record, f"episode {eid}: {record.reason}"
        elif self.session.active and self.session.episode_id == eid:
            response.message = f"episode {eid} is still running"
        else:
            response.message = (f"no result of episode {eid} (never started here, or older "
                                f"than the last {RESULT_RECORDS} results)")
        return response

    def _reset(self, tasks: tuple[str, ...], seed: int, split: str, index: int = 0,
               size: int = 0) -> tuple[bool, str, int, int]:
        # A refused reset changes nothing (SimSession.reset raises before it changes
        # anything): the running episode goes on. Else that episode ends as "reset".
        previous = self.session.result("reset") if self.session.active else None
        start = self.session.reset(tasks, seed, split, index, size)
        if previous is not None:
            self._publish_result(previous)
        if start.unsolvable_maps:
            self.counters.inc("unsolvable_maps", start.unsolvable_maps)
        self.counters.inc("episodes_started")
        stamp, fid = self._stamp(), self.config.frame_id
        goal = convert.goal_msg(start.episode_id, start.tasks, start.goal_image,
                                start.expert_length, stamp, fid, seed=start.seed,
                                index=start.index)
        self._cancel_hold()
        self._episode_key = (start.episode_id, (stamp.sec, stamp.nanosec))
        self._pin(b"", "")
        wait = self.config.agent_ready_timeout
        if wait > 0 and self.count_publishers(ifc.AGENT_READY) > 0:
            # Held before the goal goes out, so that no ready can come before the hold.
            self._step_msgs = ()
            self._held = (start.episode_id, (stamp.sec, stamp.nanosec), start.obs)
            self._held_timer = self.create_timer(wait, self._ready_timed_out)
            self.pub_goal.publish(goal)
        else:
            self.pub_goal.publish(goal)
            self._publish_step(start.obs, 0, False)
        message = (f"episode {start.episode_id}: tasks {list(start.tasks)} ({start.split}), "
                   f"seed {start.seed}, index {start.index}, expert length "
                   f"{start.expert_length}, step limit {start.step_limit}")
        self.get_logger().info(message)
        return True, message, start.episode_id, start.step_limit

    # --- the step-0 handshake -------------------------------------------------------------
    @guarded
    def _on_ready(self, msg: AgentReady) -> None:
        # Another episode's ready (an earlier one, latched; another simulator's) is no
        # answer to the hold. A ready pins no agent: anyone can send one, and a forger's
        # that came first would have had the policy's actions refused. A forged ready only
        # releases step 0 early (the policy's action then waits for its reference).
        key = (int(msg.episode_id), (int(msg.goal_stamp.sec), int(msg.goal_stamp.nanosec)))
        if key != self._episode_key or not self.session.active:
            return
        if self._held is not None and self._held[0] == key[0]:
            self._release_first_step()

    def _pin(self, gid: bytes, by: str) -> None:
        """The episode's agent is now gid's participant (b"": nobody yet); `by`: why."""
        self._agent, self._agent_by = gid, by

    @guarded
    def _ready_timed_out(self) -> None:
        if self._held is not None:
            self.counters.warn("ready_timeouts", (
                f"episode {self._held[0]}: no craft/agent_ready for it within "
                f"{self.config.agent_ready_timeout:g} s: its first observation goes out now"))
            self._release_first_step()
        self._cancel_hold()

    def _release_first_step(self) -> None:
        obs = self._held[2]
        self._cancel_hold()
        self._publish_step(obs, 0, False)

    def _cancel_hold(self) -> None:
        if self._held_timer is not None:
            self.destroy_timer(self._held_timer)
            self._held_timer = None
        self._held = None

    def _publish_step(self, obs, step: int, done: bool) -> None:
        s, stamp, fid = self.session, self._stamp(), self.config.frame_id
        st = s.state()
        state = convert.state_msg(st["episode_id"], st["step"], st["tasks"], st["events"],
                                  st["layout"], stamp, fid)
        msg = convert.observation_msg(s.episode_id, step, obs, done, stamp, fid)
        built = time_ns()
        self._step_msgs = () if done else (state, msg)
        self._publish_step_msgs(state, msg)
        if self.profile.on:
            self._published.update(stamp=stamp.sec * 1_000_000_000 + stamp.nanosec,
                                   built=built)
        if self.config.publish_human_view and self.pub_human is not None:
            try:
                from ..world.human_view import draw_world  # OpenCV only when asked for

                env = s.env
                self.pub_human.publish(convert.numpy_to_image(
                    draw_world(env.world, env.tasks, env.steps, env.success), stamp, fid))
            except Exception as e:  # noqa: BLE001 - the view is an extra; the episode goes on
                self.counters.warn("human_view_failures", f"{type(e).__name__}: {e}")

    def _publish_step_msgs(self, state, msg) -> None:
        # The state first (an expert policy needs it with the observation), the viewer's
        # copy of the image last: it is off the step's critical path.
        self.pub_state.publish(state)
        t_state = time_ns()
        self.pub_obs.publish(msg)
        t_obs = time_ns()
        self.pub_image.publish(msg.image)
        if self.profile.on:
            self._published.update(published_state=t_state, published=t_obs,
                                   published_image=time_ns())
        self._step_published = time.monotonic()

    @guarded
    def _republish(self) -> None:
        """The current step again, unchanged, when no action came for republish_period: a
        policy that started (or restarted) after it was published gets it too (per-step
        topics are not latched). Receivers tell the copy by its step and stamp."""
        period = self.config.republish_period
        if (period > 0 and self._step_msgs and self.session.active
                and time.monotonic() - self._step_published >= period):
            self._publish_step_msgs(*self._step_msgs)
            self.counters.inc("republished_steps")
            # The agent went quiet: whoever answers the step now (a restarted policy) is it.
            self._pin(b"", "")

    def _publish_result(self, end) -> None:
        self.counters.inc("episodes_finished")
        if end.success:
            self.counters.inc("episodes_succeeded")
        msg = convert.result_msg(end.episode_id, end.success, end.steps, end.tasks,
                                 end.reason, self._stamp(), self.config.frame_id)
        self.records[end.episode_id] = msg  # a restarted episode id replaces its record
        self.records.move_to_end(end.episode_id)
        while len(self.records) > RESULT_RECORDS:
            self.records.popitem(last=False)
        self.pub_result.publish(msg)
        self.get_logger().info(f"episode {end.episode_id} ended: {end.reason}, "
                               f"{end.steps} steps, tasks {list(end.tasks)}")
        self.counters.flush()

    @guarded
    def _on_action(self, msg: Action, info: dict) -> None:
        received = time_ns()
        gid = publisher_of(info)
        try:
            if self._agent and not same_participant(self._agent, gid):
                raise Rejected("foreign_action", (
                    f"action for step {int(msg.step)} of episode {int(msg.episode_id)} from "
                    f"another participant than the episode's agent (pinned by "
                    f"{self._agent_by}): participant {participant_of(info).hex() or '?'}"))
            if self._held is not None and int(msg.episode_id) == self._held[0]:
                raise Rejected("future_step", f"action for step {int(msg.step)} of episode "
                                              f"{int(msg.episode_id)}, whose first observation "
                                              "is held for agent_ready (not published yet)")
            action = self.session.check(int(msg.episode_id), int(msg.step), int(msg.action))
        except Rejected as r:
            self.counters.warn(r.kind, f"rejected action {int(msg.action)}: {r}")
            return
        if not self._agent:
            self._pin(gid, "its first accepted action")
        out = self.session.step(action)
        stepped = time_ns()
        self.counters.inc("actions")
        self._publish_step(out.obs, out.step, out.done)
        if self.profile.on:
            self.profile.record(e=int(msg.episode_id), t=int(msg.step), received=received,
                                stepped=stepped, **self._published)
        if out.done:
            self._publish_result(self.session.end(out.reason))
            if self.config.auto_reset:
                self._schedule_auto_reset()

    def _schedule_auto_reset(self) -> None:
        if self._auto_timer is not None:
            self.destroy_timer(self._auto_timer)

        def fire() -> None:
            self.destroy_timer(self._auto_timer)
            self._auto_timer = None
            if not self.session.active:
                try:
                    self._reset((), -1, "")
                except ValueError as e:
                    self.counters.warn("resets_refused", str(e))

        self._auto_timer = self.create_timer(0.05, fire)


def main(args: list[str] | None = None) -> int:
    return spin_node(SimNode, "sim_node", args, default=EXECUTOR)


if __name__ == "__main__":
    sys.exit(main())

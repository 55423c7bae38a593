"""The policy node (expert mode, `ros2 run`) against inputs that once stalled or ended it.

The test process plays the simulator itself (the core's SimSession, its messages built by
craft_sim.ros.plumbing.convert and published by the probe), so it decides exactly what the policy
gets and in which order: the real episode's goal, observations and states, and in between
one stray message (a goal or an observation of another episode id, a goal with no tasks, a
state with a cell off the map, a flood of bad states). A reference_server serves the
references; both nodes run in the namespace /pp. Each test then checks that the policy
answered the real episode's next step and played it to success, and what it counted.
It also checks that the waypoint the policy publishes is the one it used, computed from
the reference it holds, with no get_waypoint call.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from case_msgs.msg import (Action, EpisodeGoal, Observation, ReferenceTrajectory, Waypoint,
                           WorldState)
from case_msgs.srv import GetReference
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import DEFAULT, LATCHED
from craft_sim.oneshot.session import EpisodeSettings, EpisodeStart, SimSession
from craft_sim.oneshot.waypoint import waypoint_index
from case_agent.ros.policy_node import QUIET_AFTER

from ros_helpers import KEEP_ALL, NodeProcess, Probe, node, probe_fixture, wait_for

NS = "/pp"
K = 4


probe = probe_fixture("policy_robustness_probe")


@pytest.fixture(scope="module")
def nodes(tmp_path_factory, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("policy_robustness_logs")
    procs = {"ref": node("reference_server", namespace=NS).start(
                 logs, log_name="pp_reference_server"),
             "policy": node("policy_node", namespace=NS, mode="expert", service_timeout=1.0,
                            retry_period=0.2, k=K).start(logs, log_name="pp_policy_node")}
    try:
        probe.client(GetReference, f"{NS}/craft/get_reference", 30)
        yield procs
    finally:
        codes = {name: p.stop() for name, p in procs.items()}
    assert codes == {"ref": 0, "policy": 0}, codes
    for p in procs.values():
        assert "Traceback" not in p.log(), p.log()


class ProbeSim:
    """The simulator's side of the protocol, published by the probe."""

    def __init__(self, probe: Probe) -> None:
        self.probe = probe
        self.session = SimSession(EpisodeSettings(), first_seed=0)
        self.goal = probe.publisher(EpisodeGoal, f"{NS}/craft/episode_goal", LATCHED)
        self.obs = probe.publisher(Observation, f"{NS}/craft/observation", DEFAULT)
        self.state = probe.publisher(WorldState, f"{NS}/craft/state", DEFAULT)
        self.actions = probe.collect(Action, f"{NS}/craft/action", KEEP_ALL)
        self.waypoints = probe.collect(Waypoint, f"{NS}/craft/waypoint", KEEP_ALL)
        self.references = probe.collect(ReferenceTrajectory, f"{NS}/craft/reference_trajectory",
                                        KEEP_ALL)
        self.policy_counters = probe.counters(f"{NS}/policy_node")
        self.ref_counters = probe.counters(f"{NS}/reference_server")
        probe.spin_until(lambda: probe.node.count_publishers(f"{NS}/craft/action") >= 1, 30,
                         "the policy's action publisher")
        probe.spin_for(0.3)  # let the collectors match
        self.start: EpisodeStart | None = None
        self.last: tuple = ()  # the last step's (state, observation) messages, as published

    def now(self):
        return self.probe.node.get_clock().now().to_msg()

    def begin(self, tasks: tuple[str, ...] = ("ChopTree", "EatBread"),
              seed: int = 3) -> EpisodeStart:
        self.start = self.session.reset(tasks, seed)
        s = self.start
        self.goal.publish(convert.goal_msg(s.episode_id, s.tasks, s.goal_image,
                                           s.expert_length, self.now()))
        self.publish_step(s.obs, 0)
        return s

    def state_msg(self, stamp) -> WorldState:
        st = self.session.state()
        return convert.state_msg(st["episode_id"], st["step"], st["tasks"], st["events"],
                                 st["layout"], stamp)

    def publish_step(self, obs: np.ndarray, step: int, done: bool = False,
                     between: list | None = None) -> None:
        """state then observation of `step` (as sim_node does); `between`: (publisher,
        message) pairs sent after the observation and before the state instead."""
        stamp = self.now()
        state = self.state_msg(stamp)
        observation = convert.observation_msg(self.session.episode_id, step, obs, done, stamp)
        self.last = (state, observation)
        if between is None:
            self.state.publish(state)
            self.obs.publish(observation)
            return
        self.obs.publish(observation)
        for pub, msg in between:
            pub.publish(msg)
        self.state.publish(state)

    def republish(self, messages: tuple) -> None:
        """(state, observation) published again, unchanged: sim_node's republished step."""
        self.state.publish(messages[0])
        self.obs.publish(messages[1])

    def action_for(self, step: int, timeout: float = 10.0) -> int:
        eid = self.session.episode_id
        msg = self.probe.spin_until(
            lambda: next((a for a in self.actions if a.episode_id == eid and a.step == step),
                         None), timeout, f"the policy's action for episode {eid} step {step}")
        return int(msg.action)

    def step(self, between: list | None = None) -> bool:
        """Take the policy's action for the current step; publish the next. True when done."""
        t = self.session.step_count
        out = self.session.step(self.action_for(t))
        self.publish_step(out.obs, out.step, out.done, between)
        if out.done:
            self.session.end(out.reason)
        return out.done

    def play_out(self, limit: int = 200) -> bool:
        """Step until the episode ends; whether it succeeded."""
        for _ in range(limit):
            if self.step():
                break
        return bool(self.session.env.success)


@pytest.fixture(scope="module")
def sim(nodes, probe) -> ProbeSim:
    return ProbeSim(probe)


def counted(sim: ProbeSim, name: str, before: int, n: int = 1, node: str = "policy") -> None:
    counters = sim.policy_counters if node == "policy" else sim.ref_counters
    sim.probe.spin_until(lambda: counters().get(name, 0) >= before + n, 10,
                         f"{n} more {name} counts (from {before})")


def test_published_waypoint_is_the_one_computed_from_the_reference_held(sim, nodes):
    """Expert mode (the PRIVILEGED N): I = waypoint_index(t, N, T, k), R_I and R_T from the
    reference the policy got and published; no get_waypoint call to the server."""
    start = sim.begin(("BuildHouse", "EatBread"), seed=11)
    assert sim.play_out()
    eid = start.episode_id
    (ref_msg,) = [r for r in sim.references if r.episode_id == eid]
    assert tuple(ref_msg.tasks) == start.tasks
    ref = convert.reference_from_msg(ref_msg)
    sim.probe.spin_until(lambda: len([w for w in sim.waypoints if w.episode_id == eid])
                         >= sim.session.step_count, 10, "every waypoint")
    wps = sorted((w for w in sim.waypoints if w.episode_id == eid), key=lambda w: w.t)
    assert [w.t for w in wps] == list(range(sim.session.step_count))
    for w in wps:
        assert (w.reference_id, w.n_estimate, w.k) == (ref.reference_id, start.expert_length,
                                                       K)
        assert w.index == waypoint_index(w.t, start.expert_length, ref.T, K), w.t
        np.testing.assert_array_equal(convert.image_to_obs(w.waypoint), ref.frames[w.index])
        np.testing.assert_array_equal(convert.image_to_obs(w.reference_goal), ref.frames[-1])
    sim.probe.spin_for(0.6)  # counters are published twice a second
    assert sim.ref_counters().get("waypoints", 0) == 0, sim.ref_counters()


def test_a_stray_goal_of_another_episode_does_not_stall_the_running_one(sim, nodes):
    before = sim.policy_counters().get("ignored_goals", 0)
    start = sim.begin(("ChopTree", "EatBread"), seed=3)
    sim.step()  # step 0 answered: the policy follows this episode
    stray = convert.goal_msg(start.episode_id + 500, ("ChopRock",), start.goal_image, 7,
                             sim.now())
    sim.goal.publish(stray)  # e.g. a second simulator's, or a replayed bag's
    sim.probe.spin_for(0.3)
    assert sim.play_out(), "the episode did not go on after a stray goal"
    # The next real episode is followed, and the stray goal counted as ignored.
    sim.begin(("EatBread",), seed=4)
    assert sim.play_out()
    counted(sim, "ignored_goals", before)
    nodes["policy"].wait_log(f"ignored_goals: episode {start.episode_id + 500} (tasks "
                             "['ChopRock'])")


def test_a_goal_of_the_running_episode_from_another_process_does_not_take_it_over(sim, nodes):
    """A well-formed goal with the running episode's id and a current stamp, published by
    another process (its own DDS participant: a forger, a replayed bag), is noted and
    ignored: the simulator's observations still belong to the simulator's goal, so the
    episode keeps its reference and its waypoints and plays out."""
    before = sim.policy_counters().get("foreign_goal", 0)
    start = sim.begin(("ChopTree", "EatBread"), seed=8)
    sim.step()
    sim.step()
    forger = Probe("policy_robustness_forger")
    try:
        pub = forger.publisher(EpisodeGoal, f"{NS}/craft/episode_goal", LATCHED)
        forged = convert.goal_msg(start.episode_id, ("BuildHouse",), start.goal_image, 9,
                                  forger.node.get_clock().now().to_msg())
        pub.publish(forged)
        forger.spin_for(0.3)
        counted(sim, "foreign_goal", before)
        assert sim.play_out(), "the episode did not go on after a forged goal of its id"
    finally:
        forger.close()
    eid = start.episode_id
    refs = [r for r in sim.references if r.episode_id == eid]
    assert [tuple(r.tasks) for r in refs] == [start.tasks], [tuple(r.tasks) for r in refs]
    sim.probe.spin_until(lambda: len([w for w in sim.waypoints if w.episode_id == eid])
                         >= sim.session.step_count, 10, "every waypoint")
    ids = {w.reference_id for w in sim.waypoints if w.episode_id == eid}
    assert ids == {refs[0].reference_id}, ids
    nodes["policy"].wait_log(f"a goal for the running episode {eid} from another participant")


class Intruder:
    """Another process (its own DDS participant) publishing a simulator's messages in the
    system's namespace: goals, states and observations of episodes of its own."""

    def __init__(self, name: str) -> None:
        self.probe = Probe(name)
        self.goal = self.probe.publisher(EpisodeGoal, f"{NS}/craft/episode_goal", LATCHED)
        self.obs = self.probe.publisher(Observation, f"{NS}/craft/observation", DEFAULT)
        self.state = self.probe.publisher(WorldState, f"{NS}/craft/state", DEFAULT)
        self.session = SimSession(EpisodeSettings(), first_seed=100)
        self.probe.spin_for(0.3)  # let the policy's other subscriptions match

    def now(self):
        return self.probe.node.get_clock().now().to_msg()

    def episode(self, episode_id: int, tasks: tuple[str, ...], seed: int) -> None:
        """The goal, state and observation of step 0 of an episode with `episode_id`."""
        s, stamp = self.session.reset(tasks, seed), self.now()
        st = self.session.state()
        self.goal.publish(convert.goal_msg(episode_id, s.tasks, s.goal_image, s.expert_length,
                                           stamp))
        self.state.publish(convert.state_msg(episode_id, 0, st["tasks"], st["events"],
                                             st["layout"], stamp))
        self.obs.publish(convert.observation_msg(episode_id, 0, s.obs, False, stamp))
        self.probe.spin_for(0.1)

    def close(self) -> None:
        self.probe.close()


def test_another_processs_episode_does_not_take_over_the_running_one(sim, nodes):
    """A goal and an observation of another episode id from another process (a second
    simulator, a forger) while the simulator's episode goes on: the policy used to follow
    them and forget the simulator's goal, so the running episode was abandoned for good
    (its observations: "no goal of that episode")."""
    before = sim.policy_counters().get("other_episode", 0)
    intruder = Intruder("policy_robustness_intruder")
    try:
        start = sim.begin(("ChopTree", "EatBread"), seed=13)
        sim.step()
        other = start.episode_id + 700
        intruder.episode(other, ("BuildHouse",), seed=2)
        assert not sim.step(), "the episode did not go on after another process's episode"
        counted(sim, "other_episode", before)
    finally:
        intruder.close()
    assert sim.play_out(), "the episode did not go on after another process's episode"
    nodes["policy"].wait_log(f"ignored the observation of episode {other} step 0: another "
                             f"participant's, while episode {start.episode_id} goes on")
    assert not [a for a in sim.actions if a.episode_id == other]


def test_the_simulators_episode_is_taken_up_again_after_another_processs(sim, nodes):
    """The simulator's episode falls silent (QUIET_AFTER) and another process's episode
    takes over; when the simulator's next step comes and the other one has stopped, the
    policy goes back to the simulator's episode, with the reference it held and where it
    stood. It used to forget that goal and ignore the episode for good."""
    before = sim.policy_counters().get("participant_switches", 0)
    intruder = Intruder("policy_robustness_intruder2")
    try:
        start = sim.begin(("ChopTree", "EatBread"), seed=14)
        eid, other = start.episode_id, start.episode_id + 800
        sim.step()
        out = sim.session.step(sim.action_for(sim.session.step_count))
        assert not out.done
        sim.probe.spin_for(QUIET_AFTER + 0.3)  # the simulator holds its next step back
        intruder.episode(other, ("EatBread",), seed=3)
        sim.probe.spin_until(lambda: any(a.episode_id == other for a in sim.actions), 10,
                             "the policy's action in the other process's episode")
    finally:
        intruder.close()
    sim.publish_step(out.obs, out.step, out.done)  # the simulator's next step
    assert sim.play_out(), "the simulator's episode was not taken up again"
    counted(sim, "participant_switches", before, 2)
    nodes["policy"].wait_log(f"participant_switches: episode {other} fell silent: following "
                             f"episode {eid}")
    refs = [r for r in sim.references if r.episode_id == eid]
    assert [tuple(r.tasks) for r in refs] == [start.tasks], [tuple(r.tasks) for r in refs]
    sim.probe.spin_until(lambda: len([w for w in sim.waypoints if w.episode_id == eid])
                         >= sim.session.step_count, 10, "every waypoint")
    assert {w.reference_id for w in sim.waypoints if w.episode_id == eid} == {
        refs[0].reference_id}


def test_a_flood_of_forged_goals_gets_no_reference_fetched_for_them(sim, nodes):
    """2000 goals, each of a new episode id, from another process that publishes
    observations too (as a simulator does), during the simulator's episode: the policy
    asked get_reference for hundreds of them. Now for at most one (a goal of another
    participant is fetched in advance only once the followed episode has fallen silent and
    the goal has settled), and the simulator's episodes go on."""
    def asked() -> int:
        c = sim.ref_counters()
        return sum(c.get(k, 0) for k in ("references_created", "references_cached",
                                         "bad_reference_request"))

    ignored = sim.policy_counters().get("ignored_goals", 0)
    flooder = Intruder("policy_robustness_flooder")
    try:
        start = sim.begin(("ChopTree", "EatBread"), seed=15)
        sim.step()
        sim.probe.spin_for(0.6)  # the reference's request counted (twice a second)
        before = asked()
        stamp = flooder.now()
        for i in range(2000):
            flooder.goal.publish(convert.goal_msg(50_000 + i, ("ChopTree", "MakeBread"),
                                                  start.goal_image, 5, stamp, seed=i))
        flooder.probe.spin_for(0.3)
        assert sim.play_out(), "the episode did not go on during a flood of goals"
        sim.begin(("EatBread",), seed=16)  # the simulator's next episode: one fetch
        assert sim.play_out(), "the next episode was not played after a flood of goals"
        sim.probe.spin_for(1.5)  # the last counts, and time for any fetch still to come
    finally:
        flooder.close()
    print(f"get_reference requests during the flood: {asked() - before}; ignored goals: "
          f"{sim.policy_counters().get('ignored_goals', 0) - ignored}")
    assert asked() - before <= 2, asked() - before
    counted(sim, "ignored_goals", ignored, 50)  # forgotten, but counted (the flood came)


def test_a_republished_step_it_answered_gets_the_same_action_again(sim, nodes):
    """sim_node republishes a step only when no action was accepted for republish_period
    (lost, or refused while a forger's action held the pin): the policy counted the copy as
    already answered (stale_answers) and never answered again, so the episode stalled for
    good. Now it sends the same Action message again (the same stamp: not a new draw, so a
    sampled action would stay the same); a copy of an older step is still stale."""
    resent = sim.policy_counters().get("resent_actions", 0)
    stale = sim.policy_counters().get("stale_answers", 0)
    start = sim.begin(("ChopTree", "EatBread"), seed=17)
    step0 = sim.last
    sim.step()
    eid, t = start.episode_id, sim.session.step_count
    sim.action_for(t)  # answered: the copy below is of the observation it acted on

    def answers(step: int) -> list[Action]:
        return [a for a in sim.actions if a.episode_id == eid and a.step == step]

    sim.republish(sim.last)
    sim.probe.spin_until(lambda: len(answers(t)) >= 2, 10, f"the action for step {t} again")
    first, again = answers(t)[:2]
    assert (again.action, again.header.stamp) == (first.action, first.header.stamp)
    counted(sim, "resent_actions", resent)
    sim.republish(step0)  # an older step's copy: stale, not answered again
    counted(sim, "stale_answers", stale)
    sim.probe.spin_for(0.3)
    assert len(answers(0)) == 1 and len(answers(t)) == 2
    assert sim.play_out(), "the episode did not go on after a republished step"
    assert sim.policy_counters().get("resent_actions", 0) == resent + 1


def test_a_stray_observation_of_another_episode_does_not_stall_the_running_one(sim, nodes):
    before = sim.policy_counters().get("other_episode", 0)
    start = sim.begin(("ChopTree", "EatBread"), seed=5)
    sim.step()
    stray = convert.observation_msg(start.episode_id + 300, 0, start.obs, False, sim.now())
    # Between the real observation of step 2 and its state: the policy must still answer
    # step 2 of its episode when the state comes.
    assert not sim.step(between=[(sim.obs, stray)])
    assert sim.play_out(), "the episode did not go on after a stray observation"
    counted(sim, "other_episode", before)
    nodes["policy"].wait_log(f"ignored the observation of episode {start.episode_id + 300} "
                             "step 0: no goal of that episode")


def test_a_goal_with_an_empty_task_list_is_refused_and_counted(sim, nodes):
    before = sim.policy_counters().get("bad_goal", 0)
    refused_before = sim.ref_counters().get("bad_reference_request", 0)
    start = sim.begin(("EatBread", "MakeBread"), seed=6)
    sim.step()
    empty = convert.goal_msg(start.episode_id + 1, (), start.goal_image, 1, sim.now())
    sim.goal.publish(empty)
    counted(sim, "bad_goal", before)
    nodes["policy"].wait_log("bad_goal: episode "
                             f"{start.episode_id + 1}: EpisodeGoal.tasks is empty")
    assert sim.play_out()
    sim.probe.spin_for(1.0)  # long enough for several retries, had it asked for a reference
    assert sim.ref_counters().get("bad_reference_request", 0) == refused_before
    assert sim.policy_counters().get("bad_goal", 0) == before + 1


def test_stray_goals_published_right_after_the_real_one_do_not_evict_it(sim, nodes):
    """Nine goals of other ids (another publisher) the moment the real goal arrives, before
    its first observation: the policy kept 8 goals, protecting only the followed episode,
    so the real goal was evicted and its episode never played."""
    sim.begin(("EatBread",), seed=4)
    assert sim.play_out()  # the policy follows an episode (finished) when the goals come
    strays = sim.probe.publisher(EpisodeGoal, f"{NS}/craft/episode_goal", LATCHED)
    s = sim.start = sim.session.reset(("ChopTree", "MakeBread"), 21)
    sim.goal.publish(convert.goal_msg(s.episode_id, s.tasks, s.goal_image, s.expert_length,
                                      sim.now(), seed=21))
    for i in range(9):
        strays.publish(convert.goal_msg(5000 + i, ("ChopTree",), s.goal_image, 5, sim.now(),
                                        seed=i))
    sim.probe.spin_for(0.5)
    sim.publish_step(s.obs, 0)
    assert sim.play_out(), "the real episode was not played after nine stray goals"
    sim.probe.node.destroy_publisher(strays)


def test_a_goal_or_reference_request_with_too_many_tasks_is_refused_and_counted(sim, nodes):
    """A goal of 100,000 tasks once made the policy send that get_reference itself (and the
    server work on it for about a minute)."""
    before = sim.policy_counters().get("bad_goal", 0)
    refused_before = sim.ref_counters().get("bad_reference_request", 0)
    start = sim.begin(("EatBread", "MakeBread"), seed=12)
    sim.step()
    huge = convert.goal_msg(start.episode_id + 1, ("ChopTree",) * 100_000, start.goal_image,
                            5, sim.now())
    sim.goal.publish(huge)
    counted(sim, "bad_goal", before)
    nodes["policy"].wait_log(f"bad_goal: episode {start.episode_id + 1}: EpisodeGoal.tasks "
                             "has 100000 skills: at most 16")
    assert sim.play_out()
    assert sim.ref_counters().get("bad_reference_request", 0) == refused_before
    cli = sim.probe.client(GetReference, f"{NS}/craft/get_reference")
    res = sim.probe.call(cli, GetReference.Request(tasks=["ChopTree"] * 17, seed=1), 10)
    assert not res.ok and res.message.startswith("GetReference.tasks has 17 skills: at most "
                                                 "16"), res.message
    counted(sim, "bad_reference_request", refused_before, node="ref")


def bad_state(sim: ProbeSim, row: int) -> WorldState:
    """A state of the running episode with the agent off the map (row >= 10)."""
    msg = sim.state_msg(sim.now())
    msg.agent_row = row
    return msg


def test_a_state_with_a_cell_off_the_map_is_counted_and_the_node_goes_on(sim, nodes):
    before = sim.policy_counters().get("bad_state", 0)
    sim.begin(("ChopTree",), seed=7)
    sim.step()
    sim.state.publish(bad_state(sim, 200))
    counted(sim, "bad_state", before)
    nodes["policy"].wait_log("bad_state: WorldState: layout.agent")
    assert nodes["policy"].alive()
    # (played out on the policy's actions for this episode's id: ProbeSim.action_for)
    assert sim.play_out()


def test_a_flood_of_bad_states_is_counted_in_full_and_logged_throttled(sim, nodes):
    before = sim.policy_counters().get("bad_state", 0)
    sim.probe.spin_for(2.1)  # a fresh log window for bad_state
    text_before = nodes["policy"].log()
    log_before = text_before.count("bad_state: WorldState:")
    for i in range(40):  # within the 2 s window, paced so that no history drops any
        sim.state.publish(bad_state(sim, 10 + i))
        sim.probe.spin_for(0.01)
    counted(sim, "bad_state", before, 40)
    logged = nodes["policy"].log().count("bad_state: WorldState:") - log_before
    assert 1 <= logged, logged  # 5 a window; the 40 take about 1 s of one
    sim.probe.spin_for(2.1)
    sim.state.publish(bad_state(sim, 99))  # a new window: what the last one left out
    nodes["policy"].wait_log("more not logged in 2 s")
    wait_for(lambda: nodes["policy"].log().count("bad_state: WorldState:") == log_before
             + logged + 1, 10, "the line of the state that opened the window")
    left_out = [int(n) for n in re.findall(r"bad_state: (\d+) more not logged in 2 s",
                                           nodes["policy"].log()[len(text_before):])]
    # Every one of the 40 logged or counted as left out, 5 logged in each window that left
    # some out: 5 and 35 when (as on a quiet machine) all 40 came within one window.
    assert logged + sum(left_out) == 40, (logged, left_out)
    assert 5 * len(left_out) <= logged <= 5 * (len(left_out) + 1), (logged, left_out)
    if logged == 5:
        assert left_out == [35]
    sim.begin(("EatBread",), seed=8)
    assert sim.play_out()


def forged_step(sim: ProbeSim, step: int, obs: np.ndarray, stamp) -> None:
    """A well-formed state and observation of the running episode, of `step`, at `stamp`
    (the state the simulator's current one with another step number)."""
    state = sim.state_msg(stamp)
    state.step = step
    sim.state.publish(state)
    sim.obs.publish(convert.observation_msg(sim.session.episode_id, step, obs, False, stamp))


def test_an_observation_of_a_step_ahead_is_refused_and_the_episode_goes_on(sim, nodes):
    """Once acted on, a step ahead (current + 5, or 2^32 - 1) made the policy drop every
    real observation up to it as stale: the episode stalled for good."""
    before = sim.policy_counters().get("unexpected_step", 0)
    start = sim.begin(("ChopTree", "EatBread"), seed=9)
    sim.step()
    sim.step()
    t = sim.session.step_count
    for step in (t + 5, 2**32 - 1):
        forged_step(sim, step, start.obs, sim.now())
    sim.probe.spin_for(0.3)
    assert sim.play_out(), "the episode did not go on after an observation of a step ahead"
    counted(sim, "unexpected_step", before, 2)
    nodes["policy"].wait_log(f"unexpected_step: ignored the observation of episode "
                             f"{start.episode_id} step {t + 5}: the next step is {t + 1}")


def test_an_observation_stamped_in_the_future_is_refused_and_the_episode_goes_on(sim, nodes):
    """The next step, but stamped 1000 s ahead: once acted on, every real observation after
    it was older than the latest one answered, and dropped as stale."""
    before = sim.policy_counters().get("future_stamp", 0)
    start = sim.begin(("ChopTree", "EatBread"), seed=10)
    sim.step()
    t = sim.session.step_count
    out = sim.session.step(sim.action_for(t))
    now = sim.now()
    forged_step(sim, out.step, out.obs, Time(sec=now.sec + 1000, nanosec=now.nanosec))
    sim.probe.spin_for(0.3)
    sim.publish_step(out.obs, out.step, out.done)  # the real one
    assert not out.done
    assert sim.play_out(), "the episode did not go on after an observation from the future"
    counted(sim, "future_stamp", before)
    nodes["policy"].wait_log(f"future_stamp: ignored the observation of episode "
                             f"{start.episode_id} step {out.step}: stamped 1000")


def test_the_node_logged_no_traceback(nodes):
    assert nodes["policy"].alive() and nodes["ref"].alive()
    for p in nodes.values():
        assert "Traceback" not in p.log(), p.log()

"""The step-0 handshake through ROS: sim_node holds an episode's first observation until an
AgentReady naming the episode arrives on craft/agent_ready (never longer than
agent_ready_timeout, logged and counted), and the policy node says it is ready, with the
episode's reference in hand, before that observation is published.

Real nodes started with `ros2 run`; a probe in the test process plays the policy's part
where a test needs to control the ready message.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from builtin_interfaces.msg import Time
from case_msgs.msg import Action, AgentReady, EpisodeGoal, Observation, ReferenceTrajectory
from case_msgs.srv import ResetEpisode
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing import interface as ifc

from ros_helpers import KEEP_ALL, NodeProcess, Probe, node, probe_fixture

HOLD = "/hold"  # a simulator that waits long (30 s) for the ready: the probe answers
SHORT = "/short"  # one that waits 0.5 s: nobody answers
PLAY = "/play"  # a simulator, a reference server and the real policy node


probe = probe_fixture("step0_probe")


@pytest.fixture(scope="module")
def procs(tmp_path_factory, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("step0_logs")
    started: dict[str, NodeProcess] = {}
    try:
        started["hold"] = node("sim_node", namespace=HOLD, agent_ready_timeout=30.0,
                               max_steps=5).start(logs, log_name="hold_sim")
        started["short"] = node("sim_node", namespace=SHORT, agent_ready_timeout=0.5,
                                max_steps=5).start(logs, log_name="short_sim")
        started["play_ref"] = node("reference_server", namespace=PLAY).start(
            logs, log_name="play_ref")
        started["play_sim"] = node("sim_node", namespace=PLAY, min_tasks=1,
                                   max_tasks=2).start(logs, log_name="play_sim")
        started["play_policy"] = node("policy_node", namespace=PLAY, greedy=True,
                                      torch_threads=1).start(logs, log_name="play_policy")
        for ns in (HOLD, SHORT, PLAY):
            probe.client(ResetEpisode, f"{ns}/{ifc.RESET_EPISODE}", 30)
        yield started
    finally:
        codes = {name: p.stop() for name, p in started.items()}
    assert codes == {name: 0 for name in started}, codes


def listen(probe: Probe, ns: str) -> tuple[list, list]:
    """The goals and the observations (with their arrival time) on `ns`."""
    goals = probe.collect(EpisodeGoal, f"{ns}/{ifc.EPISODE_GOAL}", KEEP_ALL)
    obs: list[tuple[float, Observation]] = []
    probe.node.create_subscription(Observation, f"{ns}/{ifc.OBSERVATION}",
                                   lambda m: obs.append((time.monotonic(), m)), KEEP_ALL)
    probe.spin_until(lambda: probe.node.count_publishers(f"{ns}/{ifc.OBSERVATION}") >= 1, 30,
                     f"the simulator in {ns}")
    probe.spin_for(0.5)  # let the publishers match the new subscriptions
    return goals, obs


RESET_CLIENTS: dict[tuple[Probe, str], object] = {}


def reset_client(probe: Probe, ns: str):
    """One client per probe and namespace, made (and settled) before a test times a reset."""
    key = (probe, ns)
    if key not in RESET_CLIENTS:
        RESET_CLIENTS[key] = probe.client(ResetEpisode, f"{ns}/{ifc.RESET_EPISODE}")
    return RESET_CLIENTS[key]


def reset(probe: Probe, ns: str, **request) -> int:
    res = probe.call(reset_client(probe, ns), ResetEpisode.Request(**request))
    assert res.accepted, res.message
    return int(res.episode_id)


def test_the_first_observation_waits_for_a_ready_naming_its_episode(procs, probe):
    goals, obs = listen(probe, HOLD)
    counters = probe.counters(f"{HOLD}/sim_node")
    ready = probe.publisher(AgentReady, f"{HOLD}/{ifc.AGENT_READY}", ifc.qos_of(ifc.AGENT_READY))
    action = probe.publisher(Action, f"{HOLD}/{ifc.ACTION}", ifc.DEFAULT)
    probe.spin_until(lambda: probe.node.count_publishers(f"{HOLD}/{ifc.AGENT_READY}") >= 1, 10,
                     "the ready publisher in the graph")
    eid = reset(probe, HOLD, tasks=["ChopTree"], seed=3)
    goal = probe.spin_until(lambda: next((g for g in goals if g.episode_id == eid), None), 10,
                            "the goal")
    assert int(goal.seed) == 3  # the goal carries the episode's seed
    mine = lambda: [m for _, m in obs if m.episode_id == eid]  # noqa: E731
    probe.spin_for(1.0)
    assert mine() == [], "the first observation went out before any ready"
    # An action for the held step is refused: its observation is not out yet.
    action.publish(convert.action_msg(eid, 0, 4))
    probe.spin_until(lambda: counters().get("future_step", 0) >= 1, 10, "the refusal")
    # A ready of another episode, or of this id with another goal stamp, is no answer.
    stamp = goal.header.stamp
    ready.publish(convert.ready_msg(eid + 7, stamp))
    ready.publish(convert.ready_msg(eid, Time(sec=stamp.sec, nanosec=stamp.nanosec + 1)))
    probe.spin_for(1.0)
    assert mine() == []
    ready.publish(convert.ready_msg(eid, stamp))
    probe.spin_until(mine, 10, "the first observation after the ready")
    assert [m.step for m in mine()] == [0]
    # released by the ready (10 s, against the 30 s timeout), not by the timeout
    assert counters().get("ready_timeouts", -1) == 0


def test_without_a_ready_the_first_observation_goes_out_after_the_timeout(procs, probe):
    goals, obs = listen(probe, SHORT)
    counters = probe.counters(f"{SHORT}/sim_node")
    # No node publishes agent_ready here yet: no wait at all.
    reset_client(probe, SHORT)
    first = reset(probe, SHORT, tasks=["ChopTree"], seed=1)
    probe.spin_until(lambda: any(m.episode_id == first for _, m in obs), 10, "observation 0")
    assert counters().get("ready_timeouts", -1) == 0  # not held for a ready
    ready = probe.publisher(AgentReady, f"{SHORT}/{ifc.AGENT_READY}",
                            ifc.qos_of(ifc.AGENT_READY))
    probe.spin_until(lambda: probe.node.count_publishers(f"{SHORT}/{ifc.AGENT_READY}") >= 1,
                     10, "the ready publisher in the graph")
    # The probe's publisher has matched sim_node's reader; sim_node's side of that match can
    # come a little later (a loaded machine): it must see the publisher to hold step 0.
    probe.spin_for(0.3)
    # A publisher that never says ready: held for agent_ready_timeout (0.5 s), then out.
    t0 = time.monotonic()
    second = reset(probe, SHORT, tasks=["ChopTree"], seed=2)
    probe.spin_until(lambda: any(m.episode_id == second for _, m in obs), 10,
                     "observation 0 after the timeout")
    assert next(t for t, m in obs if m.episode_id == second) - t0 >= 0.45
    probe.spin_until(lambda: counters().get("ready_timeouts", 0) == 1, 10, "the count")
    assert "ready_timeouts: episode" in procs["short"].log()
    del ready


def test_the_policy_is_ready_with_its_reference_before_the_first_observation(procs, probe):
    goals, obs = listen(probe, PLAY)
    readies: list[tuple[float, AgentReady]] = []
    probe.node.create_subscription(AgentReady, f"{PLAY}/{ifc.AGENT_READY}",
                                   lambda m: readies.append((time.monotonic(), m)), KEEP_ALL)
    refs = probe.collect(ReferenceTrajectory, f"{PLAY}/{ifc.REFERENCE_TRAJECTORY}", KEEP_ALL)
    counters = probe.counters(f"{PLAY}/sim_node")
    probe.spin_until(lambda: probe.node.count_publishers(f"{PLAY}/{ifc.AGENT_READY}") >= 1, 60,
                     "the policy node")
    probe.spin_for(0.5)
    for seed in (5, 6):
        eid = reset(probe, PLAY, seed=seed)
        first = probe.spin_until(
            lambda: next((m for _, m in obs if m.episode_id == eid and m.step == 0), None),
            30, f"observation 0 of episode {eid}")
        goal = next(g for g in goals if g.episode_id == eid)
        # (Another topic: it may reach the probe after the observation.)
        said = probe.spin_until(lambda: [(t, r) for t, r in readies if r.episode_id == eid],
                                10, f"the ready of episode {eid}")
        probe.spin_for(0.2)
        assert len([r for _, r in readies if r.episode_id == eid]) == 1, said
        assert convert.stamp_of(goal) == (said[0][1].goal_stamp.sec,
                                          said[0][1].goal_stamp.nanosec)
        # The ready (published once the reference came) was out before observation 0.
        ready_ns = said[0][1].header.stamp.sec * 10**9 + said[0][1].header.stamp.nanosec
        assert ready_ns <= first.header.stamp.sec * 10**9 + first.header.stamp.nanosec
        # The reference it asked for is the one of the episode's seed.
        ref = probe.spin_until(lambda: next((r for r in refs if r.episode_id == eid), None),
                               30, f"the reference of episode {eid}")
        assert int(ref.seed) == seed  # reference_seed 0 + the episode's seed
    assert counters().get("ready_timeouts", -1) == 0

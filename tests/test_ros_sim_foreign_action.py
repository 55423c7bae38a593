"""sim_node (`ros2 run`, its default EventsExecutor) takes the actions of one DDS
participant per episode: its agent, the participant of the episode's first accepted action
(an AgentReady pins nobody: it only releases the held step 0). A forger (a second rclpy
context in the test process: its own DDS participant, as another process would be)
publishes well-formed actions of the running episode and step; each is refused and
counted (`foreign_action`) and the episode goes on with its agent's actions. Before the
rule, the forged action was taken and stepped the episode.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from case_msgs.msg import Action, AgentReady, EpisodeGoal, Observation
from case_msgs.srv import ResetEpisode

from craft_sim.ros.plumbing.interface import DEFAULT, LATCHED

from ros_helpers import KEEP_ALL, Probe, node, probe_fixture, stopped_cleanly

NS = "/fa"

probe = probe_fixture("foreign_action_probe")


@pytest.fixture(scope="module")
def sim(tmp_path_factory, probe) -> Iterator[dict]:
    logs = tmp_path_factory.mktemp("foreign_action_logs")
    procs = {"sim": node("sim_node", namespace=NS, republish_period=0.0).start(
        logs, log_name="fa_sim_node")}
    forger = None
    with stopped_cleanly(procs):
        try:
            reset = probe.client(ResetEpisode, f"{NS}/craft/reset_episode", 30)
            forger = Probe("foreign_action_forger")
            box = {"proc": procs["sim"], "reset": reset, "forger": forger,
                   "obs": probe.collect(Observation, f"{NS}/craft/observation", KEEP_ALL),
                   "goals": probe.collect(EpisodeGoal, f"{NS}/craft/episode_goal", LATCHED),
                   "counters": probe.counters(f"{NS}/sim_node"),
                   "act": probe.publisher(Action, f"{NS}/craft/action", DEFAULT),
                   "forge": forger.publisher(Action, f"{NS}/craft/action", DEFAULT)}
            yield box
        finally:
            if forger is not None:
                forger.close()
    assert "Traceback" not in procs["sim"].log(), procs["sim"].log()


def reset(probe: Probe, sim: dict, seed: int) -> int:
    r = probe.call(sim["reset"], ResetEpisode.Request(tasks=["ChopTree", "EatBread"],
                                                      seed=seed))
    assert r.accepted, r.message
    return int(r.episode_id)


def step_shown(probe: Probe, sim: dict, eid: int, step: int, timeout: float = 10.0) -> None:
    probe.spin_until(lambda: any(o.episode_id == eid and o.step == step for o in sim["obs"]),
                     timeout, f"observation {step} of episode {eid}")


def refused(probe: Probe, sim: dict, before: int) -> None:
    probe.spin_until(lambda: sim["counters"]().get("foreign_action", 0) > before, 10,
                     "one more foreign_action count")


def steps_of(sim: dict, eid: int) -> list[int]:
    return [int(o.step) for o in sim["obs"] if o.episode_id == eid]


def test_an_action_from_another_participant_is_refused_and_the_agent_plays_on(probe, sim):
    """No handshake (no AgentReady publisher): the first accepted action pins its
    participant; a forged action for the next step is refused, the agent's is taken."""
    eid = reset(probe, sim, seed=3)
    step_shown(probe, sim, eid, 0)
    sim["act"].publish(Action(episode_id=eid, step=0, action=4))
    step_shown(probe, sim, eid, 1)
    before = sim["counters"]().get("foreign_action", 0)
    sim["forge"].publish(Action(episode_id=eid, step=1, action=4))
    refused(probe, sim, before)
    assert steps_of(sim, eid) == [0, 1], "a forged action stepped the episode"
    sim["act"].publish(Action(episode_id=eid, step=1, action=4))
    step_shown(probe, sim, eid, 2)
    assert steps_of(sim, eid) == [0, 1, 2]
    sim["proc"].wait_log(f"foreign_action: rejected action 4: action for step 1 of episode "
                         f"{eid} from another participant than the episode's agent (pinned "
                         "by its first accepted action)")


def test_a_new_episode_clears_the_pin(probe, sim):
    """The next episode's agent is whoever's action it accepts first: here the forger's
    participant, and the previous agent's action is then the foreign one."""
    eid = reset(probe, sim, seed=4)
    step_shown(probe, sim, eid, 0)
    sim["forge"].publish(Action(episode_id=eid, step=0, action=4))
    step_shown(probe, sim, eid, 1)
    before = sim["counters"]().get("foreign_action", 0)
    sim["act"].publish(Action(episode_id=eid, step=1, action=4))
    refused(probe, sim, before)
    assert steps_of(sim, eid) == [0, 1]


def test_an_agent_ready_releases_step_0_but_pins_nobody(probe, sim):
    """With the handshake, a forger's AgentReady (well-formed: the goal's id and stamp)
    releases the held step 0, and that is all: the agent is still the participant of the
    first accepted action, here the probe's; the forger's action for step 1 is then the
    foreign one. (When a ready pinned its sender, the probe's action for step 0 was refused
    as foreign and, with a real policy, every episode stalled: tests/test_ros_agent_pin.py.)
    """
    forged_ready = sim["forger"].publisher(AgentReady, f"{NS}/craft/agent_ready", LATCHED)
    try:
        probe.spin_until(lambda: probe.node.count_publishers(f"{NS}/craft/agent_ready") >= 1,
                         10, "the forger's agent_ready publisher")
        probe.spin_for(0.3)  # sim_node sees the ready publisher too: it holds step 0
        seen = len(sim["goals"])
        eid = reset(probe, sim, seed=5)
        goal = probe.spin_until(lambda: next((g for g in sim["goals"][seen:]
                                              if g.episode_id == eid), None), 10, "the goal")
        probe.spin_for(0.2)
        assert steps_of(sim, eid) == [], "step 0 was not held for the ready"
        forged_ready.publish(AgentReady(episode_id=eid, goal_stamp=goal.header.stamp))
        sim["forger"].spin_for(0.1)
        step_shown(probe, sim, eid, 0)
        before = sim["counters"]().get("foreign_action", 0)
        sim["act"].publish(Action(episode_id=eid, step=0, action=4))
        step_shown(probe, sim, eid, 1)  # taken: the forger's ready pinned nobody
        assert sim["counters"]().get("foreign_action", 0) == before
        sim["forge"].publish(Action(episode_id=eid, step=1, action=4))
        refused(probe, sim, before)
        assert steps_of(sim, eid) == [0, 1], "the forger's action was taken"
        sim["proc"].wait_log(f"action for step 1 of episode {eid} from another participant "
                             "than the episode's agent (pinned by its first accepted action)")
        assert sim["counters"]().get("ready_timeouts", 0) == 0
    finally:
        sim["forger"].node.destroy_publisher(forged_ready)

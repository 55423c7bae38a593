"""The bag recorder behind its queues (issue 10, defect 2), with the real node, the real
executor and real DDS: a whole episode and the start of the next are published before the
recorder takes anything, so the executor hands it the next goal and the episode's result
long before the episode's per-step messages. Time is a clock that advances with every
message the recorder handles (a busy machine), so the backlog is deterministic: the
recorder used to close the bag close_delay after the result while the steps were still
queued, and dropped them as stale. Now a bag closes when its episode is complete (the
result and every step it names) or, with a logged list of what is missing, when nothing
more of it came for complete_timeout; a drop is logged and counted; at shutdown the queues
are drained before the bags are closed."""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from case_msgs.msg import (Action, EpisodeGoal, EpisodeResult, Observation,
                           ReferenceTrajectory, Waypoint)
from craft_sim.data.bags import bag_topics, read_bag
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import EPISODE_TOPICS, TOPICS
from craft_sim.ros.recorder import Recorder
from craft_sim.world.rules import RULES
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_msgs.msg import Header

N = 20  # steps of the recorded episode


class BusyClock:
    """Monotonic time that advances `per_read` seconds at every read: each message the
    recorder handles (it reads the clock once per message) costs that much time."""

    def __init__(self, per_read: float) -> None:
        self.t = 1000.0
        self.per_read = per_read

    def __call__(self) -> float:
        self.t += self.per_read
        return self.t


def _image(stamp: Time) -> Image:
    return Image(header=Header(stamp=stamp, frame_id="craft_world"), height=33, width=30,
                 encoding="rgb8", is_bigendian=0, step=90,
                 data=np.zeros(33 * 30 * 3, np.uint8).tobytes())


def _stamp(e: int, t: int) -> Time:
    return Time(sec=1_700_000_000 + 1000 * e + t, nanosec=0)


def publish_episode(pubs: dict, e: int, steps: int | None, tasks=("EatBread",)) -> None:
    """What sim_node and policy_node publish for one episode: the goal, the reference, every
    step's observation, image, state and (but the last) waypoint and action, then the result
    (steps=None: the episode is still running, no result)."""
    h = Header(stamp=_stamp(e, 0), frame_id="craft_world")
    pubs["craft/episode_goal"].publish(EpisodeGoal(
        header=h, episode_id=e, tasks=list(tasks), goal_image=_image(_stamp(e, 0)),
        expert_length=N))
    pubs["craft/reference_trajectory"].publish(ReferenceTrajectory(
        header=Header(stamp=_stamp(e, 0), frame_id="craft_world"), episode_id=e,
        reference_id=7, seed=e, tasks=list(tasks), frames=[_image(_stamp(e, 0))] * 2,
        actions=bytes([4])))
    for t in range((steps if steps is not None else 3) + 1):
        stamp = _stamp(e, t)
        head = Header(stamp=stamp, frame_id="craft_world")
        pubs["craft/observation"].publish(Observation(header=head, episode_id=e, step=t,
                                                      done=t == steps, image=_image(stamp)))
        pubs["craft/observation_image"].publish(_image(stamp))
        pubs["craft/state"].publish(convert.state_msg(
            e, t, tasks, dict.fromkeys(RULES.events, 0), {"agent": [0, 0], "objects": []},
            stamp))
        if steps is None or t < steps:
            pubs["craft/waypoint"].publish(Waypoint(
                header=head, episode_id=e, reference_id=7, t=t, n_estimate=N, k=4,
                index=min(t + 4, 1), waypoint=_image(stamp), reference_goal=_image(stamp)))
            pubs["craft/action"].publish(Action(header=head, episode_id=e, step=t,
                                                action=t % 4))
    if steps is not None:
        pubs["craft/episode_result"].publish(EpisodeResult(
            header=Header(stamp=_stamp(e, steps + 1), frame_id="craft_world"), episode_id=e,
            success=True, steps=steps, tasks=list(tasks), reason="success"))


@pytest.fixture
def system(tmp_path):
    """A Recorder node and a publisher node (the simulator and the policy) in one context."""
    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = []
    try:
        rec = Recorder(context=context, parameter_overrides=[
            Parameter("out_dir", value=str(tmp_path / "bags"))])
        nodes.append(rec)
        sim = rclpy.create_node("backlog_publisher", context=context)
        nodes.append(sim)
        pubs = {t: sim.create_publisher(TOPICS[t][0], t, TOPICS[t][1]) for t in EPISODE_TOPICS}
        deadline = time.monotonic() + 10
        while not all(p.get_subscription_count() >= 1 for p in pubs.values()):
            assert time.monotonic() < deadline, "the recorder did not match every publisher"
            time.sleep(0.02)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(rec)
        yield rec, pubs, executor
    finally:
        for n in nodes:
            if isinstance(n, Recorder):
                n.finish()
            n.destroy_node()
        rclpy.shutdown(context=context)


def spin_behind(rec: Recorder, executor, clock: BusyClock, quiet: float = 0.3) -> int:
    """Take the queued messages one callback at a time, ticking the recorder after each (as
    its timer does), until nothing has come for `quiet` s of real time; the number taken."""
    taken = []
    on_raw = rec._on_raw
    rec._on_raw = lambda *a: (taken.append(a[0]), on_raw(*a))  # counts the callbacks
    last, seen = time.monotonic(), 0
    while time.monotonic() - last < quiet:
        executor.spin_once(timeout_sec=0.02)
        rec._tick()
        if len(taken) != seen:
            seen, last = len(taken), time.monotonic()
    rec._on_raw = on_raw
    return seen


def test_a_backlog_in_the_executor_does_not_cut_the_episode_short(system, tmp_path):
    rec, pubs, executor = system
    clock = BusyClock(per_read=0.05)  # 20 messages a second: far behind the publishers
    rec.bags.clock = clock
    publish_episode(pubs, 1, N)  # queued whole: the recorder has taken nothing yet
    publish_episode(pubs, 2, None)  # the next episode starts
    time.sleep(0.2)
    spin_behind(rec, executor, clock)
    bag = tmp_path / "bags" / "episode_000001"
    assert bag.is_dir(), "the complete episode's bag was not finished"
    counts = {t.lstrip("/"): n for t, (_, n) in bag_topics(bag).items()}
    assert counts == {"craft/episode_goal": 1, "craft/reference_trajectory": 1,
                      "craft/observation": N + 1, "craft/observation_image": N + 1,
                      "craft/state": N + 1, "craft/waypoint": N, "craft/action": N,
                      "craft/episode_result": 1}
    assert sorted(m.msg.step for m in read_bag(bag, ["/craft/observation"])) == list(
        range(N + 1))
    assert not any(k.startswith("dropped") and v for k, v in rec.bags.counts.items()), \
        rec.bags.counts
    assert 2 in rec.bags.bags  # the running episode's bag is still open


def test_a_stop_takes_what_is_queued_before_closing_the_bags(system, tmp_path):
    """At SIGINT / SIGTERM the recorder drains its queues (Recorder.drain, as main() does)
    and only then finishes the open bags: the last episode is whole."""
    rec, pubs, executor = system
    publish_episode(pubs, 3, N)
    time.sleep(0.2)
    taken = rec.drain(executor)
    assert taken == 3 + 3 * (N + 1) + 2 * N  # goal, reference, result; 3 a step, 2 an action
    (bag,) = rec.finish()
    assert bag == tmp_path / "bags" / "episode_000003"
    counts = {t.lstrip("/"): n for t, (_, n) in bag_topics(bag).items()}
    assert counts["craft/observation"] == N + 1 and counts["craft/action"] == N, counts
    assert rec.bags.counts["bags_incomplete"] == 0

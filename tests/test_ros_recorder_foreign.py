"""The bag recorder (`ros2 run`) against a forger: another DDS participant (a second rclpy
context in the test process, as another process would be) publishing well-formed messages
in the recorder's namespace (issue 10, defects 4, 5 and 6). The probe plays the simulator
and its agent: one episode, step by step. Meanwhile the forger publishes 200 goals of new
episode ids, a goal of the running episode's id with other tasks, an observation and a
result of the running episode, and one 10 MB observation. The recorder used to open a bag
per forged goal, let the forged goal of the running id close the real bag and take the
forged result; now the one bag on disk is the real episode's, whole and with only the
probe's messages, and every forged message is counted.
"""

from __future__ import annotations

import numpy as np
from case_msgs.msg import Action, EpisodeGoal, EpisodeResult, Observation, WorldState
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import Image

from craft_sim.data.bags import read_bag
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import DEFAULT, DIAGNOSTICS, TOPICS
from craft_sim.world.rules import RULES

from ros_helpers import Probe, node, probe_fixture

NS = "/rf"
E = 5  # the real episode's id

probe = probe_fixture("recorder_foreign_probe")


def publishers(p: Probe, types: dict[str, type]) -> dict:
    return {t: p.publisher(msg_type, f"{NS}/{t}", TOPICS[t].qos)
            for t, msg_type in types.items()}


def test_forged_goals_steps_and_results_stay_out_of_the_bags(tmp_path, probe):
    out = tmp_path / "bags"
    rec = node("bag_recorder", namespace=NS, out_dir=str(out)).start(tmp_path,
                                                                     log_name="rf_recorder")
    forger = None
    try:
        health = probe.collect(DiagnosticArray, DIAGNOSTICS, DEFAULT)
        sim = publishers(probe, {"craft/episode_goal": EpisodeGoal,
                                 "craft/observation": Observation,
                                 "craft/observation_image": Image, "craft/state": WorldState,
                                 "craft/action": Action, "craft/episode_result": EpisodeResult})
        forger = Probe("recorder_forger")
        forged = publishers(forger, {"craft/episode_goal": EpisodeGoal,
                                     "craft/observation": Observation,
                                     "craft/episode_result": EpisodeResult})
        image = np.zeros((33, 30, 3), np.uint8)
        events = dict.fromkeys(RULES.events, 0)

        def now():
            return probe.node.get_clock().now().to_msg()

        def step(t: int, done: bool = False) -> None:
            stamp = now()
            sim["craft/state"].publish(convert.state_msg(
                E, t, ["EatBread"], events, {"agent": [0, 0], "objects": []}, stamp))
            msg = convert.observation_msg(E, t, image, done, stamp)
            sim["craft/observation"].publish(msg)
            sim["craft/observation_image"].publish(msg.image)

        for i in range(200):  # new ids, no steps of theirs (the forger's flood, defect 5)
            forged["craft/episode_goal"].publish(convert.goal_msg(
                1000 + i, ["ChopTree"], image, 3, now()))
            forger.spin_for(0.002)
        sim["craft/episode_goal"].publish(convert.goal_msg(E, ["EatBread"], image, 1, now()))
        step(0)
        probe.spin_for(0.3)
        forged["craft/episode_goal"].publish(convert.goal_msg(E, ["BuildHouse"], image, 9,
                                                              now()))
        forged["craft/observation"].publish(convert.observation_msg(E, 1, image, True, now()))
        forged["craft/episode_result"].publish(convert.result_msg(E, True, 1, ["BuildHouse"],
                                                                  "success", now()))
        big = convert.observation_msg(E, 1, image, False, now())
        big.image.data = bytes(10_000_000)  # defect 6: refused before it is read
        forged["craft/observation"].publish(big)
        forger.spin_for(0.3)
        sim["craft/action"].publish(convert.action_msg(E, 0, 4))
        step(1, done=True)
        sim["craft/episode_result"].publish(convert.result_msg(E, False, 1, ["EatBread"],
                                                               "step_limit", now()))

        def counts() -> dict[str, int]:
            for array in reversed(health):
                for s in array.status:
                    if s.name == "bag_recorder: bags":
                        return {kv.key: int(kv.value) for kv in s.values
                                if kv.value.isdigit()}
            return {}

        probe.spin_until(lambda: counts().get("bags_closed", 0) >= 1, 15, "a bag closed")
        probe.spin_for(1.2)  # the next health message: what came after the bag closed
        c = counts()
    finally:
        if forger is not None:
            forger.close()
        code = rec.stop()
    log = rec.log()
    assert code == 0, log
    assert "Traceback" not in log, log
    assert [p.name for p in out.iterdir()] == [f"episode_{E:06d}"], sorted(
        p.name for p in out.iterdir())[:10]
    msgs = list(read_bag(out / f"episode_{E:06d}"))
    by_topic: dict[str, list] = {}
    for topic, _, _, msg in msgs:
        by_topic.setdefault(topic, []).append(msg)
    assert [list(g.tasks) for g in by_topic[f"{NS}/craft/episode_goal"]] == [["EatBread"]]
    assert [(r.reason, r.steps) for r in by_topic[f"{NS}/craft/episode_result"]] == [
        ("step_limit", 1)]
    assert sorted(o.step for o in by_topic[f"{NS}/craft/observation"]) == [0, 1]
    assert c["bags_opened"] == 1 and c["dropped_foreign"] >= 2, c
    assert c["refused_oversize"] == 1 and c["unconfirmed_goals"] >= 190, c
    assert "dropped_foreign:" in log and "refused_oversize: 1 message(s)" in log, log
    assert "unconfirmed_goals:" in log, log

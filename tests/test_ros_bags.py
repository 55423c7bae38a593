"""Recording through the real system (the nodes of craft_sim.ros.system): sim_node,
reference_server, policy_node (expert mode) and two bag_recorders (one bag per episode in
mcap; one bag for the whole run in sqlite3), each a separate `ros2 run` process, driven by
`ros2 run case_agent run_episodes`. The bags are converted with scripts/bag_to_dataset.py
and checked against CraftEnv: the first frame's layout, replayed with the recorded
actions, gives every recorded observation.
Then, in the middle of an episode driven by hand, one recorder gets SIGINT and the other
SIGTERM: both leave complete, readable bags."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from case_msgs.msg import Action, Observation
from case_msgs.srv import ResetEpisode
from craft_sim import CraftEnv
from craft_sim.data.bags import PARTIAL, bag_topics, find_bags, read_bag
from craft_sim.data.dataset import PairData
from craft_sim.world.decode import decode_frames, frame_world
from craft_sim.ros.plumbing.interface import DEFAULT, EPISODE_TOPICS
from craft_sim.oneshot.split import split_of

from ros_helpers import (REPO, NodeProcess, node, probe_fixture, refused_at_start_up, ros2,
                         run_episodes, stopped_cleanly, wait_for)

TASKS = ("ChopTree", "EatBread", "MakeBread")
N_EPISODES = 4
TO_DATASET = REPO / "scripts" / "bag_to_dataset.py"


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("bags")


probe = probe_fixture("bags_probe")


@pytest.fixture(scope="module")
def system(tmp, probe):
    procs: dict[str, NodeProcess] = {}
    with stopped_cleanly(procs):  # every node exits 0 at the end, also when stopped before
        procs["rec"] = node("bag_recorder", out_dir=tmp / "bags").start(tmp)
        procs["run_rec"] = node("bag_recorder", name="run_recorder", out_dir=tmp / "run",
                                per_episode=False, storage="sqlite3").start(tmp)
        # No step published twice: the episode driven by hand below counts every message.
        procs["sim"] = node("sim_node", republish_period=0).start(tmp)
        procs["ref"] = node("reference_server").start(tmp)
        procs["policy"] = node("policy_node", mode="expert", service_timeout=1.0,
                               retry_period=0.2).start(tmp)
        for name in ("bag_recorder", "run_recorder"):
            procs["rec" if name == "bag_recorder" else "run_rec"].wait_log("recording [", 30)

        def recorders_subscribed() -> bool:
            return all({"bag_recorder", "run_recorder"} <= {
                i.node_name for i in probe.node.get_subscriptions_info_by_topic(f"/{t}")}
                for t in EPISODE_TOPICS)

        probe.spin_until(recorders_subscribed, 30, "both recorders on every topic")
        probe.client(ResetEpisode, "craft/reset_episode", 30)
        probe.spin_for(1.0)  # the other processes match the recorders too
        yield procs


@pytest.fixture(scope="module")
def recorded(tmp, system):
    """Run the episodes; the per-episode bags once the recorder has finished them."""
    t0 = time.monotonic()
    rc, out, summary = run_episodes(tmp / "summary.json", "--episodes", str(N_EPISODES),
                                    "--tasks", *TASKS, "--seed", "0", "--wait", "30",
                                    timeout=120)
    assert rc == 0, out
    episodes = summary["episodes"]
    assert [e["reason"] for e in episodes] == ["success"] * N_EPISODES
    bags = tmp / "bags"
    wait_for(lambda: len(find_bags([bags])) == N_EPISODES, 10, f"{N_EPISODES} finished bags")
    print(f"{N_EPISODES} episodes ({sum(e['steps'] for e in episodes)} steps) recorded in "
          f"{time.monotonic() - t0:.1f} s")
    return episodes, find_bags([bags])


def by_topic(bag) -> dict[str, list]:
    out: dict[str, list] = {}
    for m in read_bag(bag):
        out.setdefault(m.topic.lstrip("/"), []).append(m.msg)
    return out


def test_every_episode_is_recorded_whole_in_its_own_bag(recorded):
    episodes, bags = recorded
    assert [b.name for b in bags] == [f"episode_{e['episode_id']:06d}" for e in episodes]
    for e, bag in zip(episodes, bags):
        n = e["steps"]
        counts = {t.lstrip("/"): c for t, (_, c) in bag_topics(bag).items()}
        assert counts == {"craft/episode_goal": 1, "craft/observation": n + 1,
                          "craft/observation_image": n + 1, "craft/state": n + 1,
                          "craft/action": n, "craft/waypoint": n,
                          "craft/reference_trajectory": 1, "craft/episode_result": 1}, bag
        msgs = by_topic(bag)
        # Every per-episode message names its episode (the reference included).
        assert {m.episode_id for t in EPISODE_TOPICS if t != "craft/observation_image"
                for m in msgs[t]} == {e["episode_id"]}
        assert sorted(m.step for m in msgs["craft/observation"]) == list(range(n + 1))
        assert sorted(m.step for m in msgs["craft/action"]) == list(range(n))
        assert list(msgs["craft/reference_trajectory"][0].tasks) == list(TASKS)
        for obs, img in zip(sorted(msgs["craft/observation"], key=lambda m: m.step),
                            msgs["craft/observation_image"]):
            assert bytes(np.asarray(obs.image.data)) == bytes(np.asarray(img.data))


def test_ros2_bag_info_on_a_recorded_bag(recorded):
    episodes, bags = recorded
    r = subprocess.run([ros2(), "bag", "info", str(bags[0])], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    n = episodes[0]["steps"]
    assert f"Messages:          {3 * (n + 1) + 2 * n + 3}" in r.stdout
    for topic, msgtype, count in [
            ("/craft/observation", "case_msgs/msg/Observation", n + 1),
            ("/craft/observation_image", "sensor_msgs/msg/Image", n + 1),
            ("/craft/action", "case_msgs/msg/Action", n),
            ("/craft/episode_goal", "case_msgs/msg/EpisodeGoal", 1),
            ("/craft/episode_result", "case_msgs/msg/EpisodeResult", 1),
            ("/craft/state", "case_msgs/msg/WorldState", n + 1)]:
        assert f"Topic: {topic} | Type: {msgtype} | Count: {count} |" in r.stdout, r.stdout


def replay_and_compare(bag) -> tuple[np.ndarray, np.ndarray]:
    """The bag's frames and actions; asserts that CraftEnv, reset to the decoded first
    frame's layout and stepped with the recorded actions, shows every recorded frame."""
    msgs = by_topic(bag)
    obs = sorted(msgs["craft/observation"], key=lambda m: m.step)
    images = np.stack([np.asarray(o.image.data, np.uint8).reshape(33, 30, 3) for o in obs])
    actions = np.array([a.action for a in sorted(msgs["craft/action"], key=lambda m: m.step)])
    first = decode_frames(images[:1])
    world = frame_world(first["codes"][0], first["agent"][0], first["holding"][0],
                        first["hunger"][0])
    s = next(s for s in msgs["craft/state"] if s.step == 0)
    state0 = {"agent": [int(s.agent_row), int(s.agent_col)],
              "objects": [[t, int(r), int(c)] for t, r, c in zip(s.object_types, s.object_rows,
                                                                 s.object_cols)],
              "holding": s.holding or None, "hunger": float(s.hunger)}
    assert world.to_layout() == state0  # the decoded frame is the sim's state
    env = CraftEnv()
    got, _ = env.reset(options={"layout": world.to_layout(), "tasks": list(TASKS)})
    assert np.array_equal(got, images[0])
    for t, a in enumerate(actions):
        got, _, terminated, _, _ = env.step(int(a))
        assert np.array_equal(got, images[t + 1]), f"{bag}: step {t + 1}"
    assert terminated and env.success
    return images, actions


@pytest.fixture(scope="module")
def converted(tmp, recorded) -> tuple[Path, subprocess.CompletedProcess]:
    """The per-episode bags converted to a dataset (a fixture: two tests read it, and either
    may run without the other, under -k or on another pytest-xdist worker)."""
    out = tmp / "data"
    r = subprocess.run([sys.executable, str(TO_DATASET), str(tmp / "bags"), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    return out, r


def test_bags_convert_to_training_data_equal_to_what_the_env_produced(converted):
    out, r = converted
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{N_EPISODES // 2} pairs" in r.stdout and "0 unpaired, 0 skipped" in r.stdout
    data = PairData(out, split_of(TASKS))
    assert len(data) == N_EPISODES // 2 and all(data.tasks(i) == TASKS for i in range(len(data)))
    report = json.loads((out / "bags.json").read_text())
    for row in report["episodes"]:
        images, actions = replay_and_compare(row["bag"])
        demo = 2 * row["pair"] + (row["used"] == "R")
        assert np.array_equal(data.frames(demo), images)
        assert np.array_equal(data.demo_actions(demo), actions)
    batch = data.sample(np.random.default_rng(0), 16, 4)
    assert batch["Ut"].shape == (16, 33, 30, 3)


def test_recorders_stopped_by_sigint_and_sigterm_mid_episode_leave_complete_bags(
        tmp, system, recorded, converted, probe):
    per_episode, conversion = converted  # before the recorders get this test's episode
    assert conversion.returncode == 0, conversion.stdout + conversion.stderr
    assert system["policy"].stop(signal.SIGINT) == 0  # from now on the episode is by hand
    seen = probe.collect(Observation, "craft/observation", DEFAULT)
    action = probe.publisher(Action, "craft/action", DEFAULT, subscribers=3)  # sim, two recorders
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=["EatBread"], seed=50))
    assert res.accepted, res.message
    eid = res.episode_id
    for t in range(3):
        probe.spin_until(lambda t=t: any(o.episode_id == eid and o.step == t for o in seen),
                         10, f"observation {t}")
        action.publish(Action(episode_id=eid, step=t, action=4 + t % 2))  # pickup / drop
    probe.spin_until(lambda: any(o.episode_id == eid and o.step == 3 for o in seen), 10,
                     "observation 3")
    probe.spin_for(0.5)  # the recorders get them too

    rec = system["rec"]
    assert rec.stop(signal.SIGINT) == 0
    assert "SIGINT: finished 1 bag(s)" in rec.log()
    bag = tmp / "bags" / f"episode_{eid:06d}"
    assert not list((tmp / "bags").glob(f"*{PARTIAL}"))
    msgs = by_topic(bag)
    assert sorted(m.step for m in msgs["craft/observation"]) == [0, 1, 2, 3]
    assert sorted(m.step for m in msgs["craft/action"]) == [0, 1, 2]
    assert "craft/episode_result" not in msgs and len(msgs["craft/episode_goal"]) == 1
    r = subprocess.run([ros2(), "bag", "info", str(bag)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "Topic: /craft/observation | Type: case_msgs/msg/Observation | " \
                                 "Count: 4 |" in r.stdout, r.stdout + r.stderr

    run_rec = system["run_rec"]
    assert run_rec.stop(signal.SIGTERM) == 0
    assert "SIGTERM: finished 1 bag(s)" in run_rec.log()
    (run_bag,) = find_bags([tmp / "run"])
    assert not list((tmp / "run").glob(f"*{PARTIAL}"))
    assert (run_bag / f"{run_bag.name}.db3").is_file()
    msgs = by_topic(run_bag)
    assert [g.episode_id for g in msgs["craft/episode_goal"]] == \
        [e["episode_id"] for e in recorded[0]] + [eid]
    assert len([o for o in msgs["craft/observation"] if o.episode_id == eid]) == 4
    # The run's bag converts to the same pairs as the per-episode bags.
    out = tmp / "data_run"
    r = subprocess.run([sys.executable, str(TO_DATASET), str(run_bag), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{N_EPISODES // 2} pairs" in r.stdout and "1 skipped" in r.stdout
    a, b = PairData(out, split_of(TASKS)), PairData(per_episode, split_of(TASKS))
    assert np.array_equal(a.codes, b.codes) and np.array_equal(a.actions, b.actions)


def test_a_bad_parameter_is_refused(tmp):
    out = refused_at_start_up("craft_sim", "bag_recorder", "-p", "storage:=zip", "-p",
                              f"out_dir:={tmp / 'x'}")
    assert "bag_recorder: refused: parameter storage must be one of ['mcap', 'sqlite3']" in out


def test_a_failed_bag_write_is_logged_and_the_recorder_carries_on(tmp_path):
    """Disk full (any OSError) while writing loses that message only: the callback neither
    raises into the executor nor stops the next write."""
    import rclpy
    from rclpy.parameter import Parameter

    from craft_sim.data.recording import Message
    from craft_sim.ros.recorder import Recorder

    context = rclpy.Context()
    rclpy.init(context=context)
    node = None
    try:
        node = Recorder(context=context, parameter_overrides=[
            Parameter("out_dir", value=str(tmp_path / "bags"))])
        taken = []

        def disk_full(m):
            raise OSError(28, "No space left on device")

        m = Message("/craft/observation", "case_msgs/msg/Observation", b"", 1, None)
        node._write("craft/observation", disk_full, m)
        node._write("craft/observation", disk_full, m)
        node._write("craft/observation", taken.append, m)
        assert node.write_failures == 2 and taken == [m]
    finally:
        if node is not None:
            node.finish()
            node.destroy_node()
        rclpy.shutdown(context=context)

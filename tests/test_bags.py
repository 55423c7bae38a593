"""Bags without processes: the BagWriter / read_bag layer over rosbags (messages serialized
by rclpy, read back by rosbags and by rclpy), type hashes against rosidl's, the
`.partial` rule, `ros2 bag info` on a written bag, the recorder's episode routing
(craft_sim.data.recording.EpisodeBags), the exact inverse of the render
(craft_sim.world.decode) and bag -> dataset (craft_sim.data.bag_dataset,
scripts/bag_to_dataset.py) on bags written from env episodes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from case_msgs.msg import Observation, ReferenceTrajectory
from craft_sim import CraftEnv
from craft_sim.data.bag_dataset import check_actions, convert_bags, read_episodes
from craft_sim.data.bags import (BagReadError, BagWriter, TopicQos, bag_topics, case_msgs_dir,
                                 find_bags, partial_path, read_bag, ros_distro, type_hash,
                                 typestore)
from craft_sim.data.dataset import PairData
from craft_sim.world.decode import AmbiguousObservation, decode_frames, decode_observation
from craft_sim.world.render import render_frames
from craft_sim.oneshot.demos import record
from craft_sim.oneshot.episode import expert_demo
from craft_sim.ros.plumbing import convert
from craft_sim.data import recording
from craft_sim.data.recording import EpisodeBags, Message, RunBag, read_routing
from craft_sim.oneshot.session import Reference
from craft_sim.oneshot.split import split_of
from craft_sim.world.world import World
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import String

from ros_helpers import REPO, ros2

TO_DATASET = REPO / "scripts" / "bag_to_dataset.py"
T0 = 1_700_000_000_000_000_000


# --- the writer and the reader -------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_writer_and_reader_round_trip(tmp_path, storage):
    obs = [convert.observation_msg(3, t, np.full((33, 30, 3), t, np.uint8), t == 2)
           for t in range(3)]
    acts = [convert.action_msg(3, t, t + 1) for t in range(2)]
    img = convert.numpy_to_image(np.arange(2970, dtype=np.uint8).reshape(33, 30, 3) % 251)
    bag = tmp_path / "bag"
    w = BagWriter(bag, storage)
    assert partial_path(bag).is_dir() and not bag.exists()  # only the .partial while open
    w.add_topic("/observation", "case_msgs/msg/Observation", TopicQos(10, True, True))
    w.add_topic("/action", "case_msgs/Action")  # the short form
    w.add_topic("/observation_image", "sensor_msgs/msg/Image")
    w.add_topic("/state_layout", "std_msgs/msg/String")
    raw = {}
    for t, m in enumerate(obs):
        raw[("/observation", t)] = serialize_message(m)
        w.write("/observation", raw[("/observation", t)], T0 + 10 * t)
    for t, m in enumerate(acts):
        w.write("/action", serialize_message(m), T0 + 10 * t + 5)
    w.write("/observation_image", serialize_message(img), T0 + 1)
    w.write("/state_layout", serialize_message(String(data='{"a": 1}')), T0 + 2)
    with pytest.raises(KeyError, match="was not added"):
        w.write("/nope", b"", T0)
    with pytest.raises(ValueError, match="is case_msgs/msg/Action in this bag"):
        w.add_topic("/action", "std_msgs/msg/String")
    assert w.close() == bag
    assert bag.is_dir() and not partial_path(bag).exists()
    assert sorted(p.name for p in bag.iterdir()) == sorted(
        ["metadata.yaml", f"bag.{'mcap' if storage == 'mcap' else 'db3'}"])
    w.close()  # idempotent

    msgs = list(read_bag(bag))
    assert [m.timestamp - T0 for m in msgs] == sorted(m.timestamp - T0 for m in msgs)
    got_obs = [m for m in msgs if m.topic == "/observation"]
    assert [(o.msg.episode_id, o.msg.step, o.msg.done) for o in got_obs] == [
        (3, 0, False), (3, 1, False), (3, 2, True)]
    assert all((np.asarray(o.msg.image.data) == t).all() for t, o in enumerate(got_obs))
    assert [m.msg.action for m in msgs if m.topic == "/action"] == [1, 2]
    (im,) = [m.msg for m in msgs if m.topic == "/observation_image"]
    assert (im.height, im.width, im.encoding) == (33, 30, "rgb8")
    assert bytes(np.asarray(im.data)) == bytes(img.data)
    assert [m.msg.data for m in msgs if m.topic == "/state_layout"] == ['{"a": 1}']
    assert bag_topics(bag) == {"/observation": ("case_msgs/msg/Observation", 3),
                               "/action": ("case_msgs/msg/Action", 2),
                               "/observation_image": ("sensor_msgs/msg/Image", 1),
                               "/state_layout": ("std_msgs/msg/String", 1)}

    # The stored bytes are the rclpy ones: rclpy deserializes them back.
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        for conn, stamp, data in r.messages():
            if conn.topic == "/observation":
                t = (stamp - T0) // 10
                assert bytes(data) == raw[("/observation", t)]
                back = deserialize_message(bytes(data), Observation)
                assert back.step == t and bytes(back.image.data) == bytes(obs[t].image.data)
        qos = {c.topic: c.ext.offered_qos_profiles for c in r.connections}
    assert qos["/observation"][0].depth == 10
    assert qos["/observation"][0].durability.name == "TRANSIENT_LOCAL"
    assert qos["/action"] == []


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_the_bag_metadata_names_the_ros_distribution(tmp_path, monkeypatch, storage):
    """ros_distro: ROS_DISTRO when set, else the installed wheels' distribution (Kilted: the
    rclpy 9 wheel), not 'rosbags'; in metadata.yaml and in the storage file's copy."""
    import sqlite3

    from rosbags.rosbag2 import Reader

    monkeypatch.delenv("ROS_DISTRO", raising=False)
    ros_distro.cache_clear()
    assert ros_distro() == "kilted"
    monkeypatch.setenv("ROS_DISTRO", "jazzy")
    ros_distro.cache_clear()
    try:
        assert ros_distro() == "jazzy"
    finally:
        monkeypatch.delenv("ROS_DISTRO")
        ros_distro.cache_clear()
    with BagWriter(tmp_path / "b", storage) as w:
        w.add_topic("/s", "std_msgs/msg/String")
        w.write("/s", serialize_message(String(data="x")), T0)
    with Reader(tmp_path / "b") as r:
        assert r.ros_distro == "kilted"
    assert "  ros_distro: kilted\n" in (tmp_path / "b" / "metadata.yaml").read_text()
    (storage_file,) = [p for p in (tmp_path / "b").iterdir() if p.name != "metadata.yaml"]
    if storage == "sqlite3":
        db = sqlite3.connect(storage_file)
        assert db.execute("SELECT ros_distro FROM schema").fetchall() == [("kilted",)]
        (meta,) = db.execute("SELECT metadata FROM metadata").fetchone()
        db.close()
        assert "ros_distro: kilted" in meta
    else:
        data = storage_file.read_bytes()
        assert b"ros_distro: kilted" in data and b"ros_distro: rosbags" not in data


def test_type_hashes_equal_rosidl_and_the_msg_files_are_found():
    assert (case_msgs_dir() / "Observation.msg").is_file()
    share = case_msgs_dir()
    names = sorted(p.stem for p in share.glob("*.msg"))
    assert "EpisodeGoal" in names and "Waypoint" in names
    venv_share = Path(sys.prefix) / "share"
    checked = 0
    for msgtype, json_path in [(f"case_msgs/msg/{n}", share / f"{n}.json") for n in names] + [
            ("sensor_msgs/msg/Image", venv_share / "sensor_msgs/msg/Image.json"),
            ("std_msgs/msg/String", venv_share / "std_msgs/msg/String.json")]:
        rosidl = json.loads(json_path.read_text())["type_hashes"][0]
        assert rosidl["type_name"] == msgtype
        assert type_hash(msgtype) == rosidl["hash_string"], msgtype
        checked += 1
    assert checked == len(names) + 2
    assert "case_msgs/msg/Observation" in typestore().fielddefs


def test_the_bag_folder_appears_only_when_complete(tmp_path):
    bag = tmp_path / "b"
    with BagWriter(bag) as w:
        w.add_topic("/s", "std_msgs/msg/String")
        w.write("/s", serialize_message(String(data="x")), T0)
        assert not bag.exists() and find_bags([tmp_path]) == []  # .partial is left out
    assert find_bags([tmp_path]) == [bag] and find_bags([bag]) == [bag]
    with pytest.raises(FileExistsError, match="never overwritten"):
        BagWriter(bag)
    with pytest.raises(ValueError, match="storage must be one of"):
        BagWriter(tmp_path / "c", storage="zip")
    # A writer that ends in an exception still finishes what it wrote.
    with pytest.raises(RuntimeError, match="boom"):
        with BagWriter(tmp_path / "d", storage="sqlite3") as w:
            w.add_topic("/s", "std_msgs/String")
            w.write("/s", serialize_message(String(data="kept")), T0)
            raise RuntimeError("boom")
    assert [m.msg.data for m in read_bag(tmp_path / "d")] == ["kept"]
    # abort() discards; a .partial left behind blocks a new writer with a clear message.
    w = BagWriter(tmp_path / "e")
    w.abort()
    assert not (tmp_path / "e").exists() and not partial_path(tmp_path / "e").exists()
    partial_path(tmp_path / "f").mkdir()
    with pytest.raises(FileExistsError, match="killed"):
        BagWriter(tmp_path / "f")


def test_ros2_bag_info_reports_the_topics_and_counts(tmp_path):
    bag = tmp_path / "episode_000007"
    with BagWriter(bag) as w:
        w.add_topic("/observation", "case_msgs/msg/Observation")
        w.add_topic("/action", "case_msgs/msg/Action")
        for t in range(4):
            w.write("/observation", serialize_message(
                convert.observation_msg(7, t, np.zeros((33, 30, 3), np.uint8))),
                T0 + t * 100_000_000)
        for t in range(3):
            w.write("/action", serialize_message(convert.action_msg(7, t, 0)),
                    T0 + t * 100_000_000 + 1)
    r = subprocess.run([ros2(), "bag", "info", str(bag)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert "Storage id:        mcap" in r.stdout and "Messages:          7" in r.stdout
    assert "Duration:          0.300000000s" in r.stdout
    assert ("Topic: /observation | Type: case_msgs/msg/Observation | Count: 4 | "
            "Serialization Format: cdr") in r.stdout
    assert "Topic: /action | Type: case_msgs/msg/Action | Count: 3" in r.stdout
    assert "episode_000007.mcap" in r.stdout


# --- the recorder's routing ----------------------------------------------------------------
STAMP = (1_700_000_123, 987_654_321)


def _time(stamp=STAMP):
    from builtin_interfaces.msg import Time

    return Time(sec=stamp[0], nanosec=stamp[1])


def raw(kind: str, msg, msgtype: str | None = None) -> Message:
    """A message as the recorder hands it over: rclpy's serialized bytes, topic, type.
    kind: the interface's name without its ``craft/``."""
    kind = kind if "/" in kind else f"craft/{kind}"
    if msgtype is None:
        module = type(msg).__module__.split(".")
        msgtype = f"{module[0]}/{module[1]}/{type(msg).__name__}"
    return Message(f"/{kind}", msgtype, serialize_message(msg), T0, kind=kind)


@pytest.mark.parametrize("frame_id", ["", "w", "craft_world", "abcd"])
def test_rosbags_reads_the_routing_fields_of_rclpy_serialized_messages(frame_id):
    stamp = _time()
    image = np.zeros((33, 30, 3), np.uint8)
    cases = [
        ("observation", convert.observation_msg(4_000_000_001, 3, image, False, stamp,
                                                frame_id), ("data", 4_000_000_001, 3, STAMP)),
        ("action", convert.action_msg(17, 2, 5, stamp, frame_id), ("data", 17, 2, None)),
        ("waypoint", convert.waypoint_msg(20, 1, 2, 3, 4, 5, convert.numpy_to_image(image),
                                          convert.numpy_to_image(image), stamp, frame_id),
         ("data", 20, 2, None)),
        ("observation_image", convert.numpy_to_image(image, stamp, frame_id),
         ("data", None, None, STAMP)),
    ]
    for kind, msg, (route, e, step, link) in cases:
        m = read_routing(raw(kind, msg))
        assert (m.route, m.episode_id, m.step, m.link) == (route, e, step, link), kind
    goal = read_routing(raw("episode_goal", convert.goal_msg(19, ["MakeBread", "EatBread"],
                                                             image, 4, stamp, frame_id)))
    assert (goal.route, goal.episode_id, goal.stamp, goal.tasks) == (
        "goal", 19, STAMP, ("EatBread", "MakeBread"))
    result = read_routing(raw("episode_result", convert.result_msg(
        18, True, 9, ["EatBread"], "success", stamp, frame_id)))
    assert (result.route, result.episode_id, result.result_steps) == ("data", 18, 9)
    ref = read_routing(raw("reference_trajectory", ReferenceTrajectory(
        header=convert.header(stamp, frame_id), episode_id=22, tasks=["ChopTree"])))
    assert (ref.route, ref.episode_id, ref.step) == ("data", 22, None)
    state = read_routing(raw("state", convert.state_msg(21, 4, ["EatBread"], {
        e: 0 for e in ("tree_chopped", "rock_broken", "house_built", "bread_made",
                       "bread_eaten")}, {"agent": [0, 0], "objects": []}, stamp, frame_id)))
    assert (state.route, state.episode_id, state.step) == ("data", 21, 4)
    counters = read_routing(raw("sim_node/counters", convert.counters_msg("/sim_node", {})))
    assert counters.route == "newest"
    # What does not deserialize is refused with the reason.
    truncated = raw("observation", convert.observation_msg(1, 0, image))
    truncated.data = truncated.data[:-100]
    with pytest.raises(ValueError, match=r"/craft/observation: not a case_msgs/msg/Observation"):
        read_routing(truncated)
    with pytest.raises(ValueError, match="not a case_msgs/msg/Nope"):
        read_routing(Message("/x", "case_msgs/msg/Nope", b"\x00\x01\x00\x00", 0))


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Sim:
    """Serialized messages of one episode as sim_node and policy_node publish them."""

    def __init__(self, e: int, tasks=("EatBread",), sec: int = 10) -> None:
        self.e, self.tasks, self.sec = e, list(tasks), sec
        self.image = np.zeros((33, 30, 3), np.uint8)

    def stamp(self, t: int):
        return _time((self.sec, t))

    def goal(self, sec: int | None = None) -> Message:
        return raw("episode_goal", convert.goal_msg(self.e, self.tasks, self.image, 3,
                                                    _time((sec or self.sec, 0))))

    def obs(self, t: int, done: bool = False) -> Message:
        return raw("observation", convert.observation_msg(self.e, t, self.image, done,
                                                          self.stamp(t)))

    def image_of(self, t: int) -> Message:
        return raw("observation_image", convert.numpy_to_image(self.image, self.stamp(t)))

    def action(self, t: int) -> Message:
        return raw("action", convert.action_msg(self.e, t, 1))

    def result(self, steps: int, reason: str = "success") -> Message:
        return raw("episode_result", convert.result_msg(self.e, reason == "success", steps,
                                                        self.tasks, reason))

    def reference(self, sec: int | None = None, tasks=None) -> Message:
        return raw("reference_trajectory", ReferenceTrajectory(
            header=convert.header(_time((sec or self.sec, 5))), episode_id=self.e,
            tasks=list(tasks or self.tasks)))


def episode_bags(tmp_path, clock, logs, **kw) -> EpisodeBags:
    kw.setdefault("topics", ("craft/observation", "craft/observation_image", "craft/action"))
    return EpisodeBags(tmp_path, close_delay=0.5, pending_timeout=2.0, complete_timeout=3.0,
                       log=logs.append, clock=clock, **kw)


def test_episode_routing_waits_for_the_goal_links_images_and_closes_when_complete(tmp_path):
    clock = FakeClock()
    logs: list[str] = []
    bags = episode_bags(tmp_path, clock, logs)
    s = Sim(1)
    bags.add(s.image_of(0))  # before its observation: waits for the link
    bags.add(s.obs(0))  # before the goal: waits for the goal
    assert not bags.bags and list(tmp_path.iterdir()) == []
    bags.add(s.goal())
    bags.add(s.goal())  # the latched goal again: ignored
    assert bags.counts["duplicate_goals"] == 1
    bags.add(s.action(0))
    bags.add(s.result(1))  # the result overtakes the last step (another topic)
    clock.t = 1.0
    bags.tick()
    assert 1 in bags.bags  # not complete: the observation and image of step 1 are missing
    assert bags.missing(bags.bags[1]) == {"craft/observation": [1], "craft/observation_image": [1]}
    bags.add(s.obs(1, done=True))
    bags.add(s.image_of(1))
    assert bags.bags[1].complete_at == 1.0
    clock.t = 1.4
    bags.tick()
    bags.add(s.action(1))  # an extra (refused) action still on its way: kept
    assert 1 in bags.bags  # close_delay after completeness
    clock.t = 1.6
    bags.tick()
    assert not bags.bags and bags.finished == [tmp_path / "episode_000001"]
    assert bag_topics(tmp_path / "episode_000001") == {
        "/craft/episode_goal": ("case_msgs/msg/EpisodeGoal", 1),
        "/craft/observation_image": ("sensor_msgs/msg/Image", 2),
        "/craft/observation": ("case_msgs/msg/Observation", 2),
        "/craft/action": ("case_msgs/msg/Action", 2),
        "/craft/episode_result": ("case_msgs/msg/EpisodeResult", 1)}
    assert not any("dropped" in line or "INCOMPLETE" in line for line in logs)
    bags.add(s.obs(2))  # after its bag was closed: counted and logged, not recorded
    bags.tick()
    assert bags.counts["dropped_stale"] == 1
    assert any(line.startswith("dropped_stale: 1 message(s) of episodes whose bag is already "
                               "closed") and "episodes [1]" in line for line in logs)
    # A message whose goal never comes is dropped after pending_timeout (logged); a reused id
    # with a new stamp gets a new bag; an episode still open at exit is finished by close_all.
    bags.add(Sim(5).obs(0))
    clock.t = 4.0
    bags.tick()
    assert bags.counts["dropped_no_goal"] == 1 and "dropped_no_goal: 1" in logs[-1]
    bags.add(s.goal(sec=20))
    bags.add(s.obs(0))
    # A reference is routed by its episode id, also when it comes after a newer goal.
    bags.add(Sim(2, sec=30).goal())
    bags.add(Sim(2, sec=30).obs(0))  # a step of its simulator's: the goal opens the bag
    bags.add(Sim(3, ("ChopTree",), sec=40).goal())
    bags.add(Sim(3, ("ChopTree",), sec=40).obs(0))
    bags.add(s.reference(sec=25))  # -> episode 1 (second bag)
    bags.add(Sim(2, sec=30).reference())  # -> episode 2
    bags.add(Sim(3, ("ChopTree",), sec=40).reference())  # -> episode 3
    bags.add(Sim(0).reference())  # an episode older than the open ones: stale
    assert bags.counts["dropped_stale"] == 2
    assert sorted(bags.close_all()) == [tmp_path / n for n in (
        "episode_000001_1", "episode_000002", "episode_000003")]
    for name in ("episode_000001_1", "episode_000002", "episode_000003"):
        assert bag_topics(tmp_path / name)["/craft/reference_trajectory"][1] == 1
    assert bag_topics(tmp_path / "episode_000001_1")["/craft/observation"][1] == 1
    assert bags.counts["bags_incomplete"] == 3  # closed at exit without their results
    assert any("episode_000002: episode 2, 3 messages, INCOMPLETE (the recorder stopped): "
               "missing episode_result" in line for line in logs)


def test_an_episode_that_never_completes_closes_after_complete_timeout_naming_what_is_missing(
        tmp_path):
    clock = FakeClock()
    logs: list[str] = []
    publishing = {"craft/observation", "craft/observation_image", "craft/action",
                  "craft/reference_trajectory"}
    bags = episode_bags(tmp_path, clock, logs, expect=lambda kind: kind in publishing,
                        topics=("craft/observation", "craft/observation_image", "craft/action",
                                "craft/waypoint", "craft/reference_trajectory"))
    s = Sim(1)
    bags.add(s.goal())
    for t in range(6):
        if t not in (2, 3):
            bags.add(s.obs(t, done=t == 5))
        bags.add(s.image_of(t))  # the images of steps 2 and 3 never find their observation
        if t < 5:
            bags.add(s.action(t))
    bags.add(s.result(5))
    assert bags.missing(bags.bags[1]) == {"craft/observation": [2, 3],
                                          "craft/observation_image": [2, 3],
                                          "craft/reference_trajectory": []}
    # Nobody publishes waypoints: not waited for. While messages of it keep coming, the
    # episode waits; complete_timeout after the last one it is closed, with a warning.
    clock.t = 2.5
    bags.add(s.action(4))
    clock.t = 5.0
    bags.tick()
    assert 1 in bags.bags
    # The two images waited pending_timeout for their observations, then went to the newest
    # open episode (counted).
    assert bags.counts["unlinked_to_newest"] == 2
    clock.t = 5.6
    bags.tick()
    assert not bags.bags and bags.counts["bags_incomplete"] == 1
    assert bags.counts["missing_messages"] == 5
    assert any("episode_000001: episode 1, 18 messages, INCOMPLETE (nothing more of it came "
               "for 3 s): missing craft/observation steps [2-3]; craft/observation_image "
               "steps [2-3]; craft/reference_trajectory" in line for line in logs), logs
    # A publisher that appears counts: the same episode with waypoints expected.
    publishing.add("craft/waypoint")
    s2 = Sim(2, sec=50)
    bags.add(s2.goal())
    bags.add(s2.result(0))
    bags.add(s2.obs(0, done=True))
    bags.add(s2.image_of(0))
    bags.add(s2.reference())
    assert bags.missing(bags.bags[2]) == {}  # 0 steps: no action or waypoint needed


def of(source: bytes, m: Message) -> Message:
    """`m` as published by the participant `source`."""
    m.source = source
    return m


def test_a_bag_holds_only_its_simulators_and_agents_messages_and_forged_goals_open_none(
        tmp_path):
    """Issue 10, defects 4 and 5: a forger's goals (without steps of theirs) open no bag;
    its goal, observation, result and action of the running episode stay out of its bag
    (counted); the bag holds the simulator's and the agent's messages. The old routing
    opened a bag per goal and took them all."""
    clock = FakeClock()
    logs: list[str] = []
    bags = episode_bags(tmp_path, clock, logs, alive=lambda source: source == b"sim")
    for i in range(40):
        bags.add(of(b"forger", Sim(100 + i).goal()))
    assert not bags.bags and list(tmp_path.iterdir()) == []
    assert bags.counts["unconfirmed_goals"] == 40 - recording.GOALS_PER_SOURCE
    s = Sim(1)
    bags.add(of(b"sim", s.goal()))
    assert not bags.bags  # no step of it yet
    bags.add(of(b"sim", s.obs(0)))
    bags.add(of(b"sim", s.image_of(0)))
    assert list(bags.bags) == [1]
    # "A restart" while the simulator still publishes: the forger's goal and step of the
    # running id take nothing over.
    bags.add(of(b"forger", Sim(1, ("ChopTree",)).goal(sec=99)))
    bags.add(of(b"forger", s.obs(1)))
    bags.add(of(b"forger", s.result(1)))
    bags.add(of(b"policy", s.action(0)))  # the agent: the first action's participant
    bags.add(of(b"forger", s.action(0)))
    assert bags.counts["dropped_foreign"] == 3 and bags.bags[1].result_steps is None
    bags.add(of(b"sim", s.obs(1, done=True)))
    bags.add(of(b"sim", s.image_of(1)))
    bags.add(of(b"sim", s.result(1)))
    clock.t = 1.0
    bags.tick()
    assert not bags.bags and bags.finished == [tmp_path / "episode_000001"]
    assert bag_topics(tmp_path / "episode_000001") == {
        "/craft/episode_goal": ("case_msgs/msg/EpisodeGoal", 1),
        "/craft/observation": ("case_msgs/msg/Observation", 2),
        "/craft/observation_image": ("sensor_msgs/msg/Image", 2),
        "/craft/action": ("case_msgs/msg/Action", 1),
        "/craft/episode_result": ("case_msgs/msg/EpisodeResult", 1)}
    goals = [m.msg for m in read_bag(tmp_path / "episode_000001", ["/craft/episode_goal"])]
    assert [list(g.tasks) for g in goals] == [["EatBread"]]
    assert any(line.startswith("dropped_foreign: 3 message(s) of another participant")
               for line in logs), logs
    bags.close_all()
    assert bags.counts["unconfirmed_goals"] == 41  # the rest, counted at the stop
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_000001"]


def test_the_open_bags_of_one_participant_are_capped(tmp_path):
    """A forger that forges the steps too gets bags, at most max_open of them at once; the
    simulator's episode (another participant) is still recorded."""
    clock = FakeClock()
    logs: list[str] = []
    bags = episode_bags(tmp_path, clock, logs, max_open=2)
    for e in range(10, 15):
        bags.add(of(b"forger", Sim(e).goal()))
        bags.add(of(b"forger", Sim(e).obs(0)))
    assert len(bags.bags) == 2 and bags.counts["refused_bags"] == 3
    bags.add(of(b"sim", Sim(1).goal()))
    bags.add(of(b"sim", Sim(1).obs(0)))
    assert 1 in bags.bags and bags.counts["bags_opened"] == 3


def test_oversized_messages_and_an_overflow_of_waiting_ones_are_refused(tmp_path,
                                                                        monkeypatch):
    """Issue 10, defect 6: messages far larger than any legitimate one are refused before
    they are read, and what waits for its episode is bounded in bytes."""
    clock = FakeClock()
    logs: list[str] = []
    bags = episode_bags(tmp_path, clock, logs)
    big = Sim(1).obs(0)
    big.data = big.data + bytes(recording.DEFAULT_MAX_BYTES)
    bags.add(big)
    assert bags.counts["refused_oversize"] == 1 and not bags._pending
    monkeypatch.setattr(recording, "HELD_BYTES", 10 * len(Sim(1).obs(0).data))
    for t in range(15):  # of an episode whose goal never comes
        bags.add(Sim(7).obs(t))
    assert len(bags._pending) == 10 and bags.counts["dropped_overflow"] == 5
    bags.tick()
    assert any(line.startswith("refused_oversize: 1 message(s) larger than any legitimate")
               for line in logs), logs


def test_an_unreadable_message_is_counted_logged_and_left_out(tmp_path):
    clock = FakeClock()
    logs: list[str] = []
    bags = episode_bags(tmp_path, clock, logs)
    s = Sim(1)
    bags.add(s.goal())
    bad = s.obs(0)
    bad.data = bad.data[:60]
    bags.add(bad)
    bags.add(s.obs(1))  # a readable step: the goal opens the bag
    bags.tick()
    assert bags.counts["unreadable"] == 1 and bags.counts["messages"] == 2
    assert any(line.startswith("unreadable: 1 message(s) that do not deserialize") and
               "/craft/observation: not a case_msgs/msg/Observation" in line
               for line in logs), logs
    run = RunBag(tmp_path / "run", log=logs.append)
    run.add(bad)
    run.add(s.obs(0))
    assert run.close_all() == [tmp_path / "run"] and run.counts["unreadable"] == 1
    assert bag_topics(tmp_path / "run") == {"/craft/observation": ("case_msgs/msg/Observation", 1)}


# --- decoding observations -----------------------------------------------------------------
def test_decode_inverts_the_render_exactly_and_resolves_the_held_object():
    rng = np.random.default_rng(3)
    frames = 0
    for size in (1, 3, 5):
        demo, _ = expert_demo(rng, tuple(rng.choice(["ChopTree", "EatBread", "BuildHouse",
                                                     "MakeBread", "ChopRock"], size)))
        images = render_frames(demo.codes, demo.agent, demo.holding, demo.hunger)
        d = decode_frames(images)
        for k in ("codes", "agent", "holding", "hunger"):
            assert np.array_equal(d[k], getattr(demo, k)), k
        frames += len(images)
    # Random play: many pickups and drops.
    env = CraftEnv()
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        world0 = env.world.copy()
        actions = np.random.default_rng(seed).integers(0, 6, 120)
        images = [obs] + [env.step(int(a))[0] for a in actions]
        d = decode_frames(np.stack(images))
        demo = record(world0, env.tasks, actions)
        for k in ("codes", "agent", "holding", "hunger"):
            assert np.array_equal(d[k], getattr(demo, k)), (seed, k)
        assert check_actions(d, actions) == ""
        frames += len(images)
    assert frames > 1000
    # The held object over another pickupable one (random play above never gets there):
    # pick up a hammer, step onto an axe, back, onto it again. Frames 3 and 5 are ambiguous
    # alone; decode_frames takes the held type from the frame before.
    world0 = World([()] * 100, agent=11)
    world0.cells[12], world0.cells[13] = (1,), (3,)  # hammer, axe
    actions = [1, 4, 1, 3, 1]  # right, pickup, right, left, right
    demo = record(world0, ("ChopTree",), actions)
    images = render_frames(demo.codes, demo.agent, demo.holding, demo.hunger)
    ambiguous = []
    for i, img in enumerate(images):
        try:
            decode_observation(img)
        except AmbiguousObservation:
            ambiguous.append(i)
    assert ambiguous == [3, 5]
    d = decode_frames(images)
    for k in ("codes", "agent", "holding", "hunger"):
        assert np.array_equal(d[k], getattr(demo, k)), k


def test_the_ambiguous_cell_and_invalid_images():
    # The agent holds a hammer and stands on an axe: the image equals "holds the axe, on a
    # hammer"; the hint decides, and each hint renders the same image.
    w = World([()] * 100, agent=11, holding=1)  # hammer
    w.cells[11] = (3,)  # axe on the floor
    from craft_sim.world.render import render_observation

    img = render_observation(w)
    with pytest.raises(AmbiguousObservation, match="pass the held type"):
        decode_observation(img)
    assert decode_observation(img, holding=1).held_code == 2  # hammer + 1
    f = decode_observation(img, holding=3)
    assert f.held_code == 4 and f.codes[11] == 2  # axe held, hammer on the floor
    good = render_observation(World([()] * 100, agent=0))
    bad_cases = {
        "shape": (good[:32], "shape"),
        "dtype": (good.astype(np.int32), "dtype"),
        "two agents": (_set(good, (3, 3), [255, 0, 0]), "2 cells show the agent"),
        "no agent": (np.zeros_like(good), "0 cells show the agent"),
        "stray colour": (_set(good, (4, 4), [1, 2, 3]), "decoded state renders"),
        "wrong colour": (_set(good, (3, 4), [1, 2, 3]), "decoded state renders"),
        "two objects": (_set(_set(good, (3, 4), [211, 211, 211]), (3, 5), [0, 204, 204]),
                        "shows 2 objects"),
        "status row": (_set(good, (31, 20), [0, 0, 7]), "decoded state renders"),
    }
    for name, (image, text) in bad_cases.items():
        with pytest.raises(ValueError, match=text):
            decode_observation(image)
    with pytest.raises(ValueError, match="frame 1: "):
        decode_frames(np.stack([good, np.zeros_like(good)]))


def _set(img: np.ndarray, rc: tuple[int, int], value) -> np.ndarray:
    out = img.copy()
    out[rc] = value
    return out


# --- bags -> dataset -----------------------------------------------------------------------
def write_episode_bag(path: Path, episode_id: int, demo, reason: str = "success",
                      actions=None, reference=None) -> None:
    """A bag as bag_recorder writes one (goal, observations, actions, result)."""
    images = render_frames(demo.codes, demo.agent, demo.holding, demo.hunger)
    actions = demo.actions if actions is None else actions
    n = len(actions)
    with BagWriter(path) as w:
        for topic, t in [("/craft/episode_goal", "EpisodeGoal"),
                         ("/craft/observation", "Observation"),
                         ("/craft/action", "Action"), ("/craft/episode_result", "EpisodeResult"),
                         ("/craft/reference_trajectory", "ReferenceTrajectory")]:
            w.add_topic(topic, f"case_msgs/msg/{t}")
        w.write("/craft/episode_goal", serialize_message(convert.goal_msg(
            episode_id, demo.tasks, images[-1], n)), T0)
        for t in range(n + 1):  # actions first: the order in a bag does not matter
            if t < n:
                w.write("/craft/action", serialize_message(convert.action_msg(
                    episode_id, t, int(actions[t]))), T0 + 10 * t + 11)
            w.write("/craft/observation", serialize_message(convert.observation_msg(
                episode_id, t, images[t], t == n)), T0 + 10 * t + 12)
        if reference is not None:
            frames = render_frames(reference.codes, reference.agent, reference.holding,
                                   reference.hunger)
            ref = Reference(99, 5, reference.tasks, frames, reference.actions)
            w.write("/craft/reference_trajectory", serialize_message(convert.reference_msg(ref)),
                    T0 + 1)
        w.write("/craft/episode_result", serialize_message(convert.result_msg(
            episode_id, reason == "success", n, demo.tasks, reason)), T0 + 10 * n + 20)


def test_bags_to_dataset_pairs_equal_multisets_and_reports_the_rest(tmp_path):
    rng = np.random.default_rng(11)
    a, b = ("ChopTree", "EatBread"), ("BuildHouse", "ChopRock", "MakeBread")
    demos = [expert_demo(rng, tasks)[0] for tasks in (a, a, b, a, b, a, b)]
    refs = {tasks: expert_demo(rng, tasks)[0] for tasks in (a, b)}
    bags = tmp_path / "bags"
    bags.mkdir()
    for i, d in enumerate(demos[:5]):
        write_episode_bag(bags / f"episode_{i + 1:06d}", i + 1, d, reference=refs[d.tasks])
    write_episode_bag(bags / "episode_000006", 6, demos[5], reason="step_limit")
    wrong = demos[6].actions.copy()
    wrong[2] = (wrong[2] + 1) % 4
    write_episode_bag(bags / "episode_000007", 7, demos[6], actions=wrong)
    partial_path(bags / "episode_000008").mkdir()  # an unfinished bag: left out
    assert len(read_episodes(bags / "episode_000001")) == 1

    out = tmp_path / "data"
    r = subprocess.run([sys.executable, str(TO_DATASET), str(bags), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 pairs" in r.stdout and "1 unpaired, 2 skipped" in r.stdout
    assert "not a demonstration: the episode ended with 'step_limit'" in r.stdout
    assert "does not lead from frame 2 to frame 3" in r.stdout
    report = json.loads((out / "bags.json").read_text())
    used = {row["episode_id"]: row["used"] for row in report["episodes"]}
    assert used == {1: "U", 2: "R", 3: "U", 4: "unpaired", 5: "R", 6: "skipped",
                    7: "skipped"}
    loaded = {}
    for split in ("train", "test"):
        try:
            loaded[split] = PairData(out, split)
        except ValueError as e:
            assert "has no chunks" in str(e)
    pairs = [(data, i) for data in loaded.values() for i in range(len(data))]
    assert sorted(data.tasks(i) for data, i in pairs) == sorted([a, b])
    for data, i in pairs:
        u, rr = (demos[0], demos[1]) if data.tasks(i) == a else (demos[2], demos[4])
        assert split_of(data.tasks(i)) == data.split
        for j, d in ((2 * i, u), (2 * i + 1, rr)):
            assert np.array_equal(data.frames(j), render_frames(d.codes, d.agent, d.holding,
                                                                d.hunger))
            assert np.array_equal(data.demo_actions(j), d.actions)
        data.sample(np.random.default_rng(0), 8, 4)

    # Pairing with the recorded reference: every successful episode is a pair.
    out2 = tmp_path / "data_ref"
    r = subprocess.run([sys.executable, str(TO_DATASET), str(bags), "--out", str(out2),
                        "--pairing", "reference"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "5 pairs" in r.stdout and "0 unpaired, 2 skipped" in r.stdout
    data = PairData(out2, split_of(a))
    i = next(i for i in range(len(data)) if data.tasks(i) == a)
    ra = refs[a]
    assert np.array_equal(data.frames(2 * i + 1), render_frames(ra.codes, ra.agent,
                                                                ra.holding, ra.hunger))
    r = subprocess.run([sys.executable, str(TO_DATASET), str(bags), "--out", str(out2)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--overwrite" in r.stderr
    empty = tmp_path / "none"
    empty.mkdir()
    r = subprocess.run([sys.executable, str(TO_DATASET), str(empty), "--out",
                        str(tmp_path / "x")], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ))
    assert r.returncode == 1 and "no bags found" in r.stderr
    # Bags of another namespace's topics: said, not "no pairs" of nothing.
    with pytest.raises(ValueError, match=r"no episodes under namespace '/pair3' in 7 bag\(s\)"):
        convert_bags([bags], tmp_path / "y", namespace="/pair3")
    assert not (tmp_path / "y").exists()


def test_unreadable_bags_and_messages_are_skipped_and_the_rest_converted(tmp_path):
    """A truncated message recorded into a bag, and a bag whose storage file is damaged, do
    not stop the conversion: both are named, the rest is converted, the exit status is 3."""
    rng = np.random.default_rng(4)
    tasks = ("ChopTree", "EatBread")
    demos = [expert_demo(rng, tasks)[0] for _ in range(4)]
    bags = tmp_path / "bags"
    bags.mkdir()
    for i, d in enumerate(demos[:2]):
        write_episode_bag(bags / f"episode_{i + 1:06d}", i + 1, d)
    # Episode 3: one observation truncated on its way into the bag.
    d = demos[2]
    images = render_frames(d.codes, d.agent, d.holding, d.hunger)
    with BagWriter(bags / "episode_000003") as w:
        for topic, t in [("/craft/episode_goal", "EpisodeGoal"),
                         ("/craft/observation", "Observation"),
                         ("/craft/action", "Action"), ("/craft/episode_result", "EpisodeResult")]:
            w.add_topic(topic, f"case_msgs/msg/{t}")
        w.write("/craft/episode_goal", serialize_message(convert.goal_msg(
            3, d.tasks, images[-1], d.length)), T0)
        for t in range(d.length + 1):
            data = serialize_message(convert.observation_msg(3, t, images[t], t == d.length))
            w.write("/craft/observation", data[:-700] if t == 2 else data, T0 + 10 * t + 2)
            if t < d.length:
                w.write("/craft/action", serialize_message(convert.action_msg(
                    3, t, int(d.actions[t]))), T0 + 10 * t + 1)
        w.write("/craft/episode_result", serialize_message(convert.result_msg(
            3, True, d.length, d.tasks, "success")), T0 + 10 * d.length + 5)
    # Episode 4: its storage file damaged after it was finished.
    write_episode_bag(bags / "episode_000004", 4, demos[3])
    storage = bags / "episode_000004" / "episode_000004.mcap"
    storage.write_bytes(storage.read_bytes()[:200] + b"\x00" * 64)

    with pytest.raises(BagReadError,
                       match=r"episode_000003: a message on /craft/observation .* is "
                             r"not a case_msgs/msg/Observation"):
        read_episodes(bags / "episode_000003")
    problems: list = []
    (ep3,) = read_episodes(bags / "episode_000003", on_error=problems.append)
    assert len(problems) == 1 and not ep3.usable and "missing observations of steps [2]" \
        in ep3.problem
    with pytest.raises(BagReadError, match="episode_000004: cannot read the bag"):
        read_episodes(bags / "episode_000004")

    out = tmp_path / "data"
    r = subprocess.run([sys.executable, str(TO_DATASET), str(bags), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "1 pairs" in r.stdout and "0 unpaired, 1 skipped, 2 unreadable" in r.stdout
    assert "unreadable message: " in r.stderr \
        and "episode_000003: a message on /craft/observation"\
        in r.stderr
    assert "unreadable bag: " in r.stderr and "episode_000004: cannot read the bag" in r.stderr
    assert "2 unreadable bag(s) or message(s) skipped (exit status 3)" in r.stderr
    report = json.loads((out / "bags.json").read_text())
    assert [(Path(u["bag"]).name, u["skipped"]) for u in report["unreadable"]] == [
        ("episode_000003", "message"), ("episode_000004", "bag")]
    assert {row["episode_id"]: row["used"] for row in report["episodes"]} == {
        1: "U", 2: "R", 3: "skipped"}
    data = PairData(out, split_of(tasks))
    assert len(data) == 1 and np.array_equal(data.demo_actions(0), demos[0].actions)


def test_a_bag_with_a_bad_observation_image_is_reported(tmp_path):
    demo, _ = expert_demo(np.random.default_rng(2), ("EatBread",))
    bag = tmp_path / "b"
    images = render_frames(demo.codes, demo.agent, demo.holding, demo.hunger)
    images[1, 5, 5] = [9, 9, 9]
    n = demo.length
    with BagWriter(bag) as w:
        for topic, t in [("/craft/episode_goal", "EpisodeGoal"),
                         ("/craft/observation", "Observation"),
                         ("/craft/action", "Action"), ("/craft/episode_result", "EpisodeResult")]:
            w.add_topic(topic, f"case_msgs/msg/{t}")
        w.write("/craft/episode_goal", serialize_message(convert.goal_msg(
            1, demo.tasks, images[-1], n)), T0)
        for t in range(n + 1):
            w.write("/craft/observation", serialize_message(convert.observation_msg(
                1, t, images[t], t == n)), T0 + t + 1)
            if t < n:
                w.write("/craft/action", serialize_message(convert.action_msg(
                    1, t, int(demo.actions[t]))), T0 + t + 1)
        w.write("/craft/episode_result", serialize_message(convert.result_msg(
            1, True, n, demo.tasks, "success")), T0 + n + 2)
    (ep,) = read_episodes(bag)
    assert not ep.usable and ep.problem.startswith("frame 1: not an observation")


BLOCKED = '''
import importlib.abc, sys

class BlockROS(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        top = fullname.split(".")[0]
        if top == "rclpy" or top.endswith("_msgs"):
            raise ImportError(f"{fullname} is blocked: the core must not need ROS")

sys.meta_path.insert(0, BlockROS())
from craft_sim.data import bag_dataset, bags, recording
from craft_sim.world import decode
(ep,) = bag_dataset.read_episodes(sys.argv[1])
assert ep.usable, ep.problem
with bags.BagWriter(sys.argv[2], "sqlite3") as w:
    w.add_topic("/s", "std_msgs/msg/String")
    w.write_message("/s", bags.typestore().types["std_msgs/msg/String"](data="x"), 1)
assert [m.msg.data for m in bags.read_bag(sys.argv[2])] == ["x"]
assert not any(m.split(".")[0] == "rclpy" or m.split(".")[0].endswith("_msgs")
               for m in sys.modules)
print("ok", ep.steps)
'''


def test_bags_decoding_and_conversion_need_no_ros(tmp_path):
    demo, _ = expert_demo(np.random.default_rng(5), ("ChopTree",))
    write_episode_bag(tmp_path / "ep", 1, demo)
    r = subprocess.run([sys.executable, "-c", BLOCKED, str(tmp_path / "ep"),
                        str(tmp_path / "s")], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.split() == ["ok", str(demo.length)]

"""craft_sim.ros.plumbing.convert: messages <-> numpy and core types, and the errors it names."""

from __future__ import annotations

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from case_msgs.msg import Action, EpisodeGoal, Observation, ReferenceTrajectory, WorldState
from craft_sim import OBS_SHAPE, CraftEnv, World
from craft_sim.ros.plumbing import convert
from craft_sim.oneshot.session import Reference
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image


def _obs(seed: int = 0) -> np.ndarray:
    obs, _ = CraftEnv().reset(seed=seed, options={"tasks": ["ChopTree", "EatBread"]})
    return obs


def test_obs_image_round_trip_is_exact():
    obs = _obs()
    msg = convert.obs_to_image(obs)
    assert (msg.height, msg.width, msg.encoding, msg.step) == (33, 30, "rgb8", 90)
    assert msg.is_bigendian == 0 and len(msg.data) == obs.size
    assert msg.header.frame_id == "craft_world"
    back = convert.image_to_obs(deserialize_message(serialize_message(msg), Image))
    assert back.dtype == np.uint8 and back.shape == OBS_SHAPE
    np.testing.assert_array_equal(back, obs)
    back[0, 0, 0] ^= 1  # a copy, writable, not a view of the message
    np.testing.assert_array_equal(convert.image_to_obs(msg), obs)


def test_any_rgb_array_round_trips():
    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(convert.image_to_numpy(convert.numpy_to_image(img)), img)


def _bad(**fields) -> Image:
    msg = convert.obs_to_image(_obs())
    for k, v in fields.items():
        setattr(msg, k, v)
    return msg


@pytest.mark.parametrize("fields, problem", [
    ({"encoding": "bgr8"}, "encoding must be 'rgb8', got 'bgr8'"),
    ({"height": 32}, "size must be 33x30 (height x width), got 32x30"),
    ({"width": 10, "height": 10, "step": 30}, "size must be 33x30"),
    ({"step": 91}, "step must be 3 * width = 90 bytes, got 91"),
    ({"data": bytes(100)}, "data must hold step * height = 2970 bytes, got 100"),
])
def test_bad_observation_images_name_the_problem(fields, problem):
    with pytest.raises(ValueError, match="observation image") as e:
        convert.image_to_obs(_bad(**fields))
    assert problem in str(e.value)


def test_numpy_to_image_checks_the_array():
    with pytest.raises(ValueError, match=r"\(height, width, 3\)"):
        convert.numpy_to_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        convert.numpy_to_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        convert.obs_to_image(np.zeros((4, 4, 3), np.uint8))


def test_observation_and_action_messages():
    obs = _obs()
    msg = convert.observation_msg(3, 7, obs, done=True)
    assert isinstance(msg, Observation)
    ep, step, done, img = convert.observation_from_msg(msg)
    assert (ep, step, done) == (3, 7, True)
    np.testing.assert_array_equal(img, obs)
    a = convert.action_msg(3, 7, 5)
    assert isinstance(a, Action) and convert.action_from_msg(a) == (3, 7, 5)
    with pytest.raises(ValueError, match=r"action must be in 0\.\.5, got 6"):
        convert.action_from_msg(Action(episode_id=3, step=7, action=6))
    with pytest.raises(ValueError):
        convert.action_msg(3, 7, 6)


def test_goal_message_and_unknown_tasks():
    obs = _obs()
    msg = convert.goal_msg(2, ("EatBread", "ChopTree"), obs, 17)
    assert isinstance(msg, EpisodeGoal) and msg.expert_length == 17
    ep, tasks, goal, n = convert.goal_from_msg(msg)
    assert (ep, tasks, n) == (2, ("ChopTree", "EatBread"), 17)
    np.testing.assert_array_equal(goal, obs)
    assert (msg.seed, msg.index) == (0, 0)  # a plain episode's key
    keyed = convert.goal_msg(2, ("EatBread",), obs, 17, seed=40, index=6)
    assert (keyed.seed, keyed.index) == (40, 6)  # the key of episode 6 of seed 40
    msg.tasks = ["ChopTree", "Fly"]
    with pytest.raises(ValueError, match="unknown skill 'Fly'"):
        convert.goal_from_msg(msg)
    msg.tasks = []  # nothing to do, and no reference to ask for
    with pytest.raises(ValueError, match="EpisodeGoal.tasks is empty"):
        convert.goal_from_msg(msg)
    msg.tasks, msg.expert_length = ["ChopTree"], 0
    with pytest.raises(ValueError, match="expert_length must be >= 1"):
        convert.goal_from_msg(msg)


def test_reference_round_trip_and_checks():
    frames = np.stack([_obs(s) for s in range(3)])
    ref = Reference(9, 4, ("EatBread",), frames, np.array([1, 2], np.uint8), index=5)
    msg = convert.reference_msg(ref)
    assert isinstance(msg, ReferenceTrajectory) and len(msg.frames) == 3
    back = convert.reference_from_msg(deserialize_message(serialize_message(msg),
                                                          ReferenceTrajectory))
    assert (back.reference_id, back.seed, back.index, back.tasks, back.T) == (
        9, 4, 5, ("EatBread",), 2)
    np.testing.assert_array_equal(back.frames, frames)
    np.testing.assert_array_equal(back.actions, [1, 2])
    msg.actions = bytes([1])
    with pytest.raises(ValueError, match="3 frames need 2 actions, got 1"):
        convert.reference_from_msg(msg)
    msg.actions = bytes([1, 9])
    with pytest.raises(ValueError, match="action 9"):
        convert.reference_from_msg(msg)
    msg.actions = bytes([1, 2])
    msg.frames[1].encoding = "mono8"
    with pytest.raises(ValueError, match=r"frames\[1\]: encoding"):
        convert.reference_from_msg(msg)


def test_state_message_round_trip_and_errors():
    env = CraftEnv()
    env.reset(seed=1, options={"tasks": ["EatBread", "ChopTree"]})
    env.step(4)  # whatever it does: a state after a step
    events = {"tree_chopped": 2, "rock_broken": 0, "house_built": 1, "bread_made": 0,
              "bread_eaten": 3}
    layout = env.layout()
    msg = convert.state_msg(4, 1, ["EatBread", "ChopTree"], events, layout,
                            Time(sec=5, nanosec=7))
    assert isinstance(msg, WorldState) and msg.episode_id == 4 and msg.step == 1
    # Through the wire and back: every field as it was.
    state = convert.state_from_msg(deserialize_message(serialize_message(msg), WorldState))
    assert state == {"episode_id": 4, "step": 1, "tasks": ("ChopTree", "EatBread"),
                     "events": events, "layout": layout, "stamp": (5, 7)}
    assert World.from_layout(state["layout"]).to_layout() == layout
    held = {**layout, "holding": "axe", "objects": [*layout["objects"], ["axe",
                                                                          *layout["agent"]]]}
    assert convert.state_from_msg(convert.state_msg(4, 1, ["EatBread"], events, held)
                                  )["layout"]["holding"] == "axe"

    def bad(**fields) -> WorldState:
        m = deserialize_message(serialize_message(msg), WorldState)
        for k, v in fields.items():
            setattr(m, k, v)
        return m

    for m, problem in [(bad(tasks=["Fly"]), "unknown skill"),
                       (bad(event_names=["tree_chopped"]), "event_names must be the rules'"),
                       (bad(event_counts=[1, 2]), "one count each"),
                       (bad(object_rows=[1]), "equal lengths"),
                       (bad(agent_row=12), "layout.agent"),
                       (bad(object_types=["Unicorn"] * len(msg.object_types)),
                        "object type"),
                       (bad(holding="tree"), "holding")]:
        with pytest.raises(ValueError, match=problem):
            convert.state_from_msg(m)


def test_counters_and_results():
    msg = convert.counters_msg("/x", {"b": 2, "a": 1}, "a: oops")
    assert list(msg.names) == ["a", "b"] and convert.counters_to_dict(msg) == {"a": 1, "b": 2}
    r = convert.result_msg(5, True, 12, ["EatBread"], "success")
    assert convert.result_to_dict(r) == {"episode_id": 5, "success": True, "steps": 12,
                                         "tasks": ["EatBread"], "reason": "success"}

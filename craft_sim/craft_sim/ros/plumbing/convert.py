"""Messages <-> core types, in one place (the only module of craft_sim that knows both).

Images are always ``sensor_msgs/Image`` with encoding ``rgb8``, ``is_bigendian`` 0, ``step``
= 3 * width and a ``std_msgs/Header``; observations are 33 rows x 30 columns
(``craft_sim.OBS_SHAPE``). Every ``*_from_msg`` / ``*_to_numpy`` function checks what it
reads and raises ``ValueError`` naming the problem, so that a node can log it, count it and
keep serving.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from case_msgs.msg import (Action, AgentReady, Counters, EpisodeGoal, EpisodeResult,
                           Observation, ReferenceTrajectory, Waypoint, WorldState)
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from craft_sim.data.image_msg import ENCODING, image_array
from craft_sim.world.env import check_action
from craft_sim.world.render import OBS_SHAPE
from craft_sim.world.rules import RULES
from craft_sim.world.tasks import parse_tasks
from craft_sim.world.world import World
from craft_sim.oneshot.session import Reference

FRAME_ID = "craft_world"
OBS_HW = OBS_SHAPE[:2]


def header(stamp: Time | None = None, frame_id: str = FRAME_ID) -> Header:
    return Header(stamp=stamp if stamp is not None else Time(), frame_id=frame_id)


# --- images --------------------------------------------------------------------------------
def numpy_to_image(array: np.ndarray, stamp: Time | None = None,
                   frame_id: str = FRAME_ID) -> Image:
    """An (H, W, 3) uint8 RGB array as an rgb8 Image."""
    array = np.asarray(array)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"image array must be (height, width, 3) RGB, got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"image array must be uint8, got {array.dtype}")
    h, w = array.shape[:2]
    msg = Image(header=header(stamp, frame_id), height=h, width=w, encoding=ENCODING,
                is_bigendian=0, step=3 * w)
    msg.data = np.ascontiguousarray(array).tobytes()
    return msg


def image_to_numpy(msg: Image, shape: tuple[int, int] | None = None,
                   what: str = "image") -> np.ndarray:
    """An rgb8 Image as an (H, W, 3) uint8 array (a copy). `shape`: the (height, width) it
    must have (craft_sim.data.image_msg, which bags read back without ROS use too)."""
    return image_array(msg, shape, what)


def obs_to_image(obs: np.ndarray, stamp: Time | None = None,
                 frame_id: str = FRAME_ID) -> Image:
    """A Craft World observation (33 x 30 x 3 uint8) as an Image."""
    obs = np.asarray(obs)
    if obs.shape != OBS_SHAPE:
        raise ValueError(f"observation must have shape {OBS_SHAPE}, got {obs.shape}")
    return numpy_to_image(obs, stamp, frame_id)


def image_to_obs(msg: Image, what: str = "observation image") -> np.ndarray:
    """An Image that must be a 33 x 30 rgb8 Craft World observation."""
    return image_to_numpy(msg, OBS_HW, what)


# --- tasks ---------------------------------------------------------------------------------
def tasks_from_msg(tasks: Iterable[str], field: str = "tasks") -> tuple[str, ...]:
    """A task list field as the canonical sorted tuple (ValueError on an unknown skill)."""
    return parse_tasks(tasks, field)


# --- observation, action -------------------------------------------------------------------
def observation_msg(episode_id: int, step: int, obs: np.ndarray, done: bool = False,
                    stamp: Time | None = None, frame_id: str = FRAME_ID) -> Observation:
    return Observation(header=header(stamp, frame_id), episode_id=episode_id, step=step,
                       done=bool(done), image=obs_to_image(obs, stamp, frame_id))


def observation_from_msg(msg: Observation) -> tuple[int, int, bool, np.ndarray]:
    """(episode_id, step, done, image)."""
    return int(msg.episode_id), int(msg.step), bool(msg.done), image_to_obs(msg.image)


def action_msg(episode_id: int, step: int, action: int, stamp: Time | None = None,
               frame_id: str = FRAME_ID) -> Action:
    return Action(header=header(stamp, frame_id), episode_id=episode_id, step=step,
                  action=check_action(action))


def action_from_msg(msg: Action) -> tuple[int, int, int]:
    """(episode_id, step, action); ValueError if the action is not in 0..5."""
    return int(msg.episode_id), int(msg.step), check_action(int(msg.action))


# --- episode goal and result ---------------------------------------------------------------
def goal_msg(episode_id: int, tasks: Sequence[str], goal_image: np.ndarray,
             expert_length: int, stamp: Time | None = None,
             frame_id: str = FRAME_ID, seed: int = 0, index: int = 0) -> EpisodeGoal:
    """(seed, index): the episode's key."""
    return EpisodeGoal(header=header(stamp, frame_id), episode_id=episode_id, seed=int(seed),
                       index=int(index), tasks=list(tasks),
                       goal_image=obs_to_image(goal_image, stamp, frame_id),
                       expert_length=expert_length)


def goal_from_msg(msg: EpisodeGoal) -> tuple[int, tuple[str, ...], np.ndarray, int]:
    """(episode_id, tasks, goal image, expert_length). expert_length is PRIVILEGED.
    ValueError for an unknown skill, an empty task list (no episode has one: there would be
    nothing to do and no reference to ask for) or an expert_length of 0."""
    tasks = tasks_from_msg(msg.tasks, "EpisodeGoal.tasks")
    if not tasks:
        raise ValueError("EpisodeGoal.tasks is empty: an episode needs at least one skill")
    if int(msg.expert_length) < 1:
        raise ValueError(f"EpisodeGoal.expert_length must be >= 1 (the length of an expert "
                         f"solution of {list(tasks)}), got {int(msg.expert_length)}")
    return (int(msg.episode_id), tasks, image_to_obs(msg.goal_image, "EpisodeGoal.goal_image"),
            int(msg.expert_length))


def ready_msg(episode_id: int, goal_stamp: Time, stamp: Time | None = None,
              frame_id: str = FRAME_ID) -> AgentReady:
    """The policy's word that it is ready for the episode of the goal stamped `goal_stamp`."""
    return AgentReady(header=header(stamp, frame_id), episode_id=episode_id,
                      goal_stamp=goal_stamp)


def result_msg(episode_id: int, success: bool, steps: int, tasks: Sequence[str], reason: str,
               stamp: Time | None = None, frame_id: str = FRAME_ID) -> EpisodeResult:
    return EpisodeResult(header=header(stamp, frame_id), episode_id=episode_id,
                         success=bool(success), steps=steps, tasks=list(tasks), reason=reason)


def result_to_dict(msg: EpisodeResult) -> dict[str, Any]:
    return {"episode_id": int(msg.episode_id), "success": bool(msg.success),
            "steps": int(msg.steps), "tasks": list(msg.tasks), "reason": msg.reason}


# --- references and waypoints --------------------------------------------------------------
def reference_msg(ref: Reference, stamp: Time | None = None, frame_id: str = FRAME_ID,
                  frames: list[Image] | None = None,
                  episode_id: int = 0) -> ReferenceTrajectory:
    """frames: the reference's frames already as Image messages (a server's cache), else
    converted here. episode_id: the episode it is published for (0 in a GetReference
    answer)."""
    msg = ReferenceTrajectory(header=header(stamp, frame_id), episode_id=episode_id,
                              reference_id=ref.reference_id, seed=ref.seed,
                              index=ref.index, tasks=list(ref.tasks))
    msg.frames = (frames if frames is not None
                  else [obs_to_image(f, stamp, frame_id) for f in ref.frames])
    msg.actions = np.asarray(ref.actions, dtype=np.uint8).tobytes()
    return msg


def reference_from_msg(msg: ReferenceTrajectory) -> Reference:
    if len(msg.frames) < 1:
        raise ValueError("ReferenceTrajectory: no frames")
    if len(msg.actions) != len(msg.frames) - 1:
        raise ValueError(f"ReferenceTrajectory: {len(msg.frames)} frames need "
                         f"{len(msg.frames) - 1} actions, got {len(msg.actions)}")
    frames = np.stack([image_to_obs(f, f"ReferenceTrajectory.frames[{i}]")
                       for i, f in enumerate(msg.frames)])
    actions = np.frombuffer(bytes(msg.actions), dtype=np.uint8).copy()
    if actions.size and int(actions.max()) >= len(RULES.actions):
        raise ValueError(f"ReferenceTrajectory: action {int(actions.max())} is not in "
                         f"0..{len(RULES.actions) - 1}")
    return Reference(int(msg.reference_id), int(msg.seed),
                     tasks_from_msg(msg.tasks, "ReferenceTrajectory.tasks"), frames, actions,
                     int(msg.index))


def waypoint_msg(episode_id: int, reference_id: int, t: int, n_estimate: int, k: int,
                 index: int, waypoint: Image, reference_goal: Image,
                 stamp: Time | None = None, frame_id: str = FRAME_ID) -> Waypoint:
    return Waypoint(header=header(stamp, frame_id), episode_id=episode_id,
                    reference_id=reference_id, t=t, n_estimate=n_estimate, k=k, index=index,
                    waypoint=waypoint, reference_goal=reference_goal)


# --- privileged state (expert / teacher mode, recording) -----------------------------------
def state_msg(episode_id: int, step: int, tasks: Sequence[str], events: Mapping[str, int],
              layout: Mapping[str, Any], stamp: Time | None = None,
              frame_id: str = FRAME_ID) -> WorldState:
    """The simulator's full state (PRIVILEGED) as a WorldState: the layout of
    World.to_layout, the events by name in the rules' order. stamp: that of the step's
    observation, so that a reader pairs the two exactly (a restarted simulator reuses
    episode ids and steps)."""
    objects = list(layout["objects"])
    holding = layout.get("holding")
    return WorldState(
        header=header(stamp, frame_id), episode_id=episode_id, step=step, tasks=list(tasks),
        event_names=list(RULES.events), event_counts=[int(events[e]) for e in RULES.events],
        agent_row=int(layout["agent"][0]), agent_col=int(layout["agent"][1]),
        object_types=[str(o[0]) for o in objects], object_rows=[int(o[1]) for o in objects],
        object_cols=[int(o[2]) for o in objects], holding=holding or "",
        hunger=float(layout.get("hunger", 0.0)))


def state_from_msg(msg: WorldState) -> dict[str, Any]:
    """The state as the core's dict: episode_id, step, tasks (canonical), events (name ->
    count), layout (World.to_layout's schema, checked by World.from_layout) and stamp (the
    header's (sec, nanosec)); ValueError naming what is wrong."""
    tasks = tasks_from_msg(msg.tasks, "WorldState.tasks")
    names, counts = list(msg.event_names), [int(c) for c in msg.event_counts]
    if names != list(RULES.events) or len(counts) != len(names):
        raise ValueError(f"WorldState.event_names must be the rules' events {list(RULES.events)}"
                         f" with one count each, got {names} and {len(counts)} counts")
    n = len(msg.object_types)
    if not len(msg.object_rows) == len(msg.object_cols) == n:
        raise ValueError(f"WorldState: object_types, object_rows and object_cols must have "
                         f"equal lengths, got {n}, {len(msg.object_rows)}, "
                         f"{len(msg.object_cols)}")
    layout = {"agent": [int(msg.agent_row), int(msg.agent_col)],
              "objects": [[t, int(r), int(c)] for t, r, c in
                          zip(msg.object_types, msg.object_rows, msg.object_cols)],
              "holding": msg.holding or None, "hunger": float(msg.hunger)}
    try:
        World.from_layout(layout)  # ValueError naming what is wrong in the layout
    except ValueError as e:
        raise ValueError(f"WorldState: {e}") from None
    return {"episode_id": int(msg.episode_id), "step": int(msg.step), "tasks": tasks,
            "events": dict(zip(names, counts)), "layout": layout, "stamp": stamp_of(msg)}


def stamp_of(msg: Any) -> tuple[int, int]:
    """(sec, nanosec) of a message's header stamp."""
    return (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))


# --- diagnostics ---------------------------------------------------------------------------
def counters_msg(node: str, counters: Mapping[str, int], last_warning: str = "",
                 stamp: Time | None = None) -> Counters:
    names = sorted(counters)
    return Counters(header=header(stamp, ""), node=node, names=names,
                    values=[int(counters[n]) for n in names], last_warning=last_warning)


def counters_to_dict(msg: Counters) -> dict[str, int]:
    return dict(zip(msg.names, (int(v) for v in msg.values)))

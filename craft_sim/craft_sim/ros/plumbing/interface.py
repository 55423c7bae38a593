"""The ROS interface of CASE on ROS 2 in one table: every topic with its type, QoS and
publisher, and every service (docs/ros.md shows the same table; a test checks the two
agree). Nodes take their names from here, and ``subscribe`` makes their subscriptions.

Names are relative and under ``craft/`` (``craft/observation``, ``craft/action``, ...), so
that they say what they are (``/action`` is easily taken for a ROS 2 action) and a node
started with ``--ros-args -r __ns:=/pair1`` moves with all its topics and services to
``/pair1/craft/...``. Two names are not relative: each node's own ``~/counters`` and the
standard ``/diagnostics``.

QoS: everything is RELIABLE. The per-step topics (observation, its image, the state,
action, waypoint) are VOLATILE with depth 10, as a publisher with default QoS offers.
Only the per-episode messages (goal, reference, result, the policy's agent_ready) are
latched (TRANSIENT_LOCAL), so that a node started late gets the running episode's goal.
``subscribe`` makes subscriptions that match both kinds of publisher: a VOLATILE one (it
matches any reliable publisher, a plain ``ros2 topic pub`` included) and, for a latched
topic, also a TRANSIENT_LOCAL one (it gets the latched history); a message delivered by
both is passed on once.
"""

from __future__ import annotations

import inspect
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple

from case_msgs.msg import (Action, AgentReady, Counters, EpisodeGoal, EpisodeResult,
                           Observation, ReferenceTrajectory, Waypoint, WorldState)
from case_msgs.srv import GetEpisodeResult, GetReference, GetWaypoint, ResetEpisode
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.callback_groups import CallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from sensor_msgs.msg import Image


def _qos(depth: int, latched: bool) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


DEFAULT = _qos(10, latched=False)  # rclpy's default: per-step messages and events
LATCHED = _qos(1, latched=True)  # per-episode: the latest one is what counts
RESULTS = _qos(10, latched=True)  # per-episode: the last results, for late subscribers
# Services, both ends: a burst of requests (several runners, pairs, a flood) is queued,
# not overwritten. KEEP_LAST overwrites what the other end has not taken yet: depth 10
# answered 10 of a burst of 60, depth 100 about 100 of 300; KEEP_ALL answers every one
# (tests/test_ros_service_burst.py).
SERVICE_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

# Topic names (relative: a node's namespace goes before them).
OBSERVATION = "craft/observation"
OBSERVATION_IMAGE = "craft/observation_image"
HUMAN_VIEW = "craft/human_view"
STATE = "craft/state"
EPISODE_GOAL = "craft/episode_goal"
EPISODE_RESULT = "craft/episode_result"
ACTION = "craft/action"
WAYPOINT = "craft/waypoint"
REFERENCE_TRAJECTORY = "craft/reference_trajectory"
AGENT_READY = "craft/agent_ready"
COUNTERS = "~/counters"  # each node's own (private name: <node>/counters)
DIAGNOSTICS = "/diagnostics"  # the standard topic (absolute, as diagnostic_updater's)
# Service names.
RESET_EPISODE = "craft/reset_episode"
GET_EPISODE_RESULT = "craft/get_episode_result"
GET_REFERENCE = "craft/get_reference"
GET_WAYPOINT = "craft/get_waypoint"


class Topic(NamedTuple):
    type: type
    qos: QoSProfile  # what its publisher offers
    publisher: str
    what: str


TOPICS: dict[str, Topic] = {
    OBSERVATION: Topic(Observation, DEFAULT, "sim_node",
                       "U_t with episode_id, step and done"),
    OBSERVATION_IMAGE: Topic(Image, DEFAULT, "sim_node",
                             "the same image as a plain sensor_msgs/Image"),
    HUMAN_VIEW: Topic(Image, _qos(2, latched=False), "sim_node",
                      "a large picture for people (only with publish_human_view)"),
    STATE: Topic(WorldState, DEFAULT, "sim_node",
                 "PRIVILEGED full state: episode_id, step, tasks, events, the map"),
    EPISODE_GOAL: Topic(EpisodeGoal, LATCHED, "sim_node",
                        "tasks, goal image U_N, expert_length N (PRIVILEGED)"),
    EPISODE_RESULT: Topic(EpisodeResult, RESULTS, "sim_node",
                          "success, steps and reason of each finished episode"),
    ACTION: Topic(Action, DEFAULT, "policy_node", "the action answering an observation"),
    WAYPOINT: Topic(Waypoint, DEFAULT, "policy_node", "the waypoint R_I, R_T used at step t"),
    REFERENCE_TRAJECTORY: Topic(ReferenceTrajectory, LATCHED, "policy_node",
                                "the reference R_0..R_T of the current episode"),
    AGENT_READY: Topic(AgentReady, LATCHED, "policy_node",
                       "ready for an episode (its reference in hand): sim_node then "
                       "publishes its first observation"),
    "sim_node/counters": Topic(Counters, DEFAULT, "sim_node", "diagnostics counters"),
    "reference_server/counters": Topic(Counters, DEFAULT, "reference_server",
                                       "diagnostics counters"),
    "policy_node/counters": Topic(Counters, DEFAULT, "policy_node", "diagnostics counters"),
    "bag_recorder/counters": Topic(Counters, DEFAULT, "bag_recorder", "diagnostics counters"),
    DIAGNOSTICS: Topic(DiagnosticArray, DEFAULT, "every node",
                       "health: one DiagnosticStatus per node, with its counters"),
}

# Services: name -> (type, server, what it does).
SERVICES: dict[str, tuple[type, str, str]] = {
    RESET_EPISODE: (ResetEpisode, "sim_node", "end the running episode, start a new one"),
    GET_EPISODE_RESULT: (GetEpisodeResult, "sim_node",
                         "the simulator's own record of a finished episode's result"),
    GET_REFERENCE: (GetReference, "reference_server",
                    "an expert reference of a task list in a seeded map (cached)"),
    GET_WAYPOINT: (GetWaypoint, "reference_server",
                   "R_I and R_T of a cached reference for (t, n_estimate, k)"),
}

# The topics of an episode (what a recorder records by default).
EPISODE_TOPICS = (EPISODE_GOAL, OBSERVATION, OBSERVATION_IMAGE, STATE, ACTION, WAYPOINT,
                  REFERENCE_TRAJECTORY, EPISODE_RESULT)


def qos_of(topic: str) -> QoSProfile:
    """The QoS the publisher of `topic` offers."""
    return TOPICS[topic].qos


def latched(topic: str) -> bool:
    return TOPICS[topic].qos.durability == DurabilityPolicy.TRANSIENT_LOCAL


def reader_qos(topic: str, depth: int = 10, transient_local: bool = False) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(depth, qos_of(topic).depth),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                                  else DurabilityPolicy.VOLATILE))


class _Once:
    """Whether a message is new, when two subscriptions deliver it (equal messages, or equal
    bytes of a raw subscription, among the last `keep`)."""

    def __init__(self, keep: int = 16) -> None:
        self.recent: deque[Any] = deque(maxlen=keep)

    def new(self, msg: Any) -> bool:
        key = bytes(msg) if isinstance(msg, (bytes, bytearray, memoryview)) else msg
        if any(key == seen for seen in self.recent):
            return False
        self.recent.append(key)
        return True


def _once(callback: Callable[..., None]) -> Callable[..., None]:
    """`callback` called once per message, with the arity rclpy sees in it (the message
    alone, or with the message info)."""
    once = _Once()
    try:
        inspect.signature(callback).bind(object())
    except TypeError:
        return lambda msg, info: callback(msg, info) if once.new(msg) else None
    return lambda msg: callback(msg) if once.new(msg) else None


def subscribe(node: Node, topic: str, callback: Callable[..., None], *, depth: int = 10,
              raw: bool = False, callback_group: CallbackGroup | None = None
              ) -> list[Subscription]:
    """The subscriptions of `node` to `topic` (a name of TOPICS): VOLATILE (matches every
    reliable publisher, one with default QoS included) and, for a latched topic, also
    TRANSIENT_LOCAL (its history), each message passed on once. `depth`: the reader's
    history (at least the publisher's). raw: the callback gets the serialized bytes (and,
    as rclpy gives it, the message info)."""
    msg_type = TOPICS[topic].type
    both = latched(topic)
    cb = _once(callback) if both else callback
    kinds = (False, True) if both else (False,)
    # The TRANSIENT_LOCAL one does not match a VOLATILE publisher (the other one takes its
    # messages): that is expected, not a warning to log.
    quiet = SubscriptionEventCallbacks(incompatible_qos=lambda _event: None)
    return [node.create_subscription(msg_type, topic, cb, reader_qos(topic, depth, tl),
                                     raw=raw, callback_group=callback_group,
                                     event_callbacks=quiet if tl else None)
            for tl in kinds]


def publisher(node: Node, topic: str) -> Any:
    """A publisher of `topic` with its type and QoS from TOPICS."""
    return node.create_publisher(TOPICS[topic].type, topic, qos_of(topic))

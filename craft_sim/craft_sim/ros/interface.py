"""The ROS interface of CASE on ROS 2 in one table: every topic with its type and QoS, and
every service. A recorder subscribes to ``TOPICS`` (all relative names, so a namespace
applies) to get everything a run publishes; docs/ros.md shows the same table.

QoS: everything is RELIABLE. The per-step streams (observation, observation_image,
state_layout) are TRANSIENT_LOCAL with depth 10, so that a node started late (or
restarted) gets the current step; the episode goal is latched (TRANSIENT_LOCAL, depth 1).
A subscriber may ask for VOLATILE on any of them (compatible), which skips the history.
"""

from __future__ import annotations

from case_msgs.msg import (Action, Counters, EpisodeGoal, EpisodeResult, Observation,
                           ReferenceTrajectory, Waypoint)
from case_msgs.srv import GetEpisodeResult, GetReference, GetWaypoint, ResetEpisode
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String


def _qos(depth: int, latched: bool) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


STREAM = _qos(10, latched=True)  # per-step streams of the simulator
LATCHED = _qos(1, latched=True)  # the latest value is what counts
EVENTS = _qos(10, latched=False)  # commands and events
RESULTS = _qos(10, latched=True)  # the last episode results, for late subscribers

# Topics: name -> (type, publisher QoS, publisher, what it is).
TOPICS: dict[str, tuple[type, QoSProfile, str, str]] = {
    "observation": (Observation, STREAM, "sim_node",
                    "U_t with episode_id, step and done"),
    "observation_image": (Image, STREAM, "sim_node",
                          "the same image as a plain sensor_msgs/Image"),
    "human_view": (Image, _qos(2, latched=False), "sim_node",
                   "a large picture for people (only with publish_human_view)"),
    "episode_goal": (EpisodeGoal, LATCHED, "sim_node",
                     "tasks, goal image U_N, expert_length N (PRIVILEGED)"),
    "episode_result": (EpisodeResult, RESULTS, "sim_node",
                       "success, steps and reason of each finished episode"),
    "state_layout": (String, STREAM, "sim_node",
                     "PRIVILEGED full state JSON: episode_id, step, tasks, events, layout"),
    "action": (Action, EVENTS, "policy_node", "the action answering an observation"),
    "waypoint": (Waypoint, EVENTS, "policy_node", "the waypoint R_I, R_T used at step t"),
    "reference_trajectory": (ReferenceTrajectory, LATCHED, "policy_node",
                             "the reference R_0..R_T of the current episode"),
    "sim_node/counters": (Counters, LATCHED, "sim_node", "diagnostics counters"),
    "reference_server/counters": (Counters, LATCHED, "reference_server",
                                  "diagnostics counters"),
    "policy_node/counters": (Counters, LATCHED, "policy_node", "diagnostics counters"),
}

# Services: name -> (type, server, what it does).
SERVICES: dict[str, tuple[type, str, str]] = {
    "reset_episode": (ResetEpisode, "sim_node", "end the running episode, start a new one"),
    "get_episode_result": (GetEpisodeResult, "sim_node",
                           "the simulator's own record of a finished episode's result"),
    "get_reference": (GetReference, "reference_server",
                      "an expert reference of a task list in a seeded map (cached)"),
    "get_waypoint": (GetWaypoint, "reference_server",
                     "R_I and R_T of a cached reference for (t, n_estimate, k)"),
}

COUNTERS = "~/counters"  # each node's own Counters topic (TOPICS lists the default names)


def qos_of(topic: str) -> QoSProfile:
    return TOPICS[topic][1]

"""``ros2 run craft_sim reference_server``: expert reference trajectories and CASE waypoints.

Serves ``craft/get_reference`` (case_msgs/GetReference: the reference of the one-shot
episode of a task list and key (seed, index), ``craft_sim.oneshot.episode``, an expert demo in
another map than that episode's own, i.e. than a sim_node reset with that list and key
plays in; cached by (tasks, seed, index) with an id) and ``craft/get_waypoint``
(case_msgs/GetWaypoint: R_I and R_T of a cached reference, I = waypoint_index(t,
n_estimate, T, k)). The cache is an LRU of ``cache_size`` references; an id it no longer
holds (or one from before a restart) is answered ok=false, and the client asks for the
reference again. Counters on ``~/counters``, health on ``/diagnostics``. See docs/ros.md.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from case_msgs.srv import GetReference, GetWaypoint
from rclpy.node import Node

from ..oneshot.expert import ExpertFailure
from .plumbing import convert
from .plumbing.diagnostics import CALLBACK_ERRORS, CounterBoard, guarded_service
from .plumbing.interface import GET_REFERENCE, GET_WAYPOINT, SERVICE_QOS
from .plumbing.spin import spin_node
from .plumbing.params import ConfigUpdater, declare_config, param
from ..oneshot.session import Reference, ReferenceStore


@dataclass(frozen=True)
class ReferenceServerConfig:
    cache_size: int = param(64, "references kept (least recently used dropped first)")
    seed: int = param(0, "seed of the server's own seed sequence (requests with seed -1)",
                      read_only=True)
    frame_id: str = param("craft_world", "frame_id of the headers")

    def __post_init__(self) -> None:
        if self.cache_size < 1:
            raise ValueError(f"parameter cache_size must be >= 1, got {self.cache_size}")
        if self.seed < 0:
            raise ValueError(f"parameter seed must be >= 0, got {self.seed}")


class ReferenceServer(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("reference_server", **kwargs)
        self.config = declare_config(self, ReferenceServerConfig)
        self.store = ReferenceStore(self.config.cache_size, self.config.seed)
        self.counters = CounterBoard(self, ("references_created", "references_cached",
                                            "waypoints", "bad_reference_request",
                                            "unknown_reference", "bad_waypoint_request",
                                            CALLBACK_ERRORS),
                                     what="references")
        self.create_service(GetReference, GET_REFERENCE, self._on_get_reference,
                            qos_profile=SERVICE_QOS)
        self.create_service(GetWaypoint, GET_WAYPOINT, self._on_get_waypoint,
                            qos_profile=SERVICE_QOS)
        ConfigUpdater(self, ReferenceServerConfig, lambda: self.config, self._apply_config)
        self.get_logger().info(f"ready: cache of {self.config.cache_size} references")

    def _apply_config(self, config: ReferenceServerConfig) -> None:
        self.config = config
        self.store.resize(config.cache_size)

    def _frames(self, ref: Reference) -> list:
        """The reference's frames as Image messages, built once per reference."""
        images = ref.extras.get("images")
        if images is None:
            stamp = self.get_clock().now().to_msg()
            images = [convert.obs_to_image(f, stamp, self.config.frame_id) for f in ref.frames]
            ref.extras["images"] = images
        return images

    @guarded_service
    def _on_get_reference(self, request: GetReference.Request,
                          response: GetReference.Response) -> GetReference.Response:
        try:
            tasks = convert.tasks_from_msg(request.tasks, "GetReference.tasks")
            ref, cached = self.store.get(tasks, int(request.seed), int(request.index))
        except (ValueError, ExpertFailure) as e:
            response.ok, response.message = False, str(e)
            self.counters.warn("bad_reference_request", str(e))
            return response
        self.counters.inc("references_cached" if cached else "references_created")
        msg = convert.reference_msg(ref, self.get_clock().now().to_msg(), self.config.frame_id,
                                    frames=self._frames(ref))
        response.ok = True
        response.message = (f"reference {ref.reference_id}: tasks {list(ref.tasks)}, seed "
                            f"{ref.seed}, index {ref.index}, T {ref.T}"
                            + (" (cached)" if cached else ""))
        response.reference = msg
        if not cached:
            self.get_logger().info(response.message)
        return response

    @guarded_service
    def _on_get_waypoint(self, request: GetWaypoint.Request,
                         response: GetWaypoint.Response) -> GetWaypoint.Response:
        try:
            index, ref = self.store.waypoint(int(request.reference_id), int(request.t),
                                             int(request.n_estimate), int(request.k))
        except KeyError as e:
            response.ok, response.message = False, e.args[0]
            self.counters.warn("unknown_reference", response.message)
            return response
        except ValueError as e:
            response.ok, response.message = False, str(e)
            self.counters.warn("bad_waypoint_request", response.message)
            return response
        images = self._frames(ref)
        response.ok, response.index = True, index
        response.waypoint, response.reference_goal = images[index], images[ref.T]
        self.counters.inc("waypoints")
        return response


def main(args: list[str] | None = None) -> int:
    return spin_node(ReferenceServer, "reference_server", args)


if __name__ == "__main__":
    sys.exit(main())

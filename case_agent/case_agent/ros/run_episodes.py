"""``ros2 run case_agent run_episodes``: run episodes through the ROS nodes and report.

    ros2 run case_agent run_episodes --episodes 20 --split test --seed 0 \\
        --summary runs/x.json

For each episode it calls ``reset_episode`` (seed ``--seed`` + i, or the simulator's next
seed when ``--seed`` is -1), waits for that episode's ``episode_result`` (by default for
``--base-timeout`` + ``--step-timeout`` x the episode's step limit), checks it against the
simulator's own record (``get_episode_result``: a result message from anyone else, e.g. a
replayed bag or a hand-written publisher, is counted, named and ignored), and prints one
line; then the overall success rate. ``--summary`` gets a JSON summary, written atomically
(a temporary file in the same folder, then a rename). The policy node's mode and progress
parameters go into the summary, so that a run that used the privileged N says so.

Exit status: 0 when every episode ran to a result (successful or not), 1 when one was
refused or timed out or the simulator was not there, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any

import rclpy
from case_msgs.msg import EpisodeResult
from case_msgs.srv import GetEpisodeResult, ResetEpisode
from craft_sim.files import atomic_write_json
from craft_sim.ros import convert
from craft_sim.ros import interface as ifc
from rcl_interfaces.srv import GetParameters
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.utilities import remove_ros_args

POLICY_PARAMS = ("mode", "progress_mode", "k", "greedy", "checkpoint", "reference_seed",
                 "torch_threads")
BASE_TIMEOUT = 10.0  # seconds: reset, goal, reference
STEP_TIMEOUT = 0.25  # seconds per step of the limit (the ROS loop runs 200+ steps/s here)
RESULT_FIELDS = ("episode_id", "success", "steps", "tasks", "reason")


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ros2 run case_agent run_episodes",
                                description="Run episodes through sim_node and report.")
    p.add_argument("--episodes", type=int, default=1, help="number of episodes (default 1)")
    p.add_argument("--split", default="", choices=["", "train", "test"],
                   help="sample each episode's tasks from this split (default: sim_node's "
                        "defaults)")
    p.add_argument("--tasks", nargs="+", default=[], metavar="SKILL",
                   help="the task list of every episode (instead of sampling)")
    p.add_argument("--seed", type=int, default=-1,
                   help="episode i gets seed SEED + i; -1: sim_node's next seeds (default)")
    p.add_argument("--summary", type=Path, help="write a JSON summary here (atomically)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds to wait for one episode's result (default: --base-timeout "
                        "+ --step-timeout x the episode's step limit)")
    p.add_argument("--base-timeout", type=float, default=BASE_TIMEOUT,
                   help=f"see --timeout (default {BASE_TIMEOUT:g})")
    p.add_argument("--step-timeout", type=float, default=STEP_TIMEOUT,
                   help=f"see --timeout (default {STEP_TIMEOUT:g})")
    p.add_argument("--wait", type=float, default=30.0,
                   help="seconds to wait for sim_node and a policy to be up (default 30)")
    p.add_argument("--no-wait-for-agent", dest="wait_agent", action="store_false",
                   help="do not wait for a node subscribed to observation and publishing "
                        "action")
    p.add_argument("--policy-node", default="policy_node",
                   help="node whose parameters go into the summary (default policy_node)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    if args.seed < -1:
        p.error("--seed must be >= 0, or -1")
    if (args.timeout is not None and args.timeout <= 0) or args.wait < 0:
        p.error("--timeout must be > 0 and --wait >= 0")
    if args.base_timeout <= 0 or args.step_timeout <= 0:
        p.error("--base-timeout and --step-timeout must be > 0")
    return args


def episode_timeout(args: argparse.Namespace, step_limit: int) -> float:
    """Seconds to wait for an episode's result: --timeout, else base + per step x limit (a
    simulator that does not say its limit: 300 s, the old default)."""
    if args.timeout is not None:
        return float(args.timeout)
    if step_limit <= 0:
        return 300.0
    return args.base_timeout + args.step_timeout * step_limit


class Runner:
    def __init__(self, node: Node, args: argparse.Namespace) -> None:
        self.node, self.args = node, args
        self.results: dict[int, EpisodeResult] = {}
        self.forged = 0  # episode_result messages that the simulator's record contradicts
        # VOLATILE: the results of this run's episodes, not the history of earlier ones.
        node.create_subscription(EpisodeResult, ifc.EPISODE_RESULT, self._on_result,
                                 ifc.reader_qos(ifc.EPISODE_RESULT))
        self.reset = node.create_client(ResetEpisode, ifc.RESET_EPISODE)
        self.record = node.create_client(GetEpisodeResult, ifc.GET_EPISODE_RESULT)

    def _on_result(self, msg: EpisodeResult) -> None:
        self.results[int(msg.episode_id)] = msg

    def verified(self, eid: int, msg: EpisodeResult) -> dict[str, Any] | None:
        """The result of episode `eid` from the simulator's own record when `msg` (an
        episode_result message) agrees with it; None (counted, logged) when the simulator
        has no result of that episode yet: the message was not its."""
        claimed = convert.result_to_dict(msg)
        res = self.call(self.record, GetEpisodeResult.Request(episode_id=eid), 10.0)
        if res is None:
            self.log(f"run_episodes: no answer from get_episode_result for episode {eid}: "
                     "taking the episode_result message unchecked")
            return claimed
        if not res.found:
            self.forged += 1
            self.log(f"run_episodes: ignored an episode_result for episode {eid} "
                     f"({_describe(claimed)}) that the simulator did not send: "
                     f"{res.message}")
            return None
        record = convert.result_to_dict(res.result)
        if any(record[k] != claimed[k] for k in RESULT_FIELDS):
            self.forged += 1
            self.log(f"run_episodes: an episode_result for episode {eid} said "
                     f"{_describe(claimed)}, the simulator's record says {_describe(record)}: "
                     "taking the record")
        return record

    def log(self, text: str) -> None:
        print(text, flush=True)

    def spin_until(self, done: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            rclpy.spin_once(self.node, timeout_sec=min(left, 0.05))
        return True

    def wait_ready(self) -> str | None:
        a = self.args
        for client in (self.reset, self.record):
            if not client.wait_for_service(timeout_sec=a.wait):
                return (f"{client.srv_name} is not available after {a.wait:g} s (is sim_node "
                        "running?)")
        n = self.node
        if not self.spin_until(lambda: n.count_publishers(ifc.EPISODE_RESULT) > 0, a.wait):
            return f"nothing publishes episode_result after {a.wait:g} s"
        if a.wait_agent and not self.spin_until(
                lambda: n.count_subscribers(ifc.OBSERVATION) > 0
                and n.count_publishers(ifc.ACTION) > 0, a.wait):
            return (f"no agent (a node subscribed to observation and publishing action) after "
                    f"{a.wait:g} s (is policy_node running?)")
        return None

    def call(self, client: Any, request: Any, timeout: float) -> Any:
        future = client.call_async(request)
        if not self.spin_until(future.done, timeout):
            client.remove_pending_request(future)
            return None
        return future.result()

    def policy_parameters(self) -> dict[str, Any]:
        client = self.node.create_client(GetParameters, f"{self.args.policy_node}/get_parameters")
        try:
            if not client.wait_for_service(timeout_sec=2.0):
                return {}
            res = self.call(client, GetParameters.Request(names=list(POLICY_PARAMS)), 2.0)
            if res is None:
                return {}
            return {name: parameter_value_to_python(v)
                    for name, v in zip(POLICY_PARAMS, res.values) if v.type != 0}
        finally:
            self.node.destroy_client(client)

    def run_one(self, i: int) -> dict[str, Any]:
        a = self.args
        seed = a.seed + i if a.seed >= 0 else -1
        record: dict[str, Any] = {"index": i, "seed": seed}
        t0 = time.monotonic()
        res = self.call(self.reset, ResetEpisode.Request(tasks=list(a.tasks), seed=seed,
                                                         split=a.split), 30.0)
        if res is None:
            return {**record, "ok": False, "success": False, "reason": "reset timed out"}
        if not res.accepted:
            return {**record, "ok": False, "success": False,
                    "reason": f"reset refused: {res.message}"}
        eid = int(res.episode_id)
        record.update(episode_id=eid, started=res.message)
        timeout = episode_timeout(a, int(res.step_limit))
        deadline = time.monotonic() + timeout
        result = None
        while result is None:
            if not self.spin_until(lambda: eid in self.results, deadline - time.monotonic()):
                return {**record, "ok": False, "success": False,
                        "reason": f"no result within {timeout:g} s",
                        "wall_s": round(time.monotonic() - t0, 3)}
            result = self.verified(eid, self.results.pop(eid))
        wall = time.monotonic() - t0
        return {**record, "ok": result["reason"] in ("success", "step_limit"),
                "success": result["success"], "steps": result["steps"],
                "tasks": result["tasks"], "reason": result["reason"],
                "wall_s": round(wall, 3)}

    def run(self) -> tuple[int, dict[str, Any]]:
        problem = self.wait_ready()
        if problem is not None:
            self.log(f"run_episodes: {problem}")
            return 1, {"error": problem, "episodes": []}
        policy = self.policy_parameters()
        episodes = []
        for i in range(self.args.episodes):
            ep = self.run_one(i)
            episodes.append(ep)
            if ep.get("steps") is not None:
                self.log(f"episode {i + 1}/{self.args.episodes} (id {ep['episode_id']}, seed "
                         f"{ep['seed']}): {'SUCCESS' if ep['success'] else 'failure'} "
                         f"({ep['reason']}) in {ep['steps']} steps, tasks {ep['tasks']}, "
                         f"{ep['wall_s']:.2f} s")
            else:
                self.log(f"episode {i + 1}/{self.args.episodes}: {ep['reason']}")
        n_ok = sum(e["success"] for e in episodes)
        steps = sum(e.get("steps", 0) for e in episodes)
        wall = sum(e.get("wall_s", 0.0) for e in episodes)
        summary = {
            "episodes": episodes,
            "n_episodes": len(episodes),
            "n_success": n_ok,
            "success_rate": n_ok / len(episodes),
            "total_steps": steps,
            "steps_per_s": round(steps / wall, 1) if wall > 0 else None,
            "split": self.args.split, "tasks": list(self.args.tasks), "seed": self.args.seed,
            "policy": policy,
            "forged_results": self.forged,
            # Expert mode, and network mode with progress 'oracle', use the PRIVILEGED N.
            "privileged": policy.get("mode") == "expert"
                          or policy.get("progress_mode") == "oracle",
        }
        self.log(f"success {n_ok}/{len(episodes)} ({100.0 * n_ok / len(episodes):.1f}%), "
                 f"{steps} steps, {summary['steps_per_s']} steps/s"
                 + (f", policy {policy}" if policy else ""))
        rc = 0 if all(e["ok"] for e in episodes) else 1
        return rc, summary


def _describe(result: dict[str, Any]) -> str:
    return (f"{'SUCCESS' if result['success'] else 'failure'} ({result['reason']}) in "
            f"{result['steps']} steps, tasks {result['tasks']}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    args = parse_args(remove_ros_args(argv)[1:])
    rc = 1
    try:
        with rclpy.init(args=argv):
            node = rclpy.create_node(f"run_episodes_{os.getpid()}")
            rc, summary = Runner(node, args).run()
            if args.summary is not None:
                atomic_write_json(args.summary, summary)
                print(f"summary: {args.summary}", flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    return rc


if __name__ == "__main__":
    sys.exit(main())

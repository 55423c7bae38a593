"""``ros2 run case_agent run_episodes``: run episodes through the ROS nodes and report.

    ros2 run case_agent run_episodes --episodes 20 --seed 0 --summary runs/x.json

A ROS evaluation with seed S is the batch evaluation with seed S: episode i is the one-shot
episode of key (S, i) with a list of SIZES[i % len(SIZES)] skills (``--sizes``) from
``--split`` (craft_sim.oneshot.episode.evaluation_size; the defaults are those of
case_agent.evaluate.EvalConfig: sizes 2..8, the test split), which
``make_episodes(EvalConfig(seed=S, episodes=n))`` plays as its episode i (tested through
ROS in tests/test_ros_evaluation.py). For each episode it calls ``reset_episode`` with
that key, size and split (``--tasks``: that list with the key, of any split unless
``--split`` is given; ``--seed -1``: the simulator's next seed, index 0, not an
evaluation's episodes), waits for that episode's ``episode_result`` (by default for
``--base-timeout`` + ``--step-timeout`` x the episode's step limit), checks it against the
simulator's own record (``get_episode_result``: a result message from anyone else, e.g. a
replayed bag or a hand-written publisher, is counted, named and ignored), and prints one
line; then the overall success rate. ``--summary`` gets a JSON summary, written atomically
(a temporary file in the same folder, then a rename). The policy node's mode and progress
parameters go into the summary, so that a run that used the privileged N says so.

Evaluation at scale: with ``--pairs N`` (or ``--namespaces /a /b ...``) one run_episodes
drives N simulator + policy pairs at once, each under its namespace (``/pair0`` ...,
started from ``craft_sim.ros.system.pairs``): each pair takes the next episode as soon as
its last one has its result. Episode i has key (``--seed``, i) whichever pair plays it,
and the policy names its reference by the episode's key, so the per-episode results are
those of one pair (tested); the summary lists them in episode order with their namespace.

    ros2 run case_agent run_episodes --pairs 2 --episodes 700 --seed 0

A pair whose simulator (the publisher of its observations) or policy (the publisher of its
actions) has left the ROS graph for ``GONE_AFTER`` s ends its episode at once ("simulator
gone", "policy gone") and plays no more; the other pairs take the rest, and with no pair
left the episodes not played are recorded as such. Two publishers of one pair's
observations (a second simulator in its namespace, whose resets and episodes would mix
with the first's) or of its actions, and two servers of its reset_episode or
get_episode_result (rclpy takes the first of two answers: refused resets, invented
records), are refused before the first episode, and end the pair when they appear later.

Only the latest result message of each pair's running episode is kept (a flood at other
ids is counted, ``stray_results``, and dropped), and the record is also asked every
``RECORD_POLL`` s and at the timeout: a lost message is no timeout, a missing record is.
The policy's parameters are read again after the last episode (and changes watched on
/parameter_events): ``policy_changed`` in the summary, and a warning, when they changed.

Exit status: 0 when every episode ran to a result (successful or not), 1 when one was
refused or timed out or the simulator was not there, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from case_msgs.msg import EpisodeResult
from case_msgs.srv import GetEpisodeResult, ResetEpisode
from craft_sim.files import atomic_write_json, why_unwritable
from craft_sim.oneshot.episode import EVAL_SIZES, evaluation_size
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing import interface as ifc
from craft_sim.ros.plumbing.spin import stopped
from craft_sim.ros.system import pair_namespace
from craft_sim.oneshot.session import INT64_MAX, UINT32_MAX
from craft_sim.world.tasks import MAX_LIST_SIZE
from craft_sim.oneshot.split import TEST
from craft_sim.text import clipped
from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import qos_profile_parameter_events
from rclpy.utilities import remove_ros_args

POLICY_PARAMS = ("mode", "progress_mode", "k", "greedy", "checkpoint", "reference_seed",
                 "torch_threads")
BASE_TIMEOUT = 10.0  # seconds: reset, goal, reference
STEP_TIMEOUT = 0.25  # seconds per step of the limit (the ROS loop runs 200+ steps/s here)
# seconds a pair's simulator or policy may be missing from the graph before its episode is
# given up (the graph can lag a node's start or a restart by a moment)
GONE_AFTER = 3.0
MAX_PARAM_EVENTS = 50  # changes of a policy's parameters kept for the summary (per pair)
MAX_PARAM_ITEMS = 64  # items of an array parameter's value kept in the summary
# An episode's result is taken only from the simulator's own record (get_episode_result):
# asked up to VERIFY_TRIES times, VERIFY_TIMEOUT s each, and never taken unchecked.
VERIFY_TRIES, VERIFY_TIMEOUT = 3, 5.0
# Seconds of discovery before the simulators of a pair are counted, and before a new
# client's first call (the server must have matched its response reader by then).
DISCOVERY_SETTLE = 0.5
PARAM_TRIES = 3  # the policy's parameters: asked up to this many times, 2 s each
# While an episode runs its simulator's record is asked every RECORD_POLL s too: a result
# message can be lost (a reader queue of 10 overrun by a flood of others), the record not.
RECORD_POLL = 2.0
EARLY_RESULTS = 4  # result messages kept while a reset is answered (its id not known yet)
RESULT_FIELDS = ("episode_id", "success", "steps", "tasks", "reason")


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ros2 run case_agent run_episodes",
                                description="Run episodes through sim_node and report.")
    p.add_argument("--episodes", type=int, default=1, help="number of episodes (default 1)")
    p.add_argument("--split", default=None, choices=["", "train", "test"],
                   help="draw each episode's tasks from this split (default: test, as "
                        "batch evaluation; with --tasks: none, else the list must be of "
                        "it; '': sim_node's default split)")
    p.add_argument("--sizes", type=int, nargs="+", default=list(EVAL_SIZES), metavar="N",
                   help="episode i has a list of SIZES[i %% len(SIZES)] skills, as batch "
                        "evaluation's --sizes (default: "
                        f"{' '.join(map(str, EVAL_SIZES))}); 0: drawn by sim_node from its "
                        "min_tasks..max_tasks")
    p.add_argument("--tasks", nargs="+", default=[], metavar="SKILL",
                   help="the task list of every episode (instead of drawing one)")
    p.add_argument("--seed", type=int, default=-1,
                   help="episode i is the episode of key (SEED, i), batch evaluation's "
                        "episode i of seed SEED; -1: sim_node's next seeds, index 0, not "
                        "an evaluation's episodes (default)")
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
    where = p.add_mutually_exclusive_group()
    where.add_argument("--namespaces", nargs="+", metavar="NS",
                       help="play on the simulator + policy pairs under these namespaces "
                            "at once (default: the one in this node's namespace)")
    where.add_argument("--pairs", type=int, metavar="N",
                       help="play on N pairs under /pair0 ... /pair<N-1> (as "
                            "craft_sim.ros.system.pairs starts them)")
    args = p.parse_args(argv)
    if args.split is None:  # a given list is of whichever split it is, unless told
        args.split = "" if args.tasks else TEST
    if args.pairs is not None and args.pairs < 1:
        p.error(f"--pairs must be >= 1, got {args.pairs}")
    if args.namespaces is not None:
        bad = [ns for ns in args.namespaces
               if not ns.startswith("/") or (len(ns) > 1 and ns.endswith("/"))]
        if bad or len(set(args.namespaces)) != len(args.namespaces):
            p.error(f"--namespaces must be distinct absolute namespaces such as /pair0, got "
                    f"{args.namespaces}")
    if len(namespaces(args)) > 1 and args.seed == -1:
        p.error("several pairs need --seed >= 0: with -1 each simulator would play its own "
                "next seeds, the same ones on every pair")
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    if not -1 <= args.seed <= INT64_MAX:
        p.error(f"--seed must be in 0..{INT64_MAX} (an int64), or -1; got {args.seed}")
    if args.episodes - 1 > UINT32_MAX:
        p.error(f"--episodes must be at most {UINT32_MAX + 1} (episode i is index i, a "
                f"uint32); got {args.episodes}")
    if any(not 0 <= s <= MAX_LIST_SIZE for s in args.sizes):
        p.error(f"--sizes must be in 1..{MAX_LIST_SIZE} (0: drawn by sim_node), got "
                f"{args.sizes}")
    if (args.timeout is not None and args.timeout <= 0) or args.wait < 0:
        p.error("--timeout must be > 0 and --wait >= 0")
    if args.base_timeout <= 0 or args.step_timeout <= 0:
        p.error("--base-timeout and --step-timeout must be > 0")
    if (why := why_unwritable(args.summary)) is not None:  # before the episodes, not after
        p.error(f"--summary {why}")
    return args


def namespaces(args: argparse.Namespace) -> list[str]:
    """The pairs' namespaces ("": this node's own)."""
    if args.pairs is not None:
        return [pair_namespace(i) for i in range(args.pairs)]
    return list(args.namespaces) if args.namespaces else [""]


def episode_timeout(args: argparse.Namespace, step_limit: int) -> float:
    """Seconds to wait for an episode's result: --timeout, else base + per step x limit (a
    simulator that does not say its limit: 300 s, the old default)."""
    if args.timeout is not None:
        return float(args.timeout)
    if step_limit <= 0:
        return 300.0
    return args.base_timeout + args.step_timeout * step_limit


class Pair:
    """One simulator (with its policy) under a namespace: its clients, the results it
    publishes and the episode it is running (a small state machine that Runner.run advances
    without blocking, so that every pair runs at once)."""

    def __init__(self, node: Node, namespace: str) -> None:
        self.namespace = namespace
        # Only the running episode's latest result message is kept (a flood of messages at
        # other ids must not grow the runner: they are counted, `strays`, and dropped).
        self.pending: EpisodeResult | None = None
        self.early: deque[EpisodeResult] = deque(maxlen=EARLY_RESULTS)
        self.strays = 0
        # VOLATILE: the results of this run's episodes, not the history of earlier ones.
        node.create_subscription(EpisodeResult, _name(namespace, ifc.EPISODE_RESULT),
                                 self._on_result, ifc.reader_qos(ifc.EPISODE_RESULT))
        self.reset = node.create_client(ResetEpisode, _name(namespace, ifc.RESET_EPISODE),
                                        qos_profile=ifc.SERVICE_QOS)
        self.record = node.create_client(GetEpisodeResult,
                                         _name(namespace, ifc.GET_EPISODE_RESULT),
                                         qos_profile=ifc.SERVICE_QOS)
        self.episode: dict[str, Any] | None = None  # the one running here
        self.state = "idle"  # idle, resetting, running, verifying
        self.future: Any = None
        self.deadline = 0.0
        self.claimed: EpisodeResult | None = None  # the message the record is asked about
        self.poll_at = 0.0  # when the record is asked next without a message
        self.verify_deadline = 0.0
        self.verify_tries = 0
        self.observation = _name(namespace, ifc.OBSERVATION)
        self.action = _name(namespace, ifc.ACTION)
        self.seen = time.monotonic()  # when its simulator and policy were last in the graph
        self.gone: str | None = None  # why it plays no more

    def _on_result(self, msg: EpisodeResult) -> None:
        # A list longer than any simulator's cannot be a result: not kept (the message is
        # already deserialized by then, but it is never held).
        if len(msg.tasks) > MAX_LIST_SIZE:
            self.strays += 1
        elif self.state == "resetting":  # before the reset's answer: its id not known yet
            self.early.append(msg)
        elif (self.state in ("running", "verifying") and self.episode is not None
              and int(msg.episode_id) == self.episode["episode_id"]):
            self.pending = msg
        else:
            self.strays += 1


def _python_value(value: Any) -> Any:
    """A ParameterValue as the summary's JSON can hold it: a string naming its type where
    rclpy knows no such type, bytes as hex, a float that is not finite as its name
    ("nan", "inf"), a string cut to 1000 characters (anyone may publish on
    /parameter_events: a forged event must neither end the run nor make its summary
    unwritable, invalid JSON or huge)."""
    try:
        return _json_safe(parameter_value_to_python(value))
    except RuntimeError:
        return f"<a parameter value of unknown type {int(value.type)}>"


def _json_safe(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return clipped(bytes(value).hex())
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return clipped(value)
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value[:MAX_PARAM_ITEMS]]
    return value


def _name(namespace: str, name: str) -> str:
    """`name` (relative) under `namespace` ("" or "/x": the node's own namespace then)."""
    return f"{namespace.rstrip('/')}/{name}" if namespace else name


def episode_request(args: argparse.Namespace, i: int) -> ResetEpisode.Request:
    """The reset of episode i: key (--seed, i) (--seed -1: the simulator's next seed, index
    0), a list of --sizes[i % len] skills from --split, or --tasks; so with --seed S it is
    batch evaluation's episode i of seed S (make_episodes)."""
    seeded = args.seed >= 0
    return ResetEpisode.Request(
        tasks=list(args.tasks), seed=args.seed if seeded else -1, index=i if seeded else 0,
        size=0 if args.tasks else evaluation_size(args.sizes, i), split=args.split)


class Runner:
    """Plays --episodes over the pairs of --namespaces (one: this node's namespace): each
    pair takes the next episode as soon as its last one has its result, so N pairs run N
    episodes at once. Episode i has key (--seed, i) on whichever pair plays it."""

    def __init__(self, node: Node, args: argparse.Namespace) -> None:
        self.node, self.args = node, args
        self.forged = 0  # episode_result messages that the simulator's record contradicts
        self.pairs = [Pair(node, ns) for ns in namespaces(args)]
        # The policies' parameters are read before the first episode and after the last; a
        # change in between (even one set back) comes on /parameter_events, kept per node
        # from the first episode on (MAX_PARAM_EVENTS of them).
        self.watching = False
        self.param_events: dict[str, list[dict[str, Any]]] = {}
        self.param_clients: dict[str, Any] = {}  # per pair's namespace: policy_parameters
        node.create_subscription(ParameterEvent, "/parameter_events", self._on_params,
                                 qos_profile_parameter_events)

    def policy_name(self, namespace: str) -> str:
        """The fully qualified name of the policy node of the pair in `namespace`."""
        base = namespace or self.node.get_namespace()
        return f"{base.rstrip('/')}/{self.args.policy_node}"

    def _on_params(self, msg: ParameterEvent) -> None:
        if not self.watching:
            return
        if msg.node not in {self.policy_name(p.namespace) for p in self.pairs}:
            return
        kept = self.param_events.setdefault(msg.node, [])
        for param in msg.changed_parameters:
            if param.name in POLICY_PARAMS and len(kept) < MAX_PARAM_EVENTS:
                kept.append({"name": param.name, "value": _python_value(param.value)})

    def policy_changes(self, before: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The pairs whose policy parameters changed during the run (read again now, and
        the changes seen on /parameter_events), each with before, after and the changes;
        a warning for each."""
        changes = []
        for pair, old in zip(self.pairs, before):
            new = self.policy_parameters(pair.namespace)  # {}: gone, not known
            events = self.param_events.get(self.policy_name(pair.namespace), [])
            if (new and new != old) or events:
                changes.append({"namespace": pair.namespace, "before": old,
                                "after": new or None, "changes": events})
                diff = ", ".join(f"{k} {old.get(k)!r} -> {new.get(k)!r}"
                                 for k in sorted(set(old) | set(new))
                                 if new and old.get(k) != new.get(k))
                where = f" in {pair.namespace}" if pair.namespace else ""
                self.log(f"run_episodes: warning: the policy's parameters{where} changed "
                         f"during the run ({diff or 'set back by the end'}; changes "
                         f"{events}): its episodes did not all run with the summary's "
                         "'policy' (the parameters at the start)")
        return changes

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
        a, n = self.args, self.node
        for pair in self.pairs:
            where = f" in {pair.namespace}" if pair.namespace else ""
            for client in (pair.reset, pair.record):
                if not client.wait_for_service(timeout_sec=a.wait):
                    return (f"{client.srv_name} is not available after {a.wait:g} s (is "
                            f"sim_node running{where}?)")
            result = _name(pair.namespace, ifc.EPISODE_RESULT)
            if not self.spin_until(lambda: n.count_publishers(result) > 0, a.wait):
                return f"nothing publishes {result} after {a.wait:g} s"
            obs, action = pair.observation, pair.action
            if a.wait_agent and not self.spin_until(
                    lambda: n.count_subscribers(obs) > 0 and n.count_publishers(action) > 0,
                    a.wait):
                return (f"no agent (a node subscribed to {obs} and publishing {action}) after "
                        f"{a.wait:g} s (is policy_node running{where}?)")
        # Discovery shows the publishers of a topic one by one: a moment more before counting
        # the simulators (a second one found later still ends its pair: `missing`).
        self.spin_until(lambda: False, DISCOVERY_SETTLE)
        for pair in self.pairs:
            crowd = self.crowded(pair)
            if crowd is not None:
                return f"{crowd} (stop one, or give each its own namespace)"
        return None

    def crowded(self, pair: Pair) -> str | None:
        """What is wrong when more than one node publishes the pair's observations (a second
        simulator), serves its resets or records (rclpy takes the first of two answers: a
        second server's refusals or invented records would be taken for the simulator's)
        or, with an agent expected, publishes its actions (a second policy, a forger)."""
        n = self.node
        where = f" in {pair.namespace}" if pair.namespace else ""
        restarted = ("(or a restarted simulator whose crashed predecessor has not left the "
                     "graph yet: up to 5 s)")
        simulators = n.count_publishers(pair.observation)
        if simulators > 1:
            return (f"{simulators} nodes publish {pair.observation}: a second simulator{where} "
                    f"{restarted} would mix its resets and episodes with the first's")
        for client, what in ((pair.reset, "refused or invented resets"),
                             (pair.record, "invented records of results")):
            service = n.resolve_service_name(client.srv_name)  # "/craft/...", not relative
            servers = n.count_services(service)
            if servers > 1:
                return (f"{servers} servers of {service}: a second server{where} "
                        f"{restarted} would answer first with {what}, taken for the "
                        "simulator's")
        agents = n.count_publishers(pair.action) if self.args.wait_agent else 0
        if agents > 1:
            return (f"{agents} nodes publish {pair.action}: a second policy{where} (or any "
                    "other publisher of actions) would act in this pair's episodes")
        return None

    def call(self, client: Any, request: Any, timeout: float) -> Any:
        future = client.call_async(request)
        if not self.spin_until(future.done, timeout):
            client.remove_pending_request(future)
            return None
        return future.result()

    def policy_parameters(self, namespace: str = "") -> dict[str, Any]:
        """The POLICY_PARAMS the pair's policy answers (asked up to PARAM_TRIES times); {}
        when it does not. One client per pair, kept and given DISCOVERY_SETTLE before its
        first call: a new client's first answer is dropped if the server has not matched
        its reader yet (tests/test_ros_service_burst.py)."""
        client = self.param_clients.get(namespace)
        if client is None:
            service = _name(namespace, f"{self.args.policy_node}/get_parameters")
            client = self.param_clients[namespace] = self.node.create_client(
                GetParameters, service)
            if client.wait_for_service(timeout_sec=2.0):
                self.spin_until(lambda: False, DISCOVERY_SETTLE)
        for _ in range(PARAM_TRIES):
            if not client.service_is_ready():
                return {}
            res = self.call(client, GetParameters.Request(names=list(POLICY_PARAMS)), 2.0)
            if res is not None:
                return {name: _python_value(v)
                        for name, v in zip(POLICY_PARAMS, res.values) if v.type != 0}
        return {}

    # --- one pair's episode, step by step (never blocking) ------------------------------
    def start(self, pair: Pair, i: int) -> None:
        request = episode_request(self.args, i)
        # "index": the episode's place in this run (and, with a seed, its key's index).
        pair.episode = {"index": i, "seed": int(request.seed), "size": int(request.size),
                        "t0": time.monotonic()}
        if len(self.pairs) > 1:
            pair.episode["namespace"] = pair.namespace
        pair.future = pair.reset.call_async(request)
        pair.state, pair.deadline = "resetting", time.monotonic() + 30.0
        pair.seen = time.monotonic()

    def advance(self, pair: Pair) -> dict[str, Any] | None:
        """Move `pair` on when what it waits for came (or its deadline passed); its
        episode's record once that episode is over."""
        ep, now = pair.episode, time.monotonic()
        if pair.state == "resetting":
            if not pair.future.done():
                if now < pair.deadline:
                    return None
                pair.reset.remove_pending_request(pair.future)
                return self.finish(pair, {"ok": False, "success": False,
                                          "reason": "reset timed out"})
            if self.crowded(pair) is not None:  # an answer maybe not the simulator's
                return None  # `missing` gives the pair up
            res = pair.future.result()
            if not res.accepted:
                return self.finish(pair, {"ok": False, "success": False,
                                          "reason": f"reset refused: {res.message}"})
            ep.update(episode_id=int(res.episode_id), started=res.message)
            ep["timeout"] = episode_timeout(self.args, int(res.step_limit))
            pair.state, pair.deadline = "running", now + ep["timeout"]
            pair.poll_at = now + RECORD_POLL
            for msg in pair.early:  # a result taken before the reset's answer
                if int(msg.episode_id) == ep["episode_id"]:
                    pair.pending = msg
                else:
                    pair.strays += 1
            pair.early.clear()
        if pair.state == "running":
            # The record is asked when a message claims a result, every RECORD_POLL s (a
            # lost message), and at the deadline: only a missing record is a timeout.
            if pair.pending is None and now < pair.poll_at and now < pair.deadline:
                return None
            pair.verify_tries = 0
            self.ask_record(pair, now)
        if pair.state == "verifying":
            if not pair.future.done():
                if now < pair.verify_deadline:
                    return None
                pair.record.remove_pending_request(pair.future)
                if pair.verify_tries < VERIFY_TRIES:  # asked again: never taken unchecked
                    self.ask_record(pair, now)
                    return None
                if pair.claimed is None and now < pair.deadline:
                    pair.state, pair.poll_at = "running", now + RECORD_POLL  # a busy one
                    return None
                self.log(f"run_episodes: no answer from get_episode_result for episode "
                         f"{ep['episode_id']} after {VERIFY_TRIES} tries of "
                         f"{VERIFY_TIMEOUT:g} s: its result is not taken")
                return self.finish(pair, {
                    "ok": False, "success": False,
                    "reason": f"result not verified: no answer from get_episode_result "
                              f"({VERIFY_TRIES} tries)"})
            if self.crowded(pair) is not None:  # an answer maybe not the simulator's
                return None  # `missing` gives the pair up
            result = self.verified(ep["episode_id"], pair.claimed, pair.future.result())
            pair.claimed = None
            if result is None:  # no record yet: the episode runs on (or has timed out)
                if now >= pair.deadline:
                    return self.finish(pair, {
                        "ok": False, "success": False,
                        "reason": f"no result within {ep['timeout']:g} s"})
                pair.state, pair.poll_at = "running", now + RECORD_POLL
                return None
            if pair.pending is not None:  # one more claim came meanwhile: checked too
                self.verified(ep["episode_id"], pair.pending, pair.future.result())
            return self.finish(pair, {
                "ok": result["reason"] in ("success", "step_limit"),
                "success": result["success"], "steps": result["steps"],
                "tasks": result["tasks"], "reason": result["reason"]})
        return None

    def ask_record(self, pair: Pair, now: float) -> None:
        """Ask the simulator for its own record of the pair's episode (once more), about
        the latest result message of it if one came."""
        if pair.pending is not None:
            pair.claimed, pair.pending = pair.pending, None
        pair.future = pair.record.call_async(
            GetEpisodeResult.Request(episode_id=pair.episode["episode_id"]))
        pair.verify_tries += 1
        pair.state, pair.verify_deadline = "verifying", now + VERIFY_TIMEOUT

    def missing(self, pair: Pair) -> dict[str, Any] | None:
        """Give up `pair`'s episode (and the pair) once its simulator or policy has been
        gone from the graph for GONE_AFTER s: the outcome, or None while it is there."""
        n, now = self.node, time.monotonic()
        crowd = self.crowded(pair)  # one that discovery showed only after the first episode
        if crowd is not None:
            pair.gone = "crowded"
            self.log(f"run_episodes: {crowd}; this pair plays no more")
            if pair.state in ("resetting", "verifying"):
                client = pair.reset if pair.state == "resetting" else pair.record
                client.remove_pending_request(pair.future)
            return {"ok": False, "success": False, "reason": crowd.split(":")[0]}
        simulators = n.count_publishers(pair.observation)
        who = ("simulator" if simulators == 0 else
               "policy" if self.args.wait_agent and n.count_publishers(pair.action) == 0
               else None)
        if who is None:
            pair.seen = now
            return None
        if now - pair.seen < GONE_AFTER:
            return None
        topic = pair.observation if who == "simulator" else pair.action
        pair.gone = f"{who} gone"
        if pair.state in ("resetting", "verifying"):  # no answer will come
            client = pair.reset if pair.state == "resetting" else pair.record
            client.remove_pending_request(pair.future)
        where = f" in {pair.namespace}" if pair.namespace else ""
        self.log(f"run_episodes: the {who}{where} has left the graph (nothing has published "
                 f"{topic} for {GONE_AFTER:g} s): its episode is given up, it plays no more")
        return {"ok": False, "success": False,
                "reason": f"{who} gone (nothing published {topic} for {GONE_AFTER:g} s)"}

    def finish(self, pair: Pair, outcome: dict[str, Any]) -> dict[str, Any]:
        ep = pair.episode
        t0 = ep.pop("t0")
        ep.pop("timeout", None)
        ep.update(outcome)
        if "steps" in outcome or "episode_id" in ep:
            ep["wall_s"] = round(time.monotonic() - t0, 3)
        pair.episode, pair.state, pair.future, pair.claimed = None, "idle", None, None
        return ep

    def verified(self, eid: int, msg: EpisodeResult | None,
                 res: GetEpisodeResult.Response) -> dict[str, Any] | None:
        """The result of episode `eid` from the simulator's own record `res` (`msg`, the
        episode_result message that claimed it, if any, is counted and logged when it
        disagrees); None when the simulator has no result of that episode yet (a message
        that claimed one was not its: counted, logged)."""
        if msg is None:
            return convert.result_to_dict(res.result) if res.found else None
        claimed = convert.result_to_dict(msg)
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

    def play(self) -> list[dict[str, Any]]:
        """Every episode, spread over the pairs; the records in episode order."""
        n = self.args.episodes
        todo, done = deque(range(n)), {}
        t0 = time.monotonic()
        while len(done) < n:
            live = [pair for pair in self.pairs if pair.gone is None]
            if not live:  # every pair is gone: the rest cannot be played
                for i in todo:
                    done[i] = {"index": i, "ok": False, "success": False,
                               "reason": "not played: no simulator and policy pair left"}
                    self.report(done[i], len(done))
                break
            for pair in live:
                if pair.state == "idle" and todo:
                    self.start(pair, todo.popleft())
                ep = self.advance(pair)
                if ep is None and pair.state != "idle":
                    outcome = self.missing(pair)
                    ep = self.finish(pair, outcome) if outcome is not None else None
                if ep is not None:
                    done[ep["index"]] = ep
                    self.report(ep, len(done))
                    if pair.state == "idle" and todo and pair.gone is None:
                        self.start(pair, todo.popleft())
            rclpy.spin_once(self.node, timeout_sec=0.05)
        self.wall_s = time.monotonic() - t0
        return [done[i] for i in range(n)]

    def report(self, ep: dict[str, Any], finished: int) -> None:
        n = self.args.episodes
        where = f" on {ep['namespace']}" if "namespace" in ep else ""
        if ep.get("steps") is not None:
            key = (f"key ({ep['seed']}, {ep['index']})" if ep["seed"] >= 0
                   else "the simulator's seed")
            self.log(f"episode {ep['index'] + 1}/{n} (id {ep['episode_id']}{where}, "
                     f"{key}): {'SUCCESS' if ep['success'] else 'failure'} "
                     f"({ep['reason']}) in {ep['steps']} steps, tasks {ep['tasks']}, "
                     f"{ep['wall_s']:.2f} s ({finished}/{n} done)")
        else:
            self.log(f"episode {ep['index'] + 1}/{n}{where}: {ep['reason']}")

    def run(self) -> tuple[int, dict[str, Any]]:
        problem = self.wait_ready()
        if problem is not None:
            self.log(f"run_episodes: {problem}")
            return 1, {"error": problem, "episodes": []}
        pair_policies = [self.policy_parameters(p.namespace) for p in self.pairs]
        policy = pair_policies[0]
        if any(other != policy for other in pair_policies[1:]):
            self.log(f"run_episodes: warning: the pairs' policies differ: {pair_policies}")
        self.watching = True
        episodes = self.play()
        changed = self.policy_changes(pair_policies)
        n_ok = sum(e["success"] for e in episodes)
        steps = sum(e.get("steps", 0) for e in episodes)
        summary = {
            "episodes": episodes,
            "n_episodes": len(episodes),
            "n_success": n_ok,
            "success_rate": n_ok / len(episodes),
            "total_steps": steps,
            # Pairs run at once: the steps over the run's wall time (resets, goals and
            # references included), all pairs together.
            "steps_per_s": round(steps / self.wall_s, 1) if self.wall_s > 0 else None,
            "wall_s": round(self.wall_s, 3),
            "namespaces": [p.namespace for p in self.pairs],
            "split": self.args.split, "tasks": list(self.args.tasks), "seed": self.args.seed,
            "sizes": [] if self.args.tasks else list(self.args.sizes),
            "policy": policy,
            # Pairs whose policy parameters changed during the run: before, after, changes.
            "policy_changed": changed,
            "forged_results": self.forged,
            # Result messages not of a running episode (other ids, absurd lists): dropped.
            "stray_results": sum(p.strays for p in self.pairs),
            # Expert mode, and network mode with progress 'oracle', use the PRIVILEGED N.
            "privileged": any(p.get("mode") == "expert" or p.get("progress_mode") == "oracle"
                              for p in pair_policies + [c["after"] or {} for c in changed]),
        }
        if len(self.pairs) > 1:
            summary["pair_policies"] = pair_policies
        self.log(f"success {n_ok}/{len(episodes)} ({100.0 * n_ok / len(episodes):.1f}%), "
                 f"{steps} steps, {summary['steps_per_s']} steps/s"
                 + (f" over {len(self.pairs)} pairs" if len(self.pairs) > 1 else "")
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
    context = rclpy.utilities.get_default_context()  # the one rclpy.init() initializes
    try:
        with rclpy.init(args=argv):
            try:
                node = rclpy.create_node(f"run_episodes_{os.getpid()}")
                rc, summary = Runner(node, args).run()
                if args.summary is not None:
                    atomic_write_json(args.summary, summary)
                    print(f"summary: {args.summary}", flush=True)
            except (Exception, KeyboardInterrupt) as e:
                # Ctrl-C: leave rclpy.init() only once rclpy has shut the context down
                if stopped(e, context):
                    return 130
                raise
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    return rc


if __name__ == "__main__":
    sys.exit(main())

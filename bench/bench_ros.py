"""End-to-end steps per second and step latency through ROS 2 (sim -> policy -> sim), and
the same policy on the same episodes in one process.

For each policy (``expert``: policy_node's privileged planner; ``network``: the CASE agent,
progress ``latent``, greedy), three fresh processes are started with ``ros2 run``
(reference_server, sim_node, policy_node: one pair of craft_sim.ros.system.pairs, under
/pair0) and ``ros2 run case_agent run_episodes`` plays --episodes episodes (keys
(--seed, 0), (--seed, 1), ...: batch evaluation's episodes of that seed, from --split).
With ``--pairs N`` the same episodes are then played again on 2, ..., N pairs (each its
own three processes under /pair0, /pair1, ...) by one ``run_episodes --pairs n``, which
spreads them over the pairs; the report gives their aggregate steps/s and whether every
episode's result is the one of 1 pair. A probe node in this process subscribes
to ``craft/observation`` and ``craft/action`` and measures:

- **step latency**: for every step t, the time from the simulator's stamp on observation
  t (``header.stamp``, taken just before sim_node publishes craft/state and the
  observation) to the arrival of the action for step t at the probe. The probe gets the
  action at about the time sim_node does (the same publisher, one more subscriber), so this
  is the simulator's wait for its answer: delivery to the policy, the policy's work (its
  waypoint from the reference it holds, the expert plan or the network's forward pass; no
  service call), delivery back. All processes
  share the system clock. Also given: the policy's own stamp on the action minus the
  observation stamp (without the way back). Step 0 is given apart (p50, p99), with the
  steps after it: sim_node holds observation 0 until the policy says it has the episode's
  reference (``craft/agent_ready``), so step 0 should take as long as the others;
- **ROS loop steps/s**: the steps of all episodes over the sum of their durations
  (stamp of the last observation minus stamp of observation 0): actions taken per second
  while an episode runs, the sim -> policy -> sim cycle;
- **run steps/s**: run_episodes' own figure (steps over the wall time of the run, resets,
  goals and references included; with several pairs: all pairs together).

In-process: the same episodes (the core SimSession with the simulator's settings and
seeds, so the same maps; the network agent gets the reference the server served, made
again by ``craft_sim.oneshot.session.make_reference``) played by the same policy class the node
uses (``case_agent.expert_policy.ExpertPolicy`` from the state dict, or
case_agent.network_policy.NetworkPolicy), timed over the stepping loop only (resets and
references left out), the 33x30 observation rendered each step; then the ratio ROS / in-process.

Network checkpoint: --checkpoint, else case_agent/checkpoints/default.pt if it exists, else
a random-weights model of the default size (ModelConfig(), torch seed 0), which the report
names. The policy node uses torch_threads 1, and so does the in-process agent.

    source scripts/ros_env.sh
    python bench/bench_ros.py [--policies expert network] [--episodes-expert 40]
                              [--episodes-network 10] [--seed 0] [--split test]
                              [--checkpoint PATH] [--pairs 2] [--out runs/bench_ros.json]
                              [--node-executor policy_node=lean]

A table goes to stderr; JSON to stdout (and to --out FILE).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench_output import emit
from craft_sim.ros import system
from ros_procs import ROOT, SpinningNode, load_average, own_domain_id, ros2

DEFAULT_CHECKPOINT = ROOT / "case_agent" / "checkpoints" / "default.pt"
TARGET_STEPS_PER_S = 400.0  # one pair (issue 11)
TARGET_P99_MS = 5.0  # from step 0 on
REFERENCE_SEED = 0  # policy_node's default: episode (s, i) gets the reference of (0 + s, i)
K = 4


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    a = np.asarray(values)
    return {"p50_ms": round(float(np.percentile(a, 50)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3),
            "max_ms": round(float(a.max()), 3), "n": int(a.size)}


def make_checkpoint(given: str | None, tmp: Path) -> tuple[Path, str]:
    if given:
        return Path(given), f"given: {given}"
    if DEFAULT_CHECKPOINT.is_file():
        return DEFAULT_CHECKPOINT, f"default: {DEFAULT_CHECKPOINT.relative_to(ROOT)}"
    from case_agent.checkpoint import save_checkpoint
    from case_agent.model import ModelConfig, seeded_model

    path = tmp / "random_default_size.pt"
    model = seeded_model(ModelConfig(), 0)
    save_checkpoint(path, model, train_config={"k": K})
    return path, ("random weights, ModelConfig() (case_ci_l, embed 256, hidden 256), torch "
                  "seed 0: case_agent/checkpoints/default.pt does not exist")


# --- through ROS ---------------------------------------------------------------------------
def run_ros(policy: str, args: argparse.Namespace, checkpoint: Path | None,
            tmp: Path, pairs: int = 1) -> dict[str, Any]:
    """The episodes through ROS on `pairs` simulator + policy pairs (system.pairs: each
    with its reference server, under /pair0 ...), driven by one run_episodes."""
    from case_msgs.msg import Action, Observation
    from case_msgs.srv import GetReference, ResetEpisode
    from craft_sim.ros.plumbing import interface as ifc
    from craft_sim.ros.plumbing.spin import EXECUTOR_ENV
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    logs = tmp / f"logs_{policy}_{pairs}"
    logs.mkdir()
    params: dict[str, Any] = {"mode": policy, "k": K}
    if policy == "network":
        params.update(checkpoint=checkpoint, progress_mode="latent", greedy=True,
                      torch_threads=1)
    namespaces = [system.pair_namespace(i) for i in range(pairs)]
    # --no-ready-wait: the step-0 handshake off (the code before it, for a before/after).
    sim = {"agent_ready_timeout": 0.0} if args.no_ready_wait else {}
    specs = system.pairs(pairs, policy_node=params, sim_node=sim)
    # --node-executor NODE=KIND: CRAFT_ROS_EXECUTOR for that node alone (the others keep the
    # environment's), so that one node's executor can be tried without changing defaults.
    kinds = dict(item.split("=", 1) for item in args.node_executor)
    procs: dict[str, Any] = {}
    try:
        for spec in specs:
            env = dict(os.environ)
            if spec.executable in kinds:
                env[EXECUTOR_ENV] = kinds[spec.executable]
            procs.update(system.start([spec], logs, env))
    except BaseException:
        system.stop(procs)
        raise
    probe = SpinningNode(f"bench_probe_{os.getpid()}")
    # (namespace, episode id, step) -> stamp of the observation; -> (arrival, stamp) of
    # the action.
    obs: dict[tuple[str, int, int], int] = {}
    acts: dict[tuple[str, int, int], tuple[int, int]] = {}
    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10_000,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)

    def on_obs(ns: str, msg: Observation) -> None:
        obs[(ns, int(msg.episode_id), int(msg.step))] = stamp_ns(msg.header.stamp)

    def on_action(ns: str, msg: Action) -> None:
        acts[(ns, int(msg.episode_id), int(msg.step))] = (time.time_ns(),
                                                          stamp_ns(msg.header.stamp))

    node = probe.node
    for ns in namespaces:
        node.create_subscription(Observation, f"{ns}/{ifc.OBSERVATION}",
                                 lambda m, ns=ns: on_obs(ns, m), deep)
        node.create_subscription(Action, f"{ns}/{ifc.ACTION}",
                                 lambda m, ns=ns: on_action(ns, m), deep)
    try:
        t_start = time.monotonic()
        for ns in namespaces:
            for srv, name in ((ResetEpisode, ifc.RESET_EPISODE),
                              (GetReference, ifc.GET_REFERENCE)):
                cli = node.create_client(srv, f"{ns}/{name}")
                if not cli.wait_for_service(timeout_sec=60):
                    raise RuntimeError(f"{ns}/{name} not available: "
                                       + procs[f"{ns[1:]}_sim_node"].log()[-2000:])
            policy_proc = procs[f"{ns[1:]}_policy_node"]
            deadline = time.monotonic() + 60
            while (node.count_publishers(f"{ns}/{ifc.ACTION}") < 1
                   or node.count_subscribers(f"{ns}/{ifc.OBSERVATION}") < 2):
                if time.monotonic() > deadline or not policy_proc.alive():
                    raise RuntimeError(f"{ns} policy_node not up: "
                                       + policy_proc.log()[-2000:])
                time.sleep(0.05)
        time.sleep(0.5)  # let the publishers match the probe
        startup_s = time.monotonic() - t_start
        summary_path = tmp / f"summary_{policy}_{pairs}.json"
        n = args.episodes_expert if policy == "expert" else args.episodes_network
        cmd = [ros2(), "run", "case_agent", "run_episodes", "--episodes", str(n), "--seed",
               str(args.seed), "--split", args.split, "--summary", str(summary_path),
               "--pairs", str(pairs)]
        t0 = time.monotonic()
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
        wall = time.monotonic() - t0
        if run.returncode != 0:
            raise RuntimeError(f"run_episodes failed ({run.returncode}): "
                               f"{run.stdout[-2000:]}{run.stderr[-2000:]}")
        summary = json.loads(summary_path.read_text())
        time.sleep(0.3)  # the last actions on their way to the probe
    finally:
        probe.close()
        codes = system.stop(procs)
    latency, later, first, policy_side, missing = [], [], [], [], 0
    loop_steps, loop_ns = 0, 0
    for ep in summary["episodes"]:
        ns = ep.get("namespace", namespaces[0])
        eid, steps = ep["episode_id"], ep["steps"]
        for t in range(steps):
            if (ns, eid, t) not in obs or (ns, eid, t) not in acts:
                missing += 1
                continue
            recv, act_stamp = acts[(ns, eid, t)]
            latency.append((recv - obs[(ns, eid, t)]) / 1e6)
            (first if t == 0 else later).append(latency[-1])
            policy_side.append((act_stamp - obs[(ns, eid, t)]) / 1e6)
        if (ns, eid, 0) in obs and (ns, eid, steps) in obs:
            loop_steps += steps
            loop_ns += obs[(ns, eid, steps)] - obs[(ns, eid, 0)]
    return {
        "pairs": pairs,
        "episodes": summary["n_episodes"], "successes": summary["n_success"],
        "steps": summary["total_steps"],
        "seeds_tasks_steps": [(e["seed"], e["tasks"], e["steps"], e["success"])
                              for e in summary["episodes"]],
        "episode_ids": [e["episode_id"] for e in summary["episodes"]],
        # Per pair: while an episode runs (summed over the pairs' episodes).
        "loop_steps_per_s": round(loop_steps / (loop_ns / 1e9), 1) if loop_ns else None,
        # All pairs together: run_episodes' steps over its wall time.
        "run_steps_per_s": summary["steps_per_s"],
        "run_wall_s": round(wall, 2), "startup_s": round(startup_s, 2),
        "latency": percentiles(latency), "policy_side_latency": percentiles(policy_side),
        # Step 0 apart: sim_node holds observation 0 until the policy has the episode's
        # reference (craft/agent_ready), so its latency should be that of the others.
        "latency_step_0": percentiles(first), "latency_steps_1_on": percentiles(later),
        "steps_not_seen_by_probe": missing, "policy_parameters": summary["policy"],
        "exit_codes": codes, "command": " ".join(cmd),
        # What each node logged at start (CRAFT_ROS_EXECUTOR reaches them through the
        # environment the processes inherit).
        "executors": {label: next((ln.split("executor: ", 1)[1].split()[0]
                                   for ln in p.log().splitlines() if "executor: " in ln),
                                  None) for label, p in procs.items()},
    }


# --- in-process ----------------------------------------------------------------------------
def run_in_process(policy: str, ros: dict[str, Any], checkpoint: Path | None,
                   split: str) -> dict[str, Any]:
    from craft_sim.oneshot.session import EpisodeSettings, SimSession, make_reference

    if policy == "network":
        import torch
        from case_agent.network_policy import NetworkPolicy

        torch.set_num_threads(1)
        agent = NetworkPolicy.from_checkpoint(checkpoint, k=K, progress="latent", greedy=True)
    else:
        from case_agent.expert_policy import ExpertPolicy

        expert = ExpertPolicy(K)
    session = SimSession(EpisodeSettings())  # sim_node's defaults
    loop_s, steps_all, per_step, same = 0.0, 0, [], True
    for i, ((seed, tasks, ros_steps, _), eid) in enumerate(zip(ros["seeds_tasks_steps"],
                                                                ros["episode_ids"])):
        # Episode i of the run: key (seed, i) (run_episodes --seed), the list it played.
        start = session.reset(tasks=tasks, seed=seed, index=i, split=split)
        assert list(start.tasks) == list(tasks), (start.tasks, tasks)
        if policy == "network":
            ref = make_reference(start.tasks, REFERENCE_SEED + start.seed, 0,
                                 index=start.index)
            agent.prepare(start.goal_image[None], [ref.frames], np.array([start.expert_length]))
            agent.start(start.obs[None])
        else:
            expert.begin([start.episode], start.obs[None])
        o, t = start.obs, 0
        t0 = time.perf_counter()
        while session.active:
            s0 = time.perf_counter()
            if policy == "network":
                a = int(agent.act(o[None], t)[0][0])
            else:
                a = int(expert.act(o[None], t, states=[session.state()])[0][0])
            o = session.step(a).obs
            per_step.append((time.perf_counter() - s0) * 1e3)
            t += 1
        loop_s += time.perf_counter() - t0
        steps_all += t
        same &= t == ros_steps
    return {"steps": steps_all, "loop_steps_per_s": round(steps_all / loop_s, 1),
            "step_time": percentiles(per_step), "same_steps_as_ros": bool(same)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policies", nargs="+", default=["expert", "network"],
                   choices=["expert", "network"])
    p.add_argument("--episodes-expert", type=int, default=40)
    p.add_argument("--episodes-network", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="test", choices=["", "train", "test"])
    p.add_argument("--checkpoint", help="network checkpoint (default: default.pt, else "
                                        "random weights)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per run_episodes")
    p.add_argument("--node-executor", nargs="*", default=[], metavar="NODE=KIND",
                   help="CRAFT_ROS_EXECUTOR for one node only, e.g. policy_node=lean "
                   "(the others: the environment's, else their defaults)")
    p.add_argument("--pairs", type=int, default=1, metavar="N",
                   help="also run the same episodes on 2 .. N simulator + policy pairs "
                        "(one run_episodes --pairs n each) and report their aggregate "
                        "steps/s (default 1)")
    p.add_argument("--no-ready-wait", action="store_true",
                   help="sim_node agent_ready_timeout 0: observation 0 is not held for the "
                        "policy's agent_ready (step 0 as before the handshake)")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    if args.pairs < 1:
        p.error(f"--pairs must be >= 1, got {args.pairs}")
    if any("=" not in item for item in args.node_executor):
        p.error(f"--node-executor takes NODE=KIND, got {args.node_executor}")
    domain = own_domain_id()
    report: dict[str, Any] = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor(),
                    "python": platform.python_version(), "ros_domain_id": domain,
                    "load_average_at_start": load_average()},
        "targets": {"ros_steps_per_s": TARGET_STEPS_PER_S, "p99_latency_ms": TARGET_P99_MS},
        "results": {},
    }
    with tempfile.TemporaryDirectory(prefix="bench_ros_") as d:
        tmp = Path(d)
        checkpoint = None
        if "network" in args.policies:
            checkpoint, report["checkpoint"] = make_checkpoint(args.checkpoint, tmp)
        for policy in args.policies:
            ros = run_ros(policy, args, checkpoint, tmp)
            local = run_in_process(policy, ros, checkpoint, args.split)
            ratio = (round(ros["loop_steps_per_s"] / local["loop_steps_per_s"], 3)
                     if ros["loop_steps_per_s"] else None)
            report["results"][policy] = {"ros": ros, "in_process": local,
                                         "ratio_ros_to_in_process": ratio,
                                         "load_average_after": load_average()}
            for n in range(2, args.pairs + 1):
                more = run_ros(policy, args, checkpoint, tmp, pairs=n)
                # The same episodes, whichever pair played each: the same results.
                more["same_results_as_1_pair"] = (more["seeds_tasks_steps"]
                                                  == ros["seeds_tasks_steps"])
                more["load_average_after"] = load_average()
                report["results"][policy].setdefault("more_pairs", {})[str(n)] = more
    report["machine"]["load_average_at_end"] = load_average()
    lines = ["| policy | pairs | ROS loop steps/s (per pair) | run steps/s (all pairs) | "
             "p50 ms | p99 ms | p99 ms t>=1 | step 0 p50 / p99 ms | in-process steps/s | "
             "ratio | episodes (success) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for policy, r in report["results"].items():
        runs = [(r["ros"], r)] + [(m, None) for m in r.get("more_pairs", {}).values()]
        for ros, first in runs:
            lat, s0 = ros["latency"], ros["latency_step_0"]
            same = "" if first else (", same results as 1 pair" if
                                     ros["same_results_as_1_pair"] else ", RESULTS DIFFER")
            lines.append(
                f"| {policy} | {ros['pairs']} | {ros['loop_steps_per_s']} | "
                f"{ros['run_steps_per_s']} | {lat['p50_ms']} | {lat['p99_ms']} | "
                f"{ros['latency_steps_1_on']['p99_ms']} | {s0['p50_ms']} / {s0['p99_ms']} | "
                + (f"{first['in_process']['loop_steps_per_s']} | "
                   f"{first['ratio_ros_to_in_process']} | " if first else " | | ")
                + f"{ros['episodes']} ({ros['successes']}), {ros['steps']} steps{same} |")
    print("\n".join(lines), file=sys.stderr)
    print(f"load average: start {report['machine']['load_average_at_start']}, end "
          f"{report['machine']['load_average_at_end']}", file=sys.stderr)
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

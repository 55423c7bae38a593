"""End-to-end steps per second and step latency through ROS 2 (sim -> policy -> sim), and
the same policy on the same episodes in one process.

For each policy (``expert``: policy_node's privileged planner; ``network``: the CASE agent,
progress ``latent``, greedy), three fresh processes are started with ``ros2 run``
(reference_server, sim_node, policy_node: the nodes of craft_sim.ros.system) and
``ros2 run case_agent run_episodes`` plays --episodes episodes (seeds --seed, --seed + 1,
...; tasks sampled by the simulator from --split). A probe node in this process subscribes
to ``craft/observation`` and ``craft/action`` and measures:

- **step latency**: for every step t, the time from the simulator's stamp on observation
  t (``header.stamp``, taken just before sim_node publishes craft/state and the
  observation) to the arrival of the action for step t at the probe. The probe gets the
  action at about the time sim_node does (the same publisher, one more subscriber), so this
  is the simulator's wait for its answer: delivery to the policy, the policy's work (its
  waypoint from the reference it holds, the expert plan or the network's forward pass; no
  service call), delivery back. All processes
  share the system clock. Also given: the policy's own stamp on the action minus the
  observation stamp (without the way back);
  The latency of step 0 includes the policy's wait for the episode's reference
  (get_reference), so it is given apart too, with the steps after it;
- **ROS loop steps/s**: the steps of all episodes over the sum of their durations
  (stamp of the last observation minus stamp of observation 0): actions taken per second
  while an episode runs, the sim -> policy -> sim cycle;
- **run steps/s**: run_episodes' own figure (steps over the wall time of the episodes,
  resets, goals and references included).

In-process: the same episodes (the core SimSession with the simulator's settings and
seeds, so the same maps; the network agent gets the reference the server served, made
again by ``craft_sim.session.make_reference``) played by the same controller class the
node uses (``case_agent.controllers``: ExpertController from the state dict, or
case_agent.agent.Agent), timed over the stepping loop only (resets and references left
out), the 33x30 observation rendered each step; then the ratio ROS / in-process.

Network checkpoint: --checkpoint, else case_agent/checkpoints/default.pt if it exists, else
a random-weights model of the default size (ModelConfig(), torch seed 0), which the report
names. The policy node uses torch_threads 1, and so does the in-process agent.

    source scripts/ros_env.sh
    python bench/bench_ros.py [--policies expert network] [--episodes-expert 40]
                              [--episodes-network 10] [--seed 0] [--split test]
                              [--checkpoint PATH] [--out runs/bench_ros.json]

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

from craft_sim.files import atomic_write_bytes
from craft_sim.ros import system
from ros_procs import ROOT, SpinningNode, load_average, own_domain_id, ros2

DEFAULT_CHECKPOINT = ROOT / "case_agent" / "checkpoints" / "default.pt"
TARGET_STEPS_PER_S = 200.0
TARGET_P99_MS = 10.0
REFERENCE_SEED = 0  # policy_node's default: episode e gets reference seed 0 + e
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
    import torch
    from case_agent.checkpoint import save_checkpoint
    from case_agent.model import CaseModel, ModelConfig

    path = tmp / "random_default_size.pt"
    with torch.random.fork_rng(devices=[]):  # seeded weights, the global state untouched
        torch.manual_seed(0)
        model = CaseModel(ModelConfig())
    save_checkpoint(path, model, train_config={"k": K})
    return path, ("random weights, ModelConfig() (case_ci_l, embed 256, hidden 256), torch "
                  "seed 0: case_agent/checkpoints/default.pt does not exist")


# --- through ROS ---------------------------------------------------------------------------
def run_ros(policy: str, args: argparse.Namespace, checkpoint: Path | None,
            tmp: Path) -> dict[str, Any]:
    from case_msgs.msg import Action, Observation
    from case_msgs.srv import GetReference, GetWaypoint, ResetEpisode
    from craft_sim.ros import interface as ifc
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    logs = tmp / f"logs_{policy}"
    logs.mkdir()
    params: dict[str, Any] = {"mode": policy, "k": K}
    if policy == "network":
        params.update(checkpoint=checkpoint, progress_mode="latent", greedy=True,
                      torch_threads=1)
    procs = [system.node("reference_server").start(logs), system.node("sim_node").start(logs),
             system.node("policy_node", **params).start(logs)]
    probe = SpinningNode(f"bench_probe_{os.getpid()}")
    obs: dict[tuple[int, int], int] = {}
    acts: dict[tuple[int, int], tuple[int, int]] = {}
    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10_000,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)

    def on_obs(msg: Observation) -> None:
        obs[(int(msg.episode_id), int(msg.step))] = stamp_ns(msg.header.stamp)

    def on_action(msg: Action) -> None:
        acts[(int(msg.episode_id), int(msg.step))] = (time.time_ns(),
                                                      stamp_ns(msg.header.stamp))

    node = probe.node
    node.create_subscription(Observation, ifc.OBSERVATION, on_obs, deep)
    node.create_subscription(Action, ifc.ACTION, on_action, deep)
    try:
        t_start = time.monotonic()
        for srv, name in ((ResetEpisode, ifc.RESET_EPISODE), (GetReference, ifc.GET_REFERENCE),
                          (GetWaypoint, ifc.GET_WAYPOINT)):
            cli = node.create_client(srv, name)
            if not cli.wait_for_service(timeout_sec=60):
                raise RuntimeError(f"{name} not available: " + procs[1].log()[-2000:])
        deadline = time.monotonic() + 60
        while (node.count_publishers(ifc.ACTION) < 1
               or node.count_subscribers(ifc.OBSERVATION) < 2):
            if time.monotonic() > deadline or not procs[2].alive():
                raise RuntimeError("policy_node not up: " + procs[2].log()[-2000:])
            time.sleep(0.05)
        time.sleep(0.5)  # let the publishers match the probe
        startup_s = time.monotonic() - t_start
        summary_path = tmp / f"summary_{policy}.json"
        n = args.episodes_expert if policy == "expert" else args.episodes_network
        cmd = [ros2(), "run", "case_agent", "run_episodes", "--episodes", str(n), "--seed",
               str(args.seed), "--split", args.split, "--summary", str(summary_path)]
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
        codes = [p.stop() for p in procs]
    latency, later, first, policy_side, missing = [], [], [], [], 0
    loop_steps, loop_ns = 0, 0
    for ep in summary["episodes"]:
        eid, steps = ep["episode_id"], ep["steps"]
        for t in range(steps):
            if (eid, t) not in obs or (eid, t) not in acts:
                missing += 1
                continue
            recv, act_stamp = acts[(eid, t)]
            latency.append((recv - obs[(eid, t)]) / 1e6)
            (first if t == 0 else later).append(latency[-1])
            policy_side.append((act_stamp - obs[(eid, t)]) / 1e6)
        if (eid, 0) in obs and (eid, steps) in obs:
            loop_steps += steps
            loop_ns += obs[(eid, steps)] - obs[(eid, 0)]
    return {
        "episodes": summary["n_episodes"], "successes": summary["n_success"],
        "steps": summary["total_steps"],
        "seeds_tasks_steps": [(e["seed"], e["tasks"], e["steps"], e["success"])
                              for e in summary["episodes"]],
        "episode_ids": [e["episode_id"] for e in summary["episodes"]],
        "loop_steps_per_s": round(loop_steps / (loop_ns / 1e9), 1) if loop_ns else None,
        "run_steps_per_s": summary["steps_per_s"],
        "run_wall_s": round(wall, 2), "startup_s": round(startup_s, 2),
        "latency": percentiles(latency), "policy_side_latency": percentiles(policy_side),
        # Step 0 also waits for the episode's reference (get_reference: the server makes
        # an expert demo of the task list), the steps after it do not.
        "latency_step_0": percentiles(first), "latency_steps_1_on": percentiles(later),
        "steps_not_seen_by_probe": missing, "policy_parameters": summary["policy"],
        "exit_codes": codes, "command": " ".join(cmd),
    }


# --- in-process ----------------------------------------------------------------------------
def run_in_process(policy: str, ros: dict[str, Any], checkpoint: Path | None,
                   split: str) -> dict[str, Any]:
    from craft_sim.session import EpisodeSettings, SimSession, make_reference

    if policy == "network":
        import torch
        from case_agent.agent import Agent

        torch.set_num_threads(1)
        agent = Agent.from_checkpoint(checkpoint, k=K, progress="latent", greedy=True)
    else:
        from case_agent.controllers import ExpertController

        expert = ExpertController()
    session = SimSession(EpisodeSettings())  # sim_node's defaults
    loop_s, steps_all, per_step, same = 0.0, 0, [], True
    for (seed, tasks, ros_steps, _), eid in zip(ros["seeds_tasks_steps"], ros["episode_ids"]):
        start = session.reset(seed=seed, split=split)
        assert list(start.tasks) == list(tasks), (start.tasks, tasks)
        if policy == "network":
            ref = make_reference(start.tasks, REFERENCE_SEED + eid, 0)
            agent.begin_episode(start.obs, start.goal_image, ref.frames,
                                expert_length=start.expert_length)
        else:
            expert.reset()
        o, t = start.obs, 0
        t0 = time.perf_counter()
        while session.active:
            s0 = time.perf_counter()
            a = agent.act(o, t) if policy == "network" else expert.act(session.state())[0]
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
    p.add_argument("--out", type=Path)
    args = p.parse_args()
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
    report["machine"]["load_average_at_end"] = load_average()
    lines = ["| policy | ROS loop steps/s | run steps/s | p50 ms | p99 ms | p99 ms t>=1 "
             "| step 0 p50 ms | in-process steps/s | ratio | episodes (success) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for policy, r in report["results"].items():
        ros, lat = r["ros"], r["ros"]["latency"]
        lines.append(f"| {policy} | {ros['loop_steps_per_s']} | {ros['run_steps_per_s']} | "
                     f"{lat['p50_ms']} | {lat['p99_ms']} | "
                     f"{ros['latency_steps_1_on']['p99_ms']} | "
                     f"{ros['latency_step_0']['p50_ms']} | "
                     f"{r['in_process']['loop_steps_per_s']} | "
                     f"{r['ratio_ros_to_in_process']} | {ros['episodes']} "
                     f"({ros['successes']}), {ros['steps']} steps |")
    print("\n".join(lines), file=sys.stderr)
    print(f"load average: start {report['machine']['load_average_at_start']}, end "
          f"{report['machine']['load_average_at_end']}", file=sys.stderr)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        atomic_write_bytes(args.out, (text + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())

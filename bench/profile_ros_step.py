"""Where the time of one step through ROS 2 goes: each DDS hop, serialisation, the
callbacks, the model's forward pass, for each executor.

sim_node and policy_node write per-step timestamps (``craft_sim.ros.plumbing.profile``: with
``CRAFT_ROS_PROFILE=DIR``, ``time.time_ns()`` at the points of their callbacks); every
process reads the same system clock, so the lines of the two nodes and the observation's
header stamp are subtracted. One step t (from the stamp of observation t to the stamp of
observation t + 1) is cut into:

- ``sim: build msgs``      sim_node builds craft/state (WorldState) and the Observation
- ``sim: publish state``   rclpy publish of craft/state (serialisation, the DDS write)
- ``sim: publish obs``     craft/observation (then, off the critical path, the same
                           pixels again on craft/observation_image: timed apart)
- ``hop: obs -> policy``   from the end of that publish to the start of the policy's
                           callback: DDS delivery, the executor's wake-up, deserialisation
- ``policy: decode``       the Observation -> numpy (convert.observation_from_msg)
- ``policy: to act``       which episode, which step (the node's step machine)
- ``policy: forward``      the controller: waypoint and forward pass (network mode)
- ``policy: publish act``  craft/action (then, off the critical path, craft/waypoint with
                           R_I, R_T: two images; timed apart)
- ``hop: action -> sim``   from the end of that publish to the start of sim_node's callback
- ``sim: step``            the check and SimSession.step (world step and render)
- ``sim: to stamp``        from there to the next observation's stamp (counters, state)

Step 0 is reported apart (sim_node holds observation 0 until the policy's
``craft/agent_ready``: the policy then holds the reference and has prepared its policy, so
only ``NetworkPolicy.start`` is left on step 0's path); the table is of steps >= 1. Also
measured in this process: rclpy serialisation and deserialisation of each per-step
message, ``NetworkPolicy.act`` alone, and ``begin`` and its two halves (prepare, start).

    source scripts/ros_env.sh
    python bench/profile_ros_step.py [--episodes 10] [--executors default single multi]
                                     [--out runs/profile_ros_step.json]

``--executors``: ``default`` is each node's own (sim_node events, the others lean:
craft_sim.ros.plumbing.spin); another kind (single, multi, events, lean) is set for every
node through CRAFT_ROS_EXECUTOR.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench_output import emit
from craft_sim.ros import system
from craft_sim.ros.plumbing.profile import ENV as PROFILE_ENV
from craft_sim.ros.plumbing.spin import EXECUTOR_ENV, EXECUTORS
from ros_procs import ROOT, load_average, own_domain_id, ros2, wait_for

CHECKPOINT = ROOT / "case_agent" / "checkpoints" / "default.pt"
SEGMENTS = (  # name, (node, field) start, (node, field) end; "sim" = the previous sim line
    ("sim: build msgs", ("prev", "stamp"), ("prev", "built")),
    ("sim: publish state", ("prev", "built"), ("prev", "published_state")),
    ("sim: publish obs", ("prev", "published_state"), ("prev", "published")),
    ("hop: obs -> policy", ("prev", "published"), ("policy", "received")),
    ("policy: decode", ("policy", "received"), ("policy", "decoded")),
    ("policy: to act", ("policy", "decoded"), ("policy", "started")),
    ("policy: forward", ("policy", "started"), ("policy", "computed")),
    ("policy: publish act", ("policy", "computed"), ("policy", "published")),
    ("hop: action -> sim", ("policy", "published"), ("sim", "received")),
    ("sim: step", ("sim", "received"), ("sim", "stepped")),
    ("sim: to stamp", ("sim", "stepped"), ("sim", "stamp")),
)


def pct(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p99_ms": None, "mean_ms": None, "n": 0}
    a = np.asarray(values)
    return {"p50_ms": round(float(np.percentile(a, 50)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3),
            "mean_ms": round(float(a.mean()), 3), "n": int(a.size)}


def read_lines(folder: Path, node: str) -> dict[tuple[int, int], dict[str, int]]:
    """The per-step records of a node's profile files. A streamed log of a node that was
    killed may end in a half-written line: that last line is left out (said on stderr);
    a bad line before it is an error."""
    out = {}
    for path in folder.glob(f"{node}.*.jsonl"):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                if i == len(lines) - 1:
                    print(f"{path}: its last line is cut short (left out)", file=sys.stderr)
                    continue
                raise ValueError(f"{path}, line {i + 1}: not a JSON record") from None
            out[(r["e"], r["t"])] = r
    return out


def profile_run(kind: str, episodes: int, seed: int, tmp: Path) -> dict[str, Any]:
    folder = tmp / f"profile_{kind}"
    env = {**os.environ, PROFILE_ENV: str(folder), EXECUTOR_ENV: kind}
    if kind == "default":
        del env[EXECUTOR_ENV]
    params = {"checkpoint": CHECKPOINT, "progress_mode": "latent", "greedy": True,
              "torch_threads": 1}
    procs = system.start([system.node("reference_server"), system.node("sim_node"),
                          system.node("policy_node", **params)], tmp / f"logs_{kind}", env)
    try:
        summary_path = tmp / f"summary_{kind}.json"
        cmd = [ros2(), "run", "case_agent", "run_episodes", "--episodes", str(episodes),
               "--seed", str(seed), "--split", "test", "--summary", str(summary_path)]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
        if run.returncode != 0:
            raise RuntimeError(f"run_episodes failed: {run.stdout[-2000:]}{run.stderr[-2000:]}")
        summary = json.loads(summary_path.read_text())
    finally:
        system.stop(procs)
    wait_for(lambda: list(folder.glob("policy_node.*.jsonl")), 10, "the policy's profile")
    sim, pol = read_lines(folder, "sim_node"), read_lines(folder, "policy_node")
    seg: dict[str, list[float]] = {name: [] for name, _, _ in SEGMENTS}
    off_path: dict[str, list[float]] = {"sim: publish image (after obs)": [],
                                        "policy: publish wp (after action)": []}
    cycle, step0, step0_wait = [], [], []
    for ep in summary["episodes"]:
        eid = ep["episode_id"]
        for t in range(ep["steps"]):
            p, s = pol.get((eid, t)), sim.get((eid, t))
            if p is None or s is None:
                continue
            if t == 0:
                step0.append((s["stamp"] - p["stamp"]) / 1e6)
                step0_wait.append((p["started"] - p["decoded"]) / 1e6)
                continue
            prev = sim.get((eid, t - 1))
            if prev is None:
                continue
            lines = {"prev": prev, "policy": p, "sim": s}
            for name, (a, fa), (b, fb) in SEGMENTS:
                seg[name].append((lines[b][fb] - lines[a][fa]) / 1e6)
            cycle.append((s["stamp"] - prev["stamp"]) / 1e6)
            off_path["sim: publish image (after obs)"].append(
                (prev["published_image"] - prev["published"]) / 1e6)
            off_path["policy: publish wp (after action)"].append(
                (p["published_waypoint"] - p["published"]) / 1e6)
    return {"executor": kind, "episodes": summary["n_episodes"],
            "steps": summary["total_steps"], "run_steps_per_s": summary["steps_per_s"],
            "segments": {name: pct(v) for name, v in seg.items()},
            "off_path": {name: pct(v) for name, v in off_path.items()},
            "cycle": pct(cycle), "step_0_cycle": pct(step0),
            "step_0_policy_wait": pct(step0_wait)}


def in_process() -> dict[str, Any]:
    """rclpy (de)serialisation of each per-step message and one NetworkPolicy.act."""
    import torch
    from case_agent.network_policy import NetworkPolicy
    from case_msgs.msg import Action, Observation, Waypoint, WorldState
    from craft_sim.ros.plumbing import convert
    from craft_sim.oneshot.session import EpisodeSettings, SimSession, make_reference
    from rclpy.serialization import deserialize_message, serialize_message

    session = SimSession(EpisodeSettings())
    start = session.reset(seed=0, split="test")
    st = session.state()
    obs = convert.observation_msg(start.episode_id, 0, start.obs)
    ref = make_reference(start.tasks, start.episode_id, 0)
    img = convert.obs_to_image(ref.frames[0])
    msgs = {"Observation": obs, "Image (observation_image)": obs.image,
            "WorldState": convert.state_msg(st["episode_id"], st["step"], st["tasks"],
                                            st["events"], st["layout"]),
            "Waypoint": convert.waypoint_msg(0, 1, 0, 0, 4, 4, img, img),
            "Action": convert.action_msg(0, 0, 1)}
    types = {"Observation": Observation, "Image (observation_image)": type(obs.image),
             "WorldState": WorldState, "Waypoint": Waypoint, "Action": Action}
    out: dict[str, Any] = {}
    for name, msg in msgs.items():
        raw = serialize_message(msg)
        ser, de = [], []
        for _ in range(2000):
            t0 = time.perf_counter_ns()
            serialize_message(msg)
            t1 = time.perf_counter_ns()
            deserialize_message(raw, types[name])
            de.append((time.perf_counter_ns() - t1) / 1e6)
            ser.append((t1 - t0) / 1e6)
        out[name] = {"bytes": len(raw), "serialize": pct(ser), "deserialize": pct(de)}
    torch.set_num_threads(1)
    policy = NetworkPolicy.from_checkpoint(CHECKPOINT, k=4, progress="latent", greedy=True)
    goal, frames, n = start.goal_image[None], [ref.frames], np.array([start.expert_length])
    policy.prepare(goal, frames, n)
    policy.start(start.obs[None])
    times = []
    for t in range(500):
        t0 = time.perf_counter_ns()
        policy.act(start.obs[None], t)
        times.append((time.perf_counter_ns() - t0) / 1e6)
    t0 = time.perf_counter_ns()
    policy.prepare(goal, frames, n)
    policy.start(start.obs[None])
    begin_ms = (time.perf_counter_ns() - t0) / 1e6
    # Its two halves: before observation 0 (at agent_ready) and on it.
    t0 = time.perf_counter_ns()
    policy.prepare(goal, frames, n)
    t1 = time.perf_counter_ns()
    policy.start(start.obs[None])
    prepare_ms, start_ms = (t1 - t0) / 1e6, (time.perf_counter_ns() - t1) / 1e6
    t0 = time.perf_counter_ns()
    make_reference(start.tasks, start.episode_id + 1, 0)
    reference_ms = (time.perf_counter_ns() - t0) / 1e6
    return {"messages": out, "policy_act": pct(times),
            "policy_prepare_and_start_ms": round(begin_ms, 3),
            "policy_prepare_ms": round(prepare_ms, 3),
            "policy_start_ms": round(start_ms, 3),
            "make_reference_ms": round(reference_ms, 3),
            "reference_frames": len(ref.frames)}


def table(runs: list[dict[str, Any]]) -> str:
    head = "| segment, steps >= 1 | " + " | ".join(
        f"{r['executor']} p50 / p99 ms" for r in runs) + " |"
    lines = [head, "|---|" + "---:|" * len(runs)]
    rows = [(name, lambda r, n=name: r["segments"][n]) for name, _, _ in SEGMENTS]
    rows += [("**one step (stamp to stamp)**", lambda r: r["cycle"]),
             *[(f"off the path: {name}", lambda r, n=name: r["off_path"][n])
               for name in runs[0]["off_path"]],
             ("step 0 (stamp to stamp)", lambda r: r["step_0_cycle"]),
             ("step 0: policy's wait (reference, begin)", lambda r: r["step_0_policy_wait"])]
    for name, get in rows:
        lines.append(f"| {name} | " + " | ".join(
            f"{get(r)['p50_ms']} / {get(r)['p99_ms']}" for r in runs) + " |")
    lines.append("| steps/s (run_episodes) | " + " | ".join(
        str(r["run_steps_per_s"]) for r in runs) + " |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--executors", nargs="+", default=["default", "single"],
                   choices=["default", *EXECUTORS])
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    report: dict[str, Any] = {"command": " ".join(["python", *sys.argv]),
                              "ros_domain_id": own_domain_id(),
                              "load_average_at_start": load_average(), "runs": []}
    with tempfile.TemporaryDirectory(prefix="profile_ros_") as d:
        for kind in args.executors:
            report["runs"].append(profile_run(kind, args.episodes, args.seed, Path(d)))
    report["in_process"] = in_process()
    report["load_average_at_end"] = load_average()
    print(table(report["runs"]), file=sys.stderr)
    ip = report["in_process"]
    for name, m in ip["messages"].items():
        print(f"{name}: {m['bytes']} bytes, serialize p50 {m['serialize']['p50_ms']} ms, "
              f"deserialize p50 {m['deserialize']['p50_ms']} ms", file=sys.stderr)
    print(f"NetworkPolicy.act p50 {ip['policy_act']['p50_ms']} ms, p99 "
          f"{ip['policy_act']['p99_ms']} ms; prepare + start "
          f"{ip['policy_prepare_and_start_ms']} ms ({ip['reference_frames']} frames); "
          f"make_reference {ip['make_reference_ms']} ms", file=sys.stderr)
    print(f"load average: start {report['load_average_at_start']}, end "
          f"{report['load_average_at_end']}", file=sys.stderr)
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Load test of the ROS 2 system (opt-in; not part of the test suite): --episodes episodes
(1,000 by default) in one run, with no deadlock, bounded memory, and every episode
recorded in a bag that reads back.

Started with ``ros2 run`` (the nodes of craft_sim.ros.system): reference_server, sim_node,
policy_node (--policy, expert by default: the fastest) and, when craft_sim has the
``bag_recorder`` executable, the recorder (one bag per episode, --storage) into --bags
(default: a temporary folder, removed at the end unless --keep-bags).
``ros2 run case_agent run_episodes`` plays the episodes (keys (--seed, i), tasks from
--split: batch evaluation's episodes of that seed), each with a --episode-timeout.

Checks (each reported, exit status 1 if one fails):

- **no deadlock**: run_episodes ends with status 0, every episode reached a result
  (success or step limit) within its timeout, and the whole run within --total-timeout;
- **memory**: the resident set size (VmRSS from /proc/<pid>/status) of each node's own
  process (the child of the ``ros2 run`` stand-in), sampled when run_episodes reports
  episode 50 and again at the last episode (and every --sample-every episodes between),
  grows by less than --max-growth (10%) from episode 50 to the last;
- **bags**: after the recorder is stopped (SIGINT: it finishes its open bags), there is one
  finished bag per episode (``episode_<id>``, no ``.partial`` left), every one reads back
  completely with rosbags (``craft_sim.data.bags.read_bag``: every message deserialized from the
  types stored in the bag), and holds that episode's goal and result, its steps + 1
  observations and its steps actions.

    source scripts/ros_env.sh
    python bench/bench_ros_load.py [--episodes 1000] [--policy expert] [--seed 0]
        [--split test] [--storage mcap] [--bags DIR] [--keep-bags] [--out FILE]

A summary goes to stderr; JSON to stdout (and to --out FILE).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from craft_sim.files import atomic_write_bytes
from craft_sim.ros import system
from ros_procs import NodeProcess, SpinningNode, load_average, own_domain_id, ros2, wait_for

EPISODE_LINE = re.compile(r"^episode (\d+)/(\d+) ")


def recorder_available() -> bool:
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        exe = Path(get_package_prefix("craft_sim")) / "lib" / "craft_sim" / "bag_recorder"
    except PackageNotFoundError:
        return False
    return exe.is_file() and os.access(exe, os.X_OK)


def check_bags(bag_dir: Path, episodes: list[dict[str, Any]]) -> dict[str, Any]:
    from craft_sim.data.bags import find_bags, read_bag

    partial = sorted(p.name for p in bag_dir.iterdir() if p.name.endswith(".partial"))
    bags = {p.name: p for p in find_bags([bag_dir])}
    problems: list[str] = []
    messages = 0
    t0 = time.monotonic()
    for ep in episodes:
        name = f"episode_{ep['episode_id']:06d}"
        if name not in bags:
            problems.append(f"{name}: no bag")
            continue
        try:
            counts: Counter[str] = Counter()
            ids: set[int] = set()
            for m in read_bag(bags[name]):
                counts[m.topic.rsplit("/", 1)[-1]] += 1
                if hasattr(m.msg, "episode_id"):
                    ids.add(int(m.msg.episode_id))
        except Exception as e:  # rosbags raises several types for broken bags
            problems.append(f"{name}: unreadable: {type(e).__name__}: {e}")
            continue
        messages += sum(counts.values())
        steps = ep["steps"]
        expect = {"episode_goal": 1, "episode_result": 1, "observation": steps + 1,
                  "action": steps}
        wrong = {k: (counts.get(k, 0), v) for k, v in expect.items() if counts.get(k, 0) != v}
        if wrong:
            problems.append(f"{name}: (got, expected) {wrong}")
        if ids != {ep["episode_id"]}:
            problems.append(f"{name}: messages of episodes {sorted(ids)}")
    extra = sorted(set(bags) - {f"episode_{e['episode_id']:06d}" for e in episodes})
    return {"bags": len(bags), "partial": partial, "extra_bags": extra,
            "messages_read": messages, "read_s": round(time.monotonic() - t0, 1),
            "bytes": sum(f.stat().st_size for f in bag_dir.rglob("*") if f.is_file()),
            "problems": problems[:20], "n_problems": len(problems),
            "ok": not problems and not partial and not extra and len(bags) == len(episodes)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--policy", default="expert", choices=["expert", "network"])
    p.add_argument("--checkpoint", help="network mode's checkpoint (default: the node's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="test", choices=["", "train", "test"])
    p.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"])
    p.add_argument("--bags", type=Path, help="bag folder (default: a temporary one)")
    p.add_argument("--keep-bags", action="store_true")
    p.add_argument("--no-record", action="store_true", help="run without the recorder")
    p.add_argument("--first-sample", type=int, default=50)
    p.add_argument("--sample-every", type=int, default=50)
    p.add_argument("--max-growth", type=float, default=0.10)
    p.add_argument("--episode-timeout", type=float, default=60.0)
    p.add_argument("--total-timeout", type=float, default=3600.0)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    if a.episodes <= a.first_sample:
        p.error("--episodes must be more than --first-sample")
    domain = own_domain_id()
    tmp = Path(tempfile.mkdtemp(prefix="bench_ros_load_"))
    bag_dir = a.bags or tmp / "bags"
    record = recorder_available() and not a.no_record
    report: dict[str, Any] = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"cpus": os.cpu_count(), "ros_domain_id": domain,
                    "load_average_at_start": load_average()},
        "episodes": a.episodes, "policy": a.policy,
        "recorder": ("bag_recorder, one bag per episode, " + a.storage) if record else
                    ("not run (--no-record)" if a.no_record else
                     "craft_sim has no bag_recorder executable: nothing recorded"),
    }
    params: dict[str, Any] = {"mode": a.policy, "service_timeout": 2.0}
    if a.policy == "network" and a.checkpoint:
        params["checkpoint"] = a.checkpoint
    procs: dict[str, NodeProcess] = {}
    samples: list[dict[str, Any]] = []
    checks: dict[str, Any] = {}
    runner = None
    graph = SpinningNode(f"load_probe_{os.getpid()}")
    try:
        # The nodes of craft_sim.ros.system.
        procs["reference_server"] = system.node("reference_server").start(tmp)
        procs["sim_node"] = system.node("sim_node").start(tmp)
        procs["policy_node"] = system.node("policy_node", **params).start(tmp)
        subscribers = 1
        if record:
            procs["bag_recorder"] = system.node("bag_recorder", out_dir=bag_dir,
                                                storage=a.storage).start(tmp)
            subscribers = 2
        n = graph.node
        wait_for(lambda: n.count_subscribers("craft/observation") >= subscribers
                 and n.count_publishers("craft/action") >= 1
                 and n.count_subscribers("craft/action") >= subscribers, 60,
                 "the policy (and the recorder) in the graph")
        summary_path = tmp / "summary.json"
        cmd = [ros2(), "run", "case_agent", "run_episodes", "--episodes", str(a.episodes),
               "--seed", str(a.seed), "--split", a.split, "--summary", str(summary_path),
               "--timeout", str(a.episode_timeout)]
        report["run_episodes_command"] = " ".join(cmd)
        t0 = time.monotonic()
        runner = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, bufsize=1)
        tail: list[str] = []
        for line in runner.stdout:
            tail = (tail + [line.rstrip()])[-20:]
            m = EPISODE_LINE.match(line)
            if not m:
                continue
            i = int(m.group(1))
            if i == a.first_sample or i == a.episodes or (
                    i > a.first_sample and (i - a.first_sample) % a.sample_every == 0):
                samples.append({"episode": i, "t_s": round(time.monotonic() - t0, 1),
                                "rss_kib": {k: pr.rss_kib() for k, pr in procs.items()}})
            if time.monotonic() - t0 > a.total_timeout:
                runner.kill()
                tail.append(f"killed: over --total-timeout {a.total_timeout:g} s")
                break
        rc = runner.wait()
        wall = time.monotonic() - t0
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        eps = summary.get("episodes", [])
        report["run"] = {
            "exit_code": rc, "wall_s": round(wall, 1), "episodes_done": len(eps),
            "successes": summary.get("n_success"), "steps": summary.get("total_steps"),
            "steps_per_s": summary.get("steps_per_s"),
            "longest_episode_s": max((e.get("wall_s", 0.0) for e in eps), default=None),
            "not_ok": [e for e in eps if not e["ok"]][:10], "tail": tail[-5:]}
        checks["no_deadlock"] = (rc == 0 and len(eps) == a.episodes
                                 and all(e["ok"] for e in eps))
    finally:
        if runner is not None and runner.poll() is None:
            runner.kill()
        graph.close()
        codes = {}
        if "bag_recorder" in procs:
            time.sleep(1.5)  # the last episode's bag closes close_delay after its result
            codes["bag_recorder"] = procs.pop("bag_recorder").stop()
        codes.update({k: pr.stop() for k, pr in procs.items()})
        report["exit_codes"] = codes
    first = next((s for s in samples if s["episode"] == a.first_sample), None)
    last = next((s for s in samples if s["episode"] == a.episodes), None)
    if first and last:
        growth = {k: round((last["rss_kib"][k] - v) / v, 4) for k, v in first["rss_kib"].items()}
        report["rss_growth"] = growth
        checks["memory"] = all(g < a.max_growth for g in growth.values())
    else:
        checks["memory"] = False
    report["rss_samples"] = samples
    if record:
        report["bags"] = check_bags(bag_dir, eps) if eps else {"ok": False}
        checks["bags"] = report["bags"]["ok"]
    checks["clean_exit"] = all(c == 0 for c in codes.values())
    report["checks"] = checks
    report["machine"]["load_average_at_end"] = load_average()
    if all(checks.values()) and not a.keep_bags:
        shutil.rmtree(tmp, ignore_errors=True)  # node logs and (default) bags
    else:
        report["kept"] = {"logs": str(tmp), "bags": str(bag_dir)}
    r = report.get("run", {})
    print(f"{r.get('episodes_done')}/{a.episodes} episodes ({r.get('successes')} successes, "
          f"{r.get('steps')} steps, {r.get('steps_per_s')} steps/s) in {r.get('wall_s')} s; "
          f"exit {r.get('exit_code')}", file=sys.stderr)
    if first and last:
        for k in first["rss_kib"]:
            print(f"  {k}: RSS {first['rss_kib'][k] / 1024:.1f} MiB at episode "
                  f"{a.first_sample}, {last['rss_kib'][k] / 1024:.1f} MiB at {a.episodes} "
                  f"({100 * report['rss_growth'][k]:+.1f}%)", file=sys.stderr)
    print(f"recorder: {report['recorder']}", file=sys.stderr)
    if record:
        b = report["bags"]
        print(f"  bags: {b.get('bags')} finished, {len(b.get('partial', []))} partial, "
              f"{b.get('messages_read')} messages read back in {b.get('read_s')} s, "
              f"problems: {b.get('n_problems')}", file=sys.stderr)
    print(f"checks: {checks}", file=sys.stderr)
    text = json.dumps(report, indent=2)
    print(text)
    if a.out:
        atomic_write_bytes(a.out, (text + "\n").encode())
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

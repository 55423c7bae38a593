#!/usr/bin/env python3
"""The main job: the whole ROS 2 system on a handful of unseen-task episodes.

Starts, as separate processes over DDS (`ros2 run`), the system of
craft_sim/ros/system.py: the simulator (craft_sim sim_node), the reference server, the
policy node (its default: the CASE network with the shipped checkpoint) and a bag recorder
(one rosbag2 bag per episode), then drives the episodes with
`ros2 run case_agent run_episodes`, stops everything with SIGINT, and prints a summary:
success per episode and overall, where the bags are, and a GIF of one episode.

    python scripts/main_job.py [--episodes 6] [--seed 0] [--out runs/main_job]
                               [--checkpoint case_agent/checkpoints/default.pt]

Evaluation at scale: ``--pairs N`` starts N simulator + policy pairs (each with its
reference server and, unless ``--no-bags``, its recorder, under /pair0 ... /pair<N-1>:
craft_sim.ros.system.pairs) and one ``run_episodes --pairs N`` spreads the episodes over
them, e.g. the 700-episode evaluation on every core of a 2-core machine:

    python scripts/main_job.py --pairs 2 --episodes 700 --no-bags
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from craft_sim.ros import system
from craft_sim.ros.plumbing.processes import NodeProcess, kill_with_children

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CHECKPOINT = ROOT / "case_agent" / "checkpoints" / "default.pt"


def episode_gif(bag: Path, path: Path, fps: float = 6.0, namespace: str = "") -> int:
    """Render one recorded episode's observations as the human view, into a GIF (topics
    under `namespace`, e.g. /pair0, for a pair's recorder)."""
    from craft_sim.data.bags import read_bag
    from craft_sim.world.decode import decode_frames, frame_world
    from craft_sim.world.human_view import draw_world, save_gif

    images, tasks = [], ()
    goal_topic = f"{namespace}/craft/episode_goal"
    for m in read_bag(bag, [f"{namespace}/craft/observation", goal_topic]):
        if m.topic == goal_topic:
            tasks = tuple(m.msg.tasks)
            continue
        img = m.msg.image
        images.append(np.asarray(img.data, dtype=np.uint8).reshape(img.height, img.width, 3))
    if not images:
        raise ValueError(f"{bag}: no observations recorded")
    coded = decode_frames(np.stack(images))
    frames = [draw_world(frame_world(coded["codes"][i], coded["agent"][i],
                                     coded["holding"][i], coded["hunger"][i]), tasks, i)
              for i in range(len(images))]
    return save_gif(path, frames, fps)


RESULTS = ("bags", "summary.json", "episode.gif")  # one run's, replaced together


def promote(staging: Path, out: Path) -> None:
    """A run that succeeded: its results in staging replace the last run's in out (the last
    GIF goes too: a new one is drawn from the new bags), and staging is removed. The last
    run's are moved aside (out/.previous_run) before the new ones are moved in, and deleted
    only then: a crash in between leaves them there, not deleted with nothing in their
    place (the next promote clears it)."""
    aside = out / ".previous_run"
    if aside.exists():
        shutil.rmtree(aside)
    aside.mkdir()
    for name in RESULTS:
        if (out / name).exists() or (out / name).is_symlink():
            (out / name).rename(aside / name)
    for name in RESULTS:
        if (staging / name).exists():
            (staging / name).rename(out / name)
    shutil.rmtree(aside)
    shutil.rmtree(staging)


def restore_aside(out: Path) -> None:
    """After a promote cut short between its moves (out/.previous_run holds the last run's
    results and out none of them): move them back, so that out holds them again."""
    aside = out / ".previous_run"
    if aside.is_dir() and not any((out / name).exists() for name in RESULTS):
        for name in RESULTS:
            if (aside / name).exists():
                (aside / name).rename(out / name)
        shutil.rmtree(aside)


def refusals(logs: Path) -> list[str]:
    """The lines of the nodes' logs where a node refused something or failed."""
    found = []
    for log in sorted(logs.glob("*.log")):
        for line in log.read_text(errors="replace").splitlines():
            if "refused:" in line or "Error" in line:
                found.append(f"{log.name}: {line.strip()}")
    return found[:10]


# What sim_node, reference_server and policy_node log once they are up (bag_recorder logs
# none: it is not waited for).
READY_LINE = "]: ready: "
SAYS_READY = ("sim_node", "reference_server", "policy_node")


def startup_exits(procs: Mapping[str, NodeProcess], specs: list[system.NodeSpec],
                  timeout: float = 60.0, poll: float = 0.2) -> dict[str, int]:
    """Wait until each node that says when it is up has said so (its log's READY_LINE);
    the ones that exited instead (a policy node refusing its checkpoint, a parameter
    refused): label -> exit status, seen at once instead of after run_episodes' 30 s wait
    for them. Empty when all are up, or some still start after `timeout` (run_episodes'
    own wait then tells). Once the episodes run, a lost node is run_episodes' to handle
    (with several pairs the others take the rest)."""
    waiting = {spec.label for spec in specs if spec.executable in SAYS_READY}
    deadline = time.monotonic() + timeout
    while waiting and time.monotonic() < deadline:
        exited = {n: p.proc.returncode for n, p in procs.items() if not p.alive()}
        if exited:
            return exited
        waiting = {n for n in waiting if READY_LINE not in procs[n].log()}
        time.sleep(poll)
    return {}


def stop_runner(runner: subprocess.Popen, grace: float = 5.0) -> None:
    """Stop run_episodes as a user would (SIGINT, which the `ros2` launcher passes on),
    then with its children where that is not heard (a process started in the background
    ignores SIGINT). Not subprocess.run's SIGKILL of `ros2` alone, which orphans it."""
    runner.send_signal(signal.SIGINT)
    try:
        runner.wait(grace)
    except subprocess.TimeoutExpired:
        kill_with_children(runner)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "main_job")
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--greedy", action="store_true", help="argmax actions (default: sampled)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds for one episode's result (default: run_episodes' own, "
                        "which follows the episode's step limit)")
    p.add_argument("--pairs", type=int, default=1,
                   help="simulator + policy pairs played on at once (default 1: the system "
                        "in the root namespace)")
    p.add_argument("--no-bags", dest="bags", action="store_false",
                   help="no bag recorder (and no GIF)")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    if a.pairs < 1:
        p.error(f"--pairs must be >= 1, got {a.pairs}")
    if not a.checkpoint.is_file():
        print(f"error: checkpoint {a.checkpoint} not found (see case_agent/checkpoints/)",
              file=sys.stderr)
        return 2
    if shutil.which("ros2") is None:
        print("error: no ros2 command: run `make setup` and `source scripts/ros_env.sh`",
              file=sys.stderr)
        return 2
    t0 = time.monotonic()
    out = a.out.resolve()  # run_episodes runs in the repository's root
    # The run plays into out/incomplete/ and replaces the last run's bags and summary only
    # once it has succeeded: a failed run (a bad checkpoint, a dead node) loses nothing.
    staging = out / "incomplete"
    bags, summary_path = staging / "bags", staging / "summary.json"
    logs = out / "logs"
    try:
        restore_aside(out)  # a promote cut short: the last good run's results back
        if staging.exists():
            shutil.rmtree(staging)  # an earlier failed run's partial output
        staging.mkdir(parents=True)
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"error: cannot write to --out {out}: {e}", file=sys.stderr)
        return 2
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))  # away from others' runs
    # The system's nodes; only what differs from their defaults is given here.
    policy = ({} if a.checkpoint == DEFAULT_CHECKPOINT and not a.greedy else
              {"checkpoint": str(a.checkpoint), "greedy": a.greedy})
    recorder = ("bag_recorder",) if a.bags else ()
    if a.pairs == 1:
        specs = system.system(["sim_node", "reference_server", "policy_node", *recorder],
                              sim_node={"seed": a.seed}, policy_node=policy,
                              bag_recorder={"out_dir": str(bags)})
        where: list[str] = []
    else:
        # One recorder per pair, each into its own folder (episode ids repeat per pair).
        specs = [spec.with_(out_dir=str(bags / spec.namespace.strip("/")))
                 if spec.name == "bag_recorder" else spec
                 for spec in system.pairs(a.pairs, [*system.PAIR_NODES, *recorder],
                                          policy_node=policy)]
        where = ["--pairs", str(a.pairs)]
    procs = system.start(specs, logs, env)
    rc, early = 1, {}
    try:
        early = startup_exits(procs, specs)
        if not early:
            runner = subprocess.Popen(
                ["ros2", "run", "case_agent", "run_episodes", "--episodes", str(a.episodes),
                 "--split", "test", "--seed", str(a.seed), "--summary", str(summary_path),
                 *(["--timeout", str(a.timeout)] if a.timeout is not None else []), *where],
                env=env, cwd=ROOT)
            try:
                rc = runner.wait()
            except KeyboardInterrupt:
                stop_runner(runner)
                raise
    finally:
        time.sleep(1.0)  # let the recorder close the last episode's bag
        codes = system.stop(procs)
    dead = {n: c for n, c in codes.items()
            if c not in (0, -signal.SIGINT, 130) and n not in early}
    if dead:
        print(f"warning: nodes exited with {dead}; logs in {logs}", file=sys.stderr)
    if early or rc != 0 or not summary_path.exists():
        why = (", ".join(f"{n} exited (status {c}) on starting" for n, c in early.items())
               if early else f"run_episodes failed (exit {rc})" if rc != 0
               else f"run_episodes exited 0 but wrote no summary at {summary_path}")
        print(f"error: {why}; logs in {logs}", file=sys.stderr)
        for line in refusals(logs):  # what a node refused is most often the cause
            print(f"  {line}", file=sys.stderr)
        print(f"the last good run's results in {out} are kept; this run's partial output "
              f"is in {staging}", file=sys.stderr)
        return 1
    promote(staging, out)
    bags, summary_path = out / "bags", out / "summary.json"
    summary = json.loads(summary_path.read_text())
    # Bags: in bags/ (one pair) or bags/pair<i>/ (several).
    folders = [bags] if a.pairs == 1 else [bags / system.pair_namespace(i).strip("/")
                                          for i in range(a.pairs)]
    bag_dirs = sorted(b for f in folders if f.exists() for b in f.iterdir()
                      if b.is_dir() and not b.name.endswith(".partial"))
    if a.bags:
        print(f"\n{len(bag_dirs)} bags in {bags}:")
        for b in bag_dirs[:20]:
            print(f"  {b}")
        if len(bag_dirs) > 20:
            print(f"  ... and {len(bag_dirs) - 20} more")
    gif = out / "episode.gif"
    if bag_dirs:
        # Show a successful episode when there is one (its pair's folder, its id).
        won = [(e.get("namespace", "").strip("/"), e["episode_id"])
               for e in summary["episodes"] if e.get("success")]
        shown = next((b for b in bag_dirs for ns, i in won
                      if b.name.endswith(f"_{i:06d}") and (not ns or b.parent.name == ns)),
                     bag_dirs[0])
        try:
            n = episode_gif(shown, gif,
                            namespace="" if a.pairs == 1 else f"/{shown.parent.name}")
            print(f"GIF of {shown.name} ({n} frames): {gif}")
        except ValueError as e:  # a bag without observations: the run's results still stand
            print(f"warning: no GIF: {e}", file=sys.stderr)
    print(f"summary: {summary_path}")
    print(f"overall success: {summary['n_success']}/{summary['n_episodes']} unseen-task "
          f"episodes on {a.pairs} pair{'s' if a.pairs > 1 else ''} "
          f"({summary['steps_per_s']} steps/s); {time.monotonic() - t0:.0f} s in all")
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # main's finally stops the nodes


if __name__ == "__main__":
    # SIGTERM (`kill`, a job scheduler) stops the job as Ctrl-C does: its nodes with it.
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("main_job: interrupted; its nodes are stopped", file=sys.stderr)
        sys.exit(130)

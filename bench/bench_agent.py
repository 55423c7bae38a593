#!/usr/bin/env python3
"""Latency of one `NetworkPolicy.act` (a batch of one, what the policy node does per step) with 1
thread against torch's default number of threads, in the same run, blocks interleaved; or,
with --against, of two checkpoints on 1 thread (the policy node's torch_threads).

    python bench/bench_agent.py --checkpoint case_agent/checkpoints/default.pt --steps 300
    python bench/bench_agent.py --against PEER.pt --steps 300
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from case_agent.evaluate import EvalConfig, make_episodes
from case_agent.network_policy import NetworkPolicy
from case_agent.policy import DEFAULT_CHECKPOINT
from craft_sim import CraftEnv
from craft_sim.files import atomic_write_json


def time_block(agent: NetworkPolicy, episodes: list, steps: int) -> list[float]:
    """Seconds per act over `steps` steps of the agent playing the episodes in turn."""
    out: list[float] = []
    env = CraftEnv()
    i = 0
    while len(out) < steps:
        e = episodes[i % len(episodes)]
        i += 1
        obs, _ = env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
        agent.begin([e], obs[None])
        for t in range(60):
            t0 = time.perf_counter()
            action = int(agent.act(obs[None], t)[0][0])
            out.append(time.perf_counter() - t0)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated or len(out) >= steps:
                break
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--against", type=Path, default=None,
                   help="a second checkpoint: time both on 1 thread instead of 1 thread "
                        "against the default")
    p.add_argument("--steps", type=int, default=300, help="acts per timed block")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    if a.steps < 1 or a.repeats < 1:
        p.error("--steps and --repeats must be >= 1")
    paths = {"checkpoint": a.checkpoint} | ({"against": a.against} if a.against else {})
    try:
        agents = {k: NetworkPolicy.from_checkpoint(v, progress="latent", seed=0)
                  for k, v in paths.items()}
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    episodes = make_episodes(EvalConfig(episodes=14))
    default_threads = torch.get_num_threads()
    # (label, agent, threads), timed in turn, repeat after repeat.
    if a.against:
        settings = [(k, agents[k], 1) for k in paths]
    else:
        settings = [(str(n), agents["checkpoint"], n) for n in sorted({1, default_threads})]
    times: dict[str, list[float]] = {label: [] for label, _, _ in settings}
    for agent in agents.values():
        time_block(agent, episodes, 20)  # warm-up
    for _ in range(a.repeats):
        for label, agent, n in settings:
            torch.set_num_threads(n)
            times[label] += time_block(agent, episodes, a.steps)
    torch.set_num_threads(default_threads)
    result = {"checkpoint": str(a.checkpoint), "default_threads": default_threads,
              "steps_per_setting": a.steps * a.repeats, "settings": {}}
    if a.against:
        result["against"] = str(a.against)
    for label, ts in times.items():
        ms = np.array(ts) * 1e3
        row = {"p50_ms": round(float(np.percentile(ms, 50)), 3),
               "p99_ms": round(float(np.percentile(ms, 99)), 3),
               "max_ms": round(float(ms.max()), 3)}
        result["settings"][label] = row
        what = f"{paths[label]}, 1 thread" if a.against else f"{label} thread(s)"
        print(f"{what}: p50 {row['p50_ms']:.2f} ms, p99 {row['p99_ms']:.2f} ms over "
              f"{len(ts)} acts")
    if a.against:
        mine, peer = (result["settings"][k]["p50_ms"] for k in ("checkpoint", "against"))
        ratio = result["p50_ratio_checkpoint_over_against"] = round(mine / peer, 2)
        print(f"p50 ratio, checkpoint / against: {ratio:.2f}")
    elif len(settings) == 2:
        one, many = (result["settings"][label]["p50_ms"] for label, _, _ in settings)
        result["p50_ratio_default_over_1"] = round(many / one, 2)
        print(f"p50 ratio, {default_threads} threads / 1 thread: "
              f"{result['p50_ratio_default_over_1']:.2f}")
    if a.out:
        atomic_write_json(a.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())

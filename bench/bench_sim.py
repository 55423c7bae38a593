"""Simulator throughput: steps per second with random actions, observations included.

Measures, each as the median of --repeats timed runs of about --seconds each:

- ``single``: one ``CraftEnv``, random actions, reset when an episode ends (the resets and
  their observations are part of the timed loop and each reset counts as a step);
- ``single_gym_make``: the same through ``gymnasium.make("CraftWorld-v0")`` (with the
  wrappers gymnasium adds: PassiveEnvChecker, OrderEnforcing), for comparison;
- ``vec``: ``VecCraftEnv`` with --batch worlds and autoreset=True; env-steps per second
  (batch size x batched steps), observations of all worlds included.

Each figure is reported against the project's target (50,000 single, 500,000 batched).
A table goes to stderr; JSON to stdout (and to --out FILE when given).

    python bench/bench_sim.py [--seconds 5] [--repeats 3] [--batch 256] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import craft_sim
from bench_output import emit
from craft_sim import CraftEnv, VecConfig, VecCraftEnv

TARGETS = {"single": 50_000.0, "single_gym_make": 50_000.0, "vec": 500_000.0}
CHUNK = 2_000  # steps between clock reads


def _time_single(env: Any, seconds: float, seed: int) -> float:
    """Steps per second of one env (a CraftEnv or a gymnasium.make wrapper)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    steps = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for a in rng.integers(0, 6, size=CHUNK).tolist():
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
                steps += 1
        steps += CHUNK
        now = time.perf_counter()
        if now >= deadline:
            return steps / (now - start)


def _time_vec(batch: int, seconds: float, seed: int) -> float:
    """Env-steps per second of VecCraftEnv(batch, autoreset=True)."""
    vec = VecCraftEnv(VecConfig(num_envs=batch, autoreset=True))
    vec.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 6, size=(64, batch))
    steps = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for a in actions:
            vec.step(a)
        steps += len(actions) * batch
        actions = rng.integers(0, 6, size=(64, batch))
        now = time.perf_counter()
        if now >= deadline:
            return steps / (now - start)


def _median_of(fn: Callable[[int], float], repeats: int) -> dict[str, Any]:
    runs = [fn(seed) for seed in range(repeats)]
    return {"median": statistics.median(runs), "runs": runs}


def run(seconds: float, repeats: int, batch: int) -> dict[str, Any]:
    results: dict[str, Any] = {}
    results["single"] = _median_of(lambda s: _time_single(CraftEnv(), seconds, s), repeats)
    results["single_gym_make"] = _median_of(
        lambda s: _time_single(gym.make(craft_sim.ENV_ID), seconds, s), repeats)
    results["vec"] = _median_of(lambda s: _time_vec(batch, seconds, s), repeats)
    for name, r in results.items():
        r["unit"] = "env-steps/s"
        r["target"] = TARGETS[name]
        r["ratio_to_target"] = r["median"] / TARGETS[name]
    results["vec"]["batch"] = batch
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover - not on every platform
        load = None
    return {
        "benchmark": "craft_sim",
        "seconds_per_run": seconds,
        "repeats": repeats,
        "results": results,
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "gymnasium": gym.__version__,
            "load_average_at_end": load,
            # The batched world's small matrix products go through BLAS, whose threads
            # compete for the 2 cores; these settings change the vec figure noticeably.
            "thread_env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS",
                                                          "OMP_NUM_THREADS")},
        },
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
    }


def _table(report: dict[str, Any]) -> str:
    lines = [f"{'measure':<18}{'median steps/s':>16}{'target':>12}{'ratio':>8}   runs"]
    for name, r in report["results"].items():
        runs = ", ".join(f"{v:,.0f}" for v in r["runs"])
        label = f"vec B={r['batch']}" if name == "vec" else name
        lines.append(f"{label:<18}{r['median']:>16,.0f}{r['target']:>12,.0f}"
                     f"{r['ratio_to_target']:>8.2f}   {runs}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="length of one timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measure")
    parser.add_argument("--batch", type=int, default=256, help="VecCraftEnv batch size")
    parser.add_argument("--out", help="also write the JSON report to this file")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error(f"--seconds must be > 0, got {args.seconds}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.batch < 1:
        parser.error(f"--batch must be >= 1, got {args.batch}")
    report = run(args.seconds, args.repeats, args.batch)
    print(_table(report), file=sys.stderr)
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Expert and data-engine figures, against the reference expert of the spec.

Measures:

- ``demos_per_s``: four-skill expert demos per second on one core (``expert_demo``: a random
  map, resampled while unsolvable, then ``solve`` + ``record``), over about --seconds;
- per list size 1..8, over --maps random maps each (skills drawn with replacement, a fresh
  reset map each): mean / median / 90th percentile / max demo length of the solved maps,
  the solve rate of the solvable maps (``ExpertFailure`` count: 0 is the goal, the reference
  expert failed on 10% of 4-skill and 20% of 8-skill lists), and the rate of unsolvable
  maps (``Unsolvable``: the map cannot be done at all);
- the data engine: ``scripts/generate_data.py`` for --engine-pairs pairs with --workers
  worker processes into a temporary folder (wall time of the whole command, start-up and
  meta.json included), pairs/s and bytes per pair, projected to --project pairs.

A table goes to stderr; JSON to stdout (and to --out FILE when given).

    python bench/bench_expert.py [--seconds 10] [--maps 2000] [--engine-pairs 3000]
                                 [--workers 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import craft_sim
from bench_output import emit
from craft_sim.oneshot.episode import expert_demo
from craft_sim.oneshot.expert import ExpertFailure, Unsolvable, solve
from craft_sim.world.tasks import sample_tasks
from craft_sim.world.world import sample_world

ROOT = Path(__file__).resolve().parents[1]
# The reference expert (spec, Part 1): mean demo length per list size, failure rates, speed.
REFERENCE_LENGTH = {1: 14, 2: 24, 4: 45, 8: 81}
REFERENCE_FAILURE = {4: 0.10, 8: 0.20}
REFERENCE_DEMOS_PER_S = 90.0


def demos_per_second(seconds: float, seed: int, size: int = 4) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    n = steps = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        demo, _ = expert_demo(rng, sample_tasks(rng, size))
        n += 1
        steps += demo.length
        now = time.perf_counter()
        if now >= deadline:
            return {"size": size, "demos": n, "seconds": now - start,
                    "demos_per_s": n / (now - start), "mean_length": steps / n}


def quality(size: int, maps: int, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([seed, size])
    lengths: list[int] = []
    unsolvable = failures = 0
    failure_examples: list[dict[str, Any]] = []
    start = time.perf_counter()
    for _ in range(maps):
        tasks = sample_tasks(rng, size)
        world = sample_world(rng, tasks)
        try:
            plan = solve(world, tasks)
        except Unsolvable:
            unsolvable += 1
            continue
        except ExpertFailure as e:
            failures += 1
            if len(failure_examples) < 3:
                failure_examples.append({"error": str(e), "tasks": list(tasks),
                                         "layout": world.to_layout()})
            continue
        lengths.append(len(plan.actions))
    seconds = time.perf_counter() - start
    solvable = maps - unsolvable
    arr = np.array(lengths) if lengths else np.zeros(1)
    return {
        "size": size, "maps": maps, "solved": len(lengths), "expert_failures": failures,
        "unsolvable": unsolvable, "unsolvable_rate": unsolvable / maps,
        "solve_rate_of_solvable": len(lengths) / solvable if solvable else float("nan"),
        "mean_length": float(arr.mean()), "median_length": float(np.median(arr)),
        "p90_length": float(np.percentile(arr, 90)), "max_length": int(arr.max()),
        "reference_mean_length": REFERENCE_LENGTH.get(size),
        "reference_failure_rate": REFERENCE_FAILURE.get(size),
        "solves_per_s": maps / seconds, "failure_examples": failure_examples,
    }


def engine(pairs: int, workers: int, chunk_pairs: int, project: int) -> dict[str, Any]:
    n_test = pairs // 10
    n_train = pairs - n_test
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as tmp:
        out = Path(tmp) / "data"
        cmd = [sys.executable, str(ROOT / "scripts" / "generate_data.py"), "--out", str(out),
               "--n-train", str(n_train), "--n-test", str(n_test), "--chunk-pairs",
               str(chunk_pairs), "--workers", str(workers)]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if proc.returncode != 0:
            raise RuntimeError(f"generate_data.py failed:\n{proc.stderr[-2000:]}")
        chunk_bytes = sum(p.stat().st_size for p in out.glob("[!.]*.npz"))
        total_bytes = sum(p.stat().st_size for p in out.iterdir())
    rate = pairs / seconds
    return {
        "pairs": pairs, "n_train": n_train, "n_test": n_test, "workers": workers,
        "chunk_pairs": chunk_pairs, "seconds": seconds, "pairs_per_s": rate,
        "chunk_bytes": chunk_bytes, "total_bytes": total_bytes,
        "bytes_per_pair": chunk_bytes / pairs, "project_pairs": project,
        "projected_seconds": project / rate, "projected_bytes": chunk_bytes / pairs * project,
        "command": " ".join(["python", "scripts/generate_data.py", "--out", "TMP"] + cmd[4:]),
    }


def table(result: dict[str, Any]) -> str:
    d = result["demos"]
    lines = [f"four-skill demos/s, one core: {d['demos_per_s']:.0f} "
             f"(reference ~{REFERENCE_DEMOS_PER_S:.0f}; {d['demos']} demos in "
             f"{d['seconds']:.1f} s, mean length {d['mean_length']:.1f})", ""]
    lines.append(f"{'size':>4} {'maps':>6} {'mean':>6} {'ref':>4} {'med':>5} {'p90':>5} "
                 f"{'max':>4} {'solved/solvable':>16} {'fail':>5} {'ref fail':>8} "
                 f"{'unsolvable':>10}")
    for q in result["sizes"]:
        ref = q["reference_mean_length"]
        rf = q["reference_failure_rate"]
        lines.append(
            f"{q['size']:>4} {q['maps']:>6} {q['mean_length']:>6.1f} "
            f"{ref if ref is not None else '-':>4} {q['median_length']:>5.0f} "
            f"{q['p90_length']:>5.0f} {q['max_length']:>4} "
            f"{100 * q['solve_rate_of_solvable']:>15.2f}% {q['expert_failures']:>5} "
            f"{f'{100 * rf:.0f}%' if rf is not None else '-':>8} "
            f"{100 * q['unsolvable_rate']:>9.2f}%")
    if result.get("engine"):
        e = result["engine"]
        lines += ["", f"data engine: {e['pairs']} pairs with {e['workers']} workers in "
                      f"{e['seconds']:.1f} s = {e['pairs_per_s']:.0f} pairs/s, "
                      f"{e['bytes_per_pair']:.0f} bytes/pair; projected for "
                      f"{e['project_pairs']:,} pairs: {e['projected_seconds'] / 60:.1f} min, "
                      f"{e['projected_bytes'] / 1e6:.0f} MB"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--maps", type=int, default=2000, help="random maps per list size")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(range(1, 9)))
    parser.add_argument("--engine-pairs", type=int, default=3000, help="0 skips the engine")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--chunk-pairs", type=int, default=250)
    parser.add_argument("--project", type=int, default=150_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    result: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "platform": platform.platform(), "craft_sim": craft_sim.__version__},
        "argv": sys.argv[1:],
    }
    result["demos"] = demos_per_second(args.seconds, args.seed)
    result["sizes"] = [quality(s, args.maps, args.seed) for s in args.sizes]
    if args.engine_pairs:
        result["engine"] = engine(args.engine_pairs, args.workers, args.chunk_pairs,
                                  args.project)
    print(table(result), file=sys.stderr)
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

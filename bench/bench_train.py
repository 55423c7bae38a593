#!/usr/bin/env python3
"""Training throughput, side by side: today's loop (the code of BASELINE_COMMIT, extracted
with `git archive`) against this tree's loop in its settings, each a real
`scripts/train.py` run (or `torchrun` of it) on the same data for the same budget, the
settings alternated over the repeats so that machine noise hits all alike. The figure of
a run is its own samples/s over its training steps (train_summary.json; loading the data
is not counted).

    python bench/bench_train.py --data data/paper --out runs/bench_train.json

Settings (CASE+CI+L, CPV's sizes, batch 256, k 4, one step t per pair unless m8):
  today        BASELINE_COMMIT's loop, 1 process, torch's default threads (2 here)
  1x2 fp32     this loop, 1 process x 2 threads
  1x2 bf16     ... with bf16 autocast
  2x1 fp32     2 processes x 1 thread (torchrun, DDP over gloo)
  2x1 bf16     ... with bf16 autocast
  2x1 bf16 m8  ... 8 steps t per pair sharing its U_0, U_N, R_0, R_T (faster per sample,
               slower to learn per sample: docs/benchmarks.md)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "craft_sim"))
from craft_sim.files import atomic_write_bytes  # noqa: E402

BASELINE_COMMIT = "4356719"  # main before the fast loop (issue 9)

SETTINGS = {
    "today": {"tree": "baseline", "nproc": 1, "args": []},
    "1x2 fp32": {"tree": "this", "nproc": 1, "args": ["--threads", "2", "--precision", "fp32"]},
    "1x2 bf16": {"tree": "this", "nproc": 1, "args": ["--threads", "2", "--precision", "bf16"]},
    "2x1 fp32": {"tree": "this", "nproc": 2, "args": ["--threads", "1", "--precision", "fp32"]},
    "2x1 bf16": {"tree": "this", "nproc": 2, "args": ["--threads", "1", "--precision", "bf16"]},
    "2x1 bf16 m8": {"tree": "this", "nproc": 2,
                    "args": ["--threads", "1", "--precision", "bf16", "--steps-per-pair", "8"]},
}


def extract_baseline(dest: Path) -> Path:
    """BASELINE_COMMIT's files under dest (no checkout: the working tree is untouched)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", BASELINE_COMMIT],
                             capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def run_one(setting: str, tree: Path, data: str, samples: int, variant: str,
            runs: Path) -> float:
    spec = SETTINGS[setting]
    env = dict(os.environ)
    # The tree's own cores first on the path (the venv's .pth points at this tree).
    env["PYTHONPATH"] = os.pathsep.join([str(tree / "craft_sim"), str(tree / "case_agent"),
                                         env.get("PYTHONPATH", "")])
    name = setting.replace(" ", "_")
    shutil.rmtree(runs / name, ignore_errors=True)
    script = [str(tree / "scripts" / "train.py"), "--data", data, "--variant", variant,
              "--samples", str(samples), "--runs-dir", str(runs), "--name", name,
              "--no-progress-bar", "--checkpoint-every", "100000", *spec["args"]]
    if spec["nproc"] > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={spec['nproc']}", *script]
    else:
        cmd = [sys.executable, *script]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if proc.returncode != 0:
        raise SystemExit(f"{setting}: train.py failed ({proc.returncode}):\n"
                         f"{proc.stderr[-3000:]}")
    return float(json.loads((runs / name / "train_summary.json").read_text())["samples_per_s"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/paper")
    p.add_argument("--variant", default="case_ci_l")
    p.add_argument("--samples", type=int, default=51_200, help="budget of each run")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--out", default=None)
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        tmp = Path(tmp)
        trees = {"this": ROOT, "baseline": extract_baseline(tmp / "baseline")}
        figures: dict[str, list[float]] = {s: [] for s in a.settings}
        loads = []
        for r in range(a.repeats):
            for setting in a.settings:
                loads.append(os.getloadavg()[0])
                sps = run_one(setting, trees[SETTINGS[setting]["tree"]], a.data, a.samples,
                              a.variant, tmp / "runs")
                figures[setting].append(sps)
                print(f"repeat {r}: {setting}: {sps:,.0f} samples/s", file=sys.stderr)
    base = statistics.median(figures["today"]) if "today" in figures else None
    rows = {s: {"samples_per_s": statistics.median(v), "runs": v,
                "ratio_to_today": statistics.median(v) / base if base else None}
            for s, v in figures.items()}
    result = {"variant": a.variant, "samples_per_run": a.samples, "repeats": a.repeats,
              "baseline_commit": BASELINE_COMMIT, "cpus": os.cpu_count(),
              "load_average_at_starts": loads, "time": time.strftime("%Y-%m-%d %H:%M"),
              "settings": {s: SETTINGS[s] for s in figures}, "results": rows}
    print(json.dumps(result, indent=2))
    print("| setting | samples/s (median) | ratio to today |\n|---|---:|---:|", file=sys.stderr)
    for s, row in rows.items():
        ratio = "-" if row["ratio_to_today"] is None else f"{row['ratio_to_today']:.2f}"
        print(f"| {s} | {row['samples_per_s']:,.0f} | {ratio} |", file=sys.stderr)
    if a.out:
        atomic_write_bytes(a.out, (json.dumps(result, indent=2) + "\n").encode())


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Training curves of finished runs, from their TensorBoard logs: the mean of a logged
scalar (default train/accuracy) over windows of the sample budget.

    python scripts/train_curve.py runs/report/case_ci_k4_s0 runs/report/case_k4_s0 \
        --window 500000
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from case_agent.train import logged_scalars


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="run folders (runs/NAME)")
    p.add_argument("--tag", default="train/accuracy")
    p.add_argument("--window", type=int, default=500_000, help="samples per column")
    a = p.parse_args(argv)
    if a.window < 1:
        p.error("--window must be >= 1")
    curves = {}
    for run in a.runs:
        if not run.is_dir():
            print(f"error: {run}: no such run folder", file=sys.stderr)
            return 2
        values = logged_scalars(run, a.tag)
        if not values:
            print(f"error: {run}: no {a.tag!r} in its TensorBoard logs", file=sys.stderr)
            return 2
        curves[run] = values
    # The last logged step of a run overshoots its budget by up to a batch: round.
    n_cols = max(1, max(round(max(v) / a.window) for v in curves.values()))
    edges = [(i * a.window, (i + 1) * a.window) for i in range(n_cols)]
    edges[-1] = (edges[-1][0], max(max(v) for v in curves.values()))
    print(f"mean {a.tag} per window of {a.window:,} samples")
    print("| run | " + " | ".join(f"{lo / 1e6:.3g}-{hi / 1e6:.3g}M" for lo, hi in edges) + " |")
    print("|---|" + "---:|" * n_cols)
    for run, values in curves.items():
        cells = []
        for lo, hi in edges:  # a window holds the samples lo < s <= hi
            inside = [v for s, v in values.items() if lo < s <= hi]
            cells.append(f"{statistics.mean(inside):.3f}" if inside else "-")
        print(f"| `{run.name}` | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

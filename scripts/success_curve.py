#!/usr/bin/env python3
"""Unseen-task success against training time: every snapshot of the given runs
(train.py --snapshot-every) evaluated on the same episodes, a table and a plot.

    python scripts/success_curve.py runs/agent/case_ci_w128_s0 runs/old/case_ci_l_k4_s0 \
        --episodes 700 --plot docs/success_vs_hours.png

Each snapshot's evaluation is kept next to it (snapshots/eval_<samples>_<episodes>.json, with
_seed<S> before .json for a --seed other than the default), so a rerun evaluates only new
snapshots; a kept one of other episodes (its config) is evaluated again.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import torch
import tyro

from case_agent.checkpoint import (load_checkpoint, model_from_checkpoint, policy_defaults,
                                   training_test_fraction)
from case_agent.evaluate import (EvalConfig, config_record, make_episodes, run_episodes,
                                 summarize)
from case_agent.network_policy import NetworkPolicy
from craft_sim.files import atomic_path, atomic_write_json, why_unwritable


def snapshots(run: Path) -> list[Path]:
    """train.py's snapshots of a run, model_<samples>.pt, by samples (other files left)."""
    found = [p for p in (run / "snapshots").glob("model_*.pt")
             if p.stem.split("_", 1)[1].isdigit()]
    return sorted(found, key=lambda p: int(p.stem.split("_")[1]))


def evaluation_path(path: Path, episodes_config: EvalConfig) -> Path:
    """Where a snapshot's evaluation is kept: eval_<samples>_<episodes>.json for the
    evaluation's default seed, eval_<samples>_<episodes>_seed<S>.json for another."""
    seed = "" if episodes_config.seed == EvalConfig.seed else f"_seed{episodes_config.seed}"
    return path.with_name(f"eval_{path.stem.split('_')[1]}_{episodes_config.episodes}"
                          f"{seed}.json")


def evaluate_snapshot(path: Path, episodes_config: EvalConfig, cache: dict) -> dict:
    out = evaluation_path(path, episodes_config)
    if out.exists():
        kept = json.loads(out.read_text())
        if kept.get("config") == config_record(episodes_config):
            return kept  # else of other episodes (another test fraction): evaluated again
    payload = load_checkpoint(path)
    fraction = training_test_fraction(payload)
    if fraction is not None and fraction != episodes_config.test_fraction:
        raise ValueError(f"{path}: trained on test fraction {fraction}, the episodes use "
                         f"{episodes_config.test_fraction}")
    model = model_from_checkpoint(payload, path)
    key = episodes_config
    if key not in cache:
        cache[key] = make_episodes(episodes_config)
    k = policy_defaults(payload, path).k
    policy = NetworkPolicy(model, k=k, progress=episodes_config.progress,
                           seed=episodes_config.seed)
    result = run_episodes(cache[key], policy, batch=episodes_config.batch)
    summary = summarize(result, episodes_config, {
        "checkpoint": str(path), "samples": int(path.stem.split("_")[1]),
        "train_seconds": float(payload.get("train_seconds", 0.0)), "k": k})
    atomic_write_json(out, summary)
    return summary


@dataclass(frozen=True)
class CurveCommand:
    """Unseen-task success against training time, one curve per run folder."""

    # The run folders (train.py --snapshot-every): one curve each.
    runs: tyro.conf.Positional[tuple[Path, ...]]
    episodes: int = 700  # unseen-task episodes per snapshot (the same ones for every one)
    seed: int = EvalConfig.seed  # of the episodes and the sampled actions
    threads: int = 1  # torch intra-op threads
    plot: Path | None = None  # write the plot here (PNG)
    # A figure measured elsewhere (say where in LABEL), drawn as a point; repeatable.
    known: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()


def main(argv: list[str] | None = None) -> int:
    a = tyro.cli(CurveCommand, args=argv, prog="scripts/success_curve.py")
    if not a.runs:
        print("error: give one run folder or more", file=sys.stderr)
        return 2
    if a.threads < 1:
        print(f"error: --threads must be >= 1, got {a.threads}", file=sys.stderr)
        return 2
    if (why := why_unwritable(a.plot)) is not None:  # before the evaluations, not after
        print(f"error: --plot {why}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    known = []
    for item in a.known:
        try:
            label, hours, success = item.rsplit(":", 2)
            known.append((label, float(hours), float(success)))
        except ValueError:
            print(f"error: --known {item!r}: expected LABEL:HOURS:SUCCESS", file=sys.stderr)
            return 2
    cache: dict = {}
    curves: dict[str, list[dict]] = {}
    for run in a.runs:
        snaps = snapshots(run)
        if not snaps:
            print(f"error: {run}: no snapshots (train with --snapshot-every)", file=sys.stderr)
            return 2
        try:
            fraction = training_test_fraction(load_checkpoint(snaps[0]))
            config = EvalConfig(episodes=a.episodes, seed=a.seed,
                                test_fraction=fraction if fraction is not None
                                else EvalConfig.test_fraction)
            curves[str(run)] = [evaluate_snapshot(s, config, cache) for s in snaps]
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(f"unseen-task success ({a.episodes} episodes, seed {a.seed}, latent waypoints, "
          "sampled actions)")
    print("| run | samples | training hours | success | 8 tasks |\n|---|---:|---:|---:|---:|")
    for run, rows in curves.items():
        for r in rows:
            eight = r["per_size"].get("8", {}).get("success")
            print(f"| `{run}` | {r['samples']:,} | {r['train_seconds'] / 3600:.2f} | "
                  f"{r['success']:.3f} | {'-' if eight is None else f'{eight:.2f}'} |")
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for run, rows in curves.items():
            ax.plot([r["train_seconds"] / 3600 for r in rows], [r["success"] for r in rows],
                    marker="o", label=Path(run).name)
        for i, (label, hours, success) in enumerate(known):
            ax.plot([hours], [success], marker="sx^v"[i % 4], linestyle="none", color="gray",
                    label=label)
        ax.set_xlabel("training hours on this machine")
        ax.set_ylabel(f"unseen-task success ({a.episodes} episodes)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        with atomic_path(a.plot) as tmp:
            fig.savefig(tmp, format="png", dpi=120)
        print(f"wrote {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

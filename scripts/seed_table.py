#!/usr/bin/env python3
"""One recipe over several seeds: each model (one per training seed) evaluated on the same
unseen-task episodes and on the same held-out expert states, then best / mean / std over
the seeds, per number of tasks: the table of docs/results.md, "This project's agent".

    python scripts/seed_table.py case_agent/checkpoints/default.pt \
        runs/agent/case_ci_w128_s1/model.pt runs/agent/case_ci_w128_s2/model.pt

Evaluations are scripts/evaluate.py's (latent waypoints, sampled actions, its --out JSON),
kept in --work and redone only when their model is newer; held-out accuracy is the
argmax accuracy on case_agent.heldout's states (what TensorBoard's heldout/accuracy logs).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import torch
import tyro

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from case_agent.evaluate import EvalConfig, best_mean_std
from case_agent.heldout import HeldOutStates, check_heldout_split
from case_agent.run_jobs import (evaluate_command, evaluation_current, run_script,
                                 single_thread_env)
from case_agent.train_config import MAX_HELDOUT_STATES
from craft_sim.files import atomic_write_json, why_unwritable
from craft_sim.oneshot.episode import EVAL_SIZES

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class SeedTableCommand:
    """One recipe over several seeds (scripts/seed_table.py)"""

    # the models, one per training seed
    checkpoints: Annotated[tuple[Path, ...], tyro.conf.Positional]
    episodes: int = 700  # evaluate.py --episodes
    seed: int = EvalConfig.seed  # evaluate.py --seed: the same episodes for every model
    data: str = "data/paper"  # whose test split holds the held-out states
    heldout_states: int = 4096  # as train.py's --heldout-states
    work: Path = Path("runs/seed_table")  # evaluations are kept here
    out: Path | None = None  # also write the table's figures as JSON here


def label(checkpoint: Path) -> str:
    """A run's model by its run's name, any other file by its own, and the file's place:
    two runs of one name in two folders are two models, not one evaluation."""
    name = checkpoint.parent.name if checkpoint.name == "model.pt" else checkpoint.stem
    place = hashlib.sha256(str(checkpoint.resolve()).encode()).hexdigest()[:8]
    return f"{name}-{place}"


def evaluation(cmd: SeedTableCommand, checkpoint: Path) -> dict:
    out = cmd.work / f"{label(checkpoint)}_eval_{cmd.episodes}_seed{cmd.seed}.json"
    if not evaluation_current(out, checkpoint.parent, checkpoint.name):
        run_script(evaluate_command(checkpoint.resolve(), out.resolve(), cmd.episodes,
                                    cmd.seed, "latent"), ROOT, single_thread_env())
    return json.loads(out.read_text())


def heldout_accuracy(cmd: SeedTableCommand, checkpoint: Path) -> float:
    out = cmd.work / f"{label(checkpoint)}_heldout_{cmd.heldout_states}.json"
    if evaluation_current(out, checkpoint.parent, checkpoint.name):
        return json.loads(out.read_text())["accuracy"]
    payload = load_checkpoint(checkpoint)
    model = model_from_checkpoint(payload, checkpoint).eval()
    k = policy_defaults(payload, checkpoint).k  # (its split: checked by main before any work)
    accuracy = HeldOutStates(cmd.data, cmd.heldout_states, k).evaluate(model)["accuracy"]
    atomic_write_json(out, {"checkpoint": str(checkpoint), "accuracy": accuracy})
    return accuracy


def main(argv: list[str] | None = None) -> int:
    cmd = tyro.cli(SeedTableCommand, args=argv, prog="scripts/seed_table.py",
                   description=__doc__.splitlines()[0])
    if not cmd.checkpoints:
        print("error: give one checkpoint or more", file=sys.stderr)
        return 2
    if cmd.episodes < len(EVAL_SIZES) or not 1 <= cmd.heldout_states <= MAX_HELDOUT_STATES:
        # the table has a column per list size: at least one episode of each
        print(f"error: --episodes must be >= {len(EVAL_SIZES)} (one per list size) and "
              f"--heldout-states in 1..{MAX_HELDOUT_STATES}, got {cmd.episodes} and "
              f"{cmd.heldout_states}", file=sys.stderr)
        return 2
    if (why := why_unwritable(cmd.out)) is not None:  # before the work, not after it
        print(f"error: --out {why}", file=sys.stderr)
        return 2
    missing = [str(c) for c in cmd.checkpoints if not c.is_file()]
    if missing:
        print(f"error: no such checkpoint: {', '.join(missing)}", file=sys.stderr)
        return 2
    twice = sorted({str(c) for c in cmd.checkpoints
                    if [d.resolve() for d in cmd.checkpoints].count(c.resolve()) > 1})
    if twice:
        print(f"error: a checkpoint given twice: {', '.join(twice)}", file=sys.stderr)
        return 2
    if not (Path(cmd.data) / "meta.json").exists():
        print(f"error: no dataset at {cmd.data} (make it with scripts/generate_data.py)",
              file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        for checkpoint in cmd.checkpoints:  # every refusal before the first evaluation
            payload = load_checkpoint(checkpoint)
            model_from_checkpoint(payload, checkpoint)  # its weights fit its network
            check_heldout_split(cmd.data, payload, checkpoint)
            policy_defaults(payload, checkpoint)  # its k, read for the held-out states
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        cmd.work.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"error: --work {cmd.work}: cannot make it: {e.strerror or e}", file=sys.stderr)
        return 2
    rows = []
    for checkpoint in cmd.checkpoints:
        try:
            ev = evaluation(cmd, checkpoint)
        except subprocess.CalledProcessError as e:  # its own message is above
            print(f"error: scripts/evaluate.py failed on {checkpoint} (exit status "
                  f"{e.returncode})", file=sys.stderr)
            return 1
        rows.append({"model": str(checkpoint), "success": ev["success"],
                     "per_size": {s: ev["per_size"][str(s)]["success"] for s in EVAL_SIZES},
                     "heldout_accuracy": heldout_accuracy(cmd, checkpoint)})
    sizes = " | ".join(str(s) for s in EVAL_SIZES)
    lines = [f"| model | success | {sizes} tasks | held-out accuracy |",
             "|---|---:|" + "---:|" * len(EVAL_SIZES) + "---:|"]
    for r in rows:
        per = " | ".join(f"{r['per_size'][s]:.2f}" for s in EVAL_SIZES)
        lines.append(f"| `{r['model']}` | {r['success']:.3f} | {per} | "
                     f"{r['heldout_accuracy']:.3f} |")
    summary = {"success": best_mean_std([r["success"] for r in rows]),
               "heldout_accuracy": best_mean_std([r["heldout_accuracy"] for r in rows]),
               "per_size": {s: best_mean_std([r["per_size"][s] for r in rows])
                            for s in EVAL_SIZES}}
    for i, what in enumerate(("best", "mean", "std")):
        per = " | ".join(f"{summary['per_size'][s][i]:.2f}" for s in EVAL_SIZES)
        lines.append(f"| **{what}** over {len(rows)} seeds | {summary['success'][i]:.3f} | "
                     f"{per} | {summary['heldout_accuracy'][i]:.3f} |")
    print("\n".join(lines))
    if cmd.out is not None:
        atomic_write_json(cmd.out, {"episodes": cmd.episodes, "seed": cmd.seed,
                                    "rows": rows, "best_mean_std": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())

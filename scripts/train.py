#!/usr/bin/env python3
"""Train a CASE agent (or a baseline) offline on paired demonstrations.

    python scripts/train.py --data data/paper --variant case_ci_l --k 4 --seed 0 \
        --samples 1000000

Every field of TrainConfig (case_agent/train.py) is a flag, its ModelConfig's too
(--variant, --channels, --hidden, ...): --help lists them.

The run lives in runs/<name>/ (config, TensorBoard logs, checkpoint.pt, model.pt).
Killing it and rerunning the same command resumes from the last checkpoint. Both cores
(or several machines) in one run, DDP over gloo, each process one thread:

    torchrun --nproc-per-node 2 scripts/train.py --data data/paper --threads 1 ...

--stop-after-minutes M ends the sitting at the first checkpoint after M minutes of training
(exit status 0, no model.pt: torchrun takes any other status for a failure); the same command
resumes it.
"""

from __future__ import annotations

import json
import os
import sys

import tyro

from case_agent.train import TrainConfig, train


def parse_args(argv: list[str] | None) -> TrainConfig:
    """TrainConfig from the command line: one flag per field, the model's fields without a
    prefix (--channels, not --model.channels). A bad flag or value: a message naming it,
    exit status 2."""
    return tyro.cli(TrainConfig, args=argv, prog="scripts/train.py",
                    description=__doc__.splitlines()[0],
                    config=(tyro.conf.OmitArgPrefixes,))


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    try:
        summary = train(config)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    leader = os.environ.get("RANK", "0") == "0"  # torchrun: one report, from rank 0
    if leader:
        print(json.dumps(summary, indent=2))
    if summary.get("stopped_at") is not None:
        if leader:
            print(f"stopped at step {summary['stopped_at']} of {summary['steps']} "
                  f"(--stop-after-minutes {config.stop_after_minutes}); the same command "
                  f"resumes it from {config.run_dir / 'checkpoint.pt'}", file=sys.stderr)
        return 0  # what was asked (torchrun takes any other status for a failed worker)
    if leader:
        print(f"model: {config.run_dir / 'model.pt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

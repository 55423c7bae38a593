#!/usr/bin/env python3
"""Train a CASE agent (or a baseline) offline on paired demonstrations.

    python scripts/train.py --data data/paper --variant case_ci_l --k 4 --seed 0 \
        --samples 1000000

The run lives in runs/<name>/ (config, TensorBoard logs, checkpoint.pt, model.pt).
Killing it and rerunning the same command resumes from the last checkpoint. Both cores
(or several machines) in one run, DDP over gloo, each process one thread:

    torchrun --nproc-per-node 2 scripts/train.py --data data/paper --threads 1 ...
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import fields

from case_agent.train import TrainConfig, train


def parse_args(argv: list[str] | None) -> TrainConfig:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in fields(TrainConfig):
        value = f.default  # the field's own default (the instance fills in `name`)
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=value)
        elif isinstance(value, tuple):
            parser.add_argument(flag, type=int, nargs=len(value), default=value,
                                metavar="N")
        else:
            parser.add_argument(flag, type=type(value), default=value)
    args = parser.parse_args(argv)
    try:
        return TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig)})
    except ValueError as e:
        parser.error(str(e))
        raise  # unreachable: parser.error exits


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    try:
        summary = train(config)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if os.environ.get("RANK", "0") == "0":  # torchrun: one report, from rank 0
        print(json.dumps(summary, indent=2))
        print(f"model: {config.run_dir / 'model.pt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

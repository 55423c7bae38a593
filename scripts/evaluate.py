#!/usr/bin/env python3
"""Evaluate a trained agent on unseen task lists (one-shot, batched).

    python scripts/evaluate.py --checkpoint runs/case_ci_l_k4_s0/model.pt --episodes 1000 \
        --progress latent --out runs/case_ci_l_k4_s0/eval_latent.json
    python scripts/evaluate.py --expert-replay --episodes 100    # checks the harness itself
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint
from case_agent.evaluate import (EvalConfig, expert_replay_actor, format_table, make_episodes,
                                 policy_actor, run_episodes, summarize,
                                 training_test_fraction)
from case_agent.policy import LOOKAHEADS, PROGRESS_MODES, BatchPolicy
from craft_sim.files import atomic_write_json


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path)
    p.add_argument("--expert-replay", action="store_true",
                   help="replay the expert's own solutions instead of a model")
    p.add_argument("--episodes", type=int, default=EvalConfig.episodes)
    p.add_argument("--sizes", type=int, nargs="+", default=list(EvalConfig.sizes))
    p.add_argument("--split", default=EvalConfig.split, choices=("train", "test"))
    p.add_argument("--test-fraction", type=float, default=None,
                   help="the split's held-out fraction (default: the checkpoint's training "
                   f"split, else {EvalConfig.test_fraction})")
    p.add_argument("--seed", type=int, default=EvalConfig.seed)
    p.add_argument("--progress", default=EvalConfig.progress, choices=PROGRESS_MODES)
    p.add_argument("--greedy", action="store_true", help="argmax instead of sampling")
    p.add_argument("--k", type=int, default=None, help="lookahead (default: the run's k)")
    p.add_argument("--lookahead", choices=LOOKAHEADS, default="fixed",
                   help="fixed: I = p + k; latent: k chosen per step (case_agent/policy.py)")
    p.add_argument("--plan-source", choices=("reference", "goal"), default=None,
                   help="CPV models: plan from the reference (CPV-FULL) or the own goal")
    p.add_argument("--mask-noop", action="store_true",
                   help="never pick an action that changes nothing (this project's option)")
    p.add_argument("--reference", choices=("other_map", "own_map"), default="other_map",
                   help="own_map: a PRIVILEGED diagnostic, the reference is the episode's "
                   "own expert solution")
    p.add_argument("--batch", type=int, default=EvalConfig.batch)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    if (a.checkpoint is None) == (not a.expert_replay):
        p.error("give --checkpoint or --expert-replay (one of them)")
    if a.threads:
        torch.set_num_threads(a.threads)
    payload = None
    if not a.expert_replay:
        try:
            payload = load_checkpoint(a.checkpoint)
            model = model_from_checkpoint(payload, a.checkpoint)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    trained_fraction = training_test_fraction(payload) if payload else None
    if (a.test_fraction is not None and trained_fraction is not None
            and a.test_fraction != trained_fraction):
        # Another split would put training multisets among the "unseen" ones.
        print(f"error: --test-fraction {a.test_fraction} differs from the split "
              f"{a.checkpoint} was trained on ({trained_fraction})", file=sys.stderr)
        return 2
    fraction = next(f for f in (a.test_fraction, trained_fraction, EvalConfig.test_fraction)
                    if f is not None)
    try:
        config = EvalConfig(episodes=a.episodes, sizes=tuple(a.sizes), split=a.split,
                            test_fraction=fraction, seed=a.seed, progress=a.progress,
                            greedy=a.greedy, batch=a.batch, reference=a.reference)
    except ValueError as e:
        p.error(str(e))
    extra = {}
    if a.expert_replay:
        make_actor = expert_replay_actor
        extra["actor"] = "expert replay"
    else:
        k = a.k if a.k is not None else int(payload.get("train_config", {}).get("k", 4))
        policy = BatchPolicy(model, k=k, progress=a.progress, greedy=a.greedy, seed=a.seed,
                             plan_source=a.plan_source, mask_noop=a.mask_noop,
                             lookahead=a.lookahead)
        make_actor = policy_actor(policy)
        extra.update(checkpoint=str(a.checkpoint), variant=model.config.variant, k=k,
                     plan_source=policy.plan_source if model.config.is_cpv else None,
                     mask_noop=a.mask_noop, lookahead=a.lookahead)
    t0 = time.perf_counter()
    episodes = make_episodes(config)
    t1 = time.perf_counter()
    result = run_episodes(episodes, make_actor, batch=config.batch)
    t2 = time.perf_counter()
    extra.update(seconds_episodes=round(t1 - t0, 2), seconds_rollout=round(t2 - t1, 2))
    summary = summarize(result, config, extra)
    print(format_table(summary))
    print(f"episodes made in {t1 - t0:.1f} s, rolled out in {t2 - t1:.1f} s")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(a.out, summary)
        print(f"wrote {a.out}")
    else:
        print(json.dumps({k: summary[k] for k in ("success", "episodes")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

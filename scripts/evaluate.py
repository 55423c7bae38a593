#!/usr/bin/env python3
"""Evaluate a trained agent on unseen task lists (one-shot, batched).

    python scripts/evaluate.py --checkpoint runs/case_ci_l_k4_s0/model.pt --episodes 1000 \
        --progress latent --out runs/case_ci_l_k4_s0/eval_latent.json
    python scripts/evaluate.py --expert-replay --episodes 100    # checks the harness itself
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import tyro

from case_agent.evaluate import (EvalConfig, format_table, make_episodes, run_episodes,
                                 summarize)
from case_agent.expert_policy import ExpertPolicy
from case_agent.policy import LOOKAHEADS, Policy
from craft_sim.files import atomic_write_json, why_unwritable
from craft_sim.oneshot.episode import NoSolvableMap


@dataclass(frozen=True)
class EvaluateCommand:
    """Evaluate a trained agent on unseen task lists (one-shot, batched). With
    --checkpoint, --k, --progress and --test-fraction default to what the checkpoint
    records (its trained k, its progress mode, the split it was trained on)."""

    checkpoint: Path | None = None  # the agent's checkpoint (or --expert-replay)
    # More checkpoints (the same variant, k and split) acting with --checkpoint as one:
    # the mean of their log-probabilities (network_policy.EnsemblePolicy)
    ensemble: tuple[Path, ...] = ()
    # Play the PRIVILEGED expert (it plans from the world state) instead of a model: it
    # replays each episode's own solution, which checks the harness.
    expert_replay: bool = False
    # The episodes and how they are played (case_agent.evaluate.EvalConfig).
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    k: int | None = None  # waypoint lookahead (default: the checkpoint's trained k)
    # fixed: I = p + k; latent: k chosen per step (case_agent/case_agent/policy.py)
    lookahead: Literal[LOOKAHEADS] = "fixed"
    # CPV models: plan from the reference (CPV-FULL) or the own goal (default: the variant's)
    plan_source: Literal["reference", "goal"] | None = None
    mask_noop: bool = False  # never pick an action that changes nothing (this project's)
    # sampled actions: softmax(logits / temperature); 1 = the protocol's plain softmax
    temperature: float = 1.0
    threads: int = 0  # torch intra-op threads; 0 = torch's default
    out: Path | None = None  # write the summary here as JSON

    def __post_init__(self) -> None:
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")


def parse_args(argv: list[str] | None, default: EvaluateCommand | None = None
               ) -> EvaluateCommand:
    """The command line: EvaluateCommand's fields, EvalConfig's without a prefix. A bad
    flag or value: a message naming it, exit status 2."""
    return tyro.cli(EvaluateCommand, args=argv, default=default, prog="scripts/evaluate.py",
                    config=(tyro.conf.OmitArgPrefixes,))


def fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    if (a.checkpoint is None) == (not a.expert_replay):
        return fail("give --checkpoint or --expert-replay (one of them)")
    if a.ensemble and a.checkpoint is None:
        return fail("--ensemble needs --checkpoint (the first member)")
    if (why := why_unwritable(a.out)) is not None:  # before the episodes, not after them
        return fail(f"--out {why}")
    payload: dict[str, Any] | None = None
    if a.checkpoint is not None:
        # torch only for a model: --help, a bad flag and --expert-replay need none (5 s)
        import torch

        from case_agent.checkpoint import (load_checkpoint, model_from_checkpoint,
                                           policy_defaults, training_test_fraction)
        from case_agent.network_policy import EnsemblePolicy, NetworkPolicy
        try:
            payload = load_checkpoint(a.checkpoint)
            model = model_from_checkpoint(payload, a.checkpoint)
            recorded = policy_defaults(payload, a.checkpoint)
            members = [model]
            for path in a.ensemble:
                other = load_checkpoint(path)
                members.append(model_from_checkpoint(other, path))
                if (policy_defaults(other, path).k, training_test_fraction(other)) != (
                        recorded.k, training_test_fraction(payload)):
                    raise ValueError(f"--ensemble {path}: trained with another k or split "
                                     f"than {a.checkpoint}")
            trained_fraction = training_test_fraction(payload)
        except ValueError as e:
            return fail(str(e))
        # The command line again, its defaults now the checkpoint's: a flag still wins.
        a = parse_args(argv, replace(a, k=recorded.k, evaluation=replace(
            EvalConfig(), progress=recorded.progress,
            test_fraction=(EvalConfig.test_fraction if trained_fraction is None
                           else trained_fraction))))
        if trained_fraction is not None and a.evaluation.test_fraction != trained_fraction:
            # Another split would put training multisets among the "unseen" ones.
            return fail(f"--test-fraction {a.evaluation.test_fraction} differs from the "
                        f"split {a.checkpoint} was trained on ({trained_fraction})")
        if trained_fraction is None:
            # Unknown, so not checked: "unseen" may hold lists the model was trained on.
            print(f"warning: {a.checkpoint} records no data split and its training data is "
                  f"not at hand: cannot check that the test split "
                  f"({a.evaluation.test_fraction}) holds only task lists it never saw",
                  file=sys.stderr)
        if a.threads:
            torch.set_num_threads(a.threads)
    config = a.evaluation
    extra: dict[str, Any] = {}
    policy: Policy
    if payload is None:
        policy = ExpertPolicy()
        extra["actor"] = "expert replay"
    else:
        how = dict(k=a.k, progress=config.progress, greedy=config.greedy, seed=config.seed,
                   plan_source=a.plan_source, mask_noop=a.mask_noop, lookahead=a.lookahead,
                   temperature=a.temperature)
        try:
            policy = (EnsemblePolicy(members, **how) if a.ensemble
                      else NetworkPolicy(model, **how))
        except ValueError as e:
            return fail(str(e))
        if a.ensemble:
            extra["ensemble"] = [str(p) for p in a.ensemble]
        extra.update(checkpoint=str(a.checkpoint), variant=model.config.variant, k=a.k,
                     split_checked=trained_fraction is not None,
                     plan_source=policy.plan_source if model.config.is_cpv else None,
                     mask_noop=a.mask_noop, lookahead=a.lookahead, temperature=a.temperature)
    t0 = time.perf_counter()
    try:
        episodes = make_episodes(config)
    except NoSolvableMap as e:  # e.g. a list size the world has no room for
        return fail(f"--sizes {' '.join(map(str, config.sizes))}: {e}")
    t1 = time.perf_counter()
    result = run_episodes(episodes, policy, batch=config.batch)
    t2 = time.perf_counter()
    extra.update(seconds_episodes=round(t1 - t0, 2), seconds_rollout=round(t2 - t1, 2))
    summary = summarize(result, config, extra)
    print(format_table(summary))
    print(f"episodes made in {t1 - t0:.1f} s, rolled out in {t2 - t1:.1f} s")
    if a.out:
        try:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(a.out, summary)
        except OSError as e:  # the table above is the result all the same
            print(json.dumps({k: summary[k] for k in ("success", "episodes")}))
            return fail(f"--out {a.out}: cannot write it: {e}")
        print(f"wrote {a.out}")
    else:
        print(json.dumps({k: summary[k] for k in ("success", "episodes")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

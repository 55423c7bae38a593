#!/usr/bin/env python3
"""Why do episodes fail? Rolls a checkpoint out on unseen-task episodes (as
scripts/evaluate.py does) and reports, for the failed ones: the share of the required
events done, how many end stuck (one cell for their last 50 steps) or oscillating (two
cells), the missing events, the action distribution, and how often the waypoint is
already the reference's end R_T.

    python scripts/diagnose.py --checkpoint runs/report/case_ci_k4_s0/model.pt --episodes 140
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from case_agent.evaluate import EvalConfig, make_episodes
from case_agent.network_policy import NetworkPolicy
from case_agent.policy import PROGRESS_MODES
from craft_sim import CraftConfig, VecConfig, VecCraftEnv
from craft_sim.world.rules import RULES
from craft_sim.world.tasks import required_events


@dataclass(frozen=True)
class DiagnoseCommand:
    """Why do episodes fail? (scripts/diagnose.py)"""

    checkpoint: Path  # the agent's checkpoint
    episodes: int = 140  # unseen-task episodes (EvalConfig's sizes, one list per episode)
    seed: int = EvalConfig.seed  # of the episodes and the sampled actions
    progress: Literal[PROGRESS_MODES] | None = None  # default: the checkpoint's
    threads: int = 1  # torch intra-op threads


def main(argv: list[str] | None = None) -> int:
    a = tyro.cli(DiagnoseCommand, args=argv, prog="scripts/diagnose.py")
    if a.threads < 1:
        print(f"error: --threads must be >= 1, got {a.threads}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    try:
        payload = load_checkpoint(a.checkpoint)
        model = model_from_checkpoint(payload, a.checkpoint)
        recorded = policy_defaults(payload, a.checkpoint)
        progress = recorded.progress if a.progress is None else a.progress
        config = EvalConfig(episodes=a.episodes, seed=a.seed, progress=progress)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    eps = make_episodes(config)
    policy = NetworkPolicy(model, k=recorded.k, progress=progress, seed=a.seed)
    env = VecCraftEnv(VecConfig(num_envs=len(eps), env=CraftConfig()))
    obs, _ = env.reset(options=[{"tasks": list(e.tasks), "layout": e.layout} for e in eps])
    policy.begin(eps, obs)
    reference_end = np.array([e.T for e in eps])
    t, actions, cells, at_end = 0, [], [], np.zeros(len(eps))
    while not env.done.all():
        rows = np.flatnonzero(~env.done)
        step = np.full(len(eps), -1)
        step[rows], idx = policy.act(obs[rows], t, rows)
        if idx is not None:  # CASE: count the steps whose waypoint is the reference's end
            at_end[rows] += idx == reference_end[rows]
        actions.append(step)
        cells.append(env.agent.copy())
        obs, _, _, _, _ = env.step(np.maximum(step, 0))
        t += 1
    acts, cells = np.array(actions), np.array(cells)
    failed = np.flatnonzero(~env.success)
    n_steps = (acts >= 0).sum(0)
    end_share = at_end / np.maximum(n_steps, 1)
    req = np.array([required_events(e.tasks) for e in eps])
    done_share = np.minimum(env.events, req).sum(1) / req.sum(1)
    last = [len(set(cells[-50:, i].tolist())) for i in failed]
    taken = acts[acts >= 0]
    report = {
        "checkpoint": str(a.checkpoint), "episodes": len(eps), "progress": progress,
        "success": float(env.success.mean()), "failed": int(len(failed)),
        "failed_share_of_required_events_done": float(done_share[failed].mean())
        if len(failed) else None,
        "failed_stuck_in_one_cell_last_50_steps": int(sum(n == 1 for n in last)),
        "failed_oscillating_between_two_cells": int(sum(n == 2 for n in last)),
        "failed_moving_around": int(sum(n > 2 for n in last)),
        "missing_events": dict(zip(RULES.events, np.maximum(req - env.events, 0)[failed]
                                   .sum(0).tolist())),
        # A waypoint that follows time (oracle, reference) reaches R_T while a slow agent
        # still has subtasks to do; the latent one follows the agent's own progress.
        "share_of_steps_with_waypoint_at_the_reference_end": {
            "succeeded": float(end_share[env.success].mean()) if env.success.any() else None,
            "failed": float(end_share[failed].mean()) if len(failed) else None},
        "action_distribution": dict(zip(RULES.actions, np.round(
            np.bincount(taken, minlength=len(RULES.actions)) / len(taken), 3).tolist())),
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

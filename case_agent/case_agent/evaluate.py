"""One-shot unseen-task evaluation, batched.

Each episode: a test multiset, a fresh map (solvable), the goal image U_N (the last frame
of an expert solution in that map; nothing else of it is given to the agent, except its
length N in the privileged 'oracle' progress mode), and one expert reference demo of the
same multiset in a different map. All episodes step together in a VecCraftEnv with one
policy call per step (a case_agent.policy.Policy: the network, or the PRIVILEGED expert
that checks the harness).
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from craft_sim import CraftConfig, VecConfig, VecCraftEnv
from craft_sim.oneshot.episode import (EVAL_SIZES, OTHER_MAP, OWN_MAP, Episode, evaluation_size,
                                       sample_episode)
from craft_sim.world.rules import RULES
from craft_sim.world.tasks import MAX_LIST_SIZE
from craft_sim.oneshot.split import TEST, TRAIN

from .policy import PRIVILEGED_MODES, PROGRESS_MODES, Policy, State


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 1000
    sizes: tuple[int, ...] = EVAL_SIZES  # cycled: episode i has sizes[i % len(sizes)]
    split: str = TEST
    test_fraction: float = 0.2
    seed: int = 10_000  # apart from training seeds
    progress: str = "latent"
    greedy: bool = False
    batch: int = 1000  # episodes stepped together
    # "other_map": the protocol (the reference solves the same multiset in another map);
    # "own_map": a diagnostic, PRIVILEGED: the reference is the episode's own expert
    # solution, so its order and timing match the agent's map exactly.
    reference: str = OTHER_MAP

    def __post_init__(self) -> None:
        if self.progress not in PROGRESS_MODES:
            raise ValueError(f"progress must be one of {PROGRESS_MODES}, got {self.progress!r}")
        if self.reference not in (OTHER_MAP, OWN_MAP):
            raise ValueError(f"reference must be 'other_map' or 'own_map', got "
                             f"{self.reference!r}")
        if self.episodes < 1 or self.batch < 1:
            raise ValueError("episodes and batch must be >= 1")
        if not self.sizes or not all(1 <= s <= MAX_LIST_SIZE for s in self.sizes):
            raise ValueError(f"sizes must name at least one task-list size, each 1.."
                             f"{MAX_LIST_SIZE} (the rules' largest), got {list(self.sizes)}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.split not in (TRAIN, TEST):
            raise ValueError(f"split must be {TRAIN!r} or {TEST!r}, got {self.split!r}")
        object.__setattr__(self, "sizes", tuple(int(s) for s in self.sizes))


def make_episodes(config: EvalConfig) -> list[Episode]:
    """The evaluation episodes, a function of the config only: episode i is the one-shot
    episode of key (config.seed, i) with a list of size sizes[i % len(sizes)]
    (``evaluation_size``) drawn from the split (craft_sim.oneshot.episode, the builder the
    ROS nodes and the data engine use too). ``run_episodes --seed S`` through ROS plays these
    very episodes (docs/ros.md)."""
    return [sample_episode(config.seed, i, evaluation_size(config.sizes, i), config.split,
                           config.test_fraction, reference_map=config.reference)
            for i in range(config.episodes)]


def run_episodes(episodes: Sequence[Episode], policy: Policy, batch: int = 1000
                 ) -> dict[str, Any]:
    """Step the episodes to the end with `policy` (case_agent.policy.Policy: begun on each
    batch of episodes, then asked for the actions of the running ones each step; one that
    needs_state is given their PRIVILEGED world states). Returns per-episode success,
    steps, sizes and the actions taken (one array each)."""
    success, steps, sizes, taken = [], [], [], []
    for start in range(0, len(episodes), batch):
        eps = list(episodes[start:start + batch])
        env = VecCraftEnv(VecConfig(num_envs=len(eps), env=CraftConfig()))
        obs, _ = env.reset(options=[{"tasks": list(e.tasks), "layout": e.layout} for e in eps])
        policy.begin(eps, obs)
        actions_of: list[list[int]] = [[] for _ in eps]
        t = 0
        while not env.done.all():
            rows = np.flatnonzero(~env.done)
            states = [world_state(env, r) for r in rows] if policy.needs_state else None
            actions = np.zeros(len(eps), dtype=np.int64)
            actions[rows], _ = policy.act(obs[rows], t, rows, states)
            for r in rows.tolist():
                actions_of[r].append(int(actions[r]))
            obs, _, _, _, _ = env.step(actions)
            t += 1
        success.append(env.success.copy())
        steps.append(env.steps.copy())
        sizes.append(np.array([len(e.tasks) for e in eps]))
        taken.extend(np.array(a, dtype=np.int64) for a in actions_of)
    return {"success": np.concatenate(success), "steps": np.concatenate(steps),
            "size": np.concatenate(sizes), "actions": taken}


def world_state(env: VecCraftEnv, i: int) -> State:
    """PRIVILEGED: episode i's world state, as craft_sim.oneshot.session.SimSession.state gives it
    (what the expert policy plans from)."""
    return {"step": int(env.steps[i]), "tasks": list(env.tasks[i]),
            "events": dict(zip(RULES.events, env.events[i].tolist())),
            "layout": env.world(i).to_layout()}


def config_record(config: EvalConfig) -> dict[str, Any]:
    """The evaluation's config as its summary records it (JSON's types)."""
    return {**asdict(config), "sizes": list(config.sizes)}


def summarize(result: dict[str, np.ndarray], config: EvalConfig,
              extra: dict[str, Any] | None = None) -> dict[str, Any]:
    ok, steps, size = result["success"], result["steps"], result["size"]
    per_size = {}
    for s in sorted(set(size.tolist())):
        m = size == s
        per_size[str(s)] = {"episodes": int(m.sum()), "success": float(ok[m].mean()),
                            "mean_success_length": float(steps[m & ok].mean())
                            if (m & ok).any() else None}
    return {
        "config": config_record(config),
        "privileged": config.progress in PRIVILEGED_MODES or config.reference == OWN_MAP,
        "episodes": int(len(ok)),
        "success": float(ok.mean()),
        "mean_success_length": float(steps[ok].mean()) if ok.any() else None,
        "per_size": per_size,
        **(extra or {}),
    }


def best_mean_std(xs: Sequence[float]) -> tuple[float, float, float]:
    """(best, mean, sample standard deviation) of one figure over seeds."""
    return max(xs), statistics.mean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0


def format_table(summary: dict[str, Any]) -> str:
    mode = summary["config"]["progress"]
    label = mode
    if mode in PRIVILEGED_MODES:
        label += " (PRIVILEGED: uses the expert length N)"
    if summary["config"].get("reference") == "own_map":
        label += "; reference = own-map expert solution (PRIVILEGED diagnostic)"
    lines = [f"progress mode: {label}; greedy: {summary['config']['greedy']}",
             "| tasks | episodes | success | mean length (successes) |",
             "|---|---|---|---|"]
    for s, row in summary["per_size"].items():
        length = "-" if row["mean_success_length"] is None else f"{row['mean_success_length']:.1f}"
        lines.append(f"| {s} | {row['episodes']} | {row['success']:.3f} | {length} |")
    overall = summary["mean_success_length"]
    lines.append(f"| all | {summary['episodes']} | {summary['success']:.3f} | "
                 f"{'-' if overall is None else f'{overall:.1f}'} |")
    return "\n".join(lines)

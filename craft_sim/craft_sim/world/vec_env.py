"""``VecCraftEnv``: B worlds stepped together as numpy arrays.

Same rules tables as World.step, same episode starts as CraftEnv (``start_episode`` with
one generator per world, seeded as gymnasium's vector envs seed: ``seed + i``), so B
single envs with the same seeds give exactly the same observations, rewards and flags
(tests/test_sim_vec_env.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from .env import CraftConfig
from .reset import start_episode
from .render import (OBS_SHAPE, block_view, cell_blocks, draw_status, hunger_byte,
                     render_batch, world_counts)
from .rules import DROP, N_ACTIONS, NOTHING, PICKUP, RULES
from .tasks import required_events
from .world import COLS, N_CELLS, N_MOVES, N_TYPES, NEXT_CELL, World

N_EVENTS = len(RULES.events)
_NEXT = np.array(NEXT_CELL + [list(range(N_CELLS))] * (N_ACTIONS - N_MOVES), dtype=np.int64)
_IS_MOVE = np.arange(N_ACTIONS) < N_MOVES
_BLOCKS = RULES.blocks  # (held + 1, type)
# _TRANS[h, t, u] = 1 when an object of type t becomes u (a removed object maps nowhere).
_TRANS = np.zeros((N_TYPES + 1, N_TYPES, N_TYPES), dtype=np.float32)
_EVENTS = np.zeros((N_TYPES + 1, N_TYPES, N_EVENTS), dtype=np.float32)
for _h in range(N_TYPES + 1):
    for _t in range(N_TYPES):
        if RULES.becomes[_h, _t] >= 0:
            _TRANS[_h, _t, RULES.becomes[_h, _t]] = 1
        if RULES.event_of[_h, _t] >= 0:
            _EVENTS[_h, _t, RULES.event_of[_h, _t]] = 1
_SETS_HUNGER = ~np.isnan(RULES.sets_hunger)
_HUNGER_VALUE = np.nan_to_num(RULES.sets_hunger)
_PICKUPABLE = RULES.pickupable


@dataclass(frozen=True)
class VecConfig:
    num_envs: int = 16
    env: CraftConfig = CraftConfig()
    # Reset a finished world within the same step; its last observation and info go to
    # info["final_obs"] / info["final_info"]. Without autoreset a finished world is frozen
    # (its actions are ignored) until reset(indices=...).
    autoreset: bool = False

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")


class VecCraftEnv:
    def __init__(self, config: VecConfig | None = None, **overrides: Any) -> None:
        self.config = config if config is not None else VecConfig(**overrides)
        b = self.num_envs = self.config.num_envs
        self.counts = np.zeros((b, N_CELLS, N_TYPES), dtype=np.int32)
        self.agent = np.zeros(b, dtype=np.int64)
        self.holding = np.full(b, NOTHING, dtype=np.int64)
        self.hunger = np.zeros(b, dtype=np.float64)
        self.events = np.zeros((b, N_EVENTS), dtype=np.int64)
        self.required = np.zeros((b, N_EVENTS), dtype=np.int64)
        self.steps = np.zeros(b, dtype=np.int64)
        self.step_limit = np.zeros(b, dtype=np.int64)
        self.success = np.zeros(b, dtype=bool)
        self.done = np.ones(b, dtype=bool)
        self.tasks: list[tuple[str, ...]] = [()] * b
        self.obs = np.zeros((b,) + OBS_SHAPE, dtype=np.uint8)
        self._obs_cells = block_view(self.obs)
        self._rngs: list[np.random.Generator | None] = [None] * b
        self._rows = np.arange(b)

    # --- reset ---------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: Mapping[str, Any] | Sequence[Mapping[str, Any] | None] | None = None,
              indices: Sequence[int] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all worlds, or those in `indices`. seed: an int (world i gets seed + i, as
        gymnasium's vector envs do) or one seed per reset world; options: one dict for all
        or one per reset world ({"tasks": [...], "layout": {...}})."""
        idx = list(range(self.num_envs)) if indices is None else [int(i) for i in indices]
        for i in idx:
            if not 0 <= i < self.num_envs:
                raise ValueError(f"indices: {i} is not in 0..{self.num_envs - 1}")
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + k for k in range(len(idx))]
        else:
            seeds = list(seed)
            if len(seeds) != len(idx):
                raise ValueError(f"seed: got {len(seeds)} seeds for {len(idx)} worlds")
        if options is None or isinstance(options, Mapping):
            opts = [options] * len(idx)
        else:
            opts = list(options)
            if len(opts) != len(idx):
                raise ValueError(f"options: got {len(opts)} dicts for {len(idx)} worlds")
        for i, s, o in zip(idx, seeds, opts):
            if s is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(s)
            world, tasks = start_episode(self._rngs[i], self.config.env, o)
            self._load(i, world, tasks)
        self._render_full(np.asarray(idx, dtype=np.int64))
        return self.obs.copy(), self._info()

    def _load(self, i: int, world: World, tasks: tuple[str, ...]) -> None:
        self.counts[i] = world_counts(world)
        self.agent[i] = world.agent
        self.holding[i] = world.holding
        self.hunger[i] = world.hunger
        self.events[i] = world.events
        self.tasks[i] = tasks
        self.required[i] = required_events(tasks)
        self.steps[i] = 0
        self.step_limit[i] = self.config.env.step_limit(len(tasks))
        self.success[i] = bool(np.all(self.events[i] >= self.required[i]))
        self.done[i] = False

    def _render_full(self, idx: np.ndarray) -> None:
        self.obs[idx] = render_batch(self.counts[idx], self.agent[idx], self.holding[idx],
                                     self.hunger[idx])

    # --- step ----------------------------------------------------------------------
    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, Any]]:
        a = self._check_actions(actions)
        rows = self._rows
        active = ~self.done
        before = self.agent.copy()

        target = _NEXT[a, before]
        tgt = np.where(target >= 0, target, before)
        m = np.flatnonzero(_IS_MOVE[a] & (target >= 0) & active)
        if m.size:
            tm = tgt[m]
            cell = self.counts[m, tm]  # (M, types) contents of the target cells
            h = self.holding[m] + 1
            present = cell > 0
            blocked = np.any(present & _BLOCKS[h], axis=1)
            # Every object in the target cell acts (also on a blocked move), as in
            # World.step; float32 products go through BLAS and stay exact.
            fcell = cell.astype(np.float32)[:, None, :]
            self.counts[m, tm] = np.matmul(fcell, _TRANS[h])[:, 0].astype(np.int32)
            self.events[m] += np.matmul(fcell, _EVENTS[h])[:, 0].astype(np.int64)
            sets = present & _SETS_HUNGER[h]
            hs = np.flatnonzero(np.any(sets, axis=1))
            if hs.size:
                last = N_TYPES - 1 - np.argmax(sets[hs, ::-1], axis=1)  # the last one wins
                self.hunger[m[hs]] = _HUNGER_VALUE[h[hs], last]
            enter = m[~blocked]
            self.agent[enter] = tgt[enter]

        here = self.counts[rows, before]
        pick = np.flatnonzero((a == PICKUP) & active & (self.holding == NOTHING)
                              & np.any((here > 0) & _PICKUPABLE, axis=1))
        if pick.size:
            first = np.argmax((here[pick] > 0) & _PICKUPABLE, axis=1)  # lowest type wins
            self.counts[pick, before[pick], first] -= 1
            self.holding[pick] = first
        drop = np.flatnonzero((a == DROP) & active & (self.holding != NOTHING)
                              & (here.sum(axis=1) == 0))
        if drop.size:
            self.counts[drop, before[drop], self.holding[drop]] += 1
            self.holding[drop] = NOTHING

        # Redraw the two cells an action can change, and the status row: the incremental
        # form of render_batch (tests/test_render_incremental.py).
        cells = np.stack([before, tgt], axis=1)  # (B, 2)
        blocks = cell_blocks(self.counts[rows[:, None], cells], cells == self.agent[:, None],
                             np.broadcast_to(self.holding[:, None], cells.shape))
        r, c = np.divmod(cells, COLS)
        self._obs_cells[rows[:, None], r, :, c] = blocks
        draw_status(self.obs, hunger_byte(self.hunger), self.holding != NOTHING)

        self.steps += active
        was_success = self.success.copy()
        self.success = np.all(self.events >= self.required, axis=1)
        reward = (self.success & ~was_success & active).astype(np.float64)
        terminated = self.success & active
        truncated = ~self.success & (self.steps >= self.step_limit) & active
        self.done |= terminated | truncated
        info = self._info()
        if self.config.autoreset and self.done.any():
            finished = np.flatnonzero(self.done)
            info["final_obs"] = {int(i): self.obs[i].copy() for i in finished}
            info["final_info"] = {int(i): self._info_of(i) for i in finished}
            for i in finished:
                world, tasks = start_episode(self._rngs[i], self.config.env, None)
                self._load(int(i), world, tasks)
            self._render_full(finished)
        return self.obs.copy(), reward, terminated, truncated, info

    def _check_actions(self, actions: Any) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},), got {a.shape}")
        if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions must be integers in 0..{N_ACTIONS - 1}, got dtype "
                             f"{a.dtype}")
        if a.min() < 0 or a.max() >= N_ACTIONS:
            i = int(np.flatnonzero((a < 0) | (a >= N_ACTIONS))[0])
            raise ValueError(f"actions[{i}] = {int(a[i])} is not in 0..{N_ACTIONS - 1}")
        return a.astype(np.int64)

    # --- views ---------------------------------------------------------------------
    def world(self, i: int) -> World:
        """World i as a (copied) World, e.g. for the expert."""
        cells = []
        for cell in range(N_CELLS):
            row = self.counts[i, cell]
            cells.append(tuple(t for t in range(N_TYPES) for _ in range(int(row[t]))))
        return World(cells, int(self.agent[i]), int(self.holding[i]), float(self.hunger[i]),
                     [int(e) for e in self.events[i]])

    def _info_of(self, i: int) -> dict[str, Any]:
        return {"events": dict(zip(RULES.events, self.events[i].tolist())),
                "tasks": list(self.tasks[i]), "success": bool(self.success[i]),
                "step": int(self.steps[i])}

    def _info(self) -> dict[str, Any]:
        return {"events": self.events.copy(), "success": self.success.copy(),
                "steps": self.steps.copy(), "done": self.done.copy()}


"""The Craft World state and its transition function (no rendering, no observation).

State is plain Python (a tuple of floor object types per cell) because single-world
stepping is dominated by interpreter overhead, not arithmetic. The batched world in
``vec_env.py`` is the numpy twin of this class and is tested to agree with it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .rules import DROP, NOTHING, PICKUP, RULES
from .tasks import minimum_counts

ROWS, COLS, N_CELLS, N_TYPES = RULES.rows, RULES.cols, RULES.n_cells, RULES.n_types
N_MOVES = len(RULES.moves)


def _neighbour_table() -> list[list[int]]:
    """next_cell[move][cell]: the cell a move leads to, or -1 off the grid."""
    table = []
    for dr, dc in RULES.moves:
        row = []
        for cell in range(N_CELLS):
            r, c = divmod(cell, COLS)
            nr, nc = r + dr, c + dc
            row.append(nr * COLS + nc if 0 <= nr < ROWS and 0 <= nc < COLS else -1)
        table.append(row)
    return table


NEXT_CELL = _neighbour_table()

# EFFECT[held + 1][type]: None (walk over, nothing happens) or
# (blocks, becomes, hunger or None, event or NOTHING), from the rules tables.
EFFECT: list[list[tuple[bool, int, float | None, int] | None]] = []
for _row in range(N_TYPES + 1):
    _effects = []
    for _t in range(N_TYPES):
        _blocks = bool(RULES.blocks[_row, _t])
        _becomes = int(RULES.becomes[_row, _t])
        _h = float(RULES.sets_hunger[_row, _t])
        _hunger = None if math.isnan(_h) else _h
        _event = int(RULES.event_of[_row, _t])
        if not _blocks and _becomes == _t and _hunger is None and _event == NOTHING:
            _effects.append(None)
        else:
            _effects.append((_blocks, _becomes, _hunger, _event))
    EFFECT.append(_effects)
PICKUPABLE = [bool(p) for p in RULES.pickupable]
BLOCKING = [bool(RULES.blocks[0, t]) for t in range(N_TYPES)]  # blocks when holding nothing


@dataclass
class World:
    """One Craft World. ``cells[r * COLS + c]`` is the sorted tuple of floor object types in
    that cell; the held object is not on the floor (it travels with the agent)."""

    cells: list[tuple[int, ...]]
    agent: int
    holding: int = NOTHING
    hunger: float = RULES.initial_hunger
    events: list[int] = field(default_factory=lambda: [0] * len(RULES.events))

    def copy(self) -> World:
        return World(list(self.cells), self.agent, self.holding, self.hunger, list(self.events))

    @property
    def agent_pos(self) -> tuple[int, int]:
        return divmod(self.agent, COLS)

    def step(self, action: int) -> int:
        """Apply one action (an int in 0..5, not validated here: the env validates).
        Returns the cell the action touched (the target of a move, the agent's cell for
        pickup and drop), or -1 when nothing could happen (a move off the grid)."""
        if action < N_MOVES:
            target = NEXT_CELL[action][self.agent]
            if target < 0:
                return -1
            contents = self.cells[target]
            if contents:
                effects = EFFECT[self.holding + 1]
                blocked = False
                changed = False
                new: list[int] = []
                # Every object in the cell acts, even when another one blocks (as in the
                # reference): a bread next to a tree is eaten by a blocked move.
                for t in contents:
                    eff = effects[t]
                    if eff is None:
                        new.append(t)
                        continue
                    blocks, becomes, hunger, event = eff
                    blocked = blocked or blocks
                    if becomes != t:
                        changed = True
                    if becomes >= 0:
                        new.append(becomes)
                    if hunger is not None:
                        self.hunger = hunger
                    if event >= 0:
                        self.events[event] += 1
                if changed:
                    self.cells[target] = tuple(sorted(new))
                if blocked:
                    return target
            self.agent = target
            return target
        cell = self.agent
        if action == PICKUP:
            if self.holding == NOTHING:
                contents = self.cells[cell]
                for i, t in enumerate(contents):  # sorted: the lowest type index wins
                    if PICKUPABLE[t]:
                        self.cells[cell] = contents[:i] + contents[i + 1:]
                        self.holding = t
                        break
        elif action == DROP:
            if self.holding != NOTHING and not self.cells[cell]:
                self.cells[cell] = (self.holding,)
                self.holding = NOTHING
        return cell

    def object_counts(self) -> np.ndarray:
        """Count of each type in the world, the held object included."""
        counts = np.zeros(N_TYPES, dtype=np.int64)
        for contents in self.cells:
            for t in contents:
                counts[t] += 1
        if self.holding != NOTHING:
            counts[self.holding] += 1
        return counts

    # --- layouts (the JSON schema of the issue) -------------------------------------
    def to_layout(self) -> dict[str, Any]:
        r, c = self.agent_pos
        objects = []
        for cell, contents in enumerate(self.cells):
            cr, cc = divmod(cell, COLS)
            objects.extend([RULES.objects[t], cr, cc] for t in contents)
        if self.holding != NOTHING:
            objects.append([RULES.objects[self.holding], r, c])
        return {
            "agent": [r, c],
            "objects": objects,
            "holding": None if self.holding == NOTHING else RULES.objects[self.holding],
            "hunger": float(self.hunger),
        }

    @classmethod
    def from_layout(cls, layout: Mapping[str, Any]) -> World:
        """Build a world from a layout dict, raising ValueError that names what is wrong."""
        if not isinstance(layout, Mapping):
            raise ValueError(f"layout must be a mapping, got {type(layout).__name__}")
        for key in ("agent", "objects"):
            if key not in layout:
                raise ValueError(f"layout is missing the field {key!r}")
        unknown = set(layout) - {"agent", "objects", "holding", "hunger"}
        if unknown:
            raise ValueError(f"layout has unknown fields {sorted(unknown)}")
        agent = _cell_of(layout["agent"], "layout.agent")
        cells: list[list[int]] = [[] for _ in range(N_CELLS)]
        objects = layout["objects"]
        if not isinstance(objects, Sequence) or isinstance(objects, str):
            raise ValueError("layout.objects must be a list of [type, row, col]")
        for i, entry in enumerate(objects):
            where = f"layout.objects[{i}]"
            if not isinstance(entry, Sequence) or isinstance(entry, str) or len(entry) != 3:
                raise ValueError(f"{where} must be [type, row, col], got {entry!r}")
            if not isinstance(entry[0], str):
                raise ValueError(f"{where}: object type must be a string, got {entry[0]!r}")
            t = RULES.type_index(entry[0], f"object type in {where}")
            cells[_cell_of(entry[1:], where)].append(t)

        holding_name = layout.get("holding")
        holding = NOTHING
        if holding_name is not None:
            if not isinstance(holding_name, str):
                raise ValueError(f"layout.holding must be a type name or null, got "
                                 f"{holding_name!r}")
            holding = RULES.type_index(holding_name, "layout.holding")
            if not PICKUPABLE[holding]:
                names = [RULES.objects[t] for t in range(N_TYPES) if PICKUPABLE[t]]
                raise ValueError(f"layout.holding: {holding_name!r} cannot be picked up "
                                 f"(pickupable: {names})")
            if holding not in cells[agent]:
                raise ValueError(f"layout.holding: the held {holding_name!r} must be listed in "
                                 f"layout.objects at the agent's cell {list(divmod(agent, COLS))}")
            cells[agent].remove(holding)

        for cell, contents in enumerate(cells):
            blockers = [RULES.objects[t] for t in contents if BLOCKING[t]]
            where = list(divmod(cell, COLS))
            if len(blockers) > 1:
                raise ValueError(f"layout.objects: two blocking objects {blockers} in cell "
                                 f"{where}")
            if blockers and cell == agent:
                raise ValueError(f"layout.agent: the agent cannot stand on {blockers[0]!r} at "
                                 f"{where}")

        hunger = layout.get("hunger", RULES.initial_hunger)
        if isinstance(hunger, bool) or not isinstance(hunger, (int, float)) or not (
                0.0 <= float(hunger) <= 1.0):
            raise ValueError(f"layout.hunger must be a number in [0, 1], got {hunger!r}")
        return cls([tuple(sorted(c)) for c in cells], agent, holding, float(hunger))


def _cell_of(pos: Any, where: str) -> int:
    if (not isinstance(pos, Sequence) or isinstance(pos, str) or len(pos) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                       for v in pos)):
        raise ValueError(f"{where} must be [row, col] integers, got {pos!r}")
    r, c = int(pos[0]), int(pos[1])
    if not (0 <= r < ROWS and 0 <= c < COLS):
        raise ValueError(f"{where}: cell [{r}, {c}] is off the {ROWS}x{COLS} grid")
    return r * COLS + c


def sample_world(rng: np.random.Generator, tasks: Sequence[str] = ()) -> World:
    """A random reset (spec Part 1): one object of each type, the task minimums, then
    fill to a uniform 15..24 objects by the type probabilities; distinct cells."""
    lo, hi = RULES.num_objects
    n_objects = int(rng.integers(lo, hi + 1))
    counts = np.maximum(minimum_counts(tasks), 1)
    n_fill = max(n_objects - int(counts.sum()), 0)
    types = np.repeat(np.arange(N_TYPES), counts)
    if n_fill:
        types = np.concatenate([types, rng.choice(N_TYPES, size=n_fill,
                                                  p=RULES.fill_probabilities)])
    positions = rng.permutation(N_CELLS)[: len(types) + 1]
    cells: list[tuple[int, ...]] = [()] * N_CELLS
    for t, pos in zip(types.tolist(), positions[1:].tolist()):
        cells[pos] = (t,)
    return World(cells, int(positions[0]))

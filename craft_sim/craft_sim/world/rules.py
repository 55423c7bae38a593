"""Craft World rules, loaded once from ``rules.yaml`` (beside this module) into lookup
tables.

Everything that behaves (the world, the batched world, the renderer, the expert) reads
these tables; nothing else in the package hard-codes a rule.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ..text import quoted

RULES_PATH = Path(__file__).with_name("rules.yaml")

NOTHING = -1  # "holding nothing" / "no event" / "removed"


@dataclass(frozen=True)
class Skill:
    name: str
    event: int  # index into Rules.events
    consumes: dict[int, int]  # object type -> count per repeat
    tools: tuple[int, ...]


@dataclass(frozen=True)
class Rules:
    rows: int
    cols: int
    objects: tuple[str, ...]
    actions: tuple[str, ...]
    moves: tuple[tuple[int, int], ...]  # per move action (the first len(moves) actions)
    pickupable: np.ndarray  # (n_types,) bool
    events: tuple[str, ...]
    skills: dict[str, Skill]
    # Interaction tables, indexed [held + 1, object]: held = NOTHING maps to row 0.
    blocks: np.ndarray  # bool
    becomes: np.ndarray  # int: new type, NOTHING = removed; equal to object = unchanged
    sets_hunger: np.ndarray  # float, nan = unchanged
    event_of: np.ndarray  # int, NOTHING = none
    num_objects: tuple[int, int]
    fill_probabilities: np.ndarray
    initial_hunger: float
    step_limits: tuple[tuple[int, int], ...]
    cell_pixels: int
    sprite_pixel: dict[str, tuple[int, int]]
    sprite_rgb: dict[str, tuple[int, int, int]]

    @property
    def n_types(self) -> int:
        return len(self.objects)

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    def type_index(self, name: str, field: str = "object type") -> int:
        try:
            return self.objects.index(name)
        except ValueError:
            raise ValueError(
                f"unknown {field} {quoted(name)}; expected one of {list(self.objects)}"
            ) from None

    def step_limit(self, n_skills: int) -> int:
        for max_skills, steps in self.step_limits:
            if n_skills <= max_skills:
                return steps
        return self.step_limits[-1][1]

    # --- facts derived from the tables (for the expert; nothing here is a new rule) ------
    @property
    def tools(self) -> tuple[int, ...]:
        """The types some skill needs held, in the order the skills first name them."""
        return tuple(dict.fromkeys(t for s in self.skills.values() for t in s.tools))

    def reverse_move(self, move: int) -> int:
        """The move action that undoes `move` (its vector negated)."""
        dr, dc = self.moves[move]
        return self.moves.index((-dr, -dc))

    def cleared_by(self, tool: int) -> tuple[int, ...]:
        """The blocking types that stop blocking while `tool` is held (rock for the hammer)."""
        return tuple(t for t in range(self.n_types)
                     if self.blocks[0, t] and not self.blocks[tool + 1, t])

    def made_from(self, target: int) -> tuple[tuple[int, int], ...]:
        """(source, tool) pairs: walking into a non-blocking `source` while holding `tool`
        turns it into `target` (wheat with the axe makes bread). Blocking sources (a tree
        chopped into sticks) are left out: clearing a blocker is its own step."""
        return tuple((source, tool) for tool in self.tools for source in range(self.n_types)
                     if not self.blocks[0, source] and source != target
                     and self.becomes[tool + 1, source] == target)


def _load(path: Path) -> Rules:
    data = yaml.safe_load(path.read_text())
    objects = tuple(data["objects"])
    n = len(objects)
    index = {name: i for i, name in enumerate(objects)}
    actions = tuple(data["actions"])
    moves = tuple(tuple(data["moves"][a]) for a in actions if a in data["moves"])

    pickupable = np.zeros(n, dtype=bool)
    for name in data["pickupable"]:
        pickupable[index[name]] = True

    events = list(data["events"])
    for entry in data["interactions"]:
        if "event" in entry and entry["event"] not in events:
            raise ValueError(f"{path}: interaction event {entry['event']!r} is not in events")

    # Resolve "first matching entry" once for every (held, object) pair.
    blocks = np.zeros((n + 1, n), dtype=bool)
    becomes = np.tile(np.arange(n), (n + 1, 1))
    sets_hunger = np.full((n + 1, n), np.nan)
    event_of = np.full((n + 1, n), NOTHING, dtype=np.int64)
    for held in range(-1, n):
        for obj in range(n):
            for entry in data["interactions"]:
                if entry["object"] != objects[obj]:
                    continue
                if "holding" in entry and (held < 0 or entry["holding"] != objects[held]):
                    continue
                row = held + 1
                blocks[row, obj] = bool(entry.get("block", False))
                if "becomes" in entry:
                    new = entry["becomes"]
                    becomes[row, obj] = NOTHING if new is None else index[new]
                if "hunger" in entry:
                    sets_hunger[row, obj] = float(entry["hunger"])
                if "event" in entry:
                    event_of[row, obj] = events.index(entry["event"])
                break

    skills = {}
    for name, spec in data["skills"].items():
        skills[name] = Skill(
            name=name,
            event=events.index(spec["event"]),
            consumes={index[k]: int(v) for k, v in spec["consumes"].items()},
            tools=tuple(index[t] for t in spec["tools"]),
        )

    reset = data["reset"]
    probs = np.array([reset["fill_probabilities"][o] for o in objects], dtype=np.float64)
    sprites = data["sprites"]
    return Rules(
        rows=int(data["grid"]["rows"]),
        cols=int(data["grid"]["cols"]),
        objects=objects,
        actions=actions,
        moves=moves,
        pickupable=pickupable,
        events=tuple(events),
        skills=skills,
        blocks=blocks,
        becomes=becomes,
        sets_hunger=sets_hunger,
        event_of=event_of,
        num_objects=(int(reset["num_objects"][0]), int(reset["num_objects"][1])),
        fill_probabilities=probs / probs.sum(),
        initial_hunger=float(reset["hunger"]),
        step_limits=tuple((int(e["max_skills"]), int(e["steps"])) for e in data["step_limits"]),
        cell_pixels=int(data["cell_pixels"]),
        sprite_pixel={k: tuple(v["pixel"]) for k, v in sprites.items()},
        sprite_rgb={k: tuple(v["rgb"]) for k, v in sprites.items()},
    )


RULES = _load(RULES_PATH)

# Convenience constants (indices into RULES.objects / RULES.actions).
ROCK, HAMMER, TREE, AXE, BREAD, STICKS, HOUSE, WHEAT = (RULES.objects.index(o) for o in (
    "rock", "hammer", "tree", "axe", "bread", "sticks", "house", "wheat"))
UP, RIGHT, DOWN, LEFT, PICKUP, DROP = range(len(RULES.actions))
N_ACTIONS = len(RULES.actions)

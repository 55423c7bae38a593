"""Task lists: unordered multisets of skills, their object minimums and success."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence

import numpy as np

from .rules import RULES
from ..text import quoted

SKILLS: tuple[str, ...] = tuple(RULES.skills)
MAX_LIST_SIZE = RULES.step_limits[-1][0]  # the most skills the rules have a step limit for


def parse_tasks(tasks: Iterable[str], field: str = "tasks") -> tuple[str, ...]:
    """Validate a task list and return it as a sorted tuple (its canonical multiset form).
    ValueError naming `field` for a list of more than MAX_LIST_SIZE skills or an unknown
    skill."""
    if isinstance(tasks, str):
        raise ValueError(f"{field} must be a list of skill names, got the string {quoted(tasks)}")
    if not isinstance(tasks, Iterable):
        raise ValueError(f"{field} must be a list of skill names, got {quoted(tasks)}")
    tasks = tasks if isinstance(tasks, Sequence) else list(tasks)
    if len(tasks) > MAX_LIST_SIZE:
        # Before any name is read: a list from outside (a reset, get_reference, a goal) may
        # be of any length.
        raise ValueError(f"{field} has {len(tasks)} skills: at most {MAX_LIST_SIZE} (the "
                         f"largest task list the rules have a step limit for)")
    out = []
    for name in tasks:
        if not isinstance(name, str) or name not in RULES.skills:
            raise ValueError(f"unknown skill {quoted(name)} in {field}; expected one of "
                             f"{list(SKILLS)}")
        out.append(name)
    return tuple(sorted(out))


def remaining_tasks(tasks: Sequence[str], done: Sequence[int]) -> tuple[str, ...]:
    """The skills of `tasks` not done yet (sorted), given `done`: the event counts since the
    episode started, indexed as RULES.events."""
    left: list[str] = []
    for name, mult in sorted(Counter(tasks).items()):
        left.extend([name] * max(mult - int(done[RULES.skills[name].event]), 0))
    return tuple(left)


def minimum_counts(tasks: Sequence[str]) -> np.ndarray:
    """Per-type object counts a map needs at reset so that the whole list can be done."""
    mins = np.zeros(RULES.n_types, dtype=np.int64)
    for name, mult in Counter(tasks).items():
        skill = RULES.skills[name]
        for obj, per in skill.consumes.items():
            mins[obj] += per * mult
        for tool in skill.tools:
            mins[tool] = max(mins[tool], 1)
    return mins


def required_events(tasks: Sequence[str]) -> np.ndarray:
    """Per-event counts that mean success: each skill's event, once per repeat."""
    need = np.zeros(len(RULES.events), dtype=np.int64)
    for name in tasks:
        need[RULES.skills[name].event] += 1
    return need


def is_success(events: Sequence[int], required: Sequence[int]) -> bool:
    return all(e >= r for e, r in zip(events, required))


def sample_tasks(rng: np.random.Generator, size: int) -> tuple[str, ...]:
    """A multiset of `size` skills drawn uniformly with replacement."""
    idx = rng.integers(0, len(SKILLS), size=size)
    return tuple(sorted(SKILLS[i] for i in idx))

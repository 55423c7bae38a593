"""Demos of a data set replayed as worlds: the state after t expert actions, and which
event (RULES.events index) each action caused. Pure Python over craft_sim.world."""

from __future__ import annotations

import numpy as np

from ..world.decode import frame_world
from ..world.world import World
from .dataset import PairData

NO_EVENT = -1


def demo_world(data: PairData, demo: int, t: int) -> tuple[World, World]:
    """The world at a demo's start and after its first t (expert) actions, with events."""
    s = int(data.demo_start[demo])
    start = frame_world(data.codes[s], data.agent[s], data.holding[s], data.hunger[s])
    w = start.copy()
    for a in data.actions[s:s + t]:
        w.step(int(a))
    if not np.array_equal(w.agent, data.agent[s + t]):
        raise ValueError(f"demo {demo}: replaying its actions does not give frame {t}")
    return start, w


def demo_events(data: PairData, demo: int) -> np.ndarray:
    """Per action of the demo, the event it caused (NO_EVENT for none). An action causes
    at most one event in Craft World; a replay that disagrees with the recorded frames
    raises ValueError naming the demo."""
    n = int(data.demo_length[demo])
    start, w = demo_world(data, demo, 0)
    out = np.full(n, NO_EVENT, dtype=np.int64)
    s = int(data.demo_start[demo])
    for j, a in enumerate(data.actions[s:s + n]):
        before = list(w.events)
        w.step(int(a))
        changed = [e for e, (x, y) in enumerate(zip(w.events, before)) if x != y]
        if len(changed) > 1:
            raise ValueError(f"demo {demo}: action {j} caused {len(changed)} events")
        if changed:
            out[j] = changed[0]
    if not np.array_equal(w.agent, data.agent[s + n]):
        raise ValueError(f"demo {demo}: replaying its actions does not give its last frame")
    return out


def next_event(events: np.ndarray, j: int) -> int:
    """The first event caused at or after action j (NO_EVENT if none is left)."""
    later = events[j:][events[j:] != NO_EVENT]
    return int(later[0]) if len(later) else NO_EVENT

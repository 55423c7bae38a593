"""The expert: plans a solution of a task multiset from any World state.

Strategy (all on a copy of the world, so it can also teach a learner mid-episode):
- Shortest paths by BFS where what blocks depends on what is held. Paths first avoid
  cells with side effects (bread eaten, house resting, wheat baked, sticks built on,
  trees chopped, rocks broken on the way); only if that fails may they cross them.
- Greedy ordering by an estimated cost: for every remaining skill and every way of
  holding its tool, (tool change cost) + (distance to the nearest target), from a handful
  of BFS distance maps; the cheapest is executed, then everything is re-estimated.
- When no remaining skill can be reached (a tool or a target walled in), a clearing step
  breaks the nearest rock (with the hammer) or chops the nearest tree (with the axe) that
  opens new ground. Blockers never reappear, so this terminates.
- ``solvability`` decides exactly whether a list can be done at all (a monotone fixpoint
  of what the tools can clear), so an unsolvable map is named, never mistaken for an
  expert failure.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from ..world.rules import DROP, NOTHING, PICKUP, RULES
from ..world.tasks import required_events
from ..world.world import EFFECT, N_CELLS, N_MOVES, N_TYPES, NEXT_CELL, World

INF = 1 << 30
FREE, SIDE_EFFECT, WALL = 0, 1, 2
TOOLS = RULES.tools  # the held types some skill needs (the axe, the hammer)
MAX_STEPS = 2000  # a safety net: no solvable list of <= 16 skills needs this many

# NEIGHBOURS[cell] = ((action, next_cell), ...) for the on-grid moves.
NEIGHBOURS = [tuple((a, NEXT_CELL[a][c]) for a in range(N_MOVES) if NEXT_CELL[a][c] >= 0)
              for c in range(N_CELLS)]


def _target_types() -> dict[str, tuple[int, int | None]]:
    """skill -> (the type to walk into, the tool to hold or None), from the rules."""
    out = {}
    for name, skill in RULES.skills.items():
        (target,) = skill.consumes
        tool = skill.tools[0] if skill.tools else None
        out[name] = (target, tool)
    return out


SKILL_TARGET = _target_types()
# The move that undoes each move (to step off a cell and back onto it).
REVERSE_MOVE = tuple(RULES.reverse_move(a) for a in range(N_MOVES))
CLEARED_BY = {tool: RULES.cleared_by(tool) for tool in TOOLS}  # the hammer: (rock,)
MADE_FROM = [RULES.made_from(t) for t in range(N_TYPES)]  # bread: ((wheat, axe),)

# _KIND[held + 1][contents] -> FREE / SIDE_EFFECT / WALL for a cell entered while holding.
_KIND: list[dict[tuple[int, ...], int]] = [{} for _ in range(N_TYPES + 1)]


def _kind(held: int, contents: tuple[int, ...]) -> int:
    table = _KIND[held + 1]
    k = table.get(contents)
    if k is None:
        k = FREE
        for t in contents:
            eff = EFFECT[held + 1][t]
            if eff is None:
                continue
            if eff[0]:
                k = WALL
                break
            k = SIDE_EFFECT
        table[contents] = k
    return k


class Unsolvable(Exception):
    """The task list cannot be done from this state; the message says why."""


class ExpertFailure(Exception):
    """The list is solvable but the planner did not find a solution (a planner bug)."""


@dataclass
class Plan:
    actions: list[int]
    world: World  # the final state after the actions


# --- breadth-first search -------------------------------------------------------------
def bfs(world: World, start: int, held: int, avoid: bool = True) -> tuple[list[int], list[int]]:
    """Distances and parents from `start` moving while holding `held`. Walls are never
    entered. With `avoid`, side-effect cells are reached (as destinations) but not
    walked through."""
    kinds = [_kind(held, c) for c in world.cells]
    dist = [-1] * N_CELLS
    parent = [-1] * N_CELLS
    dist[start] = 0
    queue = [start]
    for u in queue:
        if avoid and u != start and kinds[u] != FREE:
            continue
        du = dist[u] + 1
        for _, v in NEIGHBOURS[u]:
            if dist[v] < 0 and kinds[v] != WALL:
                dist[v] = du
                parent[v] = u
                queue.append(v)
    return dist, parent


def reverse_bfs(world: World, goals: Sequence[int], held: int, avoid: bool = True) -> list[int]:
    """dist_to[c]: steps from standing on c to entering a goal cell, holding `held`
    (multi-source, backwards); with `avoid`, through side-effect-free cells only."""
    kinds = [_kind(held, c) for c in world.cells]
    dist = [-1] * N_CELLS
    queue = []
    for g in goals:
        if kinds[g] != WALL:
            dist[g] = 0
            queue.append(g)
    for v in queue:
        if dist[v] > 0 and (kinds[v] == WALL or (avoid and kinds[v] != FREE)):
            continue  # v is entered on the way: never a wall, with `avoid` only free
        dv = dist[v] + 1
        for _, u in NEIGHBOURS[v]:
            if dist[u] < 0:
                dist[u] = dv
                queue.append(u)
    return dist


def _path_actions(parent: list[int], start: int, goal: int) -> list[int]:
    cells = [goal]
    while cells[-1] != start:
        cells.append(parent[cells[-1]])
    cells.reverse()
    actions = []
    for a, b in zip(cells, cells[1:]):
        for act, nxt in NEIGHBOURS[a]:
            if nxt == b:
                actions.append(act)
                break
    return actions


class _Planner:
    def __init__(self, world: World, tasks: Sequence[str]) -> None:
        self.w = world.copy()
        self.need = Counter(tasks)
        self.base_events = list(world.events)
        self.actions: list[int] = []

    # --- bookkeeping ------------------------------------------------------------------
    def remaining(self) -> Counter:
        left = Counter()
        for name, mult in self.need.items():
            done = self.w.events[RULES.skills[name].event] - self.base_events[
                RULES.skills[name].event]
            if done < mult:
                left[name] = mult - done
        return left

    def act(self, action: int) -> None:
        self.w.step(action)
        self.actions.append(action)
        if len(self.actions) > MAX_STEPS:
            raise ExpertFailure(f"no solution within {MAX_STEPS} steps")

    def cells_with(self, t: int) -> list[int]:
        return [c for c, contents in enumerate(self.w.cells) if t in contents]

    # --- walking ------------------------------------------------------------------------
    def walk_to_any(self, goals: set[int]) -> bool:
        """Walk (holding whatever is held) to the nearest goal cell, entering it. Prefers
        side-effect-free paths. Standing on a goal counts only after stepping off and back
        (entering is what triggers an effect)."""
        w = self.w
        start = w.agent
        for avoid in (True, False):
            dist, parent = bfs(w, start, w.holding, avoid)
            best, best_d = -1, INF
            for g in goals:
                if g != start and 0 < dist[g] < best_d:
                    best, best_d = g, dist[g]
            bounce = self._bounce(goals, avoid)
            if bounce is not None and (best < 0 or 2 < best_d):
                for a in bounce:
                    self.act(a)
                return True
            if best >= 0:
                for a in _path_actions(parent, start, best):
                    self.act(a)
                return True
        return False

    def _bounce(self, goals: set[int], avoid: bool) -> list[int] | None:
        """Step off the goal cell we stand on and back onto it."""
        w = self.w
        if w.agent not in goals:
            return None
        for a, n in NEIGHBOURS[w.agent]:
            k = _kind(w.holding, w.cells[n])
            if k == FREE or (not avoid and k == SIDE_EFFECT):
                return [a, REVERSE_MOVE[a]]
        return None

    def fetch(self, tool: int) -> bool:
        """End up holding `tool` (dropping what is held on the best empty cell)."""
        w = self.w
        if w.holding == tool:
            return True
        sources = self.cells_with(tool)
        if not sources:
            return False
        if w.holding != NOTHING:
            for avoid in (True, False):
                dist, parent = bfs(w, w.agent, w.holding, avoid)
                to_tool = reverse_bfs(w, sources, NOTHING, avoid)
                best, best_cost = -1, INF
                for c in range(N_CELLS):
                    if not w.cells[c] and dist[c] >= 0 and to_tool[c] >= 0:
                        cost = dist[c] + to_tool[c]
                        if cost < best_cost:
                            best, best_cost = c, cost
                if best >= 0:
                    break
            else:
                return False
            for a in _path_actions(parent, w.agent, best):
                self.act(a)
            self.act(DROP)
        if w.agent in sources and w.holding == NOTHING:
            self.act(PICKUP)
            return w.holding == tool
        if not self.walk_to_any(set(sources)):
            return False
        self.act(PICKUP)
        return w.holding == tool

    # --- choosing ------------------------------------------------------------------------
    def estimate(self, left: Counter, avoid: bool = True) -> tuple[str, int | None] | None:
        """The cheapest (skill, tool to hold) by BFS distances, or None if none reachable
        (first by side-effect-free paths, then by any paths)."""
        w = self.w
        here = w.agent
        held = w.holding
        d_now, _ = bfs(w, here, held, avoid)
        maps: dict[int, tuple[int, list[int]]] = {}  # holding -> (cost to get there, dist)
        maps[held] = (0, d_now)
        for tool in TOOLS:
            if tool == held:
                continue
            sources = self.cells_with(tool)
            if not sources:
                continue
            if held == NOTHING:
                src = min(sources, key=lambda c: d_now[c] if d_now[c] >= 0 else INF)
                if d_now[src] < 0:
                    continue
                cost = d_now[src] + 1
            else:
                to_tool = reverse_bfs(w, sources, NOTHING, avoid)
                cost = INF
                for c in range(N_CELLS):
                    if not w.cells[c] and d_now[c] >= 0 and to_tool[c] >= 0:
                        cost = min(cost, d_now[c] + to_tool[c] + 2)
                if cost >= INF:
                    continue
                src = min(sources)
            maps[tool] = (cost, bfs(w, src, tool, avoid)[0])
        best, best_cost = None, INF
        targets_of: dict[int, list[int]] = {}
        for name in sorted(left):
            target, tool = SKILL_TARGET[name]
            cells = targets_of.get(target)
            if cells is None:
                cells = targets_of[target] = self.cells_with(target)
            options = [tool] if tool is not None else list(maps)
            for hold in options:
                if hold not in maps:
                    continue
                base, dist = maps[hold]
                for c in cells:
                    d = dist[c]
                    if c == here and hold == held:
                        d = 2  # step off and back on
                    if d > 0 and base + d < best_cost:
                        best, best_cost = (name, hold), base + d
        if best is None and avoid:
            return self.estimate(left, avoid=False)
        return best

    def clear_step(self) -> bool:
        """Break or chop the nearest blocker that opens ground walkable empty-handed."""
        w = self.w
        reach, _ = bfs(w, w.agent, NOTHING, avoid=False)
        options = []
        for tool in TOOLS:
            if w.holding != tool and not any(reach[c] >= 0 or c == w.agent
                                             for c in self.cells_with(tool)):
                continue
            for c, contents in enumerate(w.cells):
                if (contents and _kind(NOTHING, contents) == WALL
                        and _kind(tool, contents) != WALL
                        and any(reach[n] < 0 and n != w.agent for _, n in NEIGHBOURS[c])):
                    options.append((tool, c))
        best: list[int] | None = None
        for tool, cell in options:
            trial = _Planner(w, [])
            if trial.fetch(tool) and trial.walk_to_any({cell}) and (
                    trial.w.cells[cell] != w.cells[cell]):
                if best is None or len(trial.actions) < len(best):
                    best = trial.actions
        if best is None:
            return False
        for a in best:
            self.act(a)
        return True

    def make_step(self, target: int) -> bool:
        """Make one `target` from a source with a tool (bake a wheat into bread with the
        axe): for a skill whose target is gone or out of reach (the solvability check
        counts such sources as targets)."""
        for source, tool in MADE_FROM[target]:
            cells = self.cells_with(source)
            if not cells:
                continue
            trial = _Planner(self.w, [])
            if not (trial.fetch(tool) and trial.walk_to_any(set(cells))):
                continue
            for a in trial.actions:
                self.act(a)
            return True
        return False

    def unstick(self, left: Counter) -> bool:
        return self.clear_step() or any(self.make_step(SKILL_TARGET[name][0])
                                        for name in sorted(left))

    def run(self) -> Plan:
        while True:
            left = self.remaining()
            if not left:
                return Plan(self.actions, self.w)
            choice = self.estimate(left)
            if choice is None:
                if not self.unstick(left):
                    raise ExpertFailure(f"stuck with {dict(left)} left")
                continue
            name, hold = choice
            target, _ = SKILL_TARGET[name]
            if hold is not None and hold != self.w.holding and not self.fetch(hold):
                raise ExpertFailure(f"could not fetch {RULES.objects[hold]} for {name}")
            if not self.walk_to_any(set(self.cells_with(target))):
                if not self.unstick(left):
                    raise ExpertFailure(f"could not reach a {RULES.objects[target]} for {name}")


def solve(world: World, tasks: Sequence[str]) -> Plan:
    """Plan actions that complete every skill of `tasks` (counted from `world`'s current
    events). Raises Unsolvable when no plan exists, ExpertFailure if the planner fails."""
    reason = unsolvable_reason(world, tasks)
    if reason is not None:
        raise Unsolvable(reason)
    return _Planner(world, tasks).run()


# --- exact solvability ---------------------------------------------------------------
def unsolvable_reason(world: World, tasks: Sequence[str]) -> str | None:
    """None if the list can be done from `world`, else why not.

    Blockers only ever disappear, so what can be done is a monotone fixpoint: repeatedly
    take every tool reachable empty-handed, break every rock reachable with the hammer,
    chop every tree reachable with the axe. At the fixpoint count the resources of each
    skill (a chopped tree leaves sticks, a baked wheat leaves bread)."""
    w = world.copy()
    cleared = [0] * N_TYPES  # blockers removed or transformed, per type (trees chopped)
    have = {tool: w.holding == tool for tool in TOOLS}
    while True:
        reach, _ = bfs(w, w.agent, NOTHING, avoid=False)
        region = [c for c in range(N_CELLS) if reach[c] >= 0]
        for tool in TOOLS:
            if not have[tool] and any(tool in w.cells[c] for c in region):
                have[tool] = True
        progress = False
        for tool in TOOLS:
            if not have[tool]:
                continue
            for t in CLEARED_BY[tool]:
                d, _ = bfs(w, w.agent, tool, avoid=False)
                for c in range(N_CELLS):
                    if d[c] > 0 and t in w.cells[c]:
                        new = tuple(sorted(x for x in (
                            [RULES.becomes[tool + 1, y] if y == t else y for y in w.cells[c]])
                            if x >= 0))
                        w.cells[c] = new
                        progress = True
                        cleared[t] += 1
        if not progress:
            break

    reach, _ = bfs(w, w.agent, NOTHING, avoid=False)
    region = [c for c in range(N_CELLS) if reach[c] >= 0]
    counts = [0] * N_TYPES
    for c in region:
        for t in w.cells[c]:
            counts[t] += 1
    if w.holding != NOTHING:
        counts[w.holding] += 1
    need = Counter(tasks)
    problems = []
    for name, mult in sorted(need.items()):
        target, tool = SKILL_TARGET[name]
        if tool is not None and not have[tool]:
            problems.append(f"{name} needs the {RULES.objects[tool]}, which cannot be reached")
            continue
        if RULES.blocks[0, target]:  # a blocker (ChopTree): those the fixpoint cleared
            avail = cleared[target]
        else:  # reachable ones (chopped trees' sticks included), plus those a reachable
            # tool makes from reachable sources (bread baked from wheat with the axe)
            avail = counts[target] + sum(counts[source] for source, maker in
                                         MADE_FROM[target] if have[maker])
        if avail < mult:
            problems.append(f"{name} x{mult} needs {mult} reachable "
                            f"{RULES.objects[target]}, only {avail} can be reached")
    return "; ".join(problems) if problems else None


def check_plan(world: World, tasks: Sequence[str], actions: Sequence[int]) -> bool:
    """Replay `actions` on a copy of `world`: does it complete `tasks`?"""
    w = world.copy()
    for a in actions:
        w.step(a)
    need = required_events(tasks)
    return all(w.events[i] - world.events[i] >= need[i] for i in range(len(need)))

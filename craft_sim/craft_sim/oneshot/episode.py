"""The one-shot episode, built in one place: task list -> a solvable map (one bounded
sampler) -> the expert solution there -> the goal image U_N -> an expert reference
R_0..R_T of the same list in another map.

Evaluation (``case_agent.evaluate.make_episodes``), the simulator and reference nodes
(through ``session.py``) and the data engine (``craft_sim.data.dataset``: the same sampler and
the same pair of maps, kept as compact codes) all build their episodes here, so that the same seed
gives the same episode everywhere.

An episode is keyed by ``(seed, index)``: its random stream is
``SeedSequence(seed, spawn_key=(index,))`` (the stream evaluation has always used for its
episode ``index``). The stream gives, in order, the task list (when it is drawn), the own
map (resampled until solvable), then the reference map (the same). A list that is *given*
is first looked for among the stream's own draws of lists of its size (``skip_task_draw``):
so a list drawn from an episode's stream and the same list given with the same key build
the same episode, and a server that is handed only (tasks, seed, index) rebuilds the
episode a simulator drew.

An evaluation of seed S over list sizes `sizes` plays the keys (S, 0), (S, 1), ...: episode
i has a list of size ``evaluation_size(sizes, i)`` (the sizes cycled). Batch evaluation
(``make_episodes``) and a ROS evaluation (``run_episodes --seed S``, which resets the
simulator with each key and size) play the same episodes so.

A key also names streams apart from its episode's (``key_seed``): the size of a list a
simulator samples (SIZE_STREAM) and the seed a policy restarts its action sampler from
(SAMPLER_STREAM).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..world.render import render_frames
from .demos import Demo, record
from .expert import Plan, Unsolvable, solve
from ..world.render import render_observation
from .split import TEST, TRAIN, sample_split_tasks
from ..world.tasks import parse_tasks, sample_tasks
from ..text import quoted
from ..world.world import World, sample_world

MAX_MAP_TRIES = 1000  # maps drawn for one list before it is given up (NoSolvableMap)
# How many of the stream's list draws a given list is looked for among; a list not found
# leaves the stream where it was. A drawn test-split list took at most 57 draws in
# episodes 0..2999 of seed 10000 at each size 2..8 (sample_split_tasks, fraction 0.2).
TASK_DRAWS_SKIPPED = 1000
OTHER_MAP, OWN_MAP = "other_map", "own_map"
SPLITS = ("", TRAIN, TEST)
EVAL_SIZES = (2, 3, 4, 5, 6, 7, 8)  # the list sizes an evaluation cycles through by default
# Streams of a key apart from its episode's: spawn key (index, stream).
SIZE_STREAM = 1  # a sampled list's size (SimSession)
SAMPLER_STREAM = 2  # a policy's action sampler (the policy node)


class NoSolvableMap(ValueError):
    """Every map drawn for a task list within the bound was unsolvable."""

    def __init__(self, tasks: Sequence[str], max_tries: int, context: str = "") -> None:
        super().__init__(f"no solvable map for {list(tasks)} in {max_tries} tries"
                         + (f" ({context})" if context else ""))
        self.tasks = tuple(tasks)
        self.max_tries = max_tries


@dataclass(frozen=True)
class SolvedMap:
    world: World  # the map as drawn (the episode's start)
    plan: Plan  # the expert's solution there; plan.world is the end state
    unsolvable: int  # maps drawn and found unsolvable before this one


def solvable_map(rng: np.random.Generator, tasks: Sequence[str],
                 max_tries: int = MAX_MAP_TRIES) -> SolvedMap:
    """A map of `tasks` drawn from `rng`, redrawn while the list cannot be done there.
    NoSolvableMap after `max_tries` maps; an ExpertFailure (a planner bug on a solvable
    map) is not hidden by a redraw."""
    if max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")
    for tried in range(max_tries):
        world = sample_world(rng, tasks)
        try:
            return SolvedMap(world, solve(world, tasks), tried)
        except Unsolvable:
            continue
    raise NoSolvableMap(tasks, max_tries)


def solvable_pair(rng: np.random.Generator, tasks: Sequence[str],
                  max_tries: int = MAX_MAP_TRIES) -> tuple[SolvedMap, SolvedMap]:
    """The own map, then the reference map, of one list: a training pair (U, R) or the
    maps of an episode."""
    own = solvable_map(rng, tasks, max_tries)
    return own, solvable_map(rng, tasks, max_tries)


def expert_demo(rng: np.random.Generator, tasks: Sequence[str],
                max_tries: int = MAX_MAP_TRIES) -> tuple[Demo, int]:
    """A recorded expert demo of `tasks` on a map drawn from `rng` (unsolvable maps
    redrawn); the demo and the number of unsolvable maps drawn first."""
    solved = solvable_map(rng, tasks, max_tries)
    return record(solved.world, tasks, solved.plan.actions), solved.unsolvable


def draw_tasks(rng: np.random.Generator, size: int, split: str = "",
               test_fraction: float = 0.2) -> tuple[str, ...]:
    """A list of `size` skills: from `split` ("train"/"test") or, with "", any list."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {quoted(split)}")
    if split:
        return sample_split_tasks(rng, size, split, test_fraction)
    return sample_tasks(rng, size)


def episode_rng(seed: int, index: int = 0) -> np.random.Generator:
    if seed < 0 or index < 0:
        raise ValueError(f"an episode's seed and index must be >= 0, got {seed}, {index}")
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


def evaluation_size(sizes: Sequence[int], index: int) -> int:
    """The list size of episode `index` of an evaluation over `sizes`: they are cycled,
    episode i has sizes[i % len(sizes)]."""
    if not sizes:
        raise ValueError("sizes must name at least one task-list size")
    if index < 0:
        raise ValueError(f"an episode's index must be >= 0, got {index}")
    return int(sizes[index % len(sizes)])


def key_seed(seed: int, index: int, stream: int) -> int:
    """A 32-bit seed of key (seed, index)'s stream `stream` (SIZE_STREAM, SAMPLER_STREAM):
    apart from the episode's own stream and from every other key's."""
    if seed < 0 or index < 0 or stream < 1:
        raise ValueError(f"key_seed needs seed, index >= 0 and stream >= 1, got {seed}, "
                         f"{index}, {stream}")
    sequence = np.random.SeedSequence(int(seed), spawn_key=(int(index), int(stream)))
    return int(sequence.generate_state(1)[0])


def skip_task_draw(rng: np.random.Generator, tasks: Sequence[str]) -> bool:
    """Move `rng` past its first draw of a list equal to `tasks` among its next
    TASK_DRAWS_SKIPPED draws of lists of that size; leave it where it was when there is
    none. Whether drawn with or without a split, a list came from the first such draw (a
    split draw rejects only lists of the other split), so the stream ends up where the
    draw left it. True when the list was found."""
    canon = tuple(sorted(tasks))
    start = rng.bit_generator.state
    for _ in range(TASK_DRAWS_SKIPPED):
        if sample_tasks(rng, len(canon)) == canon:  # the draw sample_split_tasks repeats
            return True
    rng.bit_generator.state = start
    return False


@dataclass(frozen=True, eq=False)  # eq=False: arrays have no single truth value
class Episode:
    """One one-shot episode: what the agent gets (the goal, the reference) and what only
    the harness may use (the own map's expert solution, PRIVILEGED)."""

    tasks: tuple[str, ...]
    layout: dict[str, Any]  # the own map (World.to_layout()): the episode's start
    goal: np.ndarray  # U_N (33, 30, 3) uint8: the own map's expert end state
    expert_actions: np.ndarray  # (N,) int64, PRIVILEGED: the own map's expert solution
    reference: np.ndarray  # (T+1, 33, 30, 3) uint8: R_0..R_T
    reference_actions: np.ndarray  # (T,) int64
    # What rebuilds it: make_episode(tasks, seed, index, reference_map=...). seed None: made
    # by hand, not from a key.
    seed: int | None = None
    index: int = 0
    reference_map: str = OTHER_MAP  # OWN_MAP: a PRIVILEGED diagnostic (the own solution)
    unsolvable_maps: int = 0  # maps redrawn because the list could not be done there

    @property
    def expert_length(self) -> int:
        return len(self.expert_actions)

    @property
    def T(self) -> int:
        return len(self.reference_actions)

    def same_as(self, other: Episode) -> bool:
        """The same episode: list, map, goal, expert solution and reference (whatever key
        or route built it)."""
        return (self.tasks == other.tasks and self.layout == other.layout
                and np.array_equal(self.goal, other.goal)
                and np.array_equal(self.expert_actions, other.expert_actions)
                and np.array_equal(self.reference, other.reference)
                and np.array_equal(self.reference_actions, other.reference_actions))


def _build(rng: np.random.Generator, tasks: tuple[str, ...], seed: int, index: int,
           reference_map: str, max_tries: int) -> Episode:
    if reference_map not in (OTHER_MAP, OWN_MAP):
        raise ValueError(f"reference_map must be {OTHER_MAP!r} or {OWN_MAP!r}, got "
                         f"{reference_map!r}")
    where = f"seed {seed}, index {index}"
    try:
        own = solvable_map(rng, tasks, max_tries)
        # The own-map diagnostic replays the own solution; no second map is drawn for it.
        ref = own if reference_map == OWN_MAP else solvable_map(rng, tasks, max_tries)
    except NoSolvableMap as e:
        raise NoSolvableMap(tasks, max_tries, where) from e
    demo = record(ref.world, tasks, ref.plan.actions)
    return Episode(tasks, own.world.to_layout(), render_observation(own.plan.world),
                   np.asarray(own.plan.actions, dtype=np.int64),
                   render_frames(demo.codes, demo.agent, demo.holding, demo.hunger),
                   demo.actions.astype(np.int64), int(seed), int(index), reference_map,
                   own.unsolvable + (ref.unsolvable if ref is not own else 0))


def make_episode(tasks: Sequence[str], seed: int, index: int = 0, *,
                 reference_map: str = OTHER_MAP, max_tries: int = MAX_MAP_TRIES) -> Episode:
    """The episode of a given list under key (seed, index): the same episode as that list
    drawn from the key's stream (``sample_episode``). ValueError for an unknown skill, an
    empty list or a negative seed; NoSolvableMap past `max_tries` maps."""
    canon = parse_tasks(tasks)
    if not canon:
        raise ValueError("tasks must name at least one skill")
    rng = episode_rng(seed, index)
    skip_task_draw(rng, canon)
    return _build(rng, canon, seed, index, reference_map, max_tries)


def sample_episode(seed: int, index: int, size: int, split: str = "",
                   test_fraction: float = 0.2, *, reference_map: str = OTHER_MAP,
                   max_tries: int = MAX_MAP_TRIES) -> Episode:
    """The episode of key (seed, index) whose list of `size` skills (from `split`, or any
    with "") is drawn from the key's stream."""
    rng = episode_rng(seed, index)
    tasks = draw_tasks(rng, size, split, test_fraction)
    # make_episode(tasks, seed, index) must find the stream exactly here; a list not among
    # the first TASK_DRAWS_SKIPPED draws would break that, and is said, not hidden.
    replay = episode_rng(seed, index)
    if not skip_task_draw(replay, tasks) or replay.bit_generator.state != rng.bit_generator.state:
        raise RuntimeError(f"seed {seed}, index {index}: the list {list(tasks)} took more "
                           f"than {TASK_DRAWS_SKIPPED} draws; make_episode would not rebuild "
                           "this episode (raise TASK_DRAWS_SKIPPED)")
    return _build(rng, tasks, seed, index, reference_map, max_tries)

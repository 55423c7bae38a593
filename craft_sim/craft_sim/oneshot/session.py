"""What the ROS nodes of craft_sim do, without ROS: the simulator's episode bookkeeping
(``SimSession``) and the reference server's store (``ReferenceStore``).

Both build their episodes with ``episode.py`` (the builder evaluation uses): a reset with
key (seed s, index i) and the reference of its list with the same key are the map and the
reference of one episode, the one ``make_episodes`` draws as episode i of seed s when the
list is the same; a reset with the list's size and split draws that very list.

The nodes (``ros/sim_node.py``, ``ros/reference_server.py``) only turn messages into calls
of these classes and their results back into messages (``ros/plumbing/convert.py``). This
core module imports no rclpy and no message package, so it is tested without ROS.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..world.env import CraftConfig, CraftEnv, check_action
from .expert import ExpertFailure
from .episode import SIZE_STREAM, SPLITS, Episode, make_episode, sample_episode
from ..world.rules import RULES
from .split import split_of
from ..text import quoted
from ..world.tasks import MAX_LIST_SIZE, parse_tasks
from .waypoint import waypoint_index

UINT32_MAX = 2**32 - 1
# An episode's key travels as int64 seed and uint32 index (case_msgs EpisodeGoal and
# ResetEpisode): a key outside is refused here, not met as an error in a message setter.
INT64_MAX = 2**63 - 1


class Rejected(Exception):
    """An action the simulator does not take; `kind` is the diagnostics counter name."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


# --- the simulator -------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeSettings:
    max_steps: int = 0  # 0: the per-size limits of the rules
    min_tasks: int = 2
    max_tasks: int = 8
    default_tasks: tuple[str, ...] = ()  # empty: sampled
    default_split: str = ""  # "", "train" or "test"
    test_fraction: float = 0.2
    max_map_tries: int = 1000


@dataclass(frozen=True)
class EpisodeStart:
    """A started episode: the one-shot episode and the simulator's view of its start."""

    episode_id: int
    episode: Episode  # tasks, own map, goal, expert solution, reference; seed and index
    split: str  # the split the task multiset belongs to
    obs: np.ndarray
    step_limit: int

    @property
    def seed(self) -> int:
        return int(self.episode.seed)

    @property
    def index(self) -> int:
        """With seed: the episode's key."""
        return int(self.episode.index)

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.episode.tasks

    @property
    def goal_image(self) -> np.ndarray:
        """U_N: the last frame of the expert solution in this map."""
        return self.episode.goal

    @property
    def expert_length(self) -> int:
        """N (PRIVILEGED)."""
        return self.episode.expert_length

    @property
    def unsolvable_maps(self) -> int:
        """Maps redrawn because the list could not be done there."""
        return self.episode.unsolvable_maps


@dataclass
class StepOutcome:
    obs: np.ndarray
    step: int
    done: bool
    success: bool
    reason: str  # "success", "step_limit" or "" while running


@dataclass
class EpisodeEnd:
    episode_id: int
    success: bool
    steps: int
    tasks: tuple[str, ...]
    reason: str


class SimSession:
    """One CraftEnv and the episode protocol around it: seeded resets with solvable maps
    and a goal image, step checks (episode id, step, action range), episode ends."""

    def __init__(self, settings: EpisodeSettings, first_seed: int = 0) -> None:
        self.settings = settings
        self.env = CraftEnv(self._env_config(settings))
        self.next_seed = first_seed
        self.episode_id = 0
        self.active = False
        self.current: EpisodeStart | None = None

    @staticmethod
    def _env_config(s: EpisodeSettings) -> CraftConfig:
        return CraftConfig(min_tasks=s.min_tasks, max_tasks=s.max_tasks,
                           max_steps=s.max_steps or None)

    def configure(self, settings: EpisodeSettings) -> None:
        """New settings, used from the next reset on."""
        self.settings = settings
        self.env.config = self._env_config(settings)

    @property
    def step_count(self) -> int:
        return self.env.steps

    # --- reset -----------------------------------------------------------------------------
    def _episode(self, tasks: Sequence[str], split: str, seed: int, index: int,
                 size: int) -> Episode:
        s, tries = self.settings, self.settings.max_map_tries
        if tasks:
            canon = parse_tasks(tasks)
            if size and size != len(canon):
                raise ValueError(f"size {size} given with the {len(canon)} tasks "
                                 f"{list(canon)}: give 0 or their number")
            if split and split_of(canon, s.test_fraction) != split:
                raise ValueError(f"tasks {list(canon)} belong to the "
                                 f"{split_of(canon, s.test_fraction)!r} split, not {split!r}")
            return make_episode(canon, seed, index, max_tries=tries)
        if s.default_tasks and not split and not size:
            return make_episode(s.default_tasks, seed, index, max_tries=tries)
        if not size:
            # The size from a stream of its own: the episode's stream then holds what it
            # holds in evaluation (the list, the maps), so a sampled reset equals
            # make_episodes' episode of the same key and size.
            sizes = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(
                index, SIZE_STREAM)))
            size = int(sizes.integers(s.min_tasks, s.max_tasks + 1))
        return sample_episode(seed, index, size, split, s.test_fraction, max_tries=tries)

    def reset(self, tasks: Sequence[str] = (), seed: int = -1, split: str = "",
              index: int = 0, size: int = 0) -> EpisodeStart:
        """Start the next episode: the one-shot episode of key (seed, index), of `tasks`
        or else of a list drawn from the key's stream: of `size` skills (0: drawn per key
        from min_tasks..max_tasks) from `split` (or the default split); so with episode i's
        key, size and split of an evaluation it is that evaluation's episode i
        (``make_episodes``). ValueError (nothing changes) for a bad request: an unknown
        skill, a bad split, a seed < -1 or beyond int64, an index beyond 0..uint32, a
        size out of 0..MAX_LIST_SIZE or not that of `tasks`, no solvable map
        (episode.NoSolvableMap), an expert failure. The caller ends a running episode
        first (``end("reset")``)."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}, got {quoted(split)}")
        if seed < -1:
            raise ValueError(f"seed must be >= 0, or -1 for the next seed; got {seed}")
        if not 0 <= index <= UINT32_MAX:
            raise ValueError(f"index must be in 0..{UINT32_MAX}, got {index}")
        if not 0 <= size <= MAX_LIST_SIZE:
            raise ValueError(f"size must be in 1..{MAX_LIST_SIZE} (0: drawn from min_tasks.."
                             f"max_tasks), got {size}")
        split = split or self.settings.default_split
        use_seed = self.next_seed if seed == -1 else int(seed)
        if use_seed > INT64_MAX:
            raise ValueError(f"seed must be at most {INT64_MAX} (an int64), got {use_seed}"
                             + (" (the next seed: first_seed + resets with seed -1)"
                                if seed == -1 else ""))
        try:
            episode = self._episode(tasks, split, use_seed, int(index), int(size))
        except ExpertFailure as e:  # a planner bug: this reset is refused, the node goes on
            raise ValueError(f"the expert failed on seed {use_seed}, index {index}: "
                             f"{e}") from e
        obs, _ = self.env.reset(seed=use_seed, options={"tasks": list(episode.tasks),
                                                         "layout": episode.layout})
        if seed == -1:
            self.next_seed += 1
        self.episode_id = self.episode_id + 1 if self.episode_id < UINT32_MAX else 1
        self.active = True
        self.current = EpisodeStart(self.episode_id, episode,
                                    split_of(episode.tasks, self.settings.test_fraction),
                                    obs, self.env.step_limit)
        return self.current

    # --- steps -----------------------------------------------------------------------------
    def check(self, episode_id: int, step: int, action: Any) -> int:
        """The action as an int, or Rejected (kind: invalid_action, no_episode,
        wrong_episode, stale_step, future_step) saying why it is not taken."""
        try:
            a = check_action(action)
        except ValueError as e:
            raise Rejected("invalid_action", str(e)) from None
        if not self.active:
            raise Rejected("no_episode", f"no episode is running (episode {episode_id}, "
                           f"step {step}); the last one was {self.episode_id}")
        if episode_id != self.episode_id:
            raise Rejected("wrong_episode", f"action for episode {episode_id}, but episode "
                           f"{self.episode_id} is running")
        if step < self.env.steps:
            raise Rejected("stale_step", f"stale action for step {step} of episode "
                           f"{episode_id}; the episode is at step {self.env.steps}")
        if step > self.env.steps:
            raise Rejected("future_step", f"action for step {step} of episode {episode_id}, "
                           f"which is only at step {self.env.steps}")
        return a

    def step(self, action: int) -> StepOutcome:
        if not self.active:
            raise RuntimeError("SimSession.step() without a running episode")
        obs, _, terminated, truncated, info = self.env.step(action)
        done = bool(terminated or truncated)
        reason = "success" if terminated else "step_limit" if truncated else ""
        if done:
            self.active = False
        return StepOutcome(obs, int(info["step"]), done, bool(info["success"]), reason)

    def result(self, reason: str) -> EpisodeEnd:
        """The result of the current (or just finished) episode, as it stands."""
        return EpisodeEnd(self.episode_id, bool(self.env.success), int(self.env.steps),
                          tuple(self.env.tasks), reason)

    def end(self, reason: str) -> EpisodeEnd:
        """End the current episode; its result."""
        self.active = False
        return self.result(reason)

    def state(self) -> dict[str, Any]:
        """PRIVILEGED: the full state (for an expert policy and recording)."""
        return {"episode_id": self.episode_id, "step": int(self.env.steps),
                "tasks": list(self.env.tasks),
                "events": dict(zip(RULES.events, self.env.world.events)),
                "layout": self.env.layout()}


# --- the reference server ------------------------------------------------------------------
@dataclass
class Reference:
    """An episode's reference as a server hands it out: with an id, for waypoint calls."""

    reference_id: int
    seed: int
    tasks: tuple[str, ...]
    frames: np.ndarray  # (T+1, 33, 30, 3) uint8: R_0..R_T
    actions: np.ndarray  # (T,) uint8
    index: int = 0  # with seed: the key of the episode it is the reference of
    # What a server derives from it once (e.g. its messages); dropped with it.
    extras: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def T(self) -> int:
        return len(self.frames) - 1


def make_reference(tasks: Sequence[str], seed: int, reference_id: int,
                   index: int = 0) -> Reference:
    """The reference of the one-shot episode of `tasks` with key (seed, index): an expert
    demo in another map than the episode's own (the one a SimSession reset with the same
    list and seed plays in)."""
    episode = make_episode(tasks, seed, index)
    return Reference(reference_id, int(seed), episode.tasks, episode.reference,
                     episode.reference_actions.astype(np.uint8), int(index))


class ReferenceStore:
    """References by (tasks, seed, index) and by id, least recently used dropped past
    `capacity`. Ids start at a per-process random base, so that an id from before a
    restart is unknown (not someone else's reference) afterwards."""

    def __init__(self, capacity: int = 64, seed: int = 0, first_id: int | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._seeds = np.random.default_rng(seed)
        if first_id is None:
            first_id = (time.time_ns() ^ (os.getpid() << 16)) % (2**31) + 1
        self._next_id = first_id
        self._by_key: OrderedDict[tuple[tuple[str, ...], int, int], Reference] = OrderedDict()
        self._by_id: dict[int, tuple[tuple[str, ...], int, int]] = {}
        self.created = 0
        self.hits = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._by_key)

    def _new_id(self) -> int:
        rid = self._next_id
        self._next_id = rid + 1 if rid < UINT32_MAX else 1
        return rid

    def get(self, tasks: Sequence[str], seed: int = -1,
            index: int = 0) -> tuple[Reference, bool]:
        """(reference, whether it was cached): that of the episode of `tasks` with key
        (seed, index) (make_reference). seed -1: the next seed of the store's own sequence.
        ValueError for an unknown skill, an empty list, a seed < -1 or no solvable map."""
        canon = parse_tasks(tasks)
        if not canon:
            raise ValueError("tasks must name at least one skill")
        if seed < -1:
            raise ValueError(f"seed must be >= 0, or -1 for the next seed; got {seed}")
        if seed == -1:
            seed = int(self._seeds.integers(0, 2**31))
        if not 0 <= index <= UINT32_MAX:
            raise ValueError(f"index must be in 0..{UINT32_MAX}, got {index}")
        key = (canon, int(seed), int(index))
        ref = self._by_key.get(key)
        if ref is not None:
            self._by_key.move_to_end(key)
            self.hits += 1
            return ref, True
        ref = make_reference(canon, seed, self._new_id(), index)
        self._by_key[key] = ref
        self._by_id[ref.reference_id] = key
        self.created += 1
        self._evict()
        return ref, False

    def resize(self, capacity: int) -> None:
        """A new capacity; a smaller one drops the least recently used at once."""
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._evict()

    def _evict(self) -> None:
        while len(self._by_key) > self.capacity:
            _, old = self._by_key.popitem(last=False)
            del self._by_id[old.reference_id]
            self.evicted += 1

    def __contains__(self, reference_id: int) -> bool:
        return reference_id in self._by_id

    def lookup(self, reference_id: int) -> Reference:
        key = self._by_id.get(reference_id)
        if key is None:
            raise KeyError(f"unknown reference_id {reference_id} (never served by this server, "
                           f"or dropped from its cache of {self.capacity}); call get_reference "
                           "again")
        self._by_key.move_to_end(key)
        return self._by_key[key]

    def waypoint(self, reference_id: int, t: int, n_estimate: int,
                 k: int) -> tuple[int, Reference]:
        """(I, reference): I = waypoint_index(t, n_estimate, T, k). KeyError for an unknown
        id, ValueError for n_estimate < 1."""
        ref = self.lookup(reference_id)
        if n_estimate < 1:
            raise ValueError(f"n_estimate must be >= 1, got {n_estimate}")
        return int(waypoint_index(t, n_estimate, ref.T, k)), ref

"""The unseen-task split (spec Part 2): the multisets of each size are split once,
deterministically, by a stable hash of their sorted skill names."""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from ..world.tasks import SKILLS, parse_tasks
from ..text import quoted

TRAIN, TEST = "train", "test"


def stable_hash(tasks: Sequence[str]) -> int:
    key = ",".join(sorted(tasks)).encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "big")


def multisets(size: int) -> list[tuple[str, ...]]:
    return list(itertools.combinations_with_replacement(sorted(SKILLS), size))


@lru_cache(maxsize=None)
def test_multisets(size: int, test_fraction: float = 0.2) -> frozenset[tuple[str, ...]]:
    """The held-out multisets of one size: the round(fraction * count) lowest hashes
    (at least one when the fraction is positive)."""
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    every = sorted(multisets(size), key=stable_hash)
    n_test = int(round(test_fraction * len(every)))
    if test_fraction > 0:
        n_test = max(n_test, 1)
    return frozenset(every[:n_test])


def split_of(tasks: Sequence[str], test_fraction: float = 0.2) -> str:
    canon = parse_tasks(tasks)
    return TEST if canon in test_multisets(len(canon), test_fraction) else TRAIN


def sample_split_tasks(rng: np.random.Generator, size: int, split: str,
                       test_fraction: float = 0.2) -> tuple[str, ...]:
    """Skills drawn with replacement, redrawn until the multiset belongs to `split`."""
    if split not in (TRAIN, TEST):
        raise ValueError(f"split must be {TRAIN!r} or {TEST!r}, got {quoted(split)}")
    held_out = test_multisets(size, test_fraction)
    if split == TEST and not held_out:
        raise ValueError(f"no test multisets of size {size} at test_fraction {test_fraction}")
    if split == TRAIN and len(held_out) == len(multisets(size)):
        raise ValueError(f"no training multisets of size {size} at test_fraction "
                         f"{test_fraction}: all {len(held_out)} are held out")
    while True:
        idx = rng.integers(0, len(SKILLS), size=size)
        tasks = tuple(sorted(SKILLS[i] for i in idx))
        if (tasks in held_out) == (split == TEST):
            return tasks

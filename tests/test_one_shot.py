"""The one-shot episode has one home (craft_sim.oneshot.episode): evaluation, the simulator's
session, the reference store and the data engine build it there.

The fingerprints were recorded with the code before that module existed (commit 3224aba:
make_episodes with its own sampling loop, dataset.py with demos.expert_demo): published
success figures were measured on those evaluation episodes, and the shipped data recipe
(data/paper) was made by that data engine, so both must stay bit-identical.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from case_agent.evaluate import EvalConfig, make_episodes
from craft_sim.oneshot import episode
from craft_sim.data.dataset import CHUNK_KEYS, GenerationConfig, generate_chunk
from craft_sim.oneshot.expert import ExpertFailure
from craft_sim.oneshot.episode import (MAX_MAP_TRIES, OWN_MAP, Episode, NoSolvableMap,
                                       make_episode, sample_episode, skip_task_draw, solvable_map)
from craft_sim.oneshot.session import EpisodeSettings, ReferenceStore, SimSession, make_reference
from craft_sim.oneshot.split import TEST
from craft_sim.world.tasks import sample_tasks
from craft_sim.world.world import World

ROOT = Path(__file__).resolve().parents[1]
SIZES = (2, 3, 4, 5, 6, 7, 8)

# sha256 of the first 30 evaluation episodes (test split, sizes 2..8) at commit 3224aba.
EVAL_FINGERPRINTS = {
    (10000, "other_map"): "4e02f1bb5002625e6b0dc5125fa0761c2ea03cd32e7a3557fa21c2c710f66a3b",
    (20000, "other_map"): "04e470bbae44a8bb8f4cda8c4edf11a2e52ba5c2fff2628584c3cb0dfe3a01a5",
    (10000, "own_map"): "d2fe5041bbf910346d99293a32cc5ee7c63f276ad81b4b2b03736682fa546f0a",
}
# A tiny dataset written by scripts/generate_data.py at commit 3224aba (arrays of every
# chunk and the metadata but its code version).
TINY_DATA_ARGS = ["--n-train", "5", "--n-test", "3", "--sizes", "2", "3", "8", "--seed", "7",
                  "--chunk-pairs", "2", "--test-fraction", "0.2", "--workers", "1"]
TINY_DATA_FINGERPRINT = "914f86b212441ee1393b8ca3f8091fb86476f022798a04bbb3df20b26d37f41d"
# The first 12 pairs of the first train and test chunks of the shipped recipe (data/paper:
# 150000 + 15000 pairs, seed 0, chunks of 1000), at commit 3224aba; they equal the
# beginning of data/paper/train-00000.npz and test-00000.npz.
RECIPE_PREFIX_FINGERPRINTS = {
    "train": "2897bc35020b317a15a2f0f899d5d85cc1b42b00fbfa1a608db7001d7b6c50e3",
    "test": "1b71ea1b95f9bd2ff129885d33df2817364fb230e2b20410ded5d7a5a932a261",
}


def _add_array(h: "hashlib._Hash", a: np.ndarray, dtype: type) -> None:
    a = np.ascontiguousarray(np.asarray(a, dtype=dtype))
    h.update(repr(a.shape).encode())
    h.update(a.tobytes())


def episodes_fingerprint(episodes: list[Episode]) -> str:
    h = hashlib.sha256()
    for e in episodes:
        h.update(json.dumps(list(e.tasks)).encode())
        h.update(json.dumps(e.layout, sort_keys=True).encode())
        _add_array(h, e.goal, np.uint8)
        _add_array(h, e.expert_actions, np.int64)
        _add_array(h, e.reference, np.uint8)
        _add_array(h, e.reference_actions, np.int64)
    return h.hexdigest()


def chunk_fingerprint(arrays: dict[str, np.ndarray], h: "hashlib._Hash | None" = None) -> str:
    h = h or hashlib.sha256()
    for k in CHUNK_KEYS:
        h.update(k.encode())
        h.update(str(arrays[k].dtype).encode())
        _add_array(h, arrays[k], arrays[k].dtype)
    return h.hexdigest()


def data_fingerprint(directory: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(directory.glob("*.npz")):
        h.update(path.name.encode())
        with np.load(path) as z:
            chunk_fingerprint({k: z[k] for k in CHUNK_KEYS}, h)
    meta = json.loads((directory / "meta.json").read_text())
    meta.pop("code_version")
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


# --- compatibility ---------------------------------------------------------------------
@pytest.mark.parametrize("seed,reference", sorted(EVAL_FINGERPRINTS))
def test_evaluation_episodes_are_the_published_ones(seed: int, reference: str) -> None:
    config = EvalConfig(episodes=30, sizes=SIZES, split=TEST, seed=seed, reference=reference)
    assert episodes_fingerprint(make_episodes(config)) == EVAL_FINGERPRINTS[seed, reference]


def test_generate_data_writes_the_same_tiny_dataset(tmp_path: Path) -> None:
    out = tmp_path / "tiny"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "generate_data.py"),
                           "--out", str(out), *TINY_DATA_ARGS], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert data_fingerprint(out) == TINY_DATA_FINGERPRINT


@pytest.mark.parametrize("split", ["train", "test"])
def test_the_shipped_data_recipe_is_reproduced(split: str) -> None:
    recipe = GenerationConfig(n_train=150000, n_test=15000, seed=0, chunk_pairs=1000)
    # A chunk's pairs are drawn one after another from its own stream: its first 12 pairs
    # are those of the full chunk.
    arrays = generate_chunk(recipe, split, 0, 12)
    assert chunk_fingerprint(arrays) == RECIPE_PREFIX_FINGERPRINTS[split]


# --- one episode, whoever builds it ------------------------------------------------------
def test_session_store_and_evaluation_agree_for_the_same_seed() -> None:
    seed = 10000
    episodes = make_episodes(EvalConfig(episodes=7, sizes=SIZES, seed=seed))
    store = ReferenceStore(capacity=8, first_id=1)
    session = SimSession(EpisodeSettings())
    for i, e in enumerate(episodes):
        assert (e.seed, e.index) == (seed, i)
        # The list given with the episode's key rebuilds the episode it was drawn in.
        assert make_episode(e.tasks, seed, i).same_as(e)
        start = session.reset(tasks=e.tasks, seed=seed, index=i)
        assert session.env.layout() == e.layout and start.tasks == e.tasks
        np.testing.assert_array_equal(start.goal_image, e.goal)
        np.testing.assert_array_equal(start.episode.expert_actions, e.expert_actions)
        ref, cached = store.get(list(e.tasks), seed, index=i)
        assert not cached
        np.testing.assert_array_equal(ref.frames, e.reference)
        np.testing.assert_array_equal(ref.actions, e.reference_actions)
    # A sampled reset draws the same episode as evaluation: key (seed, 0), size 2, test.
    sampled = SimSession(EpisodeSettings(min_tasks=2, max_tasks=2, default_split=TEST))
    assert sampled.reset(seed=seed).episode.same_as(episodes[0])
    # And the reference server rebuilds a simulator's episode from its list and seed.
    for seed in (0, 1, 316):
        start = SimSession(EpisodeSettings(min_tasks=1, max_tasks=4)).reset(seed=seed)
        ref, _ = store.get(start.tasks, seed)
        np.testing.assert_array_equal(ref.frames, start.episode.reference)
        assert make_episode(start.tasks, seed).same_as(start.episode)
        ref_again = make_reference(start.tasks, seed, 0)
        np.testing.assert_array_equal(ref_again.frames, ref.frames)


def test_an_episode_is_frozen_and_rebuilt_from_its_key() -> None:
    (e,) = make_episodes(EvalConfig(episodes=1, sizes=(3,), seed=5, reference="own_map"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.tasks = ("ChopTree",)  # type: ignore[misc]
    assert (e.seed, e.index, e.reference_map) == (5, 0, OWN_MAP)
    again = make_episode(e.tasks, e.seed, e.index, reference_map=e.reference_map)
    assert again.same_as(e)
    # The own-map diagnostic's reference is the own solution.
    np.testing.assert_array_equal(e.reference_actions, e.expert_actions)
    assert e.T == e.expert_length and len(e.reference) == e.T + 1
    other = make_episode(e.tasks, e.seed, e.index)
    assert not np.array_equal(other.reference[0], e.reference[0])
    assert other.layout == e.layout  # the reference map comes after the own map


def test_a_given_list_skips_the_streams_draw_of_it() -> None:
    rng = episode.episode_rng(3, 1)
    drawn = sample_tasks(rng, 4)
    replay = episode.episode_rng(3, 1)
    assert skip_task_draw(replay, drawn)
    assert replay.bit_generator.state == rng.bit_generator.state
    # A list the stream does not draw within the bound leaves it where it was.
    untouched = episode.episode_rng(3, 1)
    before = untouched.bit_generator.state
    assert not skip_task_draw(untouched, ("BuildHouse",) * 16)
    assert untouched.bit_generator.state == before
    with pytest.raises(ValueError, match="must be >= 0"):
        episode.episode_rng(-1, 0)


# --- bounds and errors -------------------------------------------------------------------
def _seed_with_an_unsolvable_first_map(tasks: tuple[str, ...]) -> int:
    for seed in range(2000):
        try:
            solvable_map(np.random.default_rng(seed), tasks, max_tries=1)
        except NoSolvableMap:
            return seed
    raise AssertionError(f"no seed below 2000 draws an unsolvable first map for {tasks}")


def test_the_sampler_is_bounded_and_says_the_list_and_the_bound() -> None:
    tasks = ("ChopRock", "ChopTree", "EatBread", "MakeBread")
    seed = _seed_with_an_unsolvable_first_map(tasks)
    with pytest.raises(NoSolvableMap, match=r"no solvable map for \['ChopRock', 'ChopTree', "
                       r"'EatBread', 'MakeBread'\] in 1 tries") as info:
        solvable_map(np.random.default_rng(seed), tasks, max_tries=1)
    assert (info.value.tasks, info.value.max_tries) == (tasks, 1)
    assert isinstance(info.value, ValueError)  # a request the nodes refuse and go on
    solved = solvable_map(np.random.default_rng(seed), tasks, max_tries=MAX_MAP_TRIES)
    assert solved.unsolvable >= 1
    with pytest.raises(ValueError, match="max_tries must be >= 1"):
        solvable_map(np.random.default_rng(0), tasks, max_tries=0)


def test_a_session_refuses_a_reset_without_a_solvable_map() -> None:
    tasks = ("ChopRock", "ChopTree", "EatBread", "MakeBread")
    for seed in range(2000):  # a key whose own map is unsolvable at the first try
        try:
            make_episode(tasks, seed, max_tries=1)
        except NoSolvableMap as e:
            problem = str(e)
            break
    else:
        raise AssertionError("no seed below 2000 draws an unsolvable first map")
    assert f"in 1 tries (seed {seed}, index 0)" in problem
    session = SimSession(EpisodeSettings(max_map_tries=1))
    first = session.reset(tasks=["ChopTree"], seed=0)
    with pytest.raises(NoSolvableMap, match=r"in 1 tries \(seed"):
        session.reset(tasks=tasks, seed=seed)
    assert session.current is first and session.episode_id == 1 and session.active


def test_a_planner_failure_refuses_the_reset(monkeypatch: pytest.MonkeyPatch) -> None:
    session = SimSession(EpisodeSettings())
    first = session.reset(tasks=["ChopTree"], seed=0)

    def failing(world: World, tasks: object) -> None:
        raise ExpertFailure("no solution within 2000 steps")

    monkeypatch.setattr(episode, "solve", failing)
    with pytest.raises(ValueError, match=r"the expert failed on seed 4, index 0: no solution"):
        session.reset(tasks=["EatBread"], seed=4)
    assert session.current is first and session.episode_id == 1
    with pytest.raises(ExpertFailure):  # evaluation and the data engine are not hiding it
        sample_episode(4, 0, 2)


def test_a_list_the_rebuild_would_not_find_is_said(monkeypatch: pytest.MonkeyPatch) -> None:
    # With no draws looked through, make_episode could not rebuild a drawn episode.
    monkeypatch.setattr(episode, "TASK_DRAWS_SKIPPED", 0)
    with pytest.raises(RuntimeError, match=r"seed 4, index 2: the list \[.*\] took more than "
                       r"0 draws; make_episode would not rebuild"):
        sample_episode(4, 2, 3, TEST)


def test_a_reset_with_an_evaluations_key_size_and_split_is_that_evaluations_episode() -> None:
    """What run_episodes --seed S asks of the simulator for episode i (key (S, i), size
    evaluation_size(sizes, i), the split) is make_episodes' episode i, and the reference
    of its list with that key is the evaluation's reference."""
    config = EvalConfig(episodes=9, seed=777)  # more episodes than sizes: the cycle wraps
    episodes = make_episodes(config)
    assert [len(e.tasks) for e in episodes] == [2, 3, 4, 5, 6, 7, 8, 2, 3]
    assert config.sizes == episode.EVAL_SIZES
    # A session whose own sampled sizes and default list would give other episodes.
    session = SimSession(EpisodeSettings(min_tasks=1, max_tasks=1,
                                         default_tasks=("ChopTree",)))
    store = ReferenceStore(capacity=16, first_id=1)
    for i, e in enumerate(episodes):
        start = session.reset(seed=777, index=i, split=TEST,
                              size=episode.evaluation_size(config.sizes, i))
        assert (start.seed, start.index) == (777, i)
        assert start.episode.same_as(e), i
        ref, _ = store.get(start.tasks, 777, index=i)
        assert (ref.seed, ref.index) == (777, i)
        np.testing.assert_array_equal(ref.frames, e.reference)
    # Index 0 is not index 1: the key names the episode.
    assert not session.reset(seed=777, index=0, size=3, split=TEST).episode.same_as(
        session.reset(seed=777, index=1, size=3, split=TEST).episode)
    # A size overrides the default list; without one the default list is played.
    assert len(session.reset(seed=1, size=4).tasks) == 4
    assert session.reset(seed=1).tasks == ("ChopTree",)


def test_a_reset_refuses_a_bad_size_and_changes_nothing() -> None:
    session = SimSession(EpisodeSettings())
    start = session.reset(seed=3)
    for kwargs, match in (({"size": 17}, r"size must be in 1\.\.16"),
                          ({"size": -1}, r"size must be in 1\.\.16"),
                          ({"tasks": ("ChopTree", "EatBread"), "size": 3},
                           r"size 3 given with the 2 tasks"),
                          ({"index": -2}, r"index must be in 0\.\.4294967295")):
        with pytest.raises(ValueError, match=match):
            session.reset(seed=4, **kwargs)
        assert session.current is start and session.episode_id == start.episode_id
    # The size of the given list is no contradiction.
    assert session.reset(tasks=("ChopTree", "EatBread"), seed=4, size=2).tasks == (
        "ChopTree", "EatBread")


def test_evaluation_sizes_cycle_and_key_seeds_are_apart() -> None:
    assert [episode.evaluation_size((2, 5), i) for i in range(5)] == [2, 5, 2, 5, 2]
    with pytest.raises(ValueError, match="at least one"):
        episode.evaluation_size((), 0)
    with pytest.raises(ValueError, match="index must be >= 0"):
        episode.evaluation_size((2,), -1)
    seeds = {episode.key_seed(s, i, stream) for s in (0, 1) for i in (0, 1, 2)
             for stream in (episode.SIZE_STREAM, episode.SAMPLER_STREAM)}
    assert len(seeds) == 12 and all(0 <= x < 2**32 for x in seeds)
    # Pinned: the scheme that draws every evaluation's episodes (a change to it changes the
    # episodes behind every reported figure).
    assert (episode.key_seed(5, 3, episode.SAMPLER_STREAM),
            episode.key_seed(5, 3, episode.SIZE_STREAM)) == (878337433, 111352413)
    with pytest.raises(ValueError, match="stream >= 1"):
        episode.key_seed(5, 3, 0)  # streams are numbered from 1

"""DART-style perturbed demonstrations: labels stay the expert's, every recorded state can
still be solved, and the last frame is a state where the whole list is done."""

import json

import numpy as np
import pytest
from sim_helpers import run_generate_data, tiny_data

from craft_sim.data.dataset import PairData, read_chunk, read_meta

from craft_sim.oneshot.demos import record
from craft_sim.oneshot.expert import Unsolvable, solve
from craft_sim.oneshot.perturbed_demos import events_since, perturbed_demo
from craft_sim.world.tasks import is_success, remaining_tasks, required_events, sample_tasks
from craft_sim.world.world import World, sample_world


def _episodes(seed: int, n: int):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        tasks = sample_tasks(rng, int(rng.integers(2, 9)))
        world = sample_world(rng, tasks)
        try:
            solve(world, tasks)
        except Unsolvable:
            continue
        out.append((world, tasks))
    return out


def _replay(world: World, actions) -> list[World]:
    w = world.copy()
    states = [w.copy()]
    for a in actions:
        w.step(int(a))
        states.append(w.copy())
    return states


def test_no_noise_is_the_clean_expert_demo():
    for world, tasks in _episodes(1, 5):
        got = perturbed_demo(np.random.default_rng(0), world, tasks, 0.0)
        want = record(world, tasks, solve(world, tasks).actions)
        assert got.perturbed == 0 and got.refused == 0
        np.testing.assert_array_equal(got.demo.actions, want.actions)
        np.testing.assert_array_equal(got.executed, want.actions)
        np.testing.assert_array_equal(got.demo.codes, want.codes)


def test_perturbed_states_are_solvable_and_end_in_success():
    perturbed = 0
    for i, (world, tasks) in enumerate(_episodes(2, 12)):
        d = perturbed_demo(np.random.default_rng(i), world, tasks, 0.3)
        perturbed += d.perturbed
        states = _replay(world, d.executed)
        # The frames are those of the executed actions.
        np.testing.assert_array_equal(d.demo.agent, [s.agent for s in states])
        # The goal image (last frame) is a state where the list is done.
        start = np.asarray(world.events)
        assert is_success(np.asarray(states[-1].events) - start, required_events(tasks))
        # Every recorded state can still be solved, and its label is the expert's own
        # next action there unless a perturbation replaced it.
        for s in states[:-1]:
            left = remaining_tasks(tasks, events_since(world, s))
            assert left, "a state before the last has nothing left to do"
            solve(s, left)
        off = d.executed != d.demo.actions
        assert off.sum() == d.perturbed
    assert perturbed > 20  # 0.3 noise over ~12 demos of ~40 steps


def test_same_seed_same_demo_and_noise_is_checked():
    world, tasks = _episodes(3, 1)[0]
    a = perturbed_demo(np.random.default_rng(7), world, tasks, 0.2)
    b = perturbed_demo(np.random.default_rng(7), world, tasks, 0.2)
    np.testing.assert_array_equal(a.executed, b.executed)
    np.testing.assert_array_equal(a.demo.actions, b.demo.actions)
    with pytest.raises(ValueError, match="noise"):
        perturbed_demo(np.random.default_rng(0), world, tasks, 1.5)


def test_remaining_tasks_counts_events_since_the_start():
    world, tasks = _episodes(4, 1)[0]
    plan = solve(world, tasks)
    assert remaining_tasks(tasks, events_since(world, world)) == tuple(sorted(tasks))
    assert remaining_tasks(tasks, events_since(world, plan.world)) == ()


def test_a_noisy_data_set_perturbs_only_the_training_pairs_own_demos(tmp_path):
    tiny_data(tmp_path / "clean", n_train=30, n_test=6)
    tiny_data(tmp_path / "noisy", "--noise", "0.3", n_train=30, n_test=6)
    # Clean data keeps the identity it had before the field existed.
    assert "noise" not in json.loads((tmp_path / "clean" / "config.json").read_text())["config"]
    assert json.loads((tmp_path / "noisy" / "config.json").read_text())["config"]["noise"] == 0.3
    meta = read_meta(tmp_path / "noisy")
    assert meta.perturbations["perturbed_steps"] > 30
    assert read_meta(tmp_path / "clean").perturbations == {}
    # The test split is the same; in training the lists, the maps and R are the same.
    for name in ("test-00000.npz",):
        a, b = read_chunk(tmp_path / "clean" / name), read_chunk(tmp_path / "noisy" / name)
        assert all(np.array_equal(a[k], b[k]) for k in a)
    clean, noisy = PairData(tmp_path / "clean"), PairData(tmp_path / "noisy")
    assert len(clean) == len(noisy) == 30
    changed = 0
    for p in range(30):
        assert clean.tasks(p) == noisy.tasks(p)
        np.testing.assert_array_equal(clean.frames(2 * p + 1), noisy.frames(2 * p + 1))
        np.testing.assert_array_equal(clean.frames(2 * p)[0], noisy.frames(2 * p)[0])
        changed += not np.array_equal(clean.demo_actions(2 * p), noisy.demo_actions(2 * p))
    assert changed > 20
    # A rerun into the noisy folder with another noise is refused, naming the change.
    proc = run_generate_data(tmp_path / "noisy", "--noise", "0.1", n_train=30, n_test=6)
    assert proc.returncode == 2 and "another configuration" in proc.stderr

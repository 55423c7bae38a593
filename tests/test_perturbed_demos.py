"""DART-style perturbed demonstrations: labels stay the expert's, every recorded state can
still be solved, and the last frame is a state where the whole list is done."""

import numpy as np
import pytest

from craft_sim.demos import record
from craft_sim.expert import Unsolvable, solve
from craft_sim.perturbed_demos import perturbed_demo, remaining_tasks
from craft_sim.tasks import is_success, required_events, sample_tasks
from craft_sim.world import World, sample_world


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
            left = remaining_tasks(tasks, world, s)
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
    assert remaining_tasks(tasks, world, world) == tuple(sorted(tasks))
    assert remaining_tasks(tasks, world, plan.world) == ()

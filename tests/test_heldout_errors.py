"""scripts/heldout_errors.py: it classifies exactly the held-out errors that
HeldOutStates counts (the same states), and its replanning sees ties."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from agent_helpers import tiny_model
from sim_helpers import load_script, tiny_data

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint
from case_agent.heldout import HeldOutStates
from craft_sim.oneshot.expert import Unsolvable, solve
from craft_sim.world.rules import RULES
from craft_sim.world.tasks import sample_tasks
from craft_sim.world.world import sample_world

ROOT = Path(__file__).resolve().parent.parent
heldout_errors = load_script("heldout_errors")

pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


def test_the_errors_are_heldout_accuracy_s_and_each_is_classified(tmp_path: Path) -> None:
    data = tiny_data(tmp_path / "tiny", n_train=30, n_test=20)
    model_path = tiny_model(data, tmp_path / "runs", "t")
    out = tmp_path / "errors.json"
    assert heldout_errors.main(["--checkpoint", str(model_path), "--data", str(data),
                                "--states", "200", "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    model = model_from_checkpoint(load_checkpoint(model_path)).eval()
    want = HeldOutStates(str(data), 200, 4).evaluate(model)["accuracy"]
    assert figures["accuracy"] == pytest.approx(want, abs=1e-6)
    assert sum(figures["kinds"].values()) == figures["errors"] > 0
    # Clean expert data: every label is the replanned expert's (a wrong demo or step in the
    # script's loop would agree only by chance, about one in six).
    assert figures["labels_replanned_same"] >= 0.99


def test_a_model_of_another_split_or_a_bad_file_is_refused(tmp_path: Path, capsys) -> None:
    data = tiny_data(tmp_path / "tiny", n_train=30, n_test=20)
    model_path = tiny_model(data, tmp_path / "runs", "t")
    other = tmp_path / "other_split.pt"
    torch.save({**load_checkpoint(model_path), "data_split": {"test_fraction": 0.3}}, other)
    common = ["--data", str(data), "--states", "50", "--out", str(tmp_path / "e.json")]
    assert heldout_errors.main(["--checkpoint", str(other), *common]) == 2
    assert (f"error: {other} was trained on a split of test fraction 0.3, {data}'s is 0.2"
            in capsys.readouterr().err)
    assert heldout_errors.main(["--checkpoint", str(tmp_path / "nope.pt"), *common]) == 2
    assert "nope.pt: checkpoint file not found" in capsys.readouterr().err
    assert heldout_errors.main(["--checkpoint", str(model_path), *common,
                                "--threads", "0"]) == 2
    assert "--threads must be >= 1 and --states in 1..131072, got 0 and 50" in \
        capsys.readouterr().err
    assert not (tmp_path / "e.json").exists()


def solvable(seed: int, size: int):
    """(tasks, world, the expert's plan) of the first solvable draw of a seeded stream."""
    rng = np.random.default_rng(seed)
    while True:
        tasks = sample_tasks(rng, size)
        world = sample_world(rng, tasks)
        try:
            return tasks, world, solve(world, tasks)
        except Unsolvable:
            continue


def test_rest_length_counts_the_steps_left_and_a_wrong_way() -> None:
    tasks, data_world, plan = solvable(5, 2)
    first = plan.actions[0]
    n = len(plan.actions)
    assert heldout_errors.rest_length(data_world, data_world, tasks, first) <= n - 1
    # Moving back where the plan came from after its first move costs two steps.
    back = {"up": "down", "down": "up", "left": "right", "right": "left"}
    name = RULES.actions[first]
    if name in back:
        after = data_world.copy()
        after.step(first)
        undo = RULES.actions.index(back[name])
        assert heldout_errors.rest_length(data_world, after, tasks, undo) >= n - 1


def test_replanned_action_is_the_plans_own_along_an_expert_demo() -> None:
    tasks, start, plan = solvable(11, 3)
    now, agree = start.copy(), 0
    for action in plan.actions:
        agree += heldout_errors.replanned_action(start, now, tasks) == action
        now.step(action)
    # The expert is Markov in its world and the tasks left along this demo (not always: the
    # data's held-out states have one exception in 4,096); at the end nothing is left.
    assert agree == len(plan.actions)
    assert heldout_errors.replanned_action(start, now, tasks) is None

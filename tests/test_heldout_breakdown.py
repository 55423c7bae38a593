"""craft_sim.data.replay and scripts/heldout_breakdown.py: the replayed events are the
demos' own, the breakdown scores exactly HeldOutStates' states, and the figures of several
checkpoints (shared errors, ensemble) follow from the models' own answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from agent_helpers import tiny_model
from sim_helpers import load_script, tiny_data

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint
from case_agent.heldout import HeldOutStates, argmax_actions, batch_logits, heldout_draw
from craft_sim.data.dataset import PairData
from craft_sim.data.replay import NO_EVENT, demo_events, demo_world, next_event
from craft_sim.oneshot.split import TEST, TRAIN
from craft_sim.world.tasks import required_events

heldout_breakdown = load_script("heldout_breakdown")

pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_data(tmp_path_factory.mktemp("breakdown") / "tiny", n_train=30, n_test=20)


def test_replayed_events_are_the_demos_own(data: Path) -> None:
    pd = PairData(str(data), TEST)
    for demo in range(2 * len(pd)):
        events = demo_events(pd, demo)
        assert len(events) == pd.demo_length[demo]
        start, end = demo_world(pd, demo, int(pd.demo_length[demo]))
        done = np.array(end.events) - np.array(start.events)
        # Each event once per action that caused it, and every task of the list is done.
        assert np.array_equal(np.bincount(events[events != NO_EVENT], minlength=len(done)),
                              done)
        assert np.all(done >= required_events(pd.tasks(demo // 2)))
        first = int(np.flatnonzero(events != NO_EVENT)[0])
        assert next_event(events, 0) == events[first] == next_event(events, first)
        assert next_event(events, len(events)) == NO_EVENT
    damaged = PairData(str(data), TEST)
    s = int(damaged.demo_start[0])
    damaged.actions[s:s + 3] = 5  # drops instead of the expert's first moves
    with pytest.raises(ValueError, match="demo 0"):
        demo_events(damaged, 0)


def test_breakdown_scores_the_heldout_states(data: Path, tmp_path: Path) -> None:
    paths = [tiny_model(data, tmp_path / "runs", f"s{seed}", seed=seed) for seed in (0, 1)]
    _, held_batch = heldout_draw(PairData(str(data), TEST), 200, 4)
    out = tmp_path / "breakdown.json"
    argv = ["--data", str(data), "--states", "200", "--out", str(out), "--checkpoints"]
    assert heldout_breakdown.main(argv + [str(p) for p in paths]) == 0
    figures = json.loads(out.read_text())
    held = HeldOutStates(str(data), 200, 4)
    wrong = []
    for row, path in zip(figures["models"], paths):
        model = model_from_checkpoint(load_checkpoint(path)).eval()
        assert row["accuracy"] == pytest.approx(held.evaluate(model)["accuracy"], abs=1e-6)
        wrong.append(argmax_actions(model, held_batch) != held_batch["action"])
        share = figures["same_subtask_share"]
        parts = [(row["accuracy_same_subtask"] or 0.0) * share,
                 (row["accuracy_other_subtask"] or 0.0) * (1 - share)]
        assert sum(parts) == pytest.approx(row["accuracy"], abs=1e-6)
    assert 0 < figures["same_subtask_share"] < 1
    assert figures["wrong_by_all"] == pytest.approx(float((wrong[0] & wrong[1]).mean()))
    # One model twice: its own accuracy, and every error shared.
    assert heldout_breakdown.main(argv + [str(paths[0])] * 2) == 0
    twice = json.loads(out.read_text())
    assert twice["ensemble_accuracy"] == pytest.approx(figures["models"][0]["accuracy"])
    assert twice["wrong_by_all"] == pytest.approx(1 - figures["models"][0]["accuracy"])


def test_checkpoints_of_different_k_are_refused(data: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture) -> None:
    paths = [str(tiny_model(data, tmp_path / "runs", f"k{k}", samples=64, k=k))
             for k in (2, 4)]
    assert heldout_breakdown.main(["--data", str(data), "--checkpoints", *paths]) == 2
    assert "different k ([2, 4])" in capsys.readouterr().err


def test_lookaheads_score_the_same_states_at_other_waypoints(
        data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tiny_model(data, tmp_path / "runs", "s0", seed=0)
    out = tmp_path / "lookaheads.json"
    argv = ["--data", str(data), "--states", "200", "--out", str(out),
            "--checkpoints", str(path), "--lookaheads"]
    assert heldout_breakdown.main(argv + ["4", "1", "4"]) == 0
    row = json.loads(out.read_text())["models"][0]
    assert list(row["accuracy_by_lookahead"]) == ["4", "1"]  # once each, in the given order
    # At the trained k, the breakdown's own states; at another, HeldOutStates' of that k.
    assert row["accuracy_by_lookahead"]["4"] == pytest.approx(row["accuracy"])
    model = model_from_checkpoint(load_checkpoint(path)).eval()
    assert row["accuracy_by_lookahead"]["1"] == pytest.approx(
        HeldOutStates(str(data), 200, 1).evaluate(model)["accuracy"], abs=1e-6)
    pd = PairData(str(data), TEST)
    idx4, b4 = heldout_draw(pd, 200, 4)
    idx1, b1 = heldout_draw(pd, 200, 1)
    assert np.array_equal(idx4["t"], idx1["t"]) and not np.array_equal(idx4["I"], idx1["I"])
    mean = sum(torch.log_softmax(batch_logits(model, b), 1) for b in (b4, b1)) / 2
    assert row["accuracy_over_lookaheads"] == pytest.approx(
        float((mean.argmax(1).numpy() == b4["action"]).mean()))
    assert "with the waypoint at k = 4:" in capsys.readouterr().out
    assert heldout_breakdown.main(argv + ["2", "-1", "5000"]) == 2
    assert "--lookaheads must be in 0..1024, got [-1, 5000]" in capsys.readouterr().err


def test_train_data_scores_training_split_states_of_each_folder(
        data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tiny_model(data, tmp_path / "runs", "s0", seed=0)
    other = tiny_data(tmp_path / "other", "--seed", "7", n_train=30, n_test=4)
    out = tmp_path / "fit.json"
    argv = ["--data", str(data), "--states", "200", "--out", str(out),
            "--checkpoints", str(path), "--train-data", str(data), str(other),
            str(other) + "/"]  # the same folder spelled twice is scored once
    assert heldout_breakdown.main(argv) == 0
    row = json.loads(out.read_text())["models"][0]
    assert list(row["accuracy_train_split"]) == [str(data), str(other)]
    model = model_from_checkpoint(load_checkpoint(path)).eval()
    for folder in (data, other):
        _, batch = heldout_draw(PairData(str(folder), TRAIN), 200, 4)
        assert row["accuracy_train_split"][str(folder)] == pytest.approx(
            float((argmax_actions(model, batch) == batch["action"]).mean()))
    assert "on training-split states of" in capsys.readouterr().out
    # A folder whose split holds other lists out is refused by name, before any work.
    wider = tiny_data(tmp_path / "wider", "--test-fraction", "0.4", n_train=30, n_test=4)
    assert heldout_breakdown.main(argv[:-3] + [str(wider)]) == 2
    err = capsys.readouterr().err
    assert f"--train-data {wider}: its split is not the model's" in err
    assert "test fraction 0.2" in err

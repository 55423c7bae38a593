"""case_agent.alignment and scripts/plan_alignment.py: the distances are between the right
embeddings, and "goal guidance" is the reference pair replaced by the agent's own."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from agent_helpers import tiny_model
from sim_helpers import load_script, tiny_data

from case_agent.alignment import pair_embeddings, plan_alignment
from case_agent.heldout import heldout_draw
from case_agent.model import CaseModel, ModelConfig
from craft_sim.data.dataset import PairData
from craft_sim.oneshot.split import TEST

plan_alignment_script = load_script("plan_alignment")

pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def states(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, np.ndarray,
                                                               np.ndarray]:
    data = tiny_data(tmp_path_factory.mktemp("tiny"), n_train=30, n_test=20)
    split = PairData(data, TEST)
    idx, batch = heldout_draw(split, 64, 4)
    lists = np.unique(split.pair_tasks[idx["pair"]], axis=0, return_inverse=True)[1]
    return data, batch, idx["pair"], lists.reshape(-1)


def test_a_reference_equal_to_the_goal_is_at_distance_0_and_changes_no_action(states) -> None:
    _, batch, pairs, lists = states
    torch.manual_seed(0)
    model = CaseModel(ModelConfig(variant="cpv_full", channels=(4, 4, 4), embed_dim=8)).eval()
    own = {**batch, "R0": batch["U0"], "RT": batch["UN"]}  # the reference is the goal
    f = plan_alignment(model, own, pairs, lists)
    assert f["distance_same_pair_median"] == pytest.approx(0.0, abs=1e-5)
    assert f["argmax_agreement"] == 1.0 and f["accuracy_goal"] == f["accuracy_reference"]
    assert f["nearest_reference_same_list"] == 1.0
    # With the real references the distances are the embeddings' own.
    real = plan_alignment(model, batch, pairs, lists)
    goal = pair_embeddings(model, batch["U0"], batch["UN"])
    ref = pair_embeddings(model, batch["R0"], batch["RT"])
    assert real["distance_same_pair_median"] == pytest.approx(
        float((goal - ref).norm(dim=1).median()), rel=1e-6)
    assert real["distance_same_pair_median"] > 0
    assert 0 <= real["argmax_agreement"] <= 1
    # A CASE model has no plan source to swap: only the distances.
    case = CaseModel(ModelConfig(variant="case_ci", channels=(4, 4, 4), embed_dim=8)).eval()
    assert "argmax_agreement" not in plan_alignment(case, batch, pairs, lists)
    with pytest.raises(ValueError, match="3 pair ids and 64 list ids for 64 states"):
        plan_alignment(model, batch, pairs[:3], lists)


def test_the_script_writes_its_figures_and_refuses_a_bad_checkpoint(states, tmp_path: Path,
                                                                    capsys) -> None:
    data = states[0]
    tiny_model(data, tmp_path / "runs", "t", variant="cpv_full", samples=128)
    out = tmp_path / "alignment.json"
    assert plan_alignment_script.main([
        "--checkpoint", str(tmp_path / "runs" / "t" / "model.pt"), "--data", str(data),
        "--states", "50", "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["variant"] == "cpv_full" and figures["states"] == 50
    assert 0 <= figures["accuracy_goal"] <= 1
    # A model saved outside training (no train_config): its policy's k, the legacy default.
    from case_agent.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint

    trained = load_checkpoint(tmp_path / "runs" / "t" / "model.pt")
    save_checkpoint(tmp_path / "bare.pt", model_from_checkpoint(trained),
                    data_split=trained["data_split"])
    assert plan_alignment_script.main([
        "--checkpoint", str(tmp_path / "bare.pt"), "--data", str(data), "--states", "50",
        "--out", str(out)]) == 0
    assert json.loads(out.read_text())["states"] == 50
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert plan_alignment_script.main(["--checkpoint", str(bad), "--data", str(data)]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
    assert plan_alignment_script.main([
        "--checkpoint", str(tmp_path / "runs" / "t" / "model.pt"), "--data", str(data),
        "--states", "1"]) == 2
    assert "--states in 2..131072, got 1 and 1" in capsys.readouterr().err

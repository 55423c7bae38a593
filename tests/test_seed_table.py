"""scripts/seed_table.py: the per-seed rows are evaluate.py's and HeldOutStates' figures,
and the summary rows are their best / mean / std."""

from __future__ import annotations

import json
import shutil
import statistics
from pathlib import Path

import pytest
import torch
from agent_helpers import tiny_model
from sim_helpers import load_script, tiny_data

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint
from case_agent.heldout import HeldOutStates

ROOT = Path(__file__).resolve().parent.parent
seed_table = load_script("seed_table")

pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


def test_rows_are_the_evaluations_and_the_summary_their_statistics(tmp_path: Path) -> None:
    data = tiny_data(tmp_path / "tiny", n_train=30, n_test=20)
    models = [tiny_model(data, tmp_path / "runs", f"s{seed}", samples=128, seed=seed)
              for seed in (0, 1)]
    out, work = tmp_path / "table.json", tmp_path / "work"
    argv = [*map(str, models), "--episodes", "14", "--data", str(data), "--heldout-states",
            "100", "--work", str(work), "--out", str(out)]
    assert seed_table.main(argv) == 0
    table = json.loads(out.read_text())
    for row, model in zip(table["rows"], models):
        ev = json.loads((work / f"{seed_table.label(model)}_eval_14_seed10000.json")
                        .read_text())
        assert ev["checkpoint"] == str(model.resolve())
        assert ev["episodes"] == 14 and row["success"] == ev["success"]
        assert row["per_size"]["8"] == ev["per_size"]["8"]["success"]
        net = model_from_checkpoint(load_checkpoint(model)).eval()
        want = HeldOutStates(str(data), 100, 4).evaluate(net)["accuracy"]
        assert row["heldout_accuracy"] == pytest.approx(want, abs=1e-6)
    acc = [r["heldout_accuracy"] for r in table["rows"]]
    best, mean, std = table["best_mean_std"]["heldout_accuracy"]
    assert (best, mean) == (max(acc), pytest.approx(statistics.mean(acc)))
    assert std == pytest.approx(statistics.stdev(acc))
    # A second run reuses the kept evaluations (none is older than its model).
    before = {p: p.stat().st_mtime for p in work.iterdir()}
    assert seed_table.main(argv) == 0
    assert {p: p.stat().st_mtime for p in work.iterdir()} == before
    # Another run of the same name (s0) in another folder is another model: its own rows.
    twin = tmp_path / "elsewhere" / "s0" / "model.pt"
    twin.parent.mkdir(parents=True)
    shutil.copy2(models[1], twin)
    assert seed_table.main([str(models[0]), str(twin), *argv[2:]]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["model"] for r in rows] == [str(models[0]), str(twin)]
    assert [r["heldout_accuracy"] for r in rows] == acc
    for model in (models[0], twin):  # each evaluation of its own file
        ev = json.loads((work / f"{seed_table.label(model)}_eval_14_seed10000.json")
                        .read_text())
        assert ev["checkpoint"] == str(model.resolve())
    assert [r["success"] for r in rows] == [r["success"] for r in table["rows"]]
    assert seed_table.main([str(models[0]), str(models[0]), *argv[2:]]) == 2


def test_a_missing_checkpoint_is_named(tmp_path: Path, capsys) -> None:
    assert seed_table.main([str(tmp_path / "nope.pt")]) == 2
    assert "nope.pt" in capsys.readouterr().err
    assert seed_table.main([str(tmp_path / "nope.pt"), "--episodes", "2"]) == 2
    assert "--episodes must be >= 7 (one per list size)" in capsys.readouterr().err


def test_a_bad_checkpoint_is_refused_before_any_evaluation(tmp_path: Path, capsys) -> None:
    data = tiny_data(tmp_path / "tiny", n_train=30, n_test=20)
    good = tiny_model(data, tmp_path / "runs", "s0", samples=64, seed=0)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[:1000])  # a copy cut short
    misfit = tmp_path / "misfit.pt"  # readable, but a weight of another shape
    payload = load_checkpoint(good)
    name = next(iter(payload["model"]))
    payload["model"][name] = torch.zeros(3, 3)
    torch.save(payload, misfit)
    work = tmp_path / "work"
    for bad, why in ((cut, "not a readable checkpoint"), (misfit, "weights do not fit")):
        argv = [str(good), str(bad), "--episodes", "7", "--data", str(data), "--work",
                str(work)]
        assert seed_table.main(argv) == 2
        err = capsys.readouterr().err
        assert f"{bad}" in err and why in err, err
        assert not work.exists()  # the good one was not evaluated first
    (tmp_path / "a_file").write_text("")
    assert seed_table.main([str(good), "--episodes", "7", "--data", str(data), "--work",
                            str(tmp_path / "a_file")]) == 2
    assert f"error: --work {tmp_path / 'a_file'}: cannot make it" in capsys.readouterr().err

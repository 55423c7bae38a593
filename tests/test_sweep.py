"""scripts/sweep.py end to end at a tiny budget: every (setting, seed) trained with the
setting's flags, evaluated, tabled; a rerun trains nothing again."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sim_helpers import load_script, tiny_data

ROOT = Path(__file__).resolve().parent.parent
sweep = load_script("sweep")


@pytest.fixture(scope="module")
def sweep_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_data(tmp_path_factory.mktemp("sweep_data") / "tiny", n_train=40,
                     chunk_pairs=20)


def test_settings_change_one_flag_each_and_unknown_ones_are_refused() -> None:
    config = sweep.SweepConfig()
    base = sweep.flags(config, "base")
    for setting in sweep.SETTINGS:
        changed = {k for k, v in sweep.flags(config, setting).items() if base[k] != v}
        assert len(changed) == (0 if setting == "base" else 1), setting
    with pytest.raises(ValueError, match="bogus"):
        sweep.SweepConfig(settings=("base", "bogus"))
    with pytest.raises(SystemExit) as exit_:
        sweep.main(["--settings", "bogus", "--write-only"])
    assert exit_.value.code == 2
    with pytest.raises(ValueError, match="jobs must be >= 1, got 0"):
        sweep.SweepConfig(jobs=0)


def test_a_run_that_fails_ends_the_sweep_with_its_error(
        sweep_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # train.py refuses the flag (before torch loads): the sweep says so, exit status 1.
    argv = ["--data", str(sweep_data), "--runs", str(tmp_path / "sweep"), "--samples", "64",
            "--settings", "base", "--seeds", "0", "--jobs", "1", "--override", "nope", "3"]
    assert sweep.main(argv) == 1
    err = capsys.readouterr().err
    assert "error: a run failed: Command" in err and "returned non-zero exit status 2" in err


def test_a_tiny_sweep_trains_evaluates_tables_and_resumes(
        sweep_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = tmp_path / "sweep"
    argv = ["--data", str(sweep_data), "--runs", str(runs), "--samples", "64",
            "--settings", "base", "b128", "--seeds", "0", "--jobs", "1",
            "--heldout-every", "0", "--episodes", "7",
            "--override", "channels", "4 4 4", "heldout-states", "16"]
    assert sweep.main(argv) == 0
    for name, batch in (("base_s0", 256), ("b128_s0", 128)):
        cfg = json.loads((runs / name / "config.json").read_text())
        assert cfg["batch_size"] == batch and list(cfg["channels"]) == [4, 4, 4]
        assert json.loads((runs / name / "eval_latent.json").read_text())["episodes"] == 7
    table = (runs / "sweep.md").read_text()
    assert "| base |" in table and "| b128 | `--batch-size 128` |" in table
    assert "Every run with `--channels 4 4 4` `--heldout-states 16`" in table
    first = {p: p.stat().st_mtime_ns for p in runs.glob("*/model.pt")}
    assert len(first) == 2
    assert sweep.main(argv) == 0  # nothing left to do: no model is rewritten
    assert first == {p: p.stat().st_mtime_ns for p in runs.glob("*/model.pt")}
    # Other overrides over the same folder: refused by name, nothing retrained, and the
    # table does not pass the runs off as the setting with those overrides.
    other = [*argv[:-1], "32"]
    assert sweep.main(other) == 2
    assert "--heldout-states: recorded 16, wanted 32" in capsys.readouterr().err
    assert first == {p: p.stat().st_mtime_ns for p in runs.glob("*/model.pt")}
    assert "| base | `(recipe)` | - | - | - | - |" in sweep.table(
        sweep.SweepConfig(runs=str(runs), samples=64, seeds=(0,), settings=("base",),
                          override={"channels": "4 4 4", "heldout-states": "32"}))

"""The analysis scripts' bad inputs: a message naming what was wrong and exit status 2, not
a traceback (a thread count torch cannot take, a snapshot that cannot be read, an output
that could not be written, a held-out sample too large for memory)."""

from __future__ import annotations

from pathlib import Path

import pytest
from sim_helpers import load_script

CASES = [
    ("success_curve", ["runs/none"], "error: --threads must be >= 1, got 0"),
    ("diagnose", ["--checkpoint", "none.pt"], "error: --threads must be >= 1, got 0"),
    ("plan_alignment", ["--checkpoint", "none.pt"], "error: --threads must be >= 1 and "
     "--states in 2..131072, got 0 and the run's"),
    ("heldout_errors", ["--checkpoint", "none.pt"], "error: --threads must be >= 1 and "
     "--states in 1..131072, got 0 and 4096"),
    ("heldout_breakdown", ["--checkpoints", "none.pt"], "error: give one checkpoint or more, "
     "--threads >= 1 and --states in 1..131072"),
]


@pytest.mark.parametrize("script,args,message", CASES, ids=[c[0] for c in CASES])
def test_a_thread_count_below_one_is_refused(script: str, args: list[str], message: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert load_script(script).main([*args, "--threads", "0"]) == 2
    assert message in capsys.readouterr().err


def test_success_curve_names_an_unreadable_snapshot_and_leaves_other_files(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    snaps = tmp_path / "run" / "snapshots"
    snaps.mkdir(parents=True)
    (snaps / "model_abc.pt").write_bytes(b"")  # not a snapshot's name: left out
    script = load_script("success_curve")
    assert script.snapshots(tmp_path / "run") == []
    (snaps / "model_256.pt").write_bytes(b"truncated")
    assert script.snapshots(tmp_path / "run") == [snaps / "model_256.pt"]
    assert script.main([str(tmp_path / "run"), "--episodes", "7"]) == 2
    assert f"error: {snaps / 'model_256.pt'}: not a readable checkpoint" in \
        capsys.readouterr().err


# A missing checkpoint or run: the output is refused first, before any work.
OUTPUTS = [
    ("heldout_errors", ["--checkpoint", "none.pt"], "--out"),
    ("heldout_breakdown", ["--checkpoints", "none.pt"], "--out"),
    ("plan_alignment", ["--checkpoint", "none.pt"], "--out"),
    ("seed_table", ["none.pt"], "--out"),
    ("success_curve", ["runs/none"], "--plot"),
]


@pytest.mark.parametrize("script,args,flag", OUTPUTS, ids=[c[0] for c in OUTPUTS])
def test_an_output_that_cannot_be_written_is_refused_before_the_work(
        script: str, args: list[str], flag: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "a_file").write_text("")
    out = tmp_path / "a_file" / "figures.json"  # its folder would be a file
    assert load_script(script).main([*args, flag, str(out)]) == 2
    assert f"error: {flag} {out}: cannot write it" in capsys.readouterr().err


@pytest.mark.parametrize("script,args,flag", [
    ("heldout_errors", ["--checkpoint", "none.pt"], "--states"),
    ("heldout_breakdown", ["--checkpoints", "none.pt"], "--states"),
    ("plan_alignment", ["--checkpoint", "none.pt"], "--states"),
    ("seed_table", ["none.pt"], "--heldout-states")])
def test_a_held_out_sample_beyond_memory_is_refused(script: str, args: list[str], flag: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert load_script(script).main([*args, flag, "100000000"]) == 2
    err = capsys.readouterr().err
    assert "..131072" in err and "100000000" in err, err

"""scripts/main_job.py's files: a run replaces the last run's results only once it has
succeeded, and a failed one names what a node refused. (The whole job, over ROS, is
`make demo`; its failure over ROS is the last test here.)"""

from __future__ import annotations

from pathlib import Path

import pytest
from sim_helpers import load_script

main_job = load_script("main_job")


def test_a_successful_run_replaces_the_last_ones_results(tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / "bags" / "episode_000001").mkdir(parents=True)
    (out / "summary.json").write_text("old")
    (out / "episode.gif").write_text("old gif")
    staging = out / "incomplete"
    (staging / "bags" / "episode_000007").mkdir(parents=True)
    (staging / "summary.json").write_text("new")
    main_job.promote(staging, out)
    assert [b.name for b in (out / "bags").iterdir()] == ["episode_000007"]
    assert (out / "summary.json").read_text() == "new"
    assert not (out / "episode.gif").exists()  # the last run's: drawn anew from these bags
    assert not staging.exists()
    # A run without bags (--no-bags) leaves none of the last run's beside its summary.
    (staging).mkdir()
    (staging / "summary.json").write_text("newer")
    main_job.promote(staging, out)
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_a_promote_cut_short_leaves_the_last_results_aside_and_the_next_one_clears_them(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    (out / "bags" / "episode_000001").mkdir(parents=True)
    (out / "summary.json").write_text("old")
    staging = out / "incomplete"
    (staging / "bags" / "episode_000007").mkdir(parents=True)
    (staging / "summary.json").write_text("new")
    real_rename = Path.rename

    def crash_on_the_new(self: Path, target: Path) -> Path:
        if self.parent == staging:
            raise OSError("the machine went down")
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", crash_on_the_new)
    with pytest.raises(OSError):
        main_job.promote(staging, out)
    aside = out / ".previous_run"
    assert (aside / "summary.json").read_text() == "old"  # not deleted
    assert [b.name for b in (aside / "bags").iterdir()] == ["episode_000001"]
    monkeypatch.setattr(Path, "rename", real_rename)
    main_job.promote(staging, out)
    assert (out / "summary.json").read_text() == "new" and not aside.exists()


def test_the_next_run_puts_the_results_a_cut_promote_left_aside_back(tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / ".previous_run" / "bags" / "episode_000001").mkdir(parents=True)
    (out / ".previous_run" / "summary.json").write_text("old")
    main_job.restore_aside(out)
    assert (out / "summary.json").read_text() == "old"
    assert [b.name for b in (out / "bags").iterdir()] == ["episode_000001"]
    assert not (out / ".previous_run").exists()
    # With results in out (the new ones were moved in), what is aside is left to promote.
    (out / ".previous_run").mkdir()
    (out / ".previous_run" / "summary.json").write_text("older")
    main_job.restore_aside(out)
    assert (out / "summary.json").read_text() == "old"


def test_the_refusals_in_the_node_logs_are_found(tmp_path: Path) -> None:
    (tmp_path / "policy_node.log").write_text(
        "policy_node: ready\npolicy_node: refused: mode network: /x.pt: not a readable "
        "checkpoint\n")
    (tmp_path / "sim_node.log").write_text("sim_node: ready\nValueError: bad seed\n")
    assert main_job.refusals(tmp_path) == [
        "policy_node.log: policy_node: refused: mode network: /x.pt: not a readable "
        "checkpoint", "sim_node.log: ValueError: bad seed"]
    assert main_job.refusals(tmp_path / "none") == []


def test_a_run_from_another_folder_then_a_refused_checkpoint_that_loses_nothing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # A relative --out is the caller's folder's, not the repository's (where run_episodes
    # runs).
    monkeypatch.chdir(tmp_path)
    assert main_job.main(["--episodes", "1", "--no-bags", "--out", "out"]) == 0
    summary = (tmp_path / "out" / "summary.json").read_bytes()
    assert b'"episodes"' in summary and not (tmp_path / "out" / "incomplete").exists()
    bad = tmp_path / "cut.pt"
    bad.write_bytes(main_job.DEFAULT_CHECKPOINT.read_bytes()[:4096])  # a copy cut short
    capsys.readouterr()
    assert main_job.main(["--episodes", "1", "--no-bags", "--out", "out",
                          "--checkpoint", str(bad)]) == 1
    err = capsys.readouterr().err
    # Seen as the node's exit on starting (not as run_episodes' failure after its 30 s
    # wait for a policy), with the node's own words; the last good run's summary kept.
    assert "error: policy_node exited (status 2) on starting" in err, err
    assert f"{bad}" in err.split("on starting", 1)[1], err
    assert (tmp_path / "out" / "summary.json").read_bytes() == summary

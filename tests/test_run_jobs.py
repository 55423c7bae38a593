"""case_agent.run_jobs: the bookkeeping report.py and sweep.py share."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from case_agent.run_jobs import (HEAD_START_MINUTES, KEPT, Deadline, Interrupted,
                                 evaluate_command, evaluation_current, keep_run, kept_scalars,
                                 run_pool,
                                 run_script, single_thread_env, steps_done, trained_to)


def make_run(path: Path, steps: int) -> Path:
    path.mkdir(parents=True)
    (path / "model.pt").write_bytes(b"weights")
    (path / "train_summary.json").write_text(json.dumps({"steps": steps}))
    return path


def test_trained_to_counts_steps_at_the_runs_batch_size(tmp_path: Path) -> None:
    run = make_run(tmp_path / "r", steps=4)
    assert trained_to(run, 1024)  # 4 steps of 256
    assert not trained_to(run, 1025)
    assert trained_to(run, 512, batch_size=128) and not trained_to(run, 513, batch_size=128)
    (run / "model.pt").unlink()
    assert not trained_to(run, 1)
    assert not trained_to(tmp_path / "missing", 1)


def test_an_evaluation_older_than_its_model_is_not_current(tmp_path: Path) -> None:
    run = make_run(tmp_path / "r", steps=1)
    out = run / "eval_latent.json"
    assert not evaluation_current(out, run)
    out.write_text("{}")
    model_time = (run / "model.pt").stat().st_mtime
    os.utime(out, (model_time + 5, model_time + 5))
    assert evaluation_current(out, run)
    os.utime(out, (model_time - 5, model_time - 5))  # the model was retrained since
    assert not evaluation_current(out, run)


def test_a_kept_run_counts_as_trained_and_evaluated_without_its_weights(tmp_path: Path
                                                                       ) -> None:
    run = make_run(tmp_path / "runs" / "r", steps=4)
    (run / "config.json").write_text('{"batch_size": 256}')
    fresh, stale = run / "eval_latent.json", run / "eval_oracle.json"
    for e in (fresh, stale):
        e.write_text('{"success": 0.5}')
    model_time = (run / "model.pt").stat().st_mtime
    os.utime(fresh, (model_time + 5, model_time + 5))
    os.utime(stale, (model_time - 5, model_time - 5))
    kept = tmp_path / "kept" / "r"
    with pytest.raises(ValueError, match="eval_oracle.json"):  # only current evaluations
        keep_run(run, kept, [fresh, stale], {}, {})
    assert not trained_to(kept, 1)  # nothing was kept
    keep_run(run, kept, [fresh], {"train/accuracy": {20: 0.5, 40: 0.75}}, {"samples": 1024})
    assert sorted(p.name for p in kept.iterdir()) == sorted(
        [KEPT, "config.json", "train_summary.json", "eval_latent.json"])  # no weights
    record = json.loads((kept / KEPT).read_text())
    import hashlib

    assert record["model_sha256"] == hashlib.sha256(b"weights").hexdigest()
    assert record["protocol"] == {"samples": 1024}
    assert trained_to(kept, 1024) and not trained_to(kept, 1025)
    assert evaluation_current(kept / "eval_latent.json", kept)
    (kept / "eval_oracle.json").write_text("{}")  # a file the record does not name
    assert not evaluation_current(kept / "eval_oracle.json", kept)
    assert kept_scalars(kept, "train/accuracy") == {20: 0.5, 40: 0.75}
    assert kept_scalars(kept, "heldout/accuracy") == {} and kept_scalars(run, "x") == {}
    (kept / KEPT).unlink()  # a half-kept run (its record is written last) does not count
    assert not trained_to(kept, 1) and not evaluation_current(kept / "eval_latent.json", kept)


def test_evaluate_command_names_the_model_and_the_episodes(tmp_path: Path) -> None:
    cmd = evaluate_command(tmp_path / "model.pt", tmp_path / "e.json", 7, 11, "latent", "goal")
    assert cmd[1] == "scripts/evaluate.py"
    text = " ".join(cmd)
    assert f"--checkpoint {tmp_path / 'model.pt'}" in text
    assert "--episodes 7 --seed 11 --progress latent --threads 1" in text
    assert cmd[-2:] == ["--plan-source", "goal"]
    assert "--plan-source" not in evaluate_command(tmp_path / "m.pt", tmp_path / "e", 7, 11,
                                                   "fixed")


def test_single_thread_env_and_run_script(tmp_path: Path) -> None:
    env = single_thread_env()
    assert env["OMP_NUM_THREADS"] == "1" and env["PATH"] == os.environ["PATH"]
    run_script(["python", "-c", "import os; open('where', 'w').write(os.getcwd())"],
               tmp_path, env)
    assert (tmp_path / "where").read_text() == str(tmp_path)
    with pytest.raises(subprocess.CalledProcessError):
        run_script(["python", "-c", "raise SystemExit(3)"], tmp_path, env)


def test_run_pool_runs_everything_side_by_side_and_raises_a_failure() -> None:
    seen, lock = [], threading.Lock()
    both_in = threading.Barrier(2, timeout=10)  # two workers really run at once

    def job(item: int) -> None:
        if item < 2:
            both_in.wait()
        with lock:
            seen.append(item)

    run_pool(range(5), job, 2, Deadline(None))
    assert sorted(seen) == [0, 1, 2, 3, 4]

    def failing(item: int) -> None:
        if item == 1:
            raise RuntimeError("job 1 failed")

    with pytest.raises(RuntimeError, match="job 1 failed"):
        run_pool(range(3), failing, 1, Deadline(None))


def test_a_command_stopped_by_a_signal_stops_the_pool(tmp_path: Path) -> None:
    """scripts/train.py stopped by a signal exits 130 or 143 after its checkpoint (a killed
    command: -2, -15): that is a stop of the batch, not a failure to go on past."""
    for code in (130, 143):
        with pytest.raises(Interrupted, match=f"exit status {code}"):
            run_script([sys.executable, "-c", f"raise SystemExit({code})"], tmp_path)
    with pytest.raises(Interrupted, match="exit status -15"):
        run_script([sys.executable, "-c", "import os, signal; signal.signal(signal.SIGTERM, "
                    "signal.SIG_DFL); os.kill(os.getpid(), signal.SIGTERM)"], tmp_path)
    seen = []

    def job(item: int) -> None:
        seen.append(item)
        run_script([sys.executable, "-c", f"raise SystemExit({130 if item == 1 else 0})"],
                   tmp_path)

    with pytest.raises(Interrupted, match="the same command goes on") as stopped:
        run_pool(range(4), job, 1, Deadline(None))
    assert seen == [0, 1] and stopped.value.signum == signal.SIGINT  # nothing started after


def test_a_command_stopped_by_a_signal_stops_the_other_workers_commands(
        tmp_path: Path) -> None:
    seen = []

    def job(item: int) -> None:
        seen.append(item)
        if item == 0:
            run_script([sys.executable, "-c", SLEEPER, str(tmp_path)], tmp_path)
        else:  # stopped (by SIGTERM, as train.py exits) while item 0 still runs
            while not (tmp_path / "started").exists():
                time.sleep(0.02)
            run_script([sys.executable, "-c", "raise SystemExit(143)"], tmp_path)

    with pytest.raises(Interrupted) as stopped:
        run_pool(range(5), job, 2, Deadline(None))
    assert sorted(seen) == [0, 1] and stopped.value.signum == signal.SIGTERM
    assert (tmp_path / "got").read_text() == "SIGTERM"


SLEEPER = """
import pathlib, signal, sys, time
def stop(signum, frame):
    pathlib.Path(sys.argv[1], "got").write_text(signal.Signals(signum).name)
    sys.exit(128 + signum)
signal.signal(signal.SIGTERM, stop)
pathlib.Path(sys.argv[1], "started").write_text("")
time.sleep(60)
"""


@pytest.mark.parametrize("signum", (signal.SIGINT, signal.SIGTERM), ids=("INT", "TERM"))
def test_a_signal_to_the_pool_stops_its_commands_and_starts_no_more(
        tmp_path: Path, signum: int) -> None:
    """Ctrl-C (or SIGTERM) to report.py or sweep.py: the running command is sent SIGTERM
    (train.py then stops after a checkpoint), no other item starts, Interrupted is raised;
    before, the pool's other workers went on starting runs after a Ctrl-C."""
    seen = []

    def job(item: int) -> None:
        seen.append(item)
        run_script([sys.executable, "-c", SLEEPER, str(tmp_path)], tmp_path)

    def signal_once_started() -> None:
        deadline = time.monotonic() + 60
        while not (tmp_path / "started").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(os.getpid(), signum)  # the main thread is waiting in run_pool by now
        os.kill(os.getpid(), signum)  # twice (impatient): still one stop, no escape

    before = signal.getsignal(signal.SIGTERM)
    killer = threading.Thread(target=signal_once_started)
    killer.start()
    with pytest.raises(Interrupted) as stopped:
        run_pool(range(3), job, 1, Deadline(None))
    killer.join()
    assert seen == [0] and (tmp_path / "got").read_text() == "SIGTERM"
    assert stopped.value.signum == signum
    assert signal.getsignal(signal.SIGTERM) is before  # put back as it was


def test_run_pool_starts_nothing_after_the_deadline() -> None:
    seen = []
    run_pool(range(3), seen.append, 1, Deadline(-1.0))  # already passed
    assert seen == []
    assert not Deadline(None).passed() and not Deadline(10.0).passed()


def test_with_an_end_a_job_starts_only_if_its_expected_time_fits() -> None:
    """Deadline(minutes, end_minutes): a job of known duration starts only if it ends by the
    end, even after `minutes`; one of unknown duration only before `minutes`."""
    late = Deadline(-1.0, end_minutes=30.0)  # `minutes` passed, 30 minutes to the end
    assert late.allows(25.0) and not late.allows(31.0) and not late.allows(None)
    early = Deadline(60.0, end_minutes=30.0)
    assert early.allows(None) and not early.allows(45.0)  # would be cut off at the end
    early.t0 -= 45 * 60  # 45 minutes later: past the end, before `minutes`
    assert not early.allows(None) and not early.allows(0.0)
    assert Deadline(60.0).allows(1e6)  # no end: only `minutes` counts

    seen = []
    run_pool([5.0, 50.0, 1.0, None], seen.append, 1, late, expected_minutes=lambda m: m)
    assert seen == [5.0, 1.0]  # the long one and the unknown one skipped, the next taken


def test_with_a_head_start_what_does_not_fit_runs_up_to_the_end_after_what_fits() -> None:
    """run_pool(head_start=): the items the deadline skips go, once every item was offered,
    to head_start with the minutes left; none with less than HEAD_START_MINUTES left, none
    without an end. A failure stops neither the other items nor the head starts."""
    late = Deadline(-1.0, end_minutes=30.0)
    seen: list[tuple[str, float | None, float | None]] = []

    def job(m: float | None) -> None:
        seen.append(("job", m, None))
        if m == 5.0:
            raise RuntimeError("job 5 failed")

    def head_start(m: float | None, left: float) -> None:
        seen.append(("head", m, left))

    with pytest.raises(RuntimeError, match="job 5 failed"):
        run_pool([50.0, 5.0, None, 1.0], job, 1, late, expected_minutes=lambda m: m,
                 head_start=head_start)
    assert [s[:2] for s in seen] == [("job", 5.0), ("job", 1.0), ("head", 50.0),
                                     ("head", None)]
    assert all(29.0 < s[2] <= 30.0 for s in seen[2:])
    # An item that fits when offered again runs in full; an error in asking how long an
    # item takes is a failure of that item alone.
    seen.clear()
    offers: list[float] = []

    def expected(m: float) -> float:
        offers.append(m)
        if m == 3.0:
            raise OSError("unreadable summary")
        return 1.0 if offers.count(m) > 1 else m

    with pytest.raises(OSError, match="unreadable summary"):
        run_pool([40.0, 3.0, 2.0], job, 1, late, expected_minutes=expected,
                 head_start=head_start)
    assert seen == [("job", 2.0, None), ("job", 40.0, None)]
    seen.clear()
    nearly = Deadline(-1.0, end_minutes=HEAD_START_MINUTES - 0.5)
    run_pool([50.0, 1.0], job, 2, nearly, expected_minutes=lambda m: m, head_start=head_start)
    assert seen == [("job", 1.0, None)]
    assert Deadline(10.0).minutes_left() is None and 29 < late.minutes_left() <= 30


def test_steps_done_reads_the_checkpoint_and_is_0_without_a_readable_one(tmp_path: Path
                                                                        ) -> None:
    import torch

    assert steps_done(tmp_path) == 0
    torch.save({"step": 37, "model": {}}, tmp_path / "checkpoint.pt")
    assert steps_done(tmp_path) == 37
    (tmp_path / "checkpoint.pt").write_bytes(b"half a file")
    assert steps_done(tmp_path) == 0

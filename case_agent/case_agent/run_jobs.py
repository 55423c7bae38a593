"""The bookkeeping of a batch of training runs and their evaluations (scripts/report.py,
scripts/sweep.py): when a run is trained to a budget, when an evaluation is current, and
a pool that runs independent single-thread jobs side by side and starts no new one after
a time limit. Everything is a subprocess of this repository's own scripts, so a batch
interrupted anywhere resumes by running it again (train.py resumes from its checkpoint;
finished runs and current evaluations are skipped). A finished run can be kept without its
weights (keep_run) in a folder that is committed, so that a batch of many hours goes on
over sessions whose runs/ folder is not kept."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any, TypeVar

from craft_sim.files import atomic_write_bytes, atomic_write_json, file_sha256

from .train_config import TrainConfig

PY = sys.executable
# A run kept without its weights: its record (the model's sha256, the protocol, the
# evaluations that were current, logged scalars); written last by keep_run, so a half-kept
# run does not count.
KEPT = "kept.json"
KEPT_FILES = ("config.json", "train_summary.json")  # copied as they are

T = TypeVar("T")
# The least time to the end worth a head start (run_pool): loading the data and the held-out
# states takes a minute or so before a run trains at all.
HEAD_START_MINUTES = 5.0


def single_thread_env() -> dict[str, str]:
    """The environment of a job that keeps to one core (its libraries' thread pools too)."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


# A command stopped by SIGINT or SIGTERM: killed by it, or as scripts/train.py stops on it,
# after a checkpoint (exit status 128 + the signal's number).
STOP_STATUSES = frozenset(code for s in (signal.SIGINT, signal.SIGTERM) for code in (-s, 128 + s))


class Interrupted(Exception):
    """A batch stopped by a signal (Ctrl-C or SIGTERM, to it or to one of its commands):
    what was finished is kept, and the same command goes on from there. signum: the signal
    (a script exits 128 + signum)."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum


_running: set[subprocess.Popen] = set()  # the commands run_script is waiting for
_running_lock = threading.Lock()
_stop_signal: list[int] = []  # set by a pool's stop: a command started after it gets it too


def run_script(cmd: list[str], root: Path, env: dict[str, str] | None = None) -> None:
    """Run one of the repository's commands from its root, echoed; its own output (progress
    bars) is dropped. A failure raises CalledProcessError naming the command; a command
    stopped by a signal raises Interrupted."""
    print("$", " ".join(cmd), flush=True)
    with subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL) as proc:
        with _running_lock:
            _running.add(proc)
            if _stop_signal:
                proc.send_signal(_stop_signal[0])
        try:
            code = proc.wait()
        except KeyboardInterrupt:  # here in the main thread: pass the stop on, then wait
            if proc.poll() is None:  # (train.py takes a second signal this soon as the same)
                proc.send_signal(signal.SIGTERM)
            proc.wait()  # Popen's own exit would wait 0.25 s only
            raise
        finally:
            with _running_lock:
                _running.discard(proc)
    if code in STOP_STATUSES:
        raise Interrupted(f"stopped by a signal (exit status {code}): {' '.join(cmd)}",
                          -code if code < 0 else code - 128)
    if code:
        raise subprocess.CalledProcessError(code, cmd)


def _signal_running(signum: int | None) -> None:
    """Send signum to the running commands and to any started from now on; None: no more."""
    with _running_lock:
        _stop_signal[:] = [] if signum is None else [signum]
        if signum is None:
            return
        for proc in _running:
            if proc.poll() is None:
                proc.send_signal(signum)


def trained_to(run_dir: Path, samples: int,
               batch_size: int = TrainConfig.batch_size) -> bool:
    """The run's model exists and its training reached `samples` at this batch size. A run
    made with a smaller budget is extended by training it again with the larger one."""
    summary = run_dir / "train_summary.json"
    if not ((run_dir / "model.pt").exists() or (run_dir / KEPT).exists()) \
            or not summary.exists():
        return False
    return json.loads(summary.read_text())["steps"] >= math.ceil(samples / batch_size)


def read_json(path: Path) -> dict | None:
    """A JSON file's contents, None when there is no such file."""
    return json.loads(path.read_text()) if path.exists() else None


def steps_done(run_dir: Path) -> int:
    """The training steps a run's checkpoint holds (0 without a readable one): where
    train.py resumes it."""
    import torch  # here: the rest of this bookkeeping needs no torch

    try:
        return int(torch.load(run_dir / "checkpoint.pt", map_location="cpu",
                              weights_only=True)["step"])
    except Exception:  # missing, half-written or of another format: start from 0
        return 0


def evaluation_current(evaluation: Path, run_dir: Path, model: str = "model.pt") -> bool:
    """The evaluation exists and was written after its model (else it is redone); in a run
    kept without its model (keep_run), it is one the record names."""
    if not evaluation.exists():
        return False
    if (run_dir / model).exists():
        return evaluation.stat().st_mtime >= (run_dir / model).stat().st_mtime
    record = kept_record(run_dir)
    return record is not None and evaluation.name in record["evaluations"]


def keep_run(run_dir: Path, kept_dir: Path, evaluations: Iterable[Path],
             scalars: dict[str, dict[int, float]], protocol: dict[str, Any]) -> None:
    """Keep what a report reads of a trained run in kept_dir, without its weights (MBs a
    run): its config and training summary, the given evaluations (each must be current),
    the model's sha256, the logged `scalars` (tag -> {step: value}) and the `protocol` it
    was made under (what a later batch checks before it counts the run: kept_record). The
    kept run then counts as trained (trained_to) and those evaluations as current
    (evaluation_current). Files are written atomically, the record last."""
    evaluations = list(evaluations)
    stale = [str(e) for e in evaluations if not evaluation_current(e, run_dir)]
    if stale:
        raise ValueError(f"cannot keep {run_dir}: evaluations not current: {stale}")
    kept_dir.mkdir(parents=True, exist_ok=True)
    (kept_dir / KEPT).unlink(missing_ok=True)  # not counted while it is rewritten
    for name in KEPT_FILES:
        atomic_write_bytes(kept_dir / name, (run_dir / name).read_bytes())
    for e in evaluations:
        atomic_write_bytes(kept_dir / e.name, e.read_bytes())
    record = {"model_sha256": file_sha256(run_dir / "model.pt"), "protocol": protocol,
              "evaluations": sorted(e.name for e in evaluations),
              "scalars": {tag: {str(step): value for step, value in sorted(values.items())}
                          for tag, values in scalars.items()}}
    atomic_write_json(kept_dir / KEPT, record)


def kept_record(run_dir: Path) -> dict[str, Any] | None:
    """The record of a run kept by keep_run (None for a run not kept)."""
    kept = run_dir / KEPT
    return json.loads(kept.read_text()) if kept.exists() else None


def kept_scalars(run_dir: Path, tag: str) -> dict[int, float]:
    """The scalars of `tag` a kept run's record holds ({} for a run not kept)."""
    record = kept_record(run_dir)
    values = {} if record is None else record["scalars"].get(tag, {})
    return {int(step): float(v) for step, v in values.items()}


def evaluate_command(checkpoint: Path, out: Path, episodes: int, seed: int, progress: str,
                     plan_source: str | None = None) -> list[str]:
    """scripts/evaluate.py on a model, one thread, the figures written to `out`."""
    cmd = [PY, "scripts/evaluate.py", "--checkpoint", str(checkpoint),
           "--episodes", str(episodes), "--seed", str(seed), "--progress", progress,
           "--threads", "1", "--out", str(out)]
    if plan_source:
        cmd += ["--plan-source", plan_source]
    return cmd


class Deadline:
    """When a batch may start a job. With `minutes` alone (None: no limit), no job starts
    after that many minutes. With `end_minutes` too (the end of the sitting, e.g. of a
    session whose runs/ folder will be gone), a job whose expected duration is known starts
    only if it would end by then, before or after `minutes`, so that the sitting's last
    hours go to the jobs that fit in them and no job is cut off; a job whose duration is not
    known still starts only before `minutes` (and before the end: set `minutes` at most
    `end_minutes` minus the longest job, as scripts/report.py asks)."""

    def __init__(self, minutes: float | None, end_minutes: float | None = None) -> None:
        self.minutes, self.end_minutes, self.t0 = minutes, end_minutes, time.monotonic()

    def elapsed_minutes(self) -> float:
        return (time.monotonic() - self.t0) / 60

    def passed(self) -> bool:
        return self.minutes is not None and self.elapsed_minutes() > self.minutes

    def minutes_left(self) -> float | None:
        """Minutes to the end (None without one)."""
        return None if self.end_minutes is None else self.end_minutes - self.elapsed_minutes()

    def allows(self, expected_minutes: float | None = None) -> bool:
        """May a job expected to take this long (None: not known) start now?"""
        if self.end_minutes is None:
            return not self.passed()
        if expected_minutes is None:  # before `minutes`, and never after the end
            return not self.passed() and self.elapsed_minutes() < self.end_minutes
        return self.elapsed_minutes() + expected_minutes <= self.end_minutes


def run_pool(items: Iterable[T], job: Callable[[T], None], workers: int,
             deadline: Deadline,
             expected_minutes: Callable[[T], float | None] | None = None,
             head_start: Callable[[T, float], None] | None = None) -> None:
    """job(item) for each item in order, `workers` at a time (independent single-thread runs
    side by side use 2 cores better than one run of 2 threads: docs/benchmarks.md,
    training); an item the deadline does not allow when a worker comes to it is skipped
    (`expected_minutes(item)`, asked then, is how long it would take: Deadline.allows).
    With `head_start` and an end (Deadline.end_minutes), a skipped item is not dropped: once
    every item has been offered (so the ones that fit go first), a free worker hands it to
    head_start(item, minutes left to the end), if at least HEAD_START_MINUTES are left, to
    make what progress it can by the end (a run trained part of the way, resumed in the next
    sitting) instead of leaving its core idle. A failed item does not stop the others; the
    first failure is raised at the end.

    A stop (Ctrl-C or SIGTERM to this process, or a command of an item stopped by a signal)
    starts no further item: the running commands are sent SIGTERM (scripts/train.py stops
    after a checkpoint; one that had the terminal's Ctrl-C already takes the second signal
    for the same stop), the pool waits for them and raises Interrupted."""
    pending: deque[T] = deque(items)
    skipped: deque[T] = deque()
    lock = threading.Lock()
    failures: list[BaseException] = []

    def offer(item: T, first: bool) -> None:
        if deadline.allows(None if expected_minutes is None else expected_minutes(item)):
            job(item)
        elif head_start is not None and first:
            with lock:
                skipped.append(item)
        elif head_start is not None:
            left = deadline.minutes_left()
            if left is not None and left >= HEAD_START_MINUTES:
                head_start(item, left)
            else:
                print(f"no head start for {item}: {left} min left", file=sys.stderr)

    stopping = threading.Event()
    stopped_by: list[int] = []  # the signal of the first stop

    def note_stop(signum: int) -> None:  # also a signal handler: no locks, no raise
        if not stopped_by:
            stopped_by.append(signum)
        stopping.set()

    def worker() -> None:
        while not stopping.is_set():
            with lock:
                if pending:
                    item, first = pending.popleft(), True
                elif skipped:
                    item, first = skipped.popleft(), False
                else:
                    return
            try:
                offer(item, first)
            except Interrupted as e:
                print(f"interrupted: {item}: {e}", file=sys.stderr, flush=True)
                note_stop(e.signum)
            except Exception as e:  # kept, raised at the end; the other items go on
                print(f"failed: {item}: {e!r}", file=sys.stderr, flush=True)
                with lock:
                    failures.append(e)

    # While the pool runs, SIGINT and SIGTERM (a scheduler's stop) only note the stop, so
    # that neither an exit nor a KeyboardInterrupt (a second Ctrl-C) leaves the commands
    # orphaned or the pool half-way; the loop below passes the stop on.
    main = threading.current_thread() is threading.main_thread()
    previous = ({s: signal.signal(s, lambda signum, _frame: note_stop(signum))
                 for s in (signal.SIGINT, signal.SIGTERM)} if main else {})
    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(worker) for _ in range(workers)]
            passed_on = False
            while not all(f.done() for f in futures):
                wait(futures, timeout=0.2)
                if stopping.is_set() and not passed_on:
                    passed_on = True
                    print("stopping: the running commands are sent SIGTERM (train.py saves "
                          "a checkpoint first); waiting for them", file=sys.stderr, flush=True)
                    _signal_running(signal.SIGTERM)
            for future in futures:
                future.result()
    finally:
        _signal_running(None)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if stopped_by:
        raise Interrupted("stopped by a signal: the items finished are kept, and the same "
                          "command goes on from there", stopped_by[0])
    if failures:
        raise failures[0]

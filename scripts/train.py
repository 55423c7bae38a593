#!/usr/bin/env python3
"""Train a CASE agent (or a baseline) offline on paired demonstrations.

    python scripts/train.py --data data/paper --variant case_ci_l --k 4 --seed 0 \
        --samples 1000000

Every field of TrainConfig (case_agent/train_config.py) is a flag, its ModelConfig's too
(--variant, --channels, --hidden, ...): --help lists them.

The run lives in runs/<name>/ (config, TensorBoard logs, checkpoint.pt, model.pt).
Killing it and rerunning the same command resumes from the last checkpoint. Both cores
(or several machines) in one run, DDP over gloo, each process one thread:

    torchrun --nproc-per-node 2 scripts/train.py --data data/paper --threads 1 ...

--stop-after-minutes M ends the sitting at the first checkpoint after M minutes of training
(exit status 0, no model.pt: torchrun takes any other status for a failure); the same command
resumes it.

SIGINT (Ctrl-C) or SIGTERM ends the sitting at the end of the step in progress, after a
checkpoint of that step, so that nothing trained is lost (exit status 128 + the signal's
number: 130, 143); the same command resumes it exactly. Under torchrun, signal the torchrun
process: it passes the signal on to every worker, all stop at one step, and torchrun then
ends with a SignalException traceback of its own (its way of saying it was signalled). A
second signal more than 2 s after the first stops at once (its last checkpoint stays; one
sooner is the same stop arriving twice, as torchrun passes a Ctrl-C on to workers that
had it already); torchrun kills what still runs after its --shutdown-timeout (30 s).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

import tyro

from case_agent.train_config import TrainConfig


def parse_args(argv: list[str] | None) -> TrainConfig:
    """TrainConfig from the command line: one flag per field, the model's fields without a
    prefix (--channels, not --model.channels). A bad flag or value: a message naming it,
    exit status 2."""
    return tyro.cli(TrainConfig, args=argv, prog="scripts/train.py",
                    description=__doc__.splitlines()[0],
                    config=(tyro.conf.OmitArgPrefixes,))


class StopRequest:
    """SIGINT and SIGTERM, while installed, ask train() to stop after the step in progress
    (the handler only notes the signal: printing from it could break into tqdm's writes).

    A signal more than REPEAT_AFTER_S after the first stops at once, as it would without
    this handler; one sooner is the same stop reaching the process twice (torchrun passes a
    Ctrl-C on to workers that the terminal signalled already; `timeout`, systemd or a batch
    pool may signal both a process and its group). The handler replaces an inherited
    SIG_IGN too: torchrun's workers started in the background ignore SIGINT, yet torchrun
    stops them with it."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)
    REPEAT_AFTER_S = 2.0

    def __init__(self) -> None:
        self.signum: int | None = None
        self._since = 0.0
        self._previous: dict[int, Callable | int | None] = {}

    def __call__(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, _frame: object) -> None:
        if self.signum is None:
            self.signum, self._since = signum, time.monotonic()
        elif time.monotonic() - self._since > self.REPEAT_AFTER_S:
            self.uninstall()
            # what the signal does by default: Ctrl-C raises, SIGTERM ends the process
            signal.signal(signum, signal.default_int_handler if signum == signal.SIGINT
                          else signal.SIG_DFL)
            signal.raise_signal(signum)

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}

    def uninstall(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    # Imported once the flags are good: a bad one or --help need not wait for torch.
    from case_agent.train import train

    stop = StopRequest()
    stop.install()
    try:
        summary = train(config, stop_requested=stop)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. a --runs-dir that cannot be written, a full disk
        print(f"error: {e} (its last checkpoint, if any, is kept: the same command resumes "
              f"from it)", file=sys.stderr)
        return 1
    finally:
        if stop.signum is None:
            stop.uninstall()
        else:  # exiting: a late copy of the stop must not kill it now
            for signum in StopRequest.SIGNALS:
                signal.signal(signum, signal.SIG_IGN)
    leader = os.environ.get("RANK", "0") == "0"  # torchrun: one report, from rank 0
    if leader:
        print(json.dumps(summary, indent=2))
    resume = f"the same command resumes it from {config.run_dir / 'checkpoint.pt'}"
    if stop.signum is not None or summary.get("stop") == "requested":
        # (stop.signum None: another rank's signal stopped this one) Stopped by a signal:
        # its status says so, even where the run got to its end or to its time first.
        signum = signal.SIGTERM if stop.signum is None else stop.signum
        if leader:
            name = signal.Signals(signum).name
            print(f"{name}: stopped at step {summary['stopped_at']} of {summary['steps']} "
                  f"after its checkpoint; {resume}" if "stopped_at" in summary else
                  f"{name}: the run had got to its end: {config.run_dir / 'model.pt'}",
                  file=sys.stderr)
        return 128 + signum
    if summary.get("stopped_at") is not None:
        if leader:
            print(f"stopped at step {summary['stopped_at']} of {summary['steps']} "
                  f"(--stop-after-minutes {config.stop_after_minutes}); {resume}",
                  file=sys.stderr)
        return 0  # what was asked (torchrun takes any other status for a failed worker)
    if leader:
        print(f"model: {config.run_dir / 'model.pt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

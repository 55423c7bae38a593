#!/usr/bin/env python3
"""The model sweep of issue 9: one setting changed at a time from the shipped recipe
(CASE+CI, g and f 32/64/128, Adam 1e-3 with a cosine rate, batch 256, bf16), every
setting trained at one fixed sample budget with 2 seeds, and compared by held-out
per-step accuracy on test-split expert states and by unseen-task success.

    python scripts/sweep.py                          # everything (hours; resumable)
    python scripts/sweep.py --settings base lr2e-3   # only these settings
    python scripts/sweep.py --write-only             # the table from what exists

Each run is runs/sweep/<setting>_s<seed>; a finished run (model.pt and its summary) and
its evaluation (eval_latent.json) are kept and skipped on a rerun; a run interrupted
mid-training resumes from its checkpoint. Two runs train side by side, one thread each
(as scripts/report.py does): the same two cores as the recipe's 2-process DDP run, and
the same batch per step, with each run its own single data stream. The table is written
to runs/sweep/sweep.md and printed.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from case_agent.evaluate import EvalConfig
from case_agent.run_jobs import (PY, Deadline, Interrupted, evaluate_command, evaluation_current,
                                 read_json, run_pool, run_script, single_thread_env, trained_to)
from craft_sim.files import atomic_write_bytes

ROOT = Path(__file__).resolve().parent.parent

# The recipe's flags that every sweep run shares (the sample budget is the sweep's).
BASE_FLAGS = {"variant": "case_ci", "channels": "32 64 128", "strides": "2 2", "k": "4",
              "lr": "0.001", "batch-size": "256", "lr-schedule": "cosine", "precision": "bf16"}

# One setting changed at a time: name -> flags that replace BASE_FLAGS'.
SETTINGS: dict[str, dict[str, str]] = {  # in the order they run
    "base": {},
    "w48": {"channels": "48 96 192"},
    "lr2e-3": {"lr": "0.002"},
    "b512": {"batch-size": "512"},
    "w64": {"channels": "64 128 256"},
    "lr5e-4": {"lr": "0.0005"},
    "b128": {"batch-size": "128"},
    "w16": {"channels": "16 32 64"},
    # Resolution: the third conv keeps the 6x5 map (no stride), 1.84x the arithmetic.
    "st21": {"strides": "2 1"},
    # Resolution, the other way: the second conv keeps the 11x10 map, the third strides to
    # 6x5 (st21's linear layer and parameter count), 1.83x st21's arithmetic per frame pair.
    "st12": {"strides": "1 2"},
}


@dataclass
class SweepConfig:
    data: str = "data/paper"
    runs: str = "runs/sweep"
    samples: int = 2_000_000  # per run
    seeds: tuple[int, ...] = (0, 1)
    settings: tuple[str, ...] = tuple(SETTINGS)
    jobs: int = 2  # runs side by side, one thread each
    heldout_every: int = 1000  # steps
    episodes: int = 700
    eval_seed: int = EvalConfig.seed  # the report's episodes
    max_minutes: float | None = None  # start no new job after this many minutes
    write_only: bool = False
    # train.py flags given to every run, over the setting's (e.g. tiny widths for a test).
    override: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [s for s in self.settings if s not in SETTINGS]
        if unknown:
            raise ValueError(f"unknown settings {unknown}; known: {list(SETTINGS)}")
        for name in ("samples", "jobs", "episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def flags(config: SweepConfig, setting: str) -> dict[str, str]:
    """The train.py flags of one setting's runs."""
    return {**BASE_FLAGS, **SETTINGS[setting], **config.override}


def run_dir(config: SweepConfig, setting: str, seed: int) -> Path:
    return Path(config.runs) / f"{setting}_s{seed}"


def finished(path: Path, config: SweepConfig, setting: str) -> bool:
    return trained_to(path, config.samples, int(flags(config, setting)["batch-size"]))


def flag_mismatches(path: Path, config: SweepConfig, setting: str) -> list[str]:
    """The flags of the setting (overrides included) that the run's recorded config.json
    does not have ("name: recorded X, wanted Y"); none for a run not started yet."""
    recorded = read_json(path / "config.json")
    if recorded is None:
        return []
    out = []
    for name, value in flags(config, setting).items():
        key = name.replace("-", "_")
        if key not in recorded:
            continue
        got = recorded[key]
        got_words = [str(x) for x in got] if isinstance(got, list) else [str(got)]
        want_words = value.split()
        try:
            same = [float(w) for w in want_words] == [float(w) for w in got_words]
        except ValueError:
            same = want_words == got_words
        if not same:
            out.append(f"--{name}: recorded {' '.join(got_words)}, wanted {value}")
    return out


def train_command(config: SweepConfig, setting: str, seed: int) -> list[str]:
    cmd = [PY, "scripts/train.py", "--data", config.data, "--seed", str(seed),
           "--samples", str(config.samples), "--runs-dir", config.runs,
           "--name", f"{setting}_s{seed}", "--heldout-every", str(config.heldout_every),
           "--threads", "1", "--no-progress-bar"]
    for name, value in flags(config, setting).items():
        cmd += [f"--{name}", *value.split()]
    return cmd


def pipeline(config: SweepConfig, setting: str, seed: int, env: dict[str, str]) -> None:
    """Train one run (resuming if interrupted), then evaluate it."""
    path = run_dir(config, setting, seed)
    mismatches = flag_mismatches(path, config, setting)
    if mismatches:
        raise ValueError(f"{path} was trained with other flags than setting {setting!r} "
                         f"with these overrides ({'; '.join(mismatches)}): give the sweep "
                         "another --runs folder or the same --override")
    if not finished(path, config, setting):
        run_script(train_command(config, setting, seed), ROOT, env)
    out = path / "eval_latent.json"
    if not evaluation_current(out, path):
        run_script(evaluate_command(path / "model.pt", out, config.episodes, config.eval_seed,
                                    "latent"), ROOT, env)


def table(config: SweepConfig) -> str:
    lines = [
        f"Sweep at {config.samples:,} samples per run, seeds {list(config.seeds)}: held-out "
        "per-step accuracy (test-split expert states, the end of training) and unseen-task "
        f"success ({config.episodes} episodes, evaluation seed {config.eval_seed}, latent "
        "waypoints, sampled actions), mean over seeds (each seed in brackets)."
        + (" Every run with " + " ".join(f"`--{k} {v}`" for k, v in config.override.items())
           + " over its setting's flags." if config.override else ""),
        "",
        "| setting | flags changed | held-out accuracy | success | 8 tasks | train min/run |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for setting in config.settings:
        acc, succ, eight, minutes = [], [], [], []
        for seed in config.seeds:
            path = run_dir(config, setting, seed)
            summary = read_json(path / "train_summary.json")
            if summary is None or not finished(path, config, setting) \
                    or flag_mismatches(path, config, setting):
                continue  # not done, or another setting's run (other overrides)
            if "accuracy" in summary.get("heldout", {}):
                acc.append(summary["heldout"]["accuracy"])
            minutes.append(summary["train_seconds"] / 60)
            ev = read_json(path / "eval_latent.json")
            if ev is not None:
                succ.append(ev["success"])
                if "8" in ev["per_size"]:
                    eight.append(ev["per_size"]["8"]["success"])

        def cell(xs: list[float]) -> str:
            if not xs:
                return "-"
            each = ", ".join(f"{x:.3f}" for x in xs)
            return f"{statistics.mean(xs):.3f} ({each})"

        changed = " ".join(f"--{k} {v}" for k, v in SETTINGS[setting].items()) or "(recipe)"
        mins = f"{statistics.mean(minutes):.0f}" if minutes else "-"
        lines.append(f"| {setting} | `{changed}` | {cell(acc)} | {cell(succ)} | "
                     f"{cell(eight)} | {mins} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    # A bad flag or value (an unknown setting): tyro names it and exits with status 2.
    config = tyro.cli(SweepConfig, args=argv, prog="scripts/sweep.py",
                      description=__doc__.splitlines()[0])
    if not config.write_only:
        if not (Path(config.data) / "meta.json").exists():
            print(f"error: no dataset at {config.data} (make it with scripts/generate_data.py)",
                  file=sys.stderr)
            return 2
        env = single_thread_env()
        todo = [(s, seed) for s in config.settings for seed in config.seeds]
        try:
            run_pool(todo, lambda item: pipeline(config, *item, env), config.jobs,
                     Deadline(config.max_minutes))
        except ValueError as e:  # a run folder of other flags: nothing was started in it
            print(f"error: {e}", file=sys.stderr)
            return 2
        except Interrupted as e:
            print(f"interrupted: {e}", file=sys.stderr)
            return 128 + e.signum
        except subprocess.CalledProcessError as e:  # its own message is on stderr above
            print(f"error: a run failed: {e}", file=sys.stderr)
            return 1
    text = table(config)
    Path(config.runs).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(config.runs) / "sweep.md", text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

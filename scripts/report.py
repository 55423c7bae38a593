#!/usr/bin/env python3
"""Reproduce the paper's table on this machine: train every variant and seed at one sample
budget on the same data, evaluate on the same unseen-task episodes, write docs/results.md.

    python scripts/report.py                      # the whole protocol (hours; resumable)
    python scripts/report.py --max-minutes 60     # stop cleanly after about an hour
    python scripts/report.py --write-only         # rewrite docs/results.md from what exists

Every finished training run (runs/report/<name>/model.pt) and evaluation
(runs/report/<name>/eval_<mode>.json) is kept and skipped when the command is rerun, so
the report can be made in several sittings. A run interrupted mid-training resumes from
its checkpoint. --max-minutes only stops new runs from starting: a started run is trained
and evaluated to its end. --end-minutes (the end of the sitting) lets a run start, even
after --max-minutes, only if its variant's rate measured in this batch says it ends by
then. --head-start (with --end-minutes) trains a run that does not fit as far as it gets by
the end instead of leaving its core idle; the next sitting resumes it from its checkpoint
(so long as runs/ is still there). With --keep DIR (a folder that is committed), each run whose
evaluations are done is also kept there without its weights (case_agent.run_jobs.keep_run),
a run kept there counts as done, and the report is made from the kept runs alone: a
protocol of more hours than one session goes on in the next, on a machine whose runs/
folder is gone. A run kept under other flags (samples, schedule, precision, episodes, data)
is refused, naming the difference.
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from case_agent.evaluate import EvalConfig, best_mean_std
from case_agent.run_jobs import (PY, Deadline, Interrupted, evaluate_command, evaluation_current,
                                 keep_run, kept_record, kept_scalars, read_json, run_pool,
                                 run_script, single_thread_env, steps_done, trained_to)
from case_agent.train import LR_SCHEDULES, PRECISIONS, TrainConfig, logged_scalars
from case_agent.train_config import MAX_HELDOUT_STATES
from craft_sim.files import atomic_path, atomic_write_bytes, file_sha256

ROOT = Path(__file__).resolve().parent.parent

# docs/results.md below this line is not the report's: kept when the report rewrites it.
KEEP_MARKER = "<!-- report.py stops here; what follows is kept as it is -->"

VARIANT_LABEL = {"cpv_full": "CPV-FULL", "cpv_goal": "CPV + goal guidance", "case": "CASE",
                 "case_ci": "CASE+CI", "case_ci_l": "CASE+CI+L"}


@dataclass(frozen=True)
class ReportConfig:
    """The protocol: what is trained and evaluated, and where the report goes."""

    data: str = "data/paper"  # a folder of scripts/generate_data.py
    runs: str = "runs/report"  # the runs dir of every training run
    samples: int = 3_000_000  # train.py --samples of every run
    lr_schedule: Literal[LR_SCHEDULES] = "constant"  # train.py --lr-schedule
    jobs: int = 2  # runs side by side (1 thread each)
    # train.py --precision (bf16: the fast loop, docs/benchmarks.md)
    precision: Literal[PRECISIONS] = "fp32"
    # train.py --heldout-every: held-out accuracy in each run's logs
    heldout_every: int = 2000
    # train.py --heldout-states: the sample those figures (and plan_alignment.py's) are of
    heldout_states: int = TrainConfig.heldout_states
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])  # seeds of the table
    k_seeds: list[int] = field(default_factory=lambda: [0])  # seeds of the k ablation
    ks: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 6, 8])  # the k ablation's k
    episodes: int = 700  # evaluate.py --episodes of every evaluation
    eval_seed: int = EvalConfig.seed  # evaluate.py --seed: the same episodes for every run
    results: str = "docs/results.md"  # the report (its plots go beside it)
    max_minutes: float | None = None  # start no new job after this many minutes
    # the end of this sitting, in minutes: a run whose variant's time is known from this
    # batch starts only if it (and its evaluations) would end by then, even after
    # --max-minutes (run_jobs.Deadline); with --keep, the runs that fit a session's last
    # hours are made in it instead of being cut off when its runs/ folder goes
    end_minutes: float | None = None
    # with --end-minutes: a run that does not fit in the sitting is not left out but trained
    # as far as it gets by the end (train.py --stop-after-minutes), once the runs that fit
    # have started, so that no core idles at a session's end; the next sitting resumes it
    head_start: bool = False
    write_only: bool = False  # rewrite the report from what exists, train nothing
    # a folder (committed) where every run is kept without its weights once its evaluations
    # are done; a run kept there counts as done (see the module's docstring)
    keep: str | None = None

    def __post_init__(self) -> None:
        # Checked here, not by the first child that gets them hours later.
        for name in ("samples", "jobs", "episodes", "heldout_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.heldout_states > MAX_HELDOUT_STATES:
            raise ValueError(f"heldout_states must be at most {MAX_HELDOUT_STATES}, got "
                             f"{self.heldout_states}")


@dataclass(frozen=True)
class Job:
    variant: str  # the trained variant (cpv_goal is evaluated from the cpv_full runs)
    k: int
    seed: int

    @property
    def name(self) -> str:
        return f"{self.variant}_k{self.k}_s{self.seed}"


def protocol(seeds: list[int], k_seeds: list[int], ks: list[int]) -> tuple[list[Job], list]:
    """Training jobs, and evaluations as (job, row label, progress, plan source)."""
    jobs: list[Job] = []
    evals = []
    for seed in seeds:
        for variant in ("case", "case_ci", "case_ci_l", "cpv_full"):
            job = Job(variant, 4, seed)
            jobs.append(job)
            if variant == "cpv_full":
                evals.append((job, "cpv_full", "latent", "reference"))
                evals.append((job, "cpv_goal", "latent", "goal"))
            else:
                evals.append((job, variant, "latent", None))
        for progress in ("oracle", "reference"):
            evals.append((Job("case_ci_l", 4, seed), "case_ci_l", progress, None))
    for seed in k_seeds:
        for k in ks:
            job = Job("case_ci_l", k, seed)
            if job not in jobs:
                jobs.append(job)
            if (job, "case_ci_l", "latent", None) not in evals:
                evals.append((job, "case_ci_l", "latent", None))
    return jobs, evals


# Each run's scripts/plan_alignment.py figures on the held-out states, made after its
# evaluations and kept with them (a run kept before it existed has none).
ALIGNMENT = "alignment.json"


# Minutes of a head start's sitting left for what is not training: loading the data before
# the clock of --stop-after-minutes starts, and the steps (and held-out measurements) up to
# the first checkpoint after it, where the run stops.
HEAD_START_SLACK = 2.0


def train_command(args: ReportConfig, job: Job) -> list[str]:
    """The command that trains (or resumes) a job's run to the batch's budget."""
    return [PY, "scripts/train.py", "--data", args.data, "--variant", job.variant,
            "--k", str(job.k), "--seed", str(job.seed), "--samples", str(args.samples),
            "--lr-schedule", args.lr_schedule, "--runs-dir", args.runs,
            "--precision", args.precision, "--heldout-every", str(args.heldout_every),
            "--heldout-states", str(args.heldout_states), "--threads", "1",
            "--no-progress-bar"]


def eval_path(run: Path, progress: str, plan_source: str | None) -> Path:
    suffix = f"_{plan_source}" if plan_source else ""
    return run / f"eval_{progress}{suffix}.json"


def finished(run_dir: Path, samples: int) -> bool:
    """Trained to this budget (at the protocol's batch size, TrainConfig's)."""
    return trained_to(run_dir, samples)


def run_dir_of(args: ReportConfig, job: Job) -> Path:
    """Where the job's figures are read: with --keep only the kept folder (the committed
    report shows what is kept, not what a session's runs/ happens to hold), else runs/."""
    return Path(args.keep if args.keep is not None else args.runs) / job.name


def done_in(folder: Path, args: ReportConfig, evals: list, job: Job) -> bool:
    """The job's run in `folder` (runs/ or the kept one) is trained to the budget and all
    its evaluations are current."""
    return finished(folder, args.samples) and all(
        evaluation_current(eval_path(folder, p, plan), folder)
        for ejob, _, p, plan in evals if ejob == job)


def run_minutes(args: ReportConfig, jobs: list[Job]) -> dict[str, list[float]]:
    """Training minutes of a run at this budget, per variant, one figure per run that has a
    training summary, at its rate (that of its last sitting, so a resumed run counts at
    its rate, not its summed hours)."""
    times: dict[str, list[float]] = {}
    for j in jobs:
        ts = read_json(run_dir_of(args, j) / "train_summary.json")
        if ts and ts.get("samples_per_s"):
            times.setdefault(j.variant, []).append(args.samples / ts["samples_per_s"] / 60)
    return times


# How much longer than its measured training time a run is expected to take when the
# batch decides whether it fits in the sitting (--end-minutes): rates vary with what else
# shares the cores (docs/benchmarks.md, training); and the time allowed per evaluation.
TIME_MARGIN = 1.15
EVALUATION_MINUTES = 2.0


def expected_minutes(args: ReportConfig, jobs: list[Job], evals: list, job: Job) -> float | None:
    """How long `job` would take from now: the training steps it has left (none for a run
    trained to the budget in runs/, or kept), at its variant's mean measured rate in this
    batch with a margin, and the evaluations not yet current; None when it has training
    left and no run of its variant has been timed yet."""
    run = Path(args.runs) / job.name
    mine = [(p, plan) for ejob, _, p, plan in evals if ejob == job]
    if args.keep is not None and done_in(Path(args.keep) / job.name, args, evals, job):
        return 0.0  # (at most its alignment to make, seconds)
    evaluations = EVALUATION_MINUTES * sum(
        not evaluation_current(eval_path(run, p, plan), run) for p, plan in mine)
    if finished(run, args.samples):
        return evaluations
    times = run_minutes(args, jobs).get(job.variant)
    if not times:
        return None
    total = math.ceil(args.samples / TrainConfig.batch_size)
    left = (total - min(steps_done(run), total)) / total
    return TIME_MARGIN * statistics.mean(times) * left + evaluations


def protocol_record(args: ReportConfig) -> dict[str, object]:
    """What a kept run must have been made under to count in this batch (None: not known
    here, not compared: the data of a --write-only report may be gone)."""
    meta = Path(args.data) / "meta.json"
    return {"samples": args.samples, "lr_schedule": args.lr_schedule,
            "precision": args.precision, "heldout_every": args.heldout_every,
            "heldout_states": args.heldout_states, "episodes": args.episodes,
            "eval_seed": args.eval_seed,
            "data_meta_sha256": file_sha256(meta) if meta.exists() else None}


# what a run kept before its protocol record had a field was made with
KEPT_BEFORE_RECORDED = {"heldout_states": TrainConfig.heldout_states}


def check_kept(args: ReportConfig, jobs: list[Job]) -> None:
    """Refuse (ValueError naming the run and the difference) a kept run made under another
    protocol: counted, it would put other figures in this table; redone, it would cost
    hours without a word."""
    if args.keep is None:
        return
    now = protocol_record(args)
    for job in jobs:
        record = kept_record(Path(args.keep) / job.name)
        if record is None:
            continue
        then = {**KEPT_BEFORE_RECORDED, **record["protocol"]}
        diffs = [f"{key} {then.get(key)!r} there, {value!r} here"
                 for key, value in now.items() if value is not None and then.get(key) != value]
        if diffs:
            raise ValueError(f"{Path(args.keep) / job.name} was kept under another protocol: "
                             + "; ".join(diffs) + " (another --keep folder, or the same flags)")


def protocol_command(given: list[str]) -> str:
    """The command line of the protocol, without the flags that only pace or print it."""
    pacing = ("--max-minutes", "--end-minutes")
    switches = ("--write-only", "--no-write-only", "--head-start", "--no-head-start")
    argv, skip = [], False
    for arg in given:
        if skip:
            skip = False
        elif arg in pacing:
            skip = True
        elif arg not in switches and not arg.startswith(tuple(f"{p}=" for p in pacing)):
            argv.append(arg)
    return " ".join(["python scripts/report.py", *argv])


def data_description(data: str) -> tuple[str, str]:
    """(what the dataset is, the command that makes it), both read from its meta.json."""
    meta_path = Path(data) / "meta.json"
    if not meta_path.exists():
        return "not found", "python scripts/generate_data.py --out " + data
    meta = json.loads(meta_path.read_text())
    cfg = meta["config"]
    n_train = sum(meta["counts"]["train"].values())
    n_test = sum(meta["counts"]["test"].values())
    what = (f"{n_train} training pairs, {n_test} test pairs (unused for training), sizes "
            f"{cfg['sizes']}, test fraction {cfg['test_fraction']}, seed {cfg['seed']}")
    command = (f"python scripts/generate_data.py --out {data} --n-train {cfg['n_train']} "
               f"--n-test {cfg['n_test']} --sizes {' '.join(str(s) for s in cfg['sizes'])} "
               f"--test-fraction {cfg['test_fraction']} --seed {cfg['seed']}")
    return what, command


def train_accuracy(run_dir: Path, last: int = 25) -> float | None:
    """Mean training accuracy over the last `last` logged batches (TensorBoard
    `train/accuracy`, one batch every log_every steps)."""
    by_step = logged_scalars(run_dir, "train/accuracy") or kept_scalars(run_dir,
                                                                         "train/accuracy")
    values = [by_step[s] for s in sorted(by_step)[-last:]]
    return statistics.mean(values) if values else None


def write_results(args: ReportConfig, jobs: list[Job], evals: list,
                  argv: list[str] | None = None) -> Path:
    """Write docs/results.md and its plots from the run folders only (every figure is read
    from a run's config, training summary or evaluation file); argv: the command line that
    made it (cited)."""
    from craft_sim.world.rules import RULES

    # (label, progress, k) -> [(seed, evaluation)], only from runs at this budget whose
    # evaluation is newer than their model.
    rows: dict[tuple[str, str, int], list[tuple[int, dict]]] = {}
    done_evals: dict[Job, list[tuple[str, str, dict]]] = {}
    for job, label, progress, plan in evals:
        run_dir = run_dir_of(args, job)
        path = eval_path(run_dir, progress, plan)
        if finished(run_dir, args.samples) and evaluation_current(path, run_dir):
            result = json.loads(path.read_text())
            rows.setdefault((label, progress, job.k), []).append((job.seed, result))
            done_evals.setdefault(job, []).append((label, progress, result))
    n_jobs = sum(finished(run_dir_of(args, j), args.samples) for j in jobs)
    n_evals = sum(len(v) for v in done_evals.values())
    complete = n_jobs == len(jobs) and n_evals == len(evals)

    configs = [c for c in (read_json(run_dir_of(args, j) / "config.json") for j in jobs) if c]
    run_cfg = configs[0] if configs else {}
    train_cmd = (f"python scripts/train.py --data {args.data} --variant VARIANT --k K --seed S "
                 f"--samples {args.samples} --lr-schedule {args.lr_schedule} --threads 1 "
                 f"--precision {args.precision} --heldout-every {args.heldout_every} "
                 + (f"--heldout-states {args.heldout_states} "
                    if args.heldout_states != TrainConfig.heldout_states else "")
                 + f"--runs-dir {args.runs}")
    eval_cmd = (f"python scripts/evaluate.py --checkpoint {args.runs}/NAME/model.pt "
                f"--episodes {args.episodes} --seed {args.eval_seed} --progress MODE "
                f"[--plan-source reference|goal] --threads 1 "
                f"--out {args.runs}/NAME/eval_MODE[_reference|_goal].json")
    data_what, data_cmd = data_description(args.data)
    limits = ", ".join(f"{steps} for up to {n} tasks" for n, steps in RULES.step_limits)
    out = [
        "# Results: the paper's table, reproduced on this machine",
        "",
        f"Made by `{protocol_command(argv or [])}`. "
        + ("All runs finished." if complete else
           f"**Incomplete: {n_jobs}/{len(jobs)} training runs and {n_evals}/{len(evals)} "
           "evaluations finished so far; rerun the command to continue.**"),
        "",
        f"- Data: `{args.data}`: {data_what}; made by `{data_cmd}`. Training draws a pair "
        "uniformly, then a step t of it uniformly (so a frame of an 8-task pair is drawn "
        "less often than one of a 2-task pair).",
        f"- Budget: {args.samples:,} training samples per run (batch "
        f"{run_cfg.get('batch_size', '?')}, Adam {run_cfg.get('lr', '?')}, "
        f"{args.lr_schedule} rate, {args.precision} precision, one thread per run, "
        f"{args.jobs} runs side by side), "
        f"seeds {args.seeds} for the table, {args.k_seeds} for the k ablation.",
        f"- Evaluation: {args.episodes} unseen-task episodes per run ({args.episodes // 7} per "
        f"size 2..8; the same episodes for every run, seed {args.eval_seed}), actions sampled "
        f"from the softmax as in CPV's evaluation, step limits {limits}.",
        "- Waypoint progress mode of the table: `latent` (no privileged information). "
        "CPV-FULL and CPV + goal guidance are the same trained CPV models (trained with the "
        "reference, as in CPV), evaluated with the reference plan and with the episode's own "
        "goal respectively (the paper's 'at test time').",
        f"- Commands: `{train_cmd}`; `{eval_cmd}`.",
    ]
    times = run_minutes(args, jobs)
    if times:
        overall = statistics.mean(t for ts in times.values() for t in ts)
        per_variant = {v: statistics.mean(ts) for v, ts in times.items()}
        total = sum(per_variant.get(j.variant, overall) for j in jobs)
        out.append("- Time: at the training rates measured so far ("
                   + ", ".join(f"{v} {m:.0f} min per run" for v, m in per_variant.items())
                   + f"; {args.jobs} runs side by side), the {len(jobs)} training runs take "
                   f"about {total / args.jobs / 60:.1f} h of wall time, plus about a minute "
                   "per evaluation.")
    out += ["", "## Unseen-task success, 2-8 tasks (best / average / std over seeds)", "",
            "| model | best | average | std | seeds | paper (best / average) |",
            "|---|---|---|---|---|---|"]
    paper = {"cpv_full": "0.432 / 0.392", "cpv_goal": "0.670 / 0.647", "case": "0.689 / 0.641",
             "case_ci": "0.701 / 0.676", "case_ci_l": "0.712 / 0.687"}
    table_seeds = set(args.seeds)

    def results(label: str, progress: str, k: int, seeds: set[int]) -> list[dict]:
        return [r for s, r in rows.get((label, progress, k), []) if s in seeds]

    table: dict[str, tuple[float, float, float]] = {}
    for label in ("cpv_full", "cpv_goal", "case", "case_ci", "case_ci_l"):
        res = results(label, "latent", 4, table_seeds)
        if not res:
            out.append(f"| {VARIANT_LABEL[label]} | - | - | - | 0 | {paper[label]} |")
            continue
        best, avg, std = best_mean_std([r["success"] for r in res])
        table[label] = (best, avg, std)
        out.append(f"| {VARIANT_LABEL[label]} | {best:.3f} | {avg:.3f} | {std:.3f} | "
                   f"{len(res)} | {paper[label]} |")

    out += ["", "## Success against the number of tasks (average over seeds)", "",
            "| model | " + " | ".join(str(s) for s in range(2, 9)) + " | seeds |",
            "|---|" + "---|" * 8]
    per_size_series = {}
    for label in ("cpv_full", "cpv_goal", "case", "case_ci", "case_ci_l"):
        res = results(label, "latent", 4, table_seeds)
        if not res:
            continue
        vals = [statistics.mean(r["per_size"][str(s)]["success"] for r in res)
                for s in range(2, 9)]
        if label in ("cpv_full", "cpv_goal", "case_ci_l"):  # the paper's figure
            per_size_series[VARIANT_LABEL[label]] = vals
        out.append(f"| {VARIANT_LABEL[label]} | " + " | ".join(f"{v:.3f}" for v in vals)
                   + f" | {len(res)} |")

    out += ["", "## Waypoint progress modes, CASE+CI+L, k = 4", "",
            "| mode | privileged | best | average | std | seeds |", "|---|---|---|---|---|---|"]
    for progress in ("oracle", "reference", "latent"):
        res = results("case_ci_l", progress, 4, table_seeds)
        if res:
            privileged = "yes (expert length N)" if progress == "oracle" else "no"
            best, avg, std = best_mean_std([r["success"] for r in res])
            out.append(f"| {progress} | {privileged} | {best:.3f} | {avg:.3f} | {std:.3f} | "
                       f"{len(res)} |")

    out += ["", f"## Lookahead k, CASE+CI+L, latent mode (seeds {args.k_seeds})", "",
            "| k | average success | std | seeds |", "|---|---|---|---|"]
    k_series = []
    for k in args.ks:
        res = results("case_ci_l", "latent", k, set(args.k_seeds))
        if res:
            _, avg, std = best_mean_std([r["success"] for r in res])
            k_series.append((k, avg, std))
            out.append(f"| {k} | {avg:.3f} | {std:.3f} | {len(res)} |")

    out += heldout_section(args, jobs)

    out += ["", "## Targets", ""]
    if "case_ci_l" in table:
        avg = table["case_ci_l"][1]
        at8 = per_size_series.get("CASE+CI+L", [None] * 7)[-1]
        gap = avg - table["cpv_full"][1] if "cpv_full" in table else None
        checks = [("CASE+CI+L average success >= 0.85", avg, avg >= 0.85),
                  ("CASE+CI+L success at 8 tasks >= 0.70", at8, at8 is not None and at8 >= 0.70),
                  ("CASE+CI+L at least 0.20 above CPV-FULL", gap, gap is not None and gap >= 0.2)]
        for text, value, ok in checks:
            shown = "-" if value is None else f"{value:.3f}"
            out.append(f"- {text}: measured {shown}: **{'met' if ok else 'NOT met'}**")
    else:
        out.append("- No CASE+CI+L evaluation yet.")
    out += ["", "Where the targets are not met, `docs/diagnostics.md` measures what limits the "
            "success (each figure with its command)."]

    out += ["", "## Every run", "",
            "| run | steps | samples/s (last sitting) | train accuracy (last 25 logged batches)"
            " | evaluations |",
            "|---|---:|---:|---:|---|"]
    for j in jobs:
        run_dir = run_dir_of(args, j)
        ts = read_json(run_dir / "train_summary.json")
        if not ts or not finished(run_dir, args.samples):
            continue
        acc = train_accuracy(run_dir)
        shown = "; ".join(f"{label} {progress} {r['success']:.3f}"
                          for label, progress, r in done_evals.get(j, []))
        out.append(f"| `{j.name}` | {ts['steps']} | {ts.get('samples_per_s', 0):,.0f} | "
                   f"{'-' if acc is None else f'{acc:.3f}'} | {shown or '-'} |")

    path = ROOT / args.results
    path.parent.mkdir(parents=True, exist_ok=True)
    kept = ""  # the sections after KEEP_MARKER are written by hand and kept as they are
    if path.exists() and KEEP_MARKER in path.read_text():
        kept = path.read_text().split(KEEP_MARKER, 1)[1]
    _plots(args, per_size_series, k_series)
    per_size_png, k_png = (p.name for p in plot_paths(path))
    out += ["", f"Plots: `{per_size_png}` (success against the number of tasks), "
            f"`{k_png}` (the k ablation), next to this file.", ""]
    text = "\n".join(out)
    if kept:
        text += "\n" + KEEP_MARKER + kept
    atomic_write_bytes(path, text.encode())
    print(f"wrote {path} ({'complete' if complete else 'incomplete'})")
    return path


def heldout_section(args: ReportConfig, jobs: list[Job]) -> list[str]:
    """Per trained variant (k = 4, the table's seeds), means over its runs: the held-out
    per-step accuracy at the end of training, and the scripts/plan_alignment.py figures
    (how close g(U_0, U_N) is to g(R_0, R_T); for CPV, the accuracy with the goal as plan
    source and how often its argmax is the reference's)."""
    lines = ["", "## Held-out expert states: accuracy, and the goal's embedding against the "
             "reference's (k = 4)", "",
             "The held-out states of TensorBoard's `heldout/accuracy` (test-split task "
             "lists); `python scripts/plan_alignment.py --checkpoint MODEL` "
             "(`case_agent/case_agent/alignment.py`): the median distance "
             "|g(U_0, U_N) - g(R_0, R_T)| "
             "of a state's own pair over that to other lists' references, the share of "
             "states whose nearest reference is of their own list, and for CPV the "
             "accuracy with the episode's goal as plan source (goal guidance) and how often "
             "its argmax action is the reference plan's.", "",
             "| model | held-out accuracy | runs | own pair / other lists | nearest reference "
             "of the same list | accuracy, goal plan | argmax agreement | runs |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    rows = 0
    for variant in ("case", "case_ci", "case_ci_l", "cpv_full"):
        accuracy, align = [], []
        for j in jobs:
            if j.variant != variant or j.k != 4 or j.seed not in args.seeds:
                continue
            run = run_dir_of(args, j)
            ts = read_json(run / "train_summary.json")
            if ts and finished(run, args.samples) and ts.get("heldout"):
                accuracy.append(ts["heldout"]["accuracy"])
            a = read_json(run / ALIGNMENT)
            if a and finished(run, args.samples) and evaluation_current(run / ALIGNMENT, run):
                align.append(a)
        if not accuracy and not align:
            continue
        rows += 1

        def mean(key: str) -> str:
            vals = [a[key] for a in align if a.get(key) is not None]
            return f"{statistics.mean(vals):.3f}" if vals else "-"

        acc = f"{statistics.mean(accuracy):.3f}" if accuracy else "-"
        lines.append(f"| {VARIANT_LABEL[variant]} | {acc} | {len(accuracy)} | "
                     f"{mean('same_pair_over_other_lists')} | "
                     f"{mean('nearest_reference_same_list')} | {mean('accuracy_goal')} | "
                     f"{mean('argmax_agreement')} | {len(align)} |")
    return lines if rows else []


def plot_paths(results: Path) -> tuple[Path, Path]:
    """The plots of a report, beside it and named after it (docs/results.md:
    docs/results_per_size.png and docs/results_k.png), so that two reports do not share one."""
    return (results.with_name(f"{results.stem}_per_size.png"),
            results.with_name(f"{results.stem}_k.png"))


def _plots(args: ReportConfig, per_size: dict[str, list[float]],
           k_series: list[tuple[int, float, float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_size_png, k_png = plot_paths(ROOT / args.results)
    if per_size:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for label, vals in per_size.items():
            ax.plot(range(2, 9), vals, marker="o", label=label)
        ax.set_xlabel("number of tasks")
        ax.set_ylabel("unseen-task success")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        with atomic_path(per_size_png) as tmp:
            fig.savefig(tmp, dpi=120)
        plt.close(fig)
    if k_series:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ks, avg, std = zip(*k_series)
        ax.errorbar(ks, avg, yerr=std, marker="o", capsize=3)
        ax.set_xlabel("lookahead k")
        ax.set_ylabel("unseen-task success (CASE+CI+L)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        with atomic_path(k_png) as tmp:
            fig.savefig(tmp, dpi=120)
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(ReportConfig, args=argv, prog="scripts/report.py")
    given = list(sys.argv[1:] if argv is None else argv)
    if args.end_minutes is not None and (args.max_minutes is None
                                         or args.max_minutes > args.end_minutes):
        print(f"error: --end-minutes {args.end_minutes} needs --max-minutes at most it (a "
              f"run of a variant not timed yet starts only before --max-minutes), got "
              f"{args.max_minutes}", file=sys.stderr)
        return 2
    if args.head_start and args.end_minutes is None:
        print("error: --head-start needs --end-minutes (the end it trains up to)",
              file=sys.stderr)
        return 2
    if not (Path(args.data) / "meta.json").exists() and not args.write_only:
        print(f"error: no dataset at {args.data} (make it with scripts/generate_data.py)",
              file=sys.stderr)
        return 2
    jobs, evals = protocol(args.seeds, args.k_seeds, args.ks)
    try:
        check_kept(args, jobs)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.write_only and not any(finished(run_dir_of(args, j), args.samples) for j in jobs):
        # (a mistyped --keep or --runs would otherwise replace the report's figures by 0/N)
        source = args.keep if args.keep is not None else args.runs
        print(f"error: --write-only: none of the protocol's {len(jobs)} runs is trained to "
              f"{args.samples} samples in {source}; {args.results} is left as it is",
              file=sys.stderr)
        return 2
    deadline = Deadline(args.max_minutes, args.end_minutes)
    interrupted: Interrupted | None = None

    if not args.write_only:
        env = single_thread_env()
        lock = threading.Lock()

        def pipeline(job: Job) -> None:
            """Train one run (resuming if interrupted), then its evaluations, even past the
            deadline (which only stops new runs from starting); with --keep, keep it once
            they are done. A run kept with all of them is skipped, unless runs/ holds
            another model of it."""
            run_dir = Path(args.runs) / job.name
            paths = [eval_path(run_dir, p, plan) for ejob, _, p, plan in evals if ejob == job]
            kept = None if args.keep is None else Path(args.keep) / job.name
            record = None if kept is None else kept_record(kept)
            weights = run_dir / "model.pt"
            if (record is not None and done_in(kept, args, evals, job)
                    and not (weights.exists()
                             and file_sha256(weights) != record["model_sha256"])
                    # its alignment is made while its weights are here to make it from
                    and (evaluation_current(kept / ALIGNMENT, kept) or not weights.exists())):
                return
            if not finished(run_dir, args.samples):
                run_script(train_command(args, job), ROOT, env)
            for ejob, _, progress, plan in evals:
                if ejob != job:
                    continue
                path = eval_path(run_dir, progress, plan)
                if not evaluation_current(path, run_dir):
                    run_script(evaluate_command(run_dir / "model.pt", path, args.episodes,
                                                args.eval_seed, progress, plan), ROOT, env)
            alignment = run_dir / ALIGNMENT
            if not evaluation_current(alignment, run_dir):
                try:
                    run_script([PY, "scripts/plan_alignment.py", "--checkpoint", str(weights),
                                "--data", args.data, "--out", str(alignment)], ROOT, env)
                except subprocess.CalledProcessError as e:  # the run is kept without it
                    print(f"warning: {job.name}: no alignment ({e})", file=sys.stderr)
            made = [alignment] if evaluation_current(alignment, run_dir) else []
            with lock:  # write_results reads the kept folders
                if kept is not None:
                    keep_run(run_dir, kept, [*paths, *made], {
                        tag: logged_scalars(run_dir, tag)
                        for tag in ("train/accuracy", "heldout/accuracy")},
                        protocol_record(args))
                write_results(args, jobs, evals, given)

        def head_start(job: Job, minutes_left: float) -> None:
            """Train a run that does not fit as far as it gets by the end; one that gets to
            its budget is then evaluated and kept, as any run, if that fits in what is left
            (else the next sitting does it, while runs/ is there)."""
            run_dir = Path(args.runs) / job.name
            if finished(run_dir, args.samples):  # (a kept run fits: run_pool never gets here)
                return
            minutes = minutes_left - HEAD_START_SLACK  # run_pool: >= HEAD_START_MINUTES left
            print(f"head start: {job.name} for {minutes:.1f} min, to be resumed", flush=True)
            run_script([*train_command(args, job), "--stop-after-minutes", f"{minutes:.1f}"],
                       ROOT, env)
            if finished(run_dir, args.samples) and deadline.allows(
                    expected_minutes(args, jobs, evals, job)):
                pipeline(job)

        try:
            run_pool(jobs, pipeline, args.jobs, deadline,
                     lambda job: expected_minutes(args, jobs, evals, job),
                     head_start if args.head_start else None)
        except Interrupted as e:  # the report of what is done so far, all the same
            interrupted = e
        except subprocess.CalledProcessError as e:  # its own message is on stderr above
            write_results(args, jobs, evals, given)
            print(f"error: a job failed: {e}", file=sys.stderr)
            return 1
    write_results(args, jobs, evals, given)
    if interrupted is not None:
        print(f"interrupted: {interrupted}", file=sys.stderr)
        return 128 + interrupted.signum
    return 0


if __name__ == "__main__":
    sys.exit(main())

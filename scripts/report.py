#!/usr/bin/env python3
"""Reproduce the paper's table on this machine: train every variant and seed at one sample
budget on the same data, evaluate on the same unseen-task episodes, write docs/results.md.

    python scripts/report.py                      # the whole protocol (hours; resumable)
    python scripts/report.py --max-minutes 60     # stop cleanly after about an hour
    python scripts/report.py --write-only         # rewrite docs/results.md from what exists

Every finished training run (runs/report/<name>/model.pt) and evaluation
(runs/report/<name>/eval_<mode>.json) is kept and skipped when the command is rerun, so
the report can be made in several sittings. A run interrupted mid-training resumes from
its checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable

VARIANT_LABEL = {"cpv_full": "CPV-FULL", "cpv_goal": "CPV + goal guidance", "case": "CASE",
                 "case_ci": "CASE+CI", "case_ci_l": "CASE+CI+L"}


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


def eval_path(run: Path, progress: str, plan_source: str | None) -> Path:
    suffix = f"_{plan_source}" if plan_source else ""
    return run / f"eval_{progress}{suffix}.json"


def run(cmd: list[str], env: dict[str, str] | None = None) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)


def finished(run_dir: Path, samples: int) -> bool:
    """Trained to this budget (batch 256). A run made with a smaller --samples is extended
    by training it again: at a constant rate that equals a run made with this budget."""
    summary = run_dir / "train_summary.json"
    if not (run_dir / "model.pt").exists() or not summary.exists():
        return False
    return json.loads(summary.read_text())["steps"] >= math.ceil(samples / 256)


def fresh(evaluation: Path, run_dir: Path) -> bool:
    """An evaluation made after its model was last written (else it is redone)."""
    return evaluation.stat().st_mtime >= (run_dir / "model.pt").stat().st_mtime


def protocol_command() -> str:
    """The command line of the protocol, without the flags that only pace or print it."""
    argv, skip = [], False
    for arg in sys.argv[1:]:
        if skip:
            skip = False
        elif arg == "--max-minutes":
            skip = True
        elif arg != "--write-only" and not arg.startswith("--max-minutes="):
            argv.append(arg)
    return " ".join(["python scripts/report.py", *argv])


def mean_std(xs: list[float]) -> tuple[float, float, float]:
    return max(xs), statistics.mean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0


def write_results(args: argparse.Namespace, jobs: list[Job], evals: list) -> Path:
    root = Path(args.runs)
    rows: dict[tuple[str, str, int], list[dict]] = {}
    for job, label, progress, plan in evals:
        path = eval_path(root / job.name, progress, plan)
        if (path.exists() and finished(root / job.name, args.samples)
                and fresh(path, root / job.name)):
            rows.setdefault((label, progress, job.k), []).append(json.loads(path.read_text()))
    n_jobs = sum(finished(root / j.name, args.samples) for j in jobs)
    n_evals = sum(finished(root / j.name, args.samples) and eval_path(root / j.name, p, s).exists()
                  and fresh(eval_path(root / j.name, p, s), root / j.name)
                  for j, _, p, s in evals)
    complete = n_jobs == len(jobs) and n_evals == len(evals)

    train_cmd = (f"python scripts/train.py --data {args.data} --variant VARIANT --k K --seed S "
                 f"--samples {args.samples} --lr-schedule {args.lr_schedule} --threads 1 "
                 f"--runs-dir {args.runs}")
    eval_cmd = (f"python scripts/evaluate.py --checkpoint {args.runs}/NAME/model.pt "
                f"--episodes {args.episodes} --seed {args.eval_seed} --progress MODE "
                f"[--plan-source reference|goal] --out {args.runs}/NAME/eval_MODE.json")
    meta_path = Path(args.data) / "meta.json"
    data_line = "?"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        n_train = sum(meta["counts"]["train"].values())
        n_test = sum(meta["counts"]["test"].values())
        data_line = (f"{n_train} training pairs, {n_test} test pairs (unused for training), "
                     f"sizes {meta['config']['sizes']}, test fraction "
                     f"{meta['config']['test_fraction']}")
    out = [
        "# Results: the paper's table, reproduced on this machine",
        "",
        f"Made by `{protocol_command()}`. "
        + ("All runs finished." if complete else
           f"**Incomplete: {n_jobs}/{len(jobs)} training runs and {n_evals}/{len(evals)} "
           "evaluations finished so far; rerun the command to continue.**"),
        "",
        f"- Data: `{args.data}`: {data_line}; made by "
        "`python scripts/generate_data.py --out data/paper --n-train 150000 --n-test 15000`.",
        f"- Budget: {args.samples:,} training samples per run (batch 256, Adam 1e-3, "
        f"{args.lr_schedule} rate, one thread per run, {args.jobs} runs side by side), "
        f"seeds {args.seeds} for the table, {args.k_seeds} for the k ablation.",
        f"- Evaluation: {args.episodes} unseen-task episodes per run ({args.episodes // 7} per "
        f"size 2..8; the same episodes for every run, seed {args.eval_seed}), actions sampled "
        "from the softmax as in CPV's evaluation, step limits 90/160/280.",
        "- Waypoint progress mode of the table: `latent` (no privileged information). "
        "CPV-FULL and CPV + goal guidance are the same trained CPV models (trained with the "
        "reference, as in CPV), evaluated with the reference plan and with the episode's own "
        "goal respectively (the paper's 'at test time').",
        f"- Commands: `{train_cmd}`; `{eval_cmd}`.",
    ]
    times = []
    for j in jobs:
        summary_path = root / j.name / "train_summary.json"
        if summary_path.exists():
            ts = json.loads(summary_path.read_text())
            if ts.get("samples_per_s"):  # of its last sitting: the rate, resumed or not
                times.append(args.samples / ts["samples_per_s"])
    if times:
        per_run = statistics.mean(times)
        out.append(f"- Time: at the training rates measured so far ({len(times)} runs), a "
                   f"run takes {per_run / 60:.0f} min on average ({args.jobs} side by side), "
                   f"so the {len(jobs)} training runs take about "
                   f"{per_run * len(jobs) / args.jobs / 3600:.1f} h of wall time, plus about "
                   "a minute per evaluation.")
    out += ["", "## Unseen-task success, 2-8 tasks (best / average / std over seeds)", "",
            "| model | best | average | std | seeds | paper (best / average) |",
            "|---|---|---|---|---|---|"]
    paper = {"cpv_full": "0.432 / 0.392", "cpv_goal": "0.670 / 0.647", "case": "0.689 / 0.641",
             "case_ci": "0.701 / 0.676", "case_ci_l": "0.712 / 0.687"}
    table: dict[str, tuple[float, float, float]] = {}
    for label in ("cpv_full", "cpv_goal", "case", "case_ci", "case_ci_l"):
        res = rows.get((label, "latent", 4), [])
        if not res:
            out.append(f"| {VARIANT_LABEL[label]} | - | - | - | 0 | {paper[label]} |")
            continue
        best, avg, std = mean_std([r["success"] for r in res])
        table[label] = (best, avg, std)
        out.append(f"| {VARIANT_LABEL[label]} | {best:.3f} | {avg:.3f} | {std:.3f} | "
                   f"{len(res)} | {paper[label]} |")

    out += ["", "## Success against the number of tasks (average over seeds)", "",
            "| model | " + " | ".join(str(s) for s in range(2, 9)) + " |",
            "|---|" + "---|" * 7]
    per_size_series = {}
    for label in ("cpv_full", "cpv_goal", "case_ci_l"):
        res = rows.get((label, "latent", 4), [])
        if not res:
            continue
        vals = [statistics.mean(r["per_size"][str(s)]["success"] for r in res)
                for s in range(2, 9)]
        per_size_series[VARIANT_LABEL[label]] = vals
        out.append(f"| {VARIANT_LABEL[label]} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")

    out += ["", "## Waypoint progress modes, CASE+CI+L, k = 4", "",
            "| mode | privileged | average success | seeds |", "|---|---|---|---|"]
    for progress in ("oracle", "reference", "latent"):
        res = rows.get(("case_ci_l", progress, 4), [])
        if res:
            privileged = "yes (expert length N)" if progress == "oracle" else "no"
            out.append(f"| {progress} | {privileged} | "
                       f"{statistics.mean(r['success'] for r in res):.3f} | {len(res)} |")

    out += ["", "## Lookahead k, CASE+CI+L, latent mode", "",
            "| k | average success | std | seeds |", "|---|---|---|---|"]
    k_series = []
    for k in args.ks:
        res = rows.get(("case_ci_l", "latent", k), [])
        if res:
            _, avg, std = mean_std([r["success"] for r in res])
            k_series.append((k, avg, std))
            out.append(f"| {k} | {avg:.3f} | {std:.3f} | {len(res)} |")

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

    _plots(args, per_size_series, k_series)
    out += ["", "Plots: `results_per_size.png` (success against the number of tasks), "
            "`results_k.png` (the k ablation), next to this file.", ""]
    path = ROOT / args.results
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(out))
    tmp.replace(path)
    print(f"wrote {path} ({'complete' if complete else 'incomplete'})")
    return path


def _plots(args: argparse.Namespace, per_size: dict[str, list[float]],
           k_series: list[tuple[int, float, float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = (ROOT / args.results).parent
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
        fig.savefig(folder / "results_per_size.png", dpi=120)
        plt.close(fig)
    if k_series:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ks, avg, std = zip(*k_series)
        ax.errorbar(ks, avg, yerr=std, marker="o", capsize=3)
        ax.set_xlabel("lookahead k")
        ax.set_ylabel("unseen-task success (CASE+CI+L)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(folder / "results_k.png", dpi=120)
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/paper")
    p.add_argument("--runs", default="runs/report")
    p.add_argument("--samples", type=int, default=3_000_000)
    p.add_argument("--lr-schedule", default="constant", choices=("constant", "cosine"))
    p.add_argument("--jobs", type=int, default=2, help="runs side by side (1 thread each)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--k-seeds", type=int, nargs="+", default=[0])
    p.add_argument("--ks", type=int, nargs="+", default=[1, 2, 3, 4, 6, 8])
    p.add_argument("--episodes", type=int, default=700)
    p.add_argument("--eval-seed", type=int, default=10_000)
    p.add_argument("--results", default="docs/results.md")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="start no new job after this many minutes")
    p.add_argument("--write-only", action="store_true")
    args = p.parse_args(argv)
    if not (Path(args.data) / "meta.json").exists() and not args.write_only:
        print(f"error: no dataset at {args.data} (make it with scripts/generate_data.py)",
              file=sys.stderr)
        return 2
    jobs, evals = protocol(args.seeds, args.k_seeds, args.ks)
    t0 = time.monotonic()

    def out_of_time() -> bool:
        return args.max_minutes is not None and time.monotonic() - t0 > 60 * args.max_minutes

    if not args.write_only:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        lock = threading.Lock()

        def pipeline(job: Job) -> None:
            """Train one run (resuming if interrupted), then its evaluations."""
            run_dir = Path(args.runs) / job.name
            if out_of_time():
                return
            if not finished(run_dir, args.samples):
                run([PY, "scripts/train.py", "--data", args.data, "--variant", job.variant,
                     "--k", str(job.k), "--seed", str(job.seed), "--samples", str(args.samples),
                     "--lr-schedule", args.lr_schedule, "--runs-dir", args.runs,
                     "--threads", "1", "--no-progress-bar"], env)
            for ejob, _, progress, plan in evals:
                if ejob != job or out_of_time():
                    continue
                path = eval_path(run_dir, progress, plan)
                if path.exists() and fresh(path, run_dir):
                    continue
                cmd = [PY, "scripts/evaluate.py", "--checkpoint", str(run_dir / "model.pt"),
                       "--episodes", str(args.episodes), "--seed", str(args.eval_seed),
                       "--progress", progress, "--threads", "1", "--out", str(path)]
                if plan:
                    cmd += ["--plan-source", plan]
                run(cmd, env)
            with lock:
                write_results(args, jobs, evals)

        # Independent single-threaded runs side by side use 2 cores better than one run
        # with 2 threads (measured: docs/benchmarks.md, training section).
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for future in [pool.submit(pipeline, job) for job in jobs]:
                future.result()
    write_results(args, jobs, evals)
    return 0


if __name__ == "__main__":
    sys.exit(main())

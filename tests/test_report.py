"""scripts/report.py: the protocol's jobs and evaluations, and when a run counts as done."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sim_helpers import load_script, script_status

ROOT = Path(__file__).resolve().parents[1]
report = load_script("report")


def test_protocol_counts_and_no_duplicates() -> None:
    jobs, evals = report.protocol([0, 1, 2], [0], [1, 2, 3, 4, 6, 8])
    # 4 trained variants x 3 seeds (cpv_goal is evaluated from the cpv_full runs) + 5 more k.
    assert len(jobs) == 12 + 5 and len(set(jobs)) == len(jobs)
    assert len(evals) == len(set(evals))
    labels = {label for _, label, _, _ in evals}
    assert labels == {"case", "case_ci", "case_ci_l", "cpv_full", "cpv_goal"}
    goal = [e for e in evals if e[1] == "cpv_goal"]
    assert all(job.variant == "cpv_full" and plan == "goal" for job, _, _, plan in goal)
    modes = {p for job, label, p, _ in evals if label == "case_ci_l" and job.k == 4}
    assert modes == {"oracle", "reference", "latent"}


def _fake_run(root: Path, name: str, steps: int, evals: dict[str, float]) -> None:
    """A finished run folder: a model, its summary and config, and evaluation files whose
    per-size success equals the overall one."""
    run = root / name
    run.mkdir(parents=True)
    (run / "model.pt").write_bytes(b"weights")
    (run / "train_summary.json").write_text(json.dumps({"steps": steps, "samples_per_s": 512}))
    (run / "config.json").write_text(json.dumps({"batch_size": 256, "lr": 0.001}))
    for file, success in evals.items():
        per_size = {str(s): {"success": success} for s in range(2, 9)}
        (run / file).write_text(json.dumps({"success": success, "per_size": per_size}))


def test_results_are_read_from_the_runs(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    samples, steps = 2560, 10
    for seed, base in ((0, 0.2), (1, 0.4)):
        _fake_run(runs, f"case_k4_s{seed}", steps, {"eval_latent.json": base + 0.1})
        _fake_run(runs, f"case_ci_k4_s{seed}", steps, {"eval_latent.json": base + 0.2})
        _fake_run(runs, f"case_ci_l_k4_s{seed}", steps,
                  {"eval_latent.json": base + 0.3, "eval_oracle.json": base + 0.35,
                   "eval_reference.json": base + 0.25})
        _fake_run(runs, f"cpv_full_k4_s{seed}", steps,
                  {"eval_latent_reference.json": base, "eval_latent_goal.json": base + 0.05})
    _fake_run(runs, "case_ci_l_k2_s0", steps, {"eval_latent.json": 0.9})
    _fake_run(runs, "case_ci_l_k8_s0", steps // 2, {"eval_latent.json": 0.95})  # unfinished
    stale = runs / "case_k4_s1" / "eval_latent.json"
    os.utime(stale, (1, 1))  # older than its model: not counted
    argv = ["--seeds", "0", "1", "--max-minutes", "5", "--end-minutes=9"]
    args = report.ReportConfig(
        data=str(tmp_path / "no_data"), runs=str(runs), samples=samples,
        lr_schedule="constant", jobs=2, precision="bf16", heldout_every=2000, seeds=[0, 1],
        k_seeds=[0], ks=[2, 4, 8],
        episodes=700, eval_seed=10_000, results=str(tmp_path / "docs" / "results.md"))
    jobs, evals = report.protocol(args.seeds, args.k_seeds, args.ks)
    text = report.write_results(args, jobs, evals, argv).read_text()
    assert "--precision bf16 --heldout-every 2000" in text
    # A hand-written part after the marker survives a rewrite.
    results = tmp_path / "docs" / "results.md"
    results.write_text(text + "\n" + report.KEEP_MARKER + "\n## By hand\n\nkept\n")
    again = report.write_results(args, jobs, evals, argv).read_text()
    assert again.startswith(text) and again.endswith(report.KEEP_MARKER + "\n## By hand\n\nkept\n")

    def row(prefix: str) -> str:
        return next(line for line in text.splitlines() if line.startswith(prefix))

    assert "Incomplete: 9/10 training runs and 14/16 evaluations" in text
    assert row("| CASE |") == "| CASE | 0.300 | 0.300 | 0.000 | 1 | 0.689 / 0.641 |"
    assert row("| CASE+CI |").startswith("| CASE+CI | 0.600 | 0.500 | 0.141 | 2 |")
    assert row("| CASE+CI+L |").startswith("| CASE+CI+L | 0.700 | 0.600 | 0.141 | 2 |")
    assert row("| CPV-FULL |").startswith("| CPV-FULL | 0.400 | 0.300 | 0.141 | 2 |")
    assert row("| CPV + goal guidance |").startswith("| CPV + goal guidance | 0.450 | 0.350 |")
    assert row("| oracle |") == "| oracle | yes (expert length N) | 0.750 | 0.650 | 0.141 | 2 |"
    # The k ablation uses the k seeds only (seed 0's k = 4 run, not both seeds), and skips
    # the unfinished k = 8 run.
    assert row("| 2 |") == "| 2 | 0.900 | 0.000 | 1 |"
    assert row("| 4 |") == "| 4 | 0.500 | 0.000 | 1 |"
    assert not any(line.startswith("| 8 |") for line in text.splitlines())
    assert "CASE+CI+L at least 0.20 above CPV-FULL: measured 0.300: **met**" in text
    assert "CASE+CI+L average success >= 0.85: measured 0.600: **NOT met**" in text
    assert "batch 256, Adam 0.001" in text
    assert "Made by `python scripts/report.py --seeds 0 1`" in text  # pacing flags left out
    import matplotlib.image

    plot = matplotlib.image.imread(tmp_path / "docs" / "results_per_size.png")
    assert plot.shape[:2] == (420, 600)  # 5 x 3.5 inches at 120 dpi
    assert plot[..., :3].std() > 0.05  # lines and text, not a blank image


def test_counts_below_one_are_refused_before_any_job() -> None:
    for name in ("samples", "jobs", "episodes", "heldout_states"):
        with pytest.raises(ValueError, match=f"{name} must be >= 1, got 0"):
            report.ReportConfig(**{name: 0})
    with pytest.raises(ValueError, match="heldout_states must be at most 131072, got 200000"):
        report.ReportConfig(heldout_states=200_000)


def test_the_cited_report_command_lines_parse() -> None:
    """The flags the docs cite (argparse's of before tyro) give the same protocol; a bad
    value is refused, naming the flag, with exit status 2."""
    cfg = report.tyro.cli(report.ReportConfig, args=[
        "--data", "data/paper", "--samples", "1000000", "--lr-schedule", "cosine",
        "--precision", "bf16", "--heldout-every", "500", "--seeds", "0", "1",
        "--k-seeds", "0", "--ks", "2", "4", "--episodes", "140", "--eval-seed", "7",
        "--max-minutes", "60", "--write-only", "--jobs", "1"])
    assert cfg == report.ReportConfig(samples=1_000_000, lr_schedule="cosine",
                                      precision="bf16", heldout_every=500, seeds=[0, 1],
                                      k_seeds=[0], ks=[2, 4], episodes=140, eval_seed=7,
                                      max_minutes=60.0, write_only=True, jobs=1)
    assert report.ReportConfig().eval_seed == 10_000 and not report.ReportConfig().write_only
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"),
                           "--precision", "fp16"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--precision" in proc.stderr, proc.stderr


def _tiny_protocol(tmp_path: Path, *more: str) -> tuple[list[str], Path, Path, Path]:
    """The command line of a tiny protocol (4 runs of one step, 7 evaluations of 7
    episodes) with --keep; (argv, runs, kept, results)."""
    from sim_helpers import tiny_data

    data = tiny_data(tmp_path / "tiny", n_train=40, chunk_pairs=20)
    runs, keep = tmp_path / "runs", tmp_path / "kept"
    results = tmp_path / "docs" / "results_9m.md"
    argv = ["--data", str(data), "--runs", str(runs), "--keep", str(keep), "--samples", "256",
            "--seeds", "0", "--k-seeds", "0", "--ks", "4", "--episodes", "7",
            "--heldout-every", "0", "--heldout-states", "64", "--results", str(results),
            *more]
    return argv, runs, keep, results


def _in_this_process(cmd: list[str], root: Path, env: dict[str, str] | None = None) -> None:
    """run_jobs.run_script's contract (a failure raises CalledProcessError) without a process
    per command; a test that uses this runs one job at a time (--jobs 1)."""
    assert cmd[0] == report.PY and cmd[1].startswith("scripts/"), cmd
    code = script_status(Path(cmd[1]).stem, cmd[2:])
    if code:
        raise subprocess.CalledProcessError(code, cmd)


def test_a_protocol_kept_in_a_folder_goes_on_without_its_run_folders(
        tmp_path: Path, monkeypatch) -> None:
    """--keep: every run whose evaluations are done is kept there without its weights; in a
    later session whose runs/ folder is gone, the kept runs count as done (nothing is
    trained or evaluated again) and the report is made from them alone, the same as from
    the run folders; a kept folder of another protocol is refused, naming the difference.
    Its commands run in this process (a torch import per command made it the suite's
    slowest test); the refusal at the end is the real script's, and tests/test_sweep.py runs
    run_jobs' pool of real subprocesses."""
    import shutil
    from dataclasses import replace

    monkeypatch.setattr(report, "run_script", _in_this_process)
    argv, runs, keep, results = _tiny_protocol(tmp_path, "--jobs", "1")
    assert report.main(argv) == 0
    jobs, evals = report.protocol([0], [0], [4])
    for job in jobs:
        kept = sorted(p.name for p in (keep / job.name).iterdir())
        wanted = sorted(report.eval_path(keep, p, plan).name
                        for j, _, p, plan in evals if j == job)
        assert kept == sorted(["kept.json", "config.json", "train_summary.json",
                               report.ALIGNMENT, *wanted])
        record = json.loads((keep / job.name / "kept.json").read_text())
        assert record["scalars"]["train/accuracy"], job  # the figure "Every run" shows
        assert record["protocol"]["samples"] == 256 and record["protocol"]["episodes"] == 7
    first = results.read_text()
    assert "All runs finished." in first
    assert "Plots: `results_9m_per_size.png`" in first  # named after the report
    assert (results.parent / "results_9m_per_size.png").exists()
    row = next(line for line in first.splitlines() if line.startswith("| `case_k4_s0` |"))
    assert row.split("|")[4].strip() != "-", row  # the training accuracy, from the record
    # The held-out section: each variant's alignment figures, CPV's plan-source ones.
    cpv = next(line for line in first.splitlines()
               if line.startswith("| CPV-FULL | ") and line.count("|") == 9)
    cells = [c.strip() for c in cpv.split("|")[1:-1]]
    # (no held-out accuracy: the tiny protocol has --heldout-every 0)
    assert cells[1:3] == ["-", "0"] and cells[-1] == "1", cpv
    assert all(c != "-" for c in cells[3:]), cpv
    case = next(line for line in first.splitlines()
                if line.startswith("| CASE | ") and line.count("|") == 9)
    assert case.split("|")[6].strip() == "-", case  # no plan source to swap
    # The same report from the run folders themselves (not kept).
    args = report.tyro.cli(report.ReportConfig, args=argv)
    from_runs = report.write_results(replace(args, keep=None, results=str(
        tmp_path / "docs" / "from_runs.md")), jobs, evals, argv).read_text()

    def body(text: str) -> list[str]:
        return [line for line in text.splitlines()
                if not line.startswith(("Made by", "Plots:"))]

    assert body(from_runs) == body(first)

    def forget_alignment(job: object) -> None:
        """As a run kept before alignment.json existed."""
        (keep / job.name / report.ALIGNMENT).unlink()
        (runs / job.name / report.ALIGNMENT).unlink(missing_ok=True)
        record = json.loads((keep / job.name / "kept.json").read_text())
        record["evaluations"].remove(report.ALIGNMENT)
        (keep / job.name / "kept.json").write_text(json.dumps(record))

    # A run kept without its alignment, its weights still in runs/, gets it made, without
    # being trained or evaluated again.
    forget_alignment(jobs[0])
    untouched = {p.name: p.stat().st_mtime for p in (runs / jobs[0].name).iterdir()}
    assert report.main(argv) == 0
    assert (keep / jobs[0].name / report.ALIGNMENT).exists()
    assert report.ALIGNMENT in json.loads((keep / jobs[0].name / "kept.json").read_text())[
        "evaluations"]
    assert all((runs / jobs[0].name / name).stat().st_mtime == t
               for name, t in untouched.items())
    assert results.read_text() == first
    shutil.rmtree(runs)  # the next session: runs/ is gone, the kept folder is committed
    results.unlink()
    assert report.main(argv) == 0
    assert not runs.exists()  # nothing was trained or evaluated again
    assert results.read_text() == first
    # Without its weights, a run kept without its alignment stays as it is.
    forget_alignment(jobs[0])
    assert report.main(argv) == 0
    assert not runs.exists() and not (keep / jobs[0].name / report.ALIGNMENT).exists()
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"), *argv,
                           "--episodes", "5"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "kept under another protocol: episodes 7 there, 5 here" \
        in proc.stderr, proc.stderr
    assert not runs.exists()
    # A run kept before the record had heldout_states was made with train.py's default.
    record_path = keep / jobs[0].name / "kept.json"
    record = json.loads(record_path.read_text())
    assert record["protocol"].pop("heldout_states") == 64
    record_path.write_text(json.dumps(record))
    args = report.tyro.cli(report.ReportConfig, args=argv)
    with pytest.raises(ValueError, match="heldout_states 4096 there, 64 here"):
        report.check_kept(args, jobs[:1])
    report.check_kept(replace(args, heldout_states=4096), jobs[:1])  # the default: counts


def test_a_run_started_before_the_deadline_is_evaluated_and_kept_after_it(
        tmp_path: Path, monkeypatch) -> None:
    """The deadline only stops new runs from starting: a run that ends training after it
    is still evaluated and kept (else, with runs/ gone, its hours would be lost)."""

    class PassesAfterTheFirstCheck:
        def __init__(self, minutes: float | None, end_minutes: float | None) -> None:
            self.calls = 0

        def allows(self, expected_minutes: float | None = None) -> bool:
            self.calls += 1
            return self.calls == 1

    monkeypatch.setattr(report, "Deadline", PassesAfterTheFirstCheck)
    # A failing alignment does not keep the run from being kept (without it).
    real_run_script = _in_this_process

    def alignment_fails(cmd: list[str], *rest: object) -> None:
        if "scripts/plan_alignment.py" in cmd:
            raise subprocess.CalledProcessError(1, cmd)
        real_run_script(cmd, *rest)

    monkeypatch.setattr(report, "run_script", alignment_fails)
    argv, runs, keep, _ = _tiny_protocol(tmp_path, "--jobs", "1", "--max-minutes", "1")
    assert report.main(argv) == 0
    assert (keep / "case_k4_s0" / "kept.json").exists()
    assert (keep / "case_k4_s0" / "eval_latent.json").exists()
    assert not (keep / "case_k4_s0" / report.ALIGNMENT).exists()
    assert not (runs / "case_ci_k4_s0").exists()  # started after the deadline: not at all


def test_a_run_that_does_not_fit_gets_a_head_start_and_is_finished_in_the_next_sitting(
        tmp_path: Path, monkeypatch) -> None:
    """--head-start: runs the deadline does not allow (here all four: no variant timed,
    --max-minutes passed) are trained up to the end (train.py --stop-after-minutes: the
    minutes left less the slack); one that reaches its budget is then evaluated and kept in
    the same sitting if that fits (here three), else (CASE+CI, made not to fit) the next
    sitting evaluates and keeps it without training it again. The command the report cites
    leaves the pacing flags out, so it runs."""
    more = ["--jobs", "1", "--max-minutes", "0", "--end-minutes", "30", "--head-start"]
    argv, runs, keep, results = _tiny_protocol(tmp_path, *more)
    seen: list[list[str]] = []
    real_run_script, real_expected = _in_this_process, report.expected_minutes
    real_deadline = report.Deadline

    def spy(cmd: list[str], *rest: object) -> None:
        seen.append(cmd)
        real_run_script(cmd, *rest)

    def case_ci_does_not_fit(args, jobs, evals, job):  # noqa: ANN001, ANN202
        trained = report.finished(Path(args.runs) / job.name, args.samples)
        return 1e3 if job.variant == "case_ci" and trained else real_expected(
            args, jobs, evals, job)

    class HalfAMinuteIn(report.Deadline):
        """A clock stopped half a minute in: the head starts' minutes do not depend on how
        fast this machine trains the tiny runs (under load they took minutes in all)."""

        def elapsed_minutes(self) -> float:
            return 0.5

    monkeypatch.setattr(report, "run_script", spy)
    monkeypatch.setattr(report, "expected_minutes", case_ci_does_not_fit)
    monkeypatch.setattr(report, "Deadline", HalfAMinuteIn)
    assert report.main(argv) == 0
    trained = [c for c in seen if "scripts/train.py" in c]
    assert [c[c.index("--variant") + 1] for c in trained] == [
        "case", "case_ci", "case_ci_l", "cpv_full"]
    for cmd in trained:
        minutes = float(cmd[cmd.index("--stop-after-minutes") + 1])
        assert minutes == pytest.approx(30 - 0.5 - report.HEAD_START_SLACK)
    assert sum("scripts/evaluate.py" in c for c in seen) == 6  # all but CASE+CI's one
    assert sorted(p.name for p in keep.iterdir()) == [
        "case_ci_l_k4_s0", "case_k4_s0", "cpv_full_k4_s0"]
    assert (runs / "case_ci_k4_s0" / "model.pt").exists()
    text = results.read_text()
    assert "Incomplete: 3/4 training runs" in text
    cited = text.split("Made by `", 1)[1].split("`", 1)[0]
    assert "--head-start" not in cited and "--max-minutes" not in cited, cited
    seen.clear()
    monkeypatch.setattr(report, "expected_minutes", real_expected)
    monkeypatch.setattr(report, "Deadline", real_deadline)  # the next sitting's real clock
    assert report.main(cited.split()[2:]) == 0  # the next sitting, by the cited command
    assert not any("scripts/train.py" in c for c in seen)
    assert [c[c.index("--out") + 1] for c in seen if "scripts/evaluate.py" in c] == [
        str(runs / "case_ci_k4_s0" / "eval_latent.json")]
    assert "All runs finished." in results.read_text()
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"),
                           "--head-start"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--head-start needs --end-minutes" in proc.stderr, \
        proc.stderr


def test_a_run_starts_only_if_its_measured_time_fits_before_the_end(tmp_path: Path) -> None:
    """--end-minutes: a run whose variant has been timed in this batch is expected to take
    that run's time (with a margin, and its evaluations); a done run takes nothing; a
    variant not timed yet is not known (the deadline of --max-minutes decides)."""
    runs = tmp_path / "runs"
    _fake_run(runs, "case_k4_s0", 10, {"eval_latent.json": 0.5})  # 2560 samples at 512/s
    args = report.ReportConfig(data=str(tmp_path / "no_data"), runs=str(runs), samples=2560,
                               seeds=[0, 1], k_seeds=[0], ks=[4])
    jobs, evals = report.protocol(args.seeds, args.k_seeds, args.ks)
    job = {j.name: j for j in jobs}
    import torch

    assert report.run_minutes(args, jobs) == {"case": [5 / 60]}

    def expected(name: str) -> float | None:
        return report.expected_minutes(args, jobs, evals, job[name])

    assert expected("case_k4_s0") == 0.0
    assert expected("case_k4_s1") == report.TIME_MARGIN * 5 / 60 + report.EVALUATION_MINUTES
    assert expected("case_ci_k4_s1") is None
    # A run trained to the budget whose evaluation is stale: only that evaluation is left.
    os.utime(runs / "case_k4_s0" / "eval_latent.json", (1, 1))
    assert expected("case_k4_s0") == report.EVALUATION_MINUTES
    # A run trained part of the way: the steps it has left; a CPV run trained to the budget
    # with nothing evaluated: its two evaluations, though no CPV run was timed.
    (runs / "case_k4_s1").mkdir()
    torch.save({"step": 4}, runs / "case_k4_s1" / "checkpoint.pt")
    assert expected("case_k4_s1") == pytest.approx(
        report.TIME_MARGIN * 5 / 60 * 6 / 10 + report.EVALUATION_MINUTES)
    _fake_run(runs, "cpv_full_k4_s1", 10, {})
    assert expected("cpv_full_k4_s1") == 2 * report.EVALUATION_MINUTES
    # --end-minutes needs --max-minutes at most it.
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"),
                           "--end-minutes", "30", "--max-minutes", "40"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "--end-minutes 30.0 needs --max-minutes at most it" in \
        proc.stderr, proc.stderr


def test_write_only_with_no_run_found_leaves_the_report(tmp_path: Path, capsys) -> None:
    results = tmp_path / "results.md"
    results.write_text("the report\n")
    for where in (["--keep", str(tmp_path / "no_such_folder")],
                  ["--runs", str(tmp_path / "no_runs")]):
        assert report.main(["--write-only", "--results", str(results), *where]) == 2
        err = capsys.readouterr().err
        assert "none of the protocol's 17 runs is trained" in err and where[1] in err, err
        assert results.read_text() == "the report\n"
    _fake_run(tmp_path / "runs", "case_k4_s0", 10, {"eval_latent.json": 0.5})
    assert report.main(["--write-only", "--results", str(results), "--runs",
                        str(tmp_path / "runs"), "--samples", "2560"]) == 0
    assert "Incomplete: 1/17 training runs" in results.read_text()

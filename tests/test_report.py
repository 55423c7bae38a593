"""scripts/report.py: the protocol's jobs and evaluations, and when a run counts as done."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("report", ROOT / "scripts" / "report.py")
report = importlib.util.module_from_spec(spec)
sys.modules["report"] = report  # its dataclasses look their module up there
spec.loader.exec_module(report)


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


def test_a_run_is_finished_only_at_the_budget_and_evaluations_go_stale(tmp_path: Path) -> None:
    run = tmp_path / "case_k4_s0"
    run.mkdir()
    assert not report.finished(run, 512)
    (run / "model.pt").write_bytes(b"weights")
    (run / "train_summary.json").write_text(json.dumps({"steps": 2}))
    assert report.finished(run, 512) and not report.finished(run, 1024)
    evaluation = run / "eval_latent.json"
    evaluation.write_text("{}")
    os.utime(evaluation, (1, 1))  # older than the model: redone
    assert not report.fresh(evaluation, run)
    os.utime(evaluation, None)
    assert report.fresh(evaluation, run)

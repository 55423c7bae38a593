"""The scripts' command lines, made from their config dataclasses by tyro, keep every flag
their hand-written argparse command lines had (docs, READMEs and notes cite them)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The flags of each script's argparse command line at commit 3224aba (before tyro).
ARGPARSE_FLAGS = {
    "train": "--data --variant --k --seed --samples --batch-size --lr --lr-schedule "
             "--embed-dim --channels --steps-per-pair --precision --name --runs-dir "
             "--checkpoint-every --log-every --heldout-every --heldout-states "
             "--snapshot-every --threads --progress-bar --no-progress-bar",
    "evaluate": "--batch --checkpoint --episodes --expert-replay --greedy --k --lookahead "
                "--mask-noop --out --plan-source --progress --reference --seed --sizes "
                "--split --test-fraction --threads",
    "diagnose": "--checkpoint --episodes --progress --seed --threads",
    "success_curve": "--episodes --known --plot --seed --threads",
    "report": "--data --episodes --eval-seed --heldout-every --jobs --k-seeds --ks "
              "--lr-schedule --max-minutes --precision --results --runs --samples --seeds "
              "--write-only",
    "generate_data": "--chunk-pairs --n-test --n-train --out --seed --sizes --test-fraction "
                     "--workers",
}


@pytest.mark.parametrize("script", sorted(ARGPARSE_FLAGS))
def test_every_flag_of_before_is_still_a_flag(script: str) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{script}.py"), "--help"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # Options as the help lists them: at the start of a line of the table ("│ --k INT").
    listed = set(re.findall(r"^\W*(--[a-z][a-z0-9-]*)", proc.stdout, flags=re.M))
    listed |= set(re.findall(r"^\W*--[a-z][a-z0-9-]*, (--[a-z][a-z0-9-]*)", proc.stdout,
                             flags=re.M))
    missing = set(ARGPARSE_FLAGS[script].split()) - listed
    assert not missing, (script, sorted(missing), proc.stdout)

"""The analysis scripts refuse a thread count torch cannot take (they set it before
anything else), naming the flag, instead of torch's traceback."""

from __future__ import annotations

import pytest
from sim_helpers import load_script

CASES = [
    ("success_curve", ["runs/none"], "error: --threads must be >= 1, got 0"),
    ("diagnose", ["--checkpoint", "none.pt"], "error: --threads must be >= 1, got 0"),
    ("plan_alignment", ["--checkpoint", "none.pt"], "error: --threads must be >= 1, got 0"),
    ("heldout_errors", ["--checkpoint", "none.pt"], "error: --threads and --states must be"),
    ("heldout_breakdown", ["--checkpoints", "none.pt"], "error: give one checkpoint or more, "
     "and --threads and --states >= 1"),
]


@pytest.mark.parametrize("script,args,message", CASES, ids=[c[0] for c in CASES])
def test_a_thread_count_below_one_is_refused(script: str, args: list[str], message: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert load_script(script).main([*args, "--threads", "0"]) == 2
    assert message in capsys.readouterr().err

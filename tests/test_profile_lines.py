"""bench/profile_ros_step.py reads the nodes' streamed step profiles (CRAFT_ROS_PROFILE): a
node killed mid-write leaves a half-written last line, which is left out; a bad line
before the last one is an error naming the file and line."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def load_bench(name: str):
    sys.path.insert(0, str(BENCH))  # the benches import their siblings
    try:
        spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


def test_a_cut_last_line_is_left_out_and_a_bad_inner_line_refused(tmp_path: Path,
                                                                  capsys) -> None:
    profile = load_bench("profile_ros_step")
    records = [{"e": 1, "t": t, "pub": 10 + t} for t in range(3)]
    path = tmp_path / "sim_node.123.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + '{"e": 1, "t"')
    got = profile.read_lines(tmp_path, "sim_node")
    assert got == {(1, t): r for t, r in enumerate(records)}
    assert "its last line is cut short" in capsys.readouterr().err
    path.write_text(json.dumps(records[0]) + "\nnot json\n" + json.dumps(records[1]) + "\n")
    with pytest.raises(ValueError, match=r"sim_node\.123\.jsonl, line 2: not a JSON record"):
        profile.read_lines(tmp_path, "sim_node")

"""craft_sim.files: a write is all or nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from craft_sim.files import atomic_path, atomic_write_json, why_unwritable


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "out.json"
    atomic_write_json(target, {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed mid-write")
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_the_temporary_keeps_the_extension_and_the_file_is_readable_by_others(
        tmp_path: Path) -> None:
    target = tmp_path / "sub" / "frames.npz"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == target.parent
        tmp.write_bytes(b"x")
    assert target.read_bytes() == b"x"
    assert target.stat().st_mode & 0o044  # not mkstemp's private 0600


def test_why_unwritable_names_the_file_it_could_not_write_and_leaves_nothing(
        tmp_path: Path) -> None:
    (tmp_path / "a_file").write_text("x")
    for bad, why in ((tmp_path / "a_file" / "sub" / "out.json",
                      f"{tmp_path / 'a_file'} is a file, not a folder"),
                     (tmp_path, "it is a folder"), (Path("/proc/x/out.json"),
                                                    "No such file or directory")):
        assert why_unwritable(bad) == f"{bad}: cannot write it: {why}"
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    assert why_unwritable(tmp_path / "link" / "out.json") == \
        f"{tmp_path / 'link' / 'out.json'}: cannot write it: {tmp_path / 'link'} is a broken link"
    for good in (tmp_path / "new" / "deeper" / "out.json", tmp_path / "a_file"):
        assert why_unwritable(good) is None
    assert why_unwritable(None) is None
    # nothing left: not the folders it made to try, nor its temporary
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "link"]

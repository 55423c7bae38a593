"""How every bench hands its figures on: the JSON report on stdout (its human-readable
tables go to stderr) and, with --out, to that file, written atomically (a crash mid-write
leaves the previous file whole)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "craft_sim"))
from craft_sim.files import atomic_write_bytes  # noqa: E402


def emit(report: dict[str, Any], out: str | Path | None) -> None:
    text = json.dumps(report, indent=2)
    print(text)
    if out:
        atomic_write_bytes(Path(out), (text + "\n").encode())


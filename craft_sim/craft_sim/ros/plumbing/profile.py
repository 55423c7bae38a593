"""Per-step timestamps of a node, for ``bench/profile_ros_step.py`` (off unless asked for).

With ``CRAFT_ROS_PROFILE=DIR`` in its environment, a node writes one JSON line per step to
``DIR/<node>.<pid>.jsonl``: the episode, the step and ``time.time_ns()`` at the points of
its callback that the profile tells apart (every process reads the same system clock, so
the lines of two nodes and the messages' header stamps can be subtracted). Without it,
``record`` does nothing and costs one attribute test.
"""

from __future__ import annotations

import atexit
import json
import os
from pathlib import Path
from typing import IO, Any

ENV = "CRAFT_ROS_PROFILE"


class StepProfile:
    def __init__(self, node_name: str) -> None:
        self.file: IO[str] | None = None
        folder = os.environ.get(ENV)
        if folder:
            path = Path(folder) / f"{node_name}.{os.getpid()}.jsonl"
            path.parent.mkdir(parents=True, exist_ok=True)
            self.file = path.open("w", buffering=1 << 16)
            atexit.register(self.close)

    @property
    def on(self) -> bool:
        return self.file is not None

    def record(self, **fields: Any) -> None:
        if self.file is not None:
            self.file.write(json.dumps(fields) + "\n")

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None

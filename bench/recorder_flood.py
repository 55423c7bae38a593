"""The bag recorder under a flood from another process (issue 10, defects 5 and 6): its
resident memory (RSS, from /proc) and the bags on disk, before and after.

A ``ros2 run craft_sim bag_recorder`` process records into a temporary folder; this
process (another DDS participant) publishes, well-formed:

- ``--big N`` Observations of ``--mb`` MB each (an image of that size) on
  ``craft/observation``, of an episode whose goal never comes, in ``--rounds`` rounds with
  ``--pause`` s between them (RSS after each round: it grows without bound, or not);
- ``--goals N`` EpisodeGoals of new episode ids (bags opened on disk, or not).

    source scripts/ros_env.sh
    python bench/recorder_flood.py [--big 100] [--mb 10] [--rounds 3] [--goals 2000]

A JSON report on stdout: RSS in MB at each point, the bags on disk, the recorder's counters
(its /diagnostics) and its exit status.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ros_procs import own_domain_id


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--big", type=int, default=100, help="big messages per round")
    p.add_argument("--mb", type=float, default=10.0, help="size of one big message, MB")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--pause", type=float, default=8.0, help="s after each round")
    p.add_argument("--goals", type=int, default=2000, help="forged goals (new ids)")
    args = p.parse_args()
    own_domain_id()

    import rclpy
    from case_msgs.msg import EpisodeGoal, Observation
    from diagnostic_msgs.msg import DiagnosticArray

    from craft_sim.ros import system
    from craft_sim.ros.plumbing import convert
    from craft_sim.ros.plumbing.interface import DEFAULT, DIAGNOSTICS, LATCHED

    tmp = Path(tempfile.mkdtemp(prefix="recorder_flood_"))
    rec = system.node("bag_recorder", out_dir=str(tmp / "bags")).start(tmp)
    rclpy.init()
    node = rclpy.create_node("flood")
    health: list = []
    node.create_subscription(DiagnosticArray, DIAGNOSTICS, health.append, DEFAULT)
    obs_pub = node.create_publisher(Observation, "craft/observation", DEFAULT)
    goal_pub = node.create_publisher(EpisodeGoal, "craft/episode_goal", LATCHED)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)

    report: dict = {"rss_mb": {}}
    try:
        end = time.monotonic() + 30
        while obs_pub.get_subscription_count() < 1 or goal_pub.get_subscription_count() < 1:
            assert time.monotonic() < end, "the recorder did not come up"
            spin(0.1)
        spin(1.0)
        def rss_mb() -> float:
            return round(rec.rss_kib() / 1024, 1)

        report["rss_mb"]["start"] = rss_mb()
        side = int(np.sqrt(args.mb * 1e6 / 3))
        big = convert.observation_msg(10**6, 0, np.zeros((33, 30, 3), np.uint8))
        big.image.height, big.image.width, big.image.step = side, side, 3 * side
        big.image.data = bytes(side * side * 3)
        report["big_message_bytes"] = side * side * 3
        for r in range(args.rounds):
            for _ in range(args.big):
                obs_pub.publish(big)
                spin(0.01)
            report["rss_mb"][f"round {r + 1}"] = rss_mb()
            spin(args.pause)
            report["rss_mb"][f"round {r + 1} + {args.pause:g} s"] = rss_mb()
        image = np.zeros((33, 30, 3), np.uint8)
        for i in range(args.goals):
            goal_pub.publish(convert.goal_msg(20_000 + i, ("EatBread",), image, 3,
                                              node.get_clock().now().to_msg()))
            if i % 50 == 0:
                spin(0.01)
        spin(3.0)
        report["rss_mb"]["after the goals"] = rss_mb()
        bags = tmp / "bags"
        report["bags_on_disk"] = len(list(bags.iterdir())) if bags.is_dir() else 0
        spin(1.2)  # the next health message
        report["counters"] = next(({kv.key: kv.value for kv in st.values}
                                   for a in reversed(health) for st in a.status
                                   if st.name == "bag_recorder: bags"), {})
    finally:
        report["recorder_exit"] = rec.stop()
        report["bags_on_disk_after_stop"] = len(list((tmp / "bags").iterdir()))
        node.destroy_node()
        rclpy.try_shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Recorded bags -> training data (chunks + meta.json, read by craft_sim.data.dataset.PairData).

    python scripts/bag_to_dataset.py runs/bags --out data/from_bags
    python scripts/bag_to_dataset.py runs/bags/episode_000001 runs/bags/episode_000002 \\
        --out data/x --pairing reference

Each argument is a bag folder (or .mcap / .db3 file) or a folder of bags (``.partial``
folders, bags that were never finished, are left out). The frames are decoded from the
recorded Observation images back into cell codes (exact; a bad image is reported), the
actions aligned by step and checked against the frames. Successful episodes with equal task
multisets are paired (U, R) in recording order; an odd one out is left unpaired, not
written, and listed in ``<out>/bags.json`` with every skipped episode and why.
``--pairing reference`` pairs each episode with the reference trajectory its policy used.
What cannot be read does not stop the rest: a bag that cannot be opened or read is skipped,
a message that does not deserialize (e.g. truncated) is left out (its episode then misses
it and is skipped with the reason); each is printed ("unreadable bag: ..." / "unreadable
message: ...") and listed in ``bags.json`` under ``unreadable``.
Runs without ROS (the rosbags library reads the bags). See docs/ros.md, "Bags".

Exit status: 0 every bag was read (episodes that are not demonstrations are skipped and
listed, which is no error); 3 the dataset was written, but a bag or a message could not be
read and was skipped; 1 nothing was written (no bags, no pairs); 2 bad arguments.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from craft_sim.data.bag_dataset import PAIRINGS, convert_bags

EXIT_UNREADABLE = 3  # written, but something could not be read and was skipped


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bags", nargs="+", type=Path, help="bag folders, bag files or folders "
                                                      "of bags")
    p.add_argument("--out", type=Path, required=True, help="the dataset folder to write")
    p.add_argument("--pairing", choices=PAIRINGS, default="episodes",
                   help="episodes: pair episodes with equal task multisets (default); "
                        "reference: pair each episode with its recorded reference")
    p.add_argument("--test-fraction", type=float, default=0.2,
                   help="the unseen-task split of craft_sim.oneshot.split (default 0.2)")
    p.add_argument("--chunk-pairs", type=int, default=1000, help="pairs per chunk file")
    p.add_argument("--namespace", default="/", help="the topics' namespace (default /)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a dataset already in --out")
    args = p.parse_args(argv)
    if not 0.0 <= args.test_fraction < 1.0:
        p.error(f"--test-fraction must be in [0, 1), got {args.test_fraction}")
    if args.chunk_pairs < 1:
        p.error(f"--chunk-pairs must be >= 1, got {args.chunk_pairs}")
    if (args.out / "meta.json").exists() and not args.overwrite:
        p.error(f"{args.out} already holds a dataset (meta.json); pass --overwrite")
    t0 = time.perf_counter()
    try:
        meta, report = convert_bags(args.bags, args.out, args.pairing, args.test_fraction,
                                    args.chunk_pairs, args.namespace)
    except (ValueError, FileNotFoundError) as e:
        print(f"bag_to_dataset: {e}", file=sys.stderr)
        return 1
    for row in report["episodes"]:
        if row["used"] in ("skipped", "unpaired"):
            print(f"{row['used']}: {row['bag']} episode {row['episode_id']} "
                  f"{row['tasks']}" + (f": {row['problem']}" if "problem" in row else ""))
    for u in report["unreadable"]:
        print(f"unreadable {u['skipped']}: {u['problem']}", file=sys.stderr)
    n = {split: sum(c.values()) for split, c in meta.counts.items()}
    print(f"{report['n_pairs']} pairs (train {n.get('train', 0)}, test {n.get('test', 0)}) "
          f"from {len(report['episodes'])} episodes; {report['n_unpaired']} unpaired, "
          f"{report['n_skipped']} skipped, {report['n_unreadable']} unreadable; {args.out} in "
          f"{time.perf_counter() - t0:.2f} s")
    if report["n_unreadable"]:
        print(f"bag_to_dataset: {report['n_unreadable']} unreadable bag(s) or message(s) "
              f"skipped (exit status {EXIT_UNREADABLE})", file=sys.stderr)
        return EXIT_UNREADABLE
    return 0


if __name__ == "__main__":
    sys.exit(main())

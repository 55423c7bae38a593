"""Recorded bags -> the paired training-data format (chunks + meta.json, read by PairData).

A bag recorded by ``bag_recorder`` (one episode, or a whole run) holds, per episode, the
``episode_goal`` (task list), the ``observation`` of every step (images U_0..U_N) and the
``action`` answering each, and the ``episode_result``. ``read_episodes`` turns them into
``Episode`` records: the frames are decoded from the images back into cell codes
(craft_sim.world.decode, exact), the actions are aligned by step, and every action is
checked to lead from its frame to the next one (a World stepped from the decoded frame), so
a bag whose frames and actions do not fit together is reported, not converted.

Pairing (``pair_episodes``): training data are pairs (U, R) of two expert solutions of the
same task multiset in different maps. Only episodes that ended in success are
demonstrations; they are grouped by task multiset and paired in recording order (first
with second, third with fourth, ...). An episode left over in a group (an odd count) is
**not** written: it is listed as unpaired in the report (``bags.json``), and a later
conversion that includes more bags can pair it. With ``pairing="reference"`` every
successful episode is paired with the reference trajectory the policy used in it (the
recorded ``reference_trajectory``: the same multiset in another map), so nothing is left
over.

Each pair goes to the split of its multiset (craft_sim.oneshot.split, ``test_fraction``), so
PairData's check that no test multiset is read as training data holds.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .bags import BagReadError, find_bags, read_bag
from .image_msg import image_array
from ..files import atomic_write_json
from .dataset import (FORMAT_VERSION, Meta, _pack, chunk_name, code_version, meta_dict,
                      write_chunk)
from ..world.decode import decode_frames, frame_world
from ..oneshot.demos import Demo
from ..world.render import OBS_SHAPE, hunger_byte
from ..oneshot.split import TEST, TRAIN, split_of, test_multisets
from ..world.tasks import SKILLS, parse_tasks

PAIRINGS = ("episodes", "reference")


@dataclass
class Episode:
    bag: str
    episode_id: int
    tasks: tuple[str, ...]
    reason: str  # the result's reason ("" when no result was recorded)
    steps: int
    demo: Demo | None = None  # the decoded frames and actions (None: not usable)
    reference: Demo | None = None  # the recorded reference trajectory, decoded
    problem: str = ""  # why it is not usable

    @property
    def usable(self) -> bool:
        return self.demo is not None and not self.problem


def _image(msg: Any, what: str) -> np.ndarray:
    """A rosbags sensor_msgs/Image as a 33x30x3 array (ValueError on anything else)."""
    return image_array(msg, OBS_SHAPE[:2], what)


def check_actions(frames: dict[str, np.ndarray], actions: np.ndarray) -> str:
    """'' if each action leads from its frame to the next one, else what does not fit."""
    from ..oneshot.demos import cell_codes

    for t, a in enumerate(actions.tolist()):
        w = frame_world(frames["codes"][t], frames["agent"][t], frames["holding"][t],
                        frames["hunger"][t])
        w.step(int(a))
        ok = (np.array_equal(cell_codes(w), frames["codes"][t + 1])
              and w.agent == frames["agent"][t + 1] and w.holding + 1 == frames["holding"][t + 1]
              and hunger_byte(w.hunger) == frames["hunger"][t + 1])
        if not ok:
            return f"action {a} at step {t} does not lead from frame {t} to frame {t + 1}"
    return ""


def _demo(tasks: tuple[str, ...], images: np.ndarray, actions: np.ndarray) -> Demo:
    frames = decode_frames(images)
    problem = check_actions(frames, actions)
    if problem:
        raise ValueError(problem)
    return Demo(tasks, frames["codes"], frames["agent"], frames["holding"], frames["hunger"],
                actions.astype(np.uint8))


@dataclass
class _Collect:
    goal: Any = None
    goal_time: int = 0
    result: Any = None
    obs: dict[int, np.ndarray] = field(default_factory=dict)
    done: dict[int, bool] = field(default_factory=dict)
    actions: dict[int, int] = field(default_factory=dict)
    conflicts: list[str] = field(default_factory=list)
    references: list[Any] = field(default_factory=list)


def read_episodes(bag: str | Path, namespace: str = "/",
                  on_error: Callable[[BagReadError], None] | None = None) -> list[Episode]:
    """The episodes of one bag (any number), in episode-id order. Topics are looked for
    under `namespace` ('/': /craft/episode_goal, /craft/observation, ...). A bag that
    cannot be read raises BagReadError; so does a message that does not deserialize,
    unless `on_error` is given (read_bag: it is called and the message left out, so its
    episode misses it). An observation with a bad image makes its episode unusable, with
    the reason."""
    ns = "/" + namespace.strip("/")
    ns = "" if ns == "/" else ns
    topics = {f"{ns}/craft/{t}": t for t in ("episode_goal", "episode_result", "observation",
                                               "action", "reference_trajectory")}
    eps: dict[int, _Collect] = defaultdict(_Collect)
    refs: list[tuple[int, Any]] = []
    for m in read_bag(bag, topics, on_error):
        kind = topics[m.topic]
        msg = m.msg
        if kind == "reference_trajectory" and int(msg.episode_id) == 0:
            refs.append((m.timestamp, msg))  # no episode named: matched by tasks below
            continue
        c = eps[int(msg.episode_id)]
        if kind == "episode_goal":
            if c.goal is None:
                c.goal, c.goal_time = msg, m.timestamp
        elif kind == "episode_result":
            c.result = c.result or msg
        elif kind == "reference_trajectory":
            c.references.append(msg)
        elif kind == "observation":
            step = int(msg.step)
            try:
                img = _image(msg.image, f"observation step {step}")
            except ValueError as err:
                c.conflicts.append(str(err))
                continue
            if step in c.obs and not np.array_equal(c.obs[step], img):
                c.conflicts.append(f"two different observations of step {step}")
            c.obs.setdefault(step, img)
            c.done[step] = bool(msg.done)
        else:
            step, a = int(msg.step), int(msg.action)
            if step in c.actions and c.actions[step] != a:
                c.conflicts.append(f"two different actions at step {step}")
            c.actions.setdefault(step, a)
    # A reference without an episode id belongs to the latest episode with the same tasks
    # whose goal came first.
    for stamp, r in refs:
        tasks = sorted(r.tasks)
        owners = [c for c in eps.values() if c.goal is not None and c.goal_time <= stamp
                  and sorted(c.goal.tasks) == tasks]
        if owners:
            max(owners, key=lambda c: c.goal_time).references.append(r)
    return [_episode(str(bag), e, c) for e, c in sorted(eps.items())]


def _episode(bag: str, e: int, c: _Collect) -> Episode:
    tasks: tuple[str, ...] = ()
    if c.goal is not None:
        try:
            tasks = parse_tasks(list(c.goal.tasks), "EpisodeGoal.tasks")
        except ValueError as err:
            return Episode(bag, e, (), "", 0, problem=str(err))
    reason = c.result.reason if c.result is not None else ""
    steps = int(c.result.steps) if c.result is not None else max(c.obs, default=0)
    ep = Episode(bag, e, tasks, reason, steps)
    if c.goal is None:
        ep.problem = "no episode_goal recorded (task list unknown)"
    elif c.result is None:
        ep.problem = "no episode_result recorded (the episode did not end in the bag)"
    elif reason != "success":
        ep.problem = f"not a demonstration: the episode ended with {reason!r}"
    elif c.conflicts:
        ep.problem = "; ".join(c.conflicts)
    else:
        missing_obs = [t for t in range(steps + 1) if t not in c.obs]
        missing_act = [t for t in range(steps) if t not in c.actions]
        if missing_obs or missing_act:
            ep.problem = (f"incomplete: missing observations of steps {missing_obs[:10]} and "
                          f"actions of steps {missing_act[:10]} ({steps} steps)")
        elif not c.done.get(steps, False):
            ep.problem = f"the observation of step {steps} is not marked done"
    if ep.problem:
        return ep
    images = np.stack([c.obs[t] for t in range(steps + 1)])
    actions = np.array([c.actions[t] for t in range(steps)], dtype=np.int64)
    try:
        ep.demo = _demo(tasks, images, actions)
    except ValueError as err:
        ep.problem = str(err)
        return ep
    for r in c.references:
        try:
            frames = np.stack([_image(f, f"reference frame {i}")
                               for i, f in enumerate(r.frames)])
            ep.reference = _demo(tasks, frames, np.asarray(r.actions, dtype=np.int64))
            break
        except ValueError:
            continue
    return ep


# --- pairing and writing -------------------------------------------------------------------
@dataclass
class Conversion:
    pairs: list[tuple[Episode, Demo]]  # (U's episode, R)
    report: dict[str, Any]


def pair_episodes(episodes: Sequence[Episode], pairing: str = "episodes") -> Conversion:
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {list(PAIRINGS)}, got {pairing!r}")
    rows = []
    pairs: list[tuple[Episode, Demo]] = []
    groups: dict[tuple[str, ...], list[Episode]] = defaultdict(list)
    for ep in episodes:
        row = {"bag": ep.bag, "episode_id": ep.episode_id, "tasks": list(ep.tasks),
               "reason": ep.reason, "steps": ep.steps}
        rows.append(row)
        if not ep.usable:
            row["used"] = "skipped"
            row["problem"] = ep.problem
        elif pairing == "reference":
            if ep.reference is None:
                row["used"], row["problem"] = "skipped", "no reference_trajectory recorded"
            else:
                row["used"], row["pair"] = "U", len(pairs)
                pairs.append((ep, ep.reference))
        else:
            groups[ep.tasks].append(ep)
            row["used"] = "unpaired"
    by_key = {(r["bag"], r["episode_id"]): r for r in rows}
    for tasks, group in groups.items():
        for u, r in zip(group[0::2], group[1::2]):
            by_key[(u.bag, u.episode_id)].update(used="U", pair=len(pairs))
            by_key[(r.bag, r.episode_id)].update(used="R", pair=len(pairs))
            pairs.append((u, r.demo))
    report = {"pairing": pairing, "episodes": rows, "n_pairs": len(pairs),
              "n_unpaired": sum(r["used"] == "unpaired" for r in rows),
              "n_skipped": sum(r["used"] == "skipped" for r in rows)}
    return Conversion(pairs, report)


def write_dataset(out: str | Path, conversion: Conversion, test_fraction: float = 0.2,
                  chunk_pairs: int = 1000, sources: Iterable[str] = ()) -> Meta:
    """Chunks of each split (pairs in recording order) and meta.json in `out`; the
    conversion report in `out`/bags.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    by_split: dict[str, list[tuple[Episode, Demo]]] = {TRAIN: [], TEST: []}
    for u, r in conversion.pairs:
        by_split[split_of(u.tasks, test_fraction)].append((u, r))
    chunks: dict[str, list[str]] = {TRAIN: [], TEST: []}
    counts: dict[str, dict[str, int]] = {TRAIN: {}, TEST: {}}
    sizes = sorted({len(u.tasks) for u, _ in conversion.pairs})
    for split, pairs in by_split.items():
        for index, start in enumerate(range(0, len(pairs), chunk_pairs)):
            part = pairs[start:start + chunk_pairs]
            demos: list[Demo] = []
            tasks_counts = np.zeros((len(part), len(SKILLS)), dtype=np.uint8)
            pair_size = np.zeros(len(part), dtype=np.uint8)
            for p, (u, r) in enumerate(part):
                demos.extend([u.demo, r])
                pair_size[p] = len(u.tasks)
                for name in u.tasks:
                    tasks_counts[p, SKILLS.index(name)] += 1
                key = str(len(u.tasks))
                counts[split][key] = counts[split].get(key, 0) + 1
            name = chunk_name(split, index)
            write_chunk(out / name, _pack(demos, tasks_counts, pair_size,
                                          np.zeros(17, dtype=np.int64)))
            chunks[split].append(name)
    config = {"n_train": len(by_split[TRAIN]), "n_test": len(by_split[TEST]),
              "sizes": sizes, "test_fraction": test_fraction, "seed": None,
              "chunk_pairs": chunk_pairs, "source": "bags",
              "pairing": conversion.report["pairing"], "bags": sorted(set(sources))}
    held = {str(s): sorted(list(m) for m in test_multisets(s, test_fraction)) for s in sizes}
    meta = Meta(FORMAT_VERSION, code_version(), config, counts,
                {str(s): 0 for s in sizes}, chunks, held)
    atomic_write_json(out / "bags.json", conversion.report)
    atomic_write_json(out / "meta.json", meta_dict(meta))
    return meta


def convert_bags(paths: Iterable[str | Path], out: str | Path, pairing: str = "episodes",
                 test_fraction: float = 0.2, chunk_pairs: int = 1000,
                 namespace: str = "/") -> tuple[Meta, dict[str, Any]]:
    """Everything: find the bags under `paths`, read their episodes, pair, write `out`.

    What cannot be read does not stop the rest: a bag that cannot be opened or read is
    skipped, a message that does not deserialize is left out (its episode then misses it
    and is skipped with the reason); each is listed in the report's ``unreadable`` (bag,
    problem, ``skipped``: the whole bag or one message) and ``n_unreadable``."""
    paths = list(paths)
    bags = find_bags(paths)
    if not bags:
        raise ValueError(f"no bags found in {[str(p) for p in paths]}")
    episodes: list[Episode] = []
    unreadable: list[dict[str, Any]] = []
    read: list[Path] = []
    for b in bags:
        def message_error(err: BagReadError, b: Path = b) -> None:
            unreadable.append({"bag": str(b), "skipped": "message", "problem": str(err)})

        try:
            episodes.extend(read_episodes(b, namespace, message_error))
        except BagReadError as err:
            unreadable.append({"bag": str(b), "skipped": "bag", "problem": str(err)})
            continue
        read.append(b)
    if not episodes and not unreadable:
        raise ValueError(f"no episodes under namespace {namespace!r} in {len(read)} bag(s): "
                         f"none records that namespace's craft/ topics (a recorder of pair i "
                         f"records under /pair<i>: --namespace)")
    conversion = pair_episodes(episodes, pairing)
    conversion.report["unreadable"] = unreadable
    conversion.report["n_unreadable"] = len(unreadable)
    if not conversion.pairs:
        raise ValueError(f"no pairs: {conversion.report['n_skipped']} episode(s) skipped, "
                         f"{conversion.report['n_unpaired']} unpaired, {len(unreadable)} "
                         "unreadable:\n"
                         + "\n".join([f"  {r['bag']} episode {r['episode_id']}: "
                                      f"{r.get('problem', r['used'])}"
                                      for r in conversion.report["episodes"]]
                                     + [f"  unreadable {u['skipped']}: {u['problem']}"
                                        for u in unreadable]))
    meta = write_dataset(out, conversion, test_fraction, chunk_pairs, [str(b) for b in read])
    return meta, conversion.report

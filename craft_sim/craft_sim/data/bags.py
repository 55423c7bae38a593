"""rosbag2 bags without rosbag2: a thin layer over the ``rosbags`` library (pure Python).

``BagWriter`` writes a standard rosbag2 bag (``metadata.yaml`` plus one ``.mcap`` file,
or ``.db3`` with storage ``sqlite3``) from messages that are already serialized (CDR
bytes, as an rclpy subscription with ``raw=True`` hands them over), so a recorder never
deserializes what it writes. ``read_bag`` iterates over a bag's messages, deserialized
by rosbags from the type definitions stored in the bag itself.

Types: ``sensor_msgs``/``std_msgs``/``builtin_interfaces`` come from rosbags' built-in
Kilted store (``Stores.ROS2_KILTED``); the ``case_msgs`` types are registered from their
``.msg`` files (the installed ``share/case_msgs/msg`` found through
``AMENT_PREFIX_PATH``, else the repository's ``case_msgs/msg``). rosbags computes the
same RIHS01 type hashes as rosidl (tests/test_bags.py checks them against rosidl's
``.json`` files), so the bags' ``type_description_hash`` values are those of rclpy.

A bag is complete or absent: the writer works in ``<path>.partial/`` (the bag folder is
``<path>.partial/<name>/``, so that its storage file already has its final name
``<name>.mcap``) and only ``close()`` moves the finished folder to ``<path>`` (one
rename) and removes ``<path>.partial``. A ``<path>.partial`` folder left behind is a
writer that was killed (SIGKILL, power loss) before it could close.

This module is core: it imports no rclpy and no message package.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, NamedTuple

STORAGES = ("mcap", "sqlite3")
# rclpy's major version in each ROS 2 distribution (its wheels name no distribution).
RCLPY_DISTROS = {3: "humble", 4: "iron", 7: "jazzy", 9: "kilted"}
PARTIAL = ".partial"
BAG_VERSION = 9  # rosbag2 metadata version of Jazzy/Kilted
CASE_MSGS = "case_msgs"
_REPO_MSGS = Path(__file__).resolve().parents[2] / CASE_MSGS / "msg"


# --- types ---------------------------------------------------------------------------------
def case_msgs_dir() -> Path:
    """The folder with case_msgs' .msg files: the installed package's share folder (first
    AMENT_PREFIX_PATH entry that has it), else the repository's case_msgs/msg."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            d = Path(prefix) / "share" / CASE_MSGS / "msg"
            if any(d.glob("*.msg")):
                return d
    if any(_REPO_MSGS.glob("*.msg")):
        return _REPO_MSGS
    raise FileNotFoundError(f"no case_msgs .msg files: neither share/{CASE_MSGS}/msg under "
                            f"AMENT_PREFIX_PATH nor {_REPO_MSGS}")


@lru_cache(maxsize=4)
def _typestore(msg_dir: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    types: dict = {}
    for path in sorted(Path(msg_dir).glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{CASE_MSGS}/msg/{path.stem}"))
    store.register(types)
    return store


def typestore(msg_dir: str | Path | None = None) -> Any:
    """rosbags' Kilted typestore with the case_msgs types registered (cached)."""
    return _typestore(str(Path(msg_dir) if msg_dir is not None else case_msgs_dir()))


def type_hash(msgtype: str, store: Any = None) -> str:
    """The RIHS01 hash of a type, e.g. 'case_msgs/msg/Observation' (same as rosidl's)."""
    return (store or typestore()).hash_rihs01(msgtype)


def full_type_name(msgtype: str) -> str:
    """'case_msgs/Observation' or 'case_msgs/msg/Observation' -> the latter."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and all(parts):
        return msgtype
    raise ValueError(f"message type must be 'pkg/msg/Name' or 'pkg/Name', got {msgtype!r}")


@dataclass(frozen=True)
class TopicQos:
    """The offered QoS of a topic, stored in the bag (a player offers the same). Plain data,
    so that this module needs no rclpy."""

    depth: int = 10
    reliable: bool = True
    transient_local: bool = False
    keep_all: bool = False

    def to_rosbags(self) -> Any:
        from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                        QosReliability, QosTime)

        zero = QosTime(0, 0)
        return Qos(QosHistory.KEEP_ALL if self.keep_all else QosHistory.KEEP_LAST,
                   self.depth,
                   QosReliability.RELIABLE if self.reliable else QosReliability.BEST_EFFORT,
                   QosDurability.TRANSIENT_LOCAL if self.transient_local
                   else QosDurability.VOLATILE,
                   zero, zero, QosLiveliness.AUTOMATIC, zero, False)


# --- the ROS distribution ------------------------------------------------------------------
@lru_cache(maxsize=1)
def ros_distro() -> str:
    """The ROS 2 distribution these bags are recorded with, for their metadata: ROS_DISTRO
    (set by a ROS install's setup), else the distribution named by an installed
    ``ros-<distro>-*`` meta-package, else the one of the installed rclpy wheel's version
    (``RCLPY_DISTROS``: ros-rclpy 9.x is Kilted), else 'unknown'. Read without importing
    ROS."""
    from importlib import metadata

    env = os.environ.get("ROS_DISTRO", "").strip().lower()
    if re.fullmatch(r"[a-z][a-z0-9_]*", env):
        return env
    names = {(d.metadata["Name"] or "").lower() for d in metadata.distributions()}
    for distro in RCLPY_DISTROS.values():
        if any(n.startswith(f"ros-{distro}-") for n in names):
            return distro
    for dist in ("ros-rclpy", "rclpy"):
        try:
            major = int(metadata.version(dist).split(".")[0])
        except (metadata.PackageNotFoundError, ValueError):
            continue
        if major in RCLPY_DISTROS:
            return RCLPY_DISTROS[major]
    return "unknown"


@lru_cache(maxsize=4)
def _writer_class(distro: str) -> type:
    """rosbags' Writer, with `distro` instead of 'rosbags' as the metadata's ros_distro (in
    metadata.yaml, in the copy inside the storage file and in the sqlite3 schema table)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

    def named(text: str) -> str:
        return re.sub(r"^(\s*)ros_distro: rosbags$", rf"\g<1>ros_distro: {distro}", text,
                      flags=re.M)

    class Mcap(McapWriter):
        def close(self, version: int, metadata: str) -> None:
            super().close(version, named(metadata))

    class Sqlite3(Sqlite3Writer):
        SQLITE_SCHEMA = Sqlite3Writer.SQLITE_SCHEMA.replace("'rosbags'", f"'{distro}'")

        def close(self, version: int, metadata: str) -> None:
            super().close(version, named(metadata))

    class DistroWriter(Writer):
        STORAGE_PLUGINS = {StoragePlugin.MCAP: Mcap, StoragePlugin.SQLITE3: Sqlite3}

        def close(self) -> None:
            super().close()
            tmp = self.metapath.with_suffix(".yaml.tmp")
            tmp.write_text(named(self.metapath.read_text("utf8")), "utf8")
            tmp.replace(self.metapath)

    return DistroWriter


# --- writing -------------------------------------------------------------------------------
def partial_path(path: str | Path) -> Path:
    """Where the bag of `path` is written until it is closed."""
    path = Path(path)
    return path.with_name(path.name + PARTIAL)


class BagWriter:
    """One rosbag2 bag, written from serialized messages.

        with BagWriter("runs/bags/episode_000001") as bag:
            bag.add_topic("/craft/observation", "case_msgs/msg/Observation", TopicQos())
            bag.write("/craft/observation", cdr_bytes, timestamp_ns)

    ``close()`` (or the end of the ``with`` block, also on an exception: what was written is
    kept) finishes the bag and renames it into place; ``abort()`` discards it.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", store: Any = None,
                 custom_data: Mapping[str, str] | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin

        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {list(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        if not self.path.name:
            raise ValueError(f"bag path {str(path)!r} has no folder name")
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already (a bag is never overwritten)")
        self.partial = partial_path(self.path)
        if self.partial.exists():
            raise FileExistsError(f"{self.partial} exists: another writer is working there, "
                                  "or one was killed (remove it)")
        self.storage = storage
        self.store = store if store is not None else typestore()
        self.partial.mkdir(parents=True)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.ros_distro = ros_distro()
        self._writer = _writer_class(self.ros_distro)(
            self.partial / self.path.name, version=BAG_VERSION, storage_plugin=plugin)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(str(key), str(value))
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.closed = False

    # --- topics and messages -----------------------------------------------------------
    def add_topic(self, topic: str, msgtype: str, qos: TopicQos | None = None) -> None:
        """Declare a topic (absolute name, e.g. '/craft/observation'). Adding it again with the
        same type does nothing; with another type is an error."""
        msgtype = full_type_name(msgtype)
        known = self._connections.get(topic)
        if known is not None:
            if known.msgtype != msgtype:
                raise ValueError(f"topic {topic} is {known.msgtype} in this bag, not {msgtype}")
            return
        if msgtype not in self.store.fielddefs:
            raise ValueError(f"unknown message type {msgtype!r} (not in the typestore)")
        self._check_open()
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.store,
            offered_qos_profiles=[qos.to_rosbags()] if qos is not None else [])
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._connections

    def write(self, topic: str, data: bytes | bytearray | memoryview, timestamp: int) -> None:
        """Write one serialized (CDR) message of a declared topic; timestamp in ns."""
        self._check_open()
        conn = self._connections.get(topic)
        if conn is None:
            raise KeyError(f"topic {topic} was not added to the bag {self.path}")
        if isinstance(data, bytearray):
            data = bytes(data)
        self._writer.write(conn, int(timestamp), data)
        self.counts[topic] += 1

    def write_message(self, topic: str, msg: Any, timestamp: int) -> None:
        """Serialize a rosbags message object (of the topic's type) and write it."""
        conn = self._connections.get(topic)
        if conn is None:
            raise KeyError(f"topic {topic} was not added to the bag {self.path}")
        self.write(topic, self.store.serialize_cdr(msg, conn.msgtype), timestamp)

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    # --- the end -----------------------------------------------------------------------
    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError(f"bag {self.path} is closed")

    def close(self) -> Path:
        """Finish the bag (index, metadata.yaml) and move it to its path; idempotent."""
        if self.closed:
            return self.path
        self.closed = True
        self._writer.close()
        os.rename(self.partial / self.path.name, self.path)
        self.partial.rmdir()
        return self.path

    def abort(self) -> None:
        """Discard the bag."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.abort()
        finally:
            shutil.rmtree(self.partial, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reading -------------------------------------------------------------------------------
class BagMessage(NamedTuple):
    topic: str
    msgtype: str
    timestamp: int  # ns, as recorded
    msg: Any  # a rosbags message object (fields as in the .msg; arrays as numpy)


class BagReadError(ValueError):
    """A bag, or one message in it, that cannot be read (the message names the bag)."""


def read_bag(path: str | Path, topics: Iterable[str] | None = None,
             on_error: Callable[[BagReadError], None] | None = None) -> Iterator[BagMessage]:
    """Every message of a bag (a folder, or one .mcap / .db3 file) in timestamp order,
    deserialized with the type definitions stored in the bag. `topics`: only these.

    A bag that cannot be opened or read raises BagReadError. A message that does not
    deserialize (e.g. truncated) raises BagReadError too, unless `on_error` is given: it is
    then called with the error and the message is left out."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    wanted = set(topics) if topics is not None else None
    try:
        with AnyReader([path], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            if not conns:
                return
            for conn, timestamp, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:  # rosbags' SerdeError and what its parsers raise
                    err = BagReadError(f"{path}: a message on {conn.topic} at {timestamp} ns "
                                       f"is not a {conn.msgtype} ({e})")
                    if on_error is None:
                        raise err from None
                    on_error(err)
                    continue
                yield BagMessage(conn.topic, conn.msgtype, timestamp, msg)
    except BagReadError:
        raise
    except Exception as e:  # a bad metadata.yaml, a damaged storage file, ...
        raise BagReadError(f"{path}: cannot read the bag ({type(e).__name__}: {e})") from e


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (type, message count) of a bag."""
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([Path(path)], default_typestore=typestore()) as reader:
            out: dict[str, tuple[str, int]] = {}
            for c in reader.connections:
                _, n = out.get(c.topic, (c.msgtype, 0))
                out[c.topic] = (c.msgtype, n + c.msgcount)
            return out
    except Exception as e:
        raise BagReadError(f"{path}: cannot read the bag ({type(e).__name__}: {e})") from e


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """The bag folders among `paths` and directly below them (a folder holding a
    metadata.yaml), sorted; `.partial` folders (unfinished bags) are left out."""
    found: set[Path] = set()
    for p in paths:
        p = Path(p)
        if (p / "metadata.yaml").is_file():
            found.add(p)
        elif p.is_dir():
            found.update(d for d in p.iterdir()
                         if (d / "metadata.yaml").is_file() and not d.name.endswith(PARTIAL))
        elif p.suffix in (".mcap", ".db3") and p.is_file():
            found.add(p)
        else:
            raise FileNotFoundError(f"{p}: not a bag folder, a folder of bags or a bag file")
    return sorted(found)

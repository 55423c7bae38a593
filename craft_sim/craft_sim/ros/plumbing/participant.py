"""Which process published a message: the DDS participant, from rclpy's message info.

A node that must tell its own peer's messages from a stray publisher's (a replayed bag, a
second simulator, a forger) in the same namespace compares participants: the first 12
bytes of a Fast DDS gid are its participant's GUID prefix, one per ROS context, so every
publisher of one process shares it and a publisher in another process has its own.
"""

from __future__ import annotations

# The GUID prefix of the gid: its participant.
PARTICIPANT_BYTES = 12


def publisher_of(info: dict | None) -> bytes:
    """The gid of a message's publisher, from rclpy's message info (b"" without one)."""
    gid = (info or {}).get("publisher_gid") or {}
    return bytes(gid.get("data", b""))


def participant_of(info: dict | None) -> bytes:
    """The publishing participant of a message (its GUID prefix; b"" without the info)."""
    return publisher_of(info)[:PARTICIPANT_BYTES]


def same_participant(a: bytes, b: bytes) -> bool:
    """Both published by one DDS participant (True where either is not known)."""
    return not a or not b or a[:PARTICIPANT_BYTES] == b[:PARTICIPANT_BYTES]

"""What an error message, a warning or a service reply quotes of its input: ``quoted``, the
one helper, so that a huge input (a 20 MB skill name in a reset request) is not copied whole
into a refusal that a node then logs, answers and re-sends in its counters."""

from __future__ import annotations

from typing import Any

QUOTE_LIMIT = 64  # characters of an input string quoted, or of another value's repr


def quoted(value: Any, limit: int = QUOTE_LIMIT) -> str:
    """repr(value), at most about `limit` characters of it: a longer string is quoted by its
    first `limit` characters and its length ('FFFF...'... (20000000 characters))."""
    if isinstance(value, str):
        if len(value) <= limit:
            return repr(value)
        return f"{value[:limit]!r}... ({len(value)} characters)"
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def clipped(text: str, limit: int = 1000) -> str:
    """`text` cut to `limit` characters (a warning, whatever quoted it)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"

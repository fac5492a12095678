"""Test-side helpers for the stage nodes' ``handle(topic, msg, now_ns) -> [(topic, message), ...]``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

from schemas import Message

M = TypeVar("M", bound=Message)


def only_message(out: Sequence[tuple[str, object]], topic: str, cls: type[M]) -> M:
    """The one message a node returned: on ``topic``, a ``cls``, valid (its ``validate()`` passes)."""
    assert len(out) == 1 and out[0][0] == topic
    msg = out[0][1]
    assert isinstance(msg, cls)
    msg.validate()  # type: ignore[attr-defined]
    return msg

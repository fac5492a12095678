"""Run stage nodes in one process, exactly as their Zenoh shells would: every message goes
through the wire codec (encode, decode, validation) and gets the stage's trace stamp, so an
in-process run gives the same numbers as the distributed pipeline."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import msgspec

from schemas import Message, decode_any, encode
from services.common.run import Node, Outputs


@dataclass
class Stage:
    name: str
    node: Node
    inputs: frozenset[str]


class InprocGraph:
    def __init__(self, stages: list[Stage]) -> None:
        self.stages = stages

    def feed(self, outputs: Outputs, in_ns: int | None = None) -> list[tuple[str, Message]]:
        """Deliver ``outputs`` (of a source such as capture) and everything they cause,
        breadth-first; returns every message produced, in order."""
        produced: list[tuple[str, Message]] = []
        queue: deque[tuple[str, Message]] = deque(self._wire(outputs))
        while queue:
            topic, msg = queue.popleft()
            produced.append((topic, msg))
            for st in self.stages:
                if topic in st.inputs:
                    t_in = time.time_ns()
                    outs = st.node.handle(topic, msg, t_in)
                    traced = [(t, msgspec.structs.replace(m, header=m.header.traced(st.name, t_in))) for t, m in outs]
                    queue.extend(self._wire(traced))
        return produced

    @staticmethod
    def _wire(outputs: Outputs) -> list[tuple[str, Message]]:
        return [(t, decode_any(*encode(m))) for t, m in outputs]

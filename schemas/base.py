"""The common header and the versioned MessagePack codec every irisnav message uses.

Every message type is a ``msgspec.Struct`` registered here with a schema name and a major
version; on the wire it is MessagePack with the Zenoh encoding
``application/msgpack;irisnav.<Type>/<major>``. Adding a field with a default is a minor change
(old bytes still decode); anything else bumps the major.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import msgspec

ENCODING_PREFIX = "application/msgpack;irisnav."

#: bounds every decoded message is held to (requirement: a single message must not stop a service, fill its
#: memory or forge log lines): names (frame ids, stages, services, operators, labels) and free text, the number
#: of items in any sequence or map, and the stages of a header's trace
MAX_NAME = 64
MAX_TEXT = 1024
MAX_ITEMS = 4096
MAX_TRACE = 32


class DecodeError(ValueError):
    """A message could not be decoded; ``reason`` is a short, countable label."""

    reason = "malformed"

    def __init__(self, message: str) -> None:
        super().__init__(message)


class WrongType(DecodeError):
    reason = "wrong_type"


class UnknownVersion(DecodeError):
    reason = "unknown_version"


class Malformed(DecodeError):
    reason = "malformed"


class StageStamp(msgspec.Struct, frozen=True):
    """When one stage received (``in_ns``) and published (``out_ns``) this frame's data."""

    stage: str
    in_ns: int
    out_ns: int


class Header(msgspec.Struct, frozen=True):
    """Carried by every message: frame number from capture, capture time, frame, timing trace."""

    seq: int
    stamp_ns: int
    frame_id: str = "camera"
    trace: tuple[StageStamp, ...] = ()

    def validate(self) -> None:
        check_name("header frame_id", self.frame_id, allow_empty=True)
        if len(self.trace) > MAX_TRACE:
            raise ValueError(f"header trace has {len(self.trace)} stages (at most {MAX_TRACE})")
        for st in self.trace:
            check_name("trace stage", st.stage, allow_empty=True)

    def traced(self, stage: str, in_ns: int, out_ns: int | None = None) -> Header:
        """A copy with one more stage stamp appended (``out_ns`` defaults to now)."""
        out = time.time_ns() if out_ns is None else out_ns
        return msgspec.structs.replace(self, trace=(*self.trace, StageStamp(stage, in_ns, out)))


class Message(msgspec.Struct, frozen=True, kw_only=True):
    """Base of all wire types: a header plus the class-level schema identity."""

    SCHEMA: ClassVar[str] = ""
    MAJOR: ClassVar[int] = 1
    header: Header


M = TypeVar("M", bound=Message)


def check_text(what: str, value: str, limit: int = MAX_TEXT) -> None:
    """A string field: at most ``limit`` characters and no control characters (a newline would forge a log
    line)."""
    if len(value) > limit:
        raise ValueError(f"{what} has {len(value)} characters (at most {limit})")
    if any(ord(c) < 0x20 or 0x7F <= ord(c) < 0xA0 for c in value):
        raise ValueError(f"{what} contains a control character")


def check_name(what: str, value: str, allow_empty: bool = False) -> None:
    if not value and not allow_empty:
        raise ValueError(f"{what} is empty")
    check_text(what, value, MAX_NAME)


def check_finite(what: str, *values: float) -> None:
    """Every one of ``values`` finite ("<what> has a non-finite value" otherwise)."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} has a non-finite value")


def check_unit(what: str, values: Sequence[float], kind: str = "vector") -> None:
    """``values`` finite (:func:`check_finite`) and of length 1 within 1e-3 ("<what> is not a unit <kind>")."""
    check_finite(what, *values)
    n = math.sqrt(sum(v * v for v in values))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"{what} is not a unit {kind} (norm {n:.6f})")


def check_values(obj: Any, where: str = "$", depth: int = 0) -> None:
    """Every float of a decoded message finite, every string bounded (``MAX_TEXT``, no control characters),
    every sequence or map at most ``MAX_ITEMS`` long. Bytes (pixels) are not looked into."""
    if depth > 16:
        raise ValueError(f"{where} is nested too deeply")
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{where} is not finite ({obj})")
    elif isinstance(obj, str):
        check_text(where, obj)
    elif isinstance(obj, bytes | memoryview | bool | int) or obj is None:
        return
    elif isinstance(obj, tuple | list):
        if len(obj) > MAX_ITEMS:
            raise ValueError(f"{where} has {len(obj)} items (at most {MAX_ITEMS})")
        for i, v in enumerate(obj):
            check_values(v, f"{where}[{i}]", depth + 1)
    elif isinstance(obj, dict):
        if len(obj) > MAX_ITEMS:
            raise ValueError(f"{where} has {len(obj)} entries (at most {MAX_ITEMS})")
        for k, v in obj.items():
            check_values(k, f"{where} key", depth + 1)
            check_values(v, f"{where}[{k!r}]", depth + 1)
    elif isinstance(obj, msgspec.Struct):
        for name in obj.__struct_fields__:
            check_values(getattr(obj, name), f"{where}.{name}", depth + 1)

_REGISTRY: dict[str, type[Message]] = {}
_DECODERS: dict[type[Message], msgspec.msgpack.Decoder[Any]] = {}
_ENCODER = msgspec.msgpack.Encoder()


def register(cls: type[M]) -> type[M]:
    """Class decorator: make ``cls`` encodable/decodable under ``cls.SCHEMA``/``cls.MAJOR``."""
    if not cls.SCHEMA:
        raise TypeError(f"{cls.__name__} has no SCHEMA name")
    if cls.SCHEMA in _REGISTRY and _REGISTRY[cls.SCHEMA] is not cls:
        raise TypeError(f"schema {cls.SCHEMA} registered twice")
    _REGISTRY[cls.SCHEMA] = cls
    _DECODERS[cls] = msgspec.msgpack.Decoder(cls)
    return cls


def registered() -> dict[str, type[Message]]:
    return dict(_REGISTRY)


def encoding_of(cls: type[Message]) -> str:
    return f"{ENCODING_PREFIX}{cls.SCHEMA}/{cls.MAJOR}"


def encode(msg: Message) -> tuple[bytes, str]:
    """Encode a registered message; returns (payload, zenoh encoding string)."""
    cls = type(msg)
    if cls not in _DECODERS:
        raise TypeError(f"{cls.__name__} is not a registered irisnav message")
    return _ENCODER.encode(msg), encoding_of(cls)


def parse_encoding(encoding: str) -> tuple[str, int]:
    """``application/msgpack;irisnav.Type/3`` -> ("Type", 3); DecodeError if not irisnav."""
    if not encoding.startswith(ENCODING_PREFIX):
        raise WrongType(f"encoding {encoding!r} is not an irisnav message encoding")
    rest = encoding[len(ENCODING_PREFIX):]
    name, sep, major = rest.partition("/")
    if not sep or not major.isdigit():
        raise WrongType(f"encoding {encoding!r} has no <Type>/<major> schema")
    return name, int(major)


def decode_any(payload: bytes, encoding: str) -> Message:
    """Decode a message of any registered type, chosen by its encoding."""
    name, major = parse_encoding(encoding)
    cls = _REGISTRY.get(name)
    if cls is None:
        raise WrongType(f"unknown message type {name!r} (encoding {encoding!r})")
    return _decode_checked(cls, major, payload)


def decode(cls: type[M], payload: bytes, encoding: str) -> M:
    """Decode ``payload`` as ``cls``; rejects another type, an unknown major, malformed bytes."""
    name, major = parse_encoding(encoding)
    if name != cls.SCHEMA:
        raise WrongType(f"expected {cls.SCHEMA}, got {name}")
    return _decode_checked(cls, major, payload)


def _decode_checked(cls: type[M], major: int, payload: bytes) -> M:
    if major != cls.MAJOR:
        raise UnknownVersion(f"{cls.SCHEMA} major version {major} is not supported (this build reads {cls.MAJOR})")
    try:
        msg: M = _DECODERS[cls].decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise Malformed(f"malformed {cls.SCHEMA}/{major}: {exc}") from exc
    except RecursionError:  # deep nesting (e.g. in an unknown field msgspec skips): a bad message, not a crash
        raise Malformed(f"malformed {cls.SCHEMA}/{major}: nested too deeply") from None
    try:
        msg.header.validate()
        check = getattr(msg, "validate", None)
        if check is not None:
            check()
        check_values(msg)
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise Malformed(f"invalid {cls.SCHEMA}/{major}: {exc}") from None
    return msg

"""The replayable log: the exact bytes, key, Zenoh encoding and stamps of every message, in MCAP.

Layout: one channel per (key, encoding), its topic the Zenoh key and its metadata holding the exact
Zenoh encoding (``zenoh.encoding``); one schema record per irisnav message type and major version
(name ``irisnav.<Type>/<major>``, a JSON Schema of the MessagePack fields), or none for payloads
that are not irisnav messages. Each message's ``log_time`` is when the recorder received it (the
original publish timing, which replay reproduces), ``publish_time`` its header stamp and
``sequence`` its header seq (both the receive time and 0 when the bytes do not decode).

Messages are written unchunked and uncompressed: a 6 MB raw frame costs ~2 ms this way, against
7-16 ms through a chunk (two more copies, a CRC) and more with compression, which barely shrinks
frames. Each record reaches the OS as soon as it is written (small ones at the next
:meth:`McapLog.flush`), so :class:`LogReader` reads a file a killed recorder left without its
summary and footer up to the last complete record.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import msgspec
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from schemas import DecodeError, registered
from schemas.base import ENCODING_PREFIX, parse_encoding

ZENOH_ENCODING = "zenoh.encoding"
LIBRARY = "irisnav recorder"


class LogFileError(ValueError):
    """A log file that cannot be opened, written or read; the message names the file."""


@dataclass(frozen=True)
class LoggedMessage:
    key: str
    encoding: str
    payload: bytes
    log_time_ns: int
    stamp_ns: int
    seq: int


def _schema_of(encoding: str) -> tuple[str, bytes] | None:
    """(schema name, JSON Schema) for an irisnav encoding whose type and major this build knows."""
    try:
        name, major = parse_encoding(encoding)
    except DecodeError:
        return None
    cls = registered().get(name)
    if cls is None or major != cls.MAJOR:
        return None
    return f"irisnav.{name}/{major}", json.dumps(msgspec.json.schema(cls)).encode()


class McapLog:
    """Appends messages to an MCAP file; :meth:`flush` makes everything so far durable in the file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            # "x": never overwrite a log (the recorder moves an old one aside first, config.keep_aside)
            self._file: BinaryIO = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise LogFileError(f"MCAP log {self.path} already exists: a log is never overwritten") from None
        except OSError as exc:
            raise LogFileError(f"cannot write MCAP log {self.path}: {exc.strerror}") from None
        self._writer = Writer(self._file, compression=CompressionType.NONE, use_chunking=False)
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.messages = 0
        self._unflushed = 0

    def _schema_id(self, encoding: str) -> int:
        sid = self._schemas.get(encoding)
        if sid is None:
            schema = _schema_of(encoding)
            sid = 0 if schema is None else self._writer.register_schema(schema[0], SchemaEncoding.JSONSchema,
                                                                         schema[1])
            self._schemas[encoding] = sid
        return sid

    def _channel_id(self, key: str, encoding: str) -> int:
        cid = self._channels.get((key, encoding))
        if cid is None:
            msg_enc = MessageEncoding.MessagePack if encoding.startswith(ENCODING_PREFIX) else encoding
            cid = self._writer.register_channel(key, msg_enc, self._schema_id(encoding), {ZENOH_ENCODING: encoding})
            self._channels[(key, encoding)] = cid
        return cid

    def _failed(self, exc: OSError) -> LogFileError:
        return LogFileError(f"cannot write MCAP log {self.path}: {exc.strerror or exc}")

    def write(self, key: str, encoding: str, payload: bytes, log_time_ns: int, stamp_ns: int, seq: int) -> None:
        try:
            self._writer.add_message(self._channel_id(key, encoding), log_time=log_time_ns, data=payload,
                                     publish_time=stamp_ns, sequence=seq % (1 << 32) if seq >= 0 else 0)
        except OSError as exc:
            raise self._failed(exc) from None
        self.messages += 1
        self._unflushed += 1

    def flush(self) -> None:
        """Hand every byte written so far to the OS (a SIGKILL after this loses none of it)."""
        if self._unflushed:
            try:
                self._writer.flush()
            except OSError as exc:
                raise self._failed(exc) from None
            self._unflushed = 0

    def close(self) -> None:
        """Write the summary (statistics, schemas, channels) and footer; closing twice is harmless."""
        if self._file.closed:
            return
        try:
            self._writer.finish()
        except OSError as exc:
            raise self._failed(exc) from None
        finally:
            self._file.close()


class _Strict:
    """A file whose reads return exactly what was asked or raise EndOfFile (a cut-off tail)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f

    def read(self, n: int) -> bytes:
        data = self._f.read(n)
        if len(data) < n:
            raise EndOfFile()
        return data


def _open_checked(path: Path) -> BinaryIO:
    try:
        f = open(path, "rb")  # noqa: SIM115 - returned to the caller
    except FileNotFoundError:
        raise LogFileError(f"log file {path} does not exist") from None
    except OSError as exc:
        raise LogFileError(f"log file {path} cannot be read: {exc.strerror}") from None
    if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
        f.close()
        raise LogFileError(f"log file {path} is not an MCAP file")
    f.seek(0)
    return f


@dataclass
class LogReader:
    """Messages of a log in file order. A file cut short ends at its last complete record and
    sets ``truncated``; ``complete`` means the summary and footer were read."""

    path: Path
    truncated: bool = False
    complete: bool = False
    _channels: dict[int, Channel] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        _open_checked(self.path).close()

    def __iter__(self) -> Iterator[LoggedMessage]:
        with _open_checked(self.path) as f:
            try:
                for rec in StreamReader(_Strict(f), validate_crcs=True).records:  # type: ignore[arg-type]
                    if isinstance(rec, Channel):
                        self._channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = self._channels[rec.channel_id]
                        yield LoggedMessage(ch.topic, ch.metadata.get(ZENOH_ENCODING, ch.message_encoding),
                                            rec.data, rec.log_time, rec.publish_time, rec.sequence)
                self.complete = True
            except (EndOfFile, CRCValidationError):
                self.truncated = True


def repair_mcap(src: str | Path, dst: str | Path) -> int:
    """Copy what a log holds (a killed recorder's: no summary, maybe a cut-off last record) into a
    complete log with summary and footer; returns the number of messages."""
    reader = LogReader(Path(src))
    out = McapLog(dst)
    try:
        for m in reader:
            out.write(m.key, m.encoding, m.payload, m.log_time_ns, m.stamp_ns, m.seq)
    finally:
        out.close()
    return out.messages


@dataclass
class ChannelInfo:
    key: str
    encoding: str
    count: int = 0


@dataclass
class LogInfo:
    path: Path
    channels: list[ChannelInfo]
    messages: int
    start_ns: int
    end_ns: int
    #: summary and footer present (False: a recorder was killed; counts come from a full scan)
    complete: bool

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0

    def counts(self) -> dict[str, int]:
        """Messages per key (all encodings together)."""
        out: dict[str, int] = {}
        for c in self.channels:
            out[c.key] = out.get(c.key, 0) + c.count
        return out


def _ends_with_magic(f: BinaryIO) -> bool:
    f.seek(0, 2)
    if f.tell() < 2 * len(MCAP0_MAGIC):
        return False
    f.seek(-len(MCAP0_MAGIC), 2)
    ok = f.read() == MCAP0_MAGIC
    f.seek(0)
    return ok


def _info_from_summary(path: Path, f: BinaryIO) -> LogInfo | None:
    try:
        summary = make_reader(f).get_summary()
    except McapError:
        return None
    if summary is None or summary.statistics is None:
        return None
    st = summary.statistics
    chans = [ChannelInfo(c.topic, c.metadata.get(ZENOH_ENCODING, c.message_encoding),
                         st.channel_message_counts.get(cid, 0)) for cid, c in summary.channels.items()]
    return LogInfo(path, sorted(chans, key=lambda c: (c.key, c.encoding)), st.message_count,
                   st.message_start_time, st.message_end_time, complete=True)


def _info_from_scan(path: Path) -> LogInfo:
    reader = LogReader(path)
    chans: dict[tuple[str, str], ChannelInfo] = {}
    n, start, end = 0, 0, 0
    for m in reader:
        info = chans.setdefault((m.key, m.encoding), ChannelInfo(m.key, m.encoding))
        info.count += 1
        start = m.log_time_ns if n == 0 else min(start, m.log_time_ns)
        end = max(end, m.log_time_ns)
        n += 1
    return LogInfo(path, sorted(chans.values(), key=lambda c: (c.key, c.encoding)), n, start, end,
                   complete=reader.complete)


def log_info(path: str | Path) -> LogInfo:
    """Keys, counts and time span: from the summary when the file has one, else by reading it all."""
    p = Path(path)
    with _open_checked(p) as f:
        info = _info_from_summary(p, f) if _ends_with_magic(f) else None
    return info if info is not None else _info_from_scan(p)

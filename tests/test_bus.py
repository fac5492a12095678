"""Real zenoh peers on 127.0.0.1: typed publish/subscribe, newest-only inbox, rejections."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from schemas import EyePose, Header, RawImage
from services.common.bus import Inbox, Publisher, Received, decode_for_topic, subscribe, zenoh_config
from services.common.images import frame_to_raw
from services.common.topics import Keys
from tests.golden.make_golden import samples


def _pair(port: int) -> tuple[zenoh.Session, zenoh.Session]:
    a = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], []))
    return a, b


def _wait(pred, timeout_s: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


@contextlib.contextmanager
def _image_link(port: int, keys: Keys) -> Iterator[tuple[Publisher, Inbox, zenoh.Session]]:
    """Two peers on loopback: a publisher on the first, the second's inbox subscribed to "image"."""
    a, b = _pair(port)
    with a, b:
        inbox = Inbox()
        sub = subscribe(b, keys, inbox, "image", "queue")
        try:
            yield Publisher(a, keys), inbox, a
        finally:
            sub.undeclare()


def test_typed_messages_cross_two_peers_on_loopback(port: int) -> None:
    with _image_link(port, Keys("t1", "c1")) as (pub, inbox, _):
        assert pub.wait_matching("image", 10.0, __import__("threading").Event())
        frame = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
        for seq in range(5):
            pub.put("image", frame_to_raw(frame, Header(seq=seq, stamp_ns=seq)))
        got = []
        while len(got) < 5:
            item = inbox.get(timeout=10.0)
            assert item is not None, "frames did not arrive"
            got.append(decode_for_topic(item))
        assert [m.header.seq for m in got] == list(range(5))
        assert all(isinstance(m, RawImage) and np.array_equal(
            np.frombuffer(m.data, np.uint8).reshape(frame.shape), frame) for m in got)
        assert pub.counters["published.image"] == 5


def test_latest_inbox_keeps_only_the_newest_and_counts_skips() -> None:
    inbox = Inbox()
    inbox.add("image", "latest")
    inbox.add("arm/enable", "queue", maxlen=3)
    for i in range(5):
        inbox.push(Received("image", bytes([i]), "x", i))
        inbox.push(Received("arm/enable", bytes([i]), "x", i))
    first = inbox.get(0.1)
    assert first is not None and first.topic == "image" and first.payload == bytes([4])
    queued = [inbox.get(0.1) for _ in range(3)]
    assert [q.payload for q in queued if q] == [bytes([2]), bytes([3]), bytes([4])]
    assert inbox.get(0.05) is None
    assert inbox.counters["skipped.image"] == 4 and inbox.counters["dropped.arm/enable"] == 2


def test_wake_ends_a_blocked_get_within_50_ms() -> None:
    """A stop signal calls wake(): the processing thread's get() must return at once, not at its timeout."""
    import threading
    import time

    inbox = Inbox()
    inbox.add("image", "latest")
    done: list[float] = []

    def worker() -> None:
        t0 = time.monotonic()
        assert inbox.get(timeout=5.0) is None
        done.append(time.monotonic() - t0)

    th = threading.Thread(target=worker)
    th.start()
    time.sleep(0.2)  # the worker is now blocked in get()
    t_wake = time.monotonic()
    inbox.wake()
    th.join(timeout=2.0)
    assert done and time.monotonic() - t_wake < 0.05 + 0.02 and done[0] < 0.2 + 0.05 + 0.05
    inbox.push(Received("image", b"x", "x", 0))  # a wake is used up: later gets wait for samples again
    got = inbox.get(0.1)
    assert got is not None and got.payload == b"x" and inbox.get(0.05) is None


def test_wrong_type_on_a_topic_is_rejected() -> None:
    from schemas import WrongType, encode

    payload, enc = encode(samples()["EyePose"])
    try:
        decode_for_topic(Received("image", payload, enc, 0))
    except WrongType as exc:
        assert "does not belong on topic image" in str(exc)
    else:
        raise AssertionError("an EyePose on the image topic must be rejected")
    assert isinstance(decode_for_topic(Received("eye", payload, enc, 0)), EyePose)


def test_multicast_scouting_is_off_by_default() -> None:
    conf = zenoh_config("peer", [], [])
    assert conf.get_json("scouting/multicast/enabled") == "false" or conf.get_json(
        "scouting/multicast/enabled") is False
    lease = zenoh_config("peer", [], [], lease_ms=1500)
    assert str(lease.get_json("transport/link/tx/lease")) == "1500"


def test_a_stage_with_large_payloads_makes_its_shared_memory_pool_before_streaming(
        port: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Making the pool took 50-80 ms: on the first crop past 64 KiB, in the middle of a closed-loop run, detect
    stalled and the next frame was overwritten in its inbox. ``prepare_shm`` makes it up front; the large frames
    sent after it make no pool of their own, and still arrive whole."""
    made: list[int] = []
    real = zenoh.shm.ShmProvider.default_backend

    def counting(size: int):  # type: ignore[no-untyped-def]
        made.append(size)
        return real(size)

    monkeypatch.setattr(zenoh.shm.ShmProvider, "default_backend", staticmethod(counting))
    keys = Keys("t3", "c1")
    with _image_link(port, keys) as (pub, inbox, a):
        assert pub.prepare_shm() and len(made) == 1
        assert pub.prepare_shm() and len(made) == 1  # once
        assert pub.wait_matching("image", 10.0, __import__("threading").Event())
        frame = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
        pub.put("image", frame_to_raw(frame, Header(seq=0, stamp_ns=1)))
        item = inbox.get(timeout=10.0)
        assert item is not None and len(made) == 1
        msg = decode_for_topic(item)
        assert isinstance(msg, RawImage) and np.array_equal(np.frombuffer(msg.data, np.uint8).reshape(frame.shape),
                                                            frame)
        assert not Publisher(a, keys, shm=False).prepare_shm()  # shared memory off: bytes, no pool
        assert len(made) == 1

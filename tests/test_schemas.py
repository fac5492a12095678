"""Message types: round trips, golden bytes, and every rejection the decoder must make."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import pytest

from schemas import (
    EllipseMsg,
    EyePose,
    Header,
    IrisFit,
    Malformed,
    RawImage,
    UnknownVersion,
    WrongType,
    decode,
    decode_any,
    encode,
    encoding_of,
    registered,
)
from tests.golden.make_golden import HEADER, samples

GOLDEN = Path(__file__).parent / "golden"


@pytest.mark.parametrize("name", sorted(samples()))
def test_golden_bytes_decode_to_the_same_message(name: str) -> None:
    msg = samples()[name]
    cls = type(msg)
    data = (GOLDEN / f"{name}.v{cls.MAJOR}.msgpack").read_bytes()
    assert decode(cls, data, encoding_of(cls)) == msg
    # The encoding may only have grown by fields with defaults (a minor change): every field of the golden
    # bytes is still there with the same value, and each new one is a field that has a default.
    old, now = msgspec.msgpack.decode(data), msgspec.msgpack.decode(encode(msg)[0])
    assert {k: now.get(k) for k in old} == old, "encoding changed: bump the major or add fields with defaults only"
    with_default = {f.encode_name for f in msgspec.structs.fields(cls) if f.required is False}
    assert set(now) - set(old) <= with_default, "a new field without a default is a major change"


def test_every_registered_type_has_a_golden_file() -> None:
    assert set(registered()) == set(samples())


@pytest.mark.parametrize("name", sorted(samples()))
def test_encoding_names_schema_and_major(name: str) -> None:
    msg = samples()[name]
    payload, enc = encode(msg)
    assert enc == f"application/msgpack;irisnav.{name}/1"
    assert decode_any(payload, enc) == msg


def test_wrong_type_unknown_major_and_malformed_are_distinct_errors() -> None:
    msg = samples()["EyePose"]
    payload, enc = encode(msg)
    with pytest.raises(WrongType, match="expected RawImage, got EyePose"):
        decode(RawImage, payload, enc)
    with pytest.raises(UnknownVersion, match="major version 2"):
        decode(EyePose, payload, enc.replace("/1", "/2"))
    with pytest.raises(Malformed, match="truncated"):
        decode(EyePose, payload[:-3], enc)
    with pytest.raises(Malformed):
        decode(EyePose, b"\xc1garbage", enc)
    with pytest.raises(WrongType, match="not an irisnav"):
        decode_any(payload, "application/json")
    with pytest.raises(WrongType, match="unknown message type 'Nope'"):
        decode_any(payload, "application/msgpack;irisnav.Nope/1")


def test_added_field_with_default_is_a_minor_change() -> None:
    """Old bytes (without a new field) still decode: the field takes its default."""

    class EyePoseV1Old(msgspec.Struct, kw_only=True):
        header: Header
        tracked: bool

    old = msgspec.msgpack.encode(EyePoseV1Old(header=HEADER, tracked=False))
    got = decode(EyePose, old, encoding_of(EyePose))
    assert got.tracked is False and got.confidence == 0.0 and got.center_mm is None


@pytest.mark.parametrize(
    "bad, reason",
    [
        (EllipseMsg(1.0, 2.0, 3.0, 4.0, 0.0), "a >= b"),
        (EllipseMsg(1.0, 2.0, 0.0, 0.0, 0.0), "a >= b > 0"),
        (EllipseMsg(math.nan, 2.0, 4.0, 3.0, 0.0), "non-finite"),
        (EllipseMsg(1.0, 2.0, 4.0, 3.0, 180.0), "outside"),
    ],
)
def test_invalid_ellipses_are_rejected_at_decode(bad: EllipseMsg, reason: str) -> None:
    payload, enc = encode(IrisFit(header=HEADER, found=True, iris=bad))
    with pytest.raises(Malformed, match=reason):
        decode(IrisFit, payload, enc)


@pytest.mark.parametrize(("support", "reason"), [(1.5, "outside"), (-0.1, "outside"), (math.nan, "non-finite")])
def test_a_fits_support_is_a_share_of_its_rays(support: float, reason: str) -> None:
    ok = IrisFit(header=HEADER, found=True, iris=EllipseMsg(1.0, 2.0, 4.0, 3.0, 0.0), support=0.5)
    assert decode(IrisFit, *encode(ok)).support == 0.5
    payload, enc = encode(msgspec.structs.replace(ok, support=support))
    with pytest.raises(Malformed, match=reason):
        decode(IrisFit, payload, enc)


def test_raw_image_size_must_match_data() -> None:
    payload, enc = encode(RawImage(header=HEADER, width=4, height=2, encoding="bgr8", step=12,
                                   data=memoryview(bytes(23))))
    with pytest.raises(Malformed, match="expected step"):
        decode(RawImage, payload, enc)


def test_eye_pose_normal_must_be_unit_and_centre_in_front() -> None:
    for kwargs, reason in [({"normal": (0.0, 0.0, -2.0)}, "unit"), ({"center_mm": (0.0, 0.0, -5.0)}, "in front")]:
        fields = {"center_mm": (0.0, 0.0, 100.0), "normal": (0.0, 0.0, -1.0)} | kwargs
        payload, enc = encode(EyePose(header=HEADER, tracked=True, **fields))  # type: ignore[arg-type]
        with pytest.raises(Malformed, match=reason):
            decode(EyePose, payload, enc)


def test_raw_image_decodes_without_copying_pixels() -> None:
    data = bytes(1920 * 1080 * 3)
    payload, enc = encode(RawImage(header=HEADER, width=1920, height=1080, encoding="bgr8", step=5760,
                                   data=memoryview(data)))
    got = decode(RawImage, payload, enc)
    assert isinstance(got.data, memoryview) and got.data.obj is payload


def test_header_trace_appends_stage_stamps() -> None:
    h = Header(seq=1, stamp_ns=10).traced("capture", 10, 20).traced("detect", 25, 40)
    assert [(s.stage, s.in_ns, s.out_ns) for s in h.trace] == [("capture", 10, 20), ("detect", 25, 40)]

"""Write one golden MessagePack file per message type (run once per major version; never edit
old files: they keep old messages decodable). ``python tests/golden/make_golden.py``"""

from __future__ import annotations

from pathlib import Path

from schemas import (
    ArmEnable,
    ArmState,
    ArmTarget,
    Box,
    CameraCalibration,
    CompressedImage,
    Crop,
    EllipseMsg,
    EyePose,
    EyeTruth,
    Header,
    Health,
    IrisFit,
    Message,
    Pose,
    Quaternion,
    RawImage,
    Regions,
    StageStamp,
    Vector3,
    encode,
)

HEADER = Header(seq=42, stamp_ns=1_765_000_000_123_456_789, frame_id="camera",
                trace=(StageStamp("capture", 1_765_000_000_123_456_789, 1_765_000_000_124_000_000),))
POSE = Pose(Vector3(100.0, -20.0, 300.0), Quaternion(0.0, 0.0, 0.0, 1.0))


def samples() -> dict[str, Message]:
    return {
        "RawImage": RawImage(header=HEADER, width=4, height=2, encoding="bgr8", step=12,
                             data=memoryview(bytes(range(24)))),
        "CompressedImage": CompressedImage(header=HEADER, format="jpeg", data=b"\xff\xd8\xff\xe0fakejpeg"),
        "CameraCalibration": CameraCalibration(header=HEADER, width=1920, height=1080, D=(0.0,) * 5,
                                               K=(1400.0, 0.0, 959.5, 0.0, 1400.0, 539.5, 0.0, 0.0, 1.0)),
        "Regions": Regions(header=HEADER, image_width=1920, image_height=1080,
                           boxes=(Box("iris", 0, 0.97, 880.0, 460.0, 1040.0, 620.0),
                                  Box("sclera", 1, 0.95, 800.0, 420.0, 1120.0, 660.0)),
                           crop=Crop(x0=860, y0=440, width=2, height=1, encoding="mono8", data=b"\x10\x20")),
        "IrisFit": IrisFit(header=HEADER, found=True, iris=EllipseMsg(960.25, 540.5, 82.5, 71.25, 12.5),
                           sclera_center_px=(961.0, 541.0), inliers=180, residual_px=0.08, confidence=0.93),
        "EyePose": EyePose(header=HEADER, tracked=True, center_mm=(0.5, -0.25, 100.0), normal=(0.0, 0.0, -1.0),
                           eyeball_center_mm=(0.5, -0.25, 110.45), confidence=0.9,
                           iris=EllipseMsg(960.25, 540.5, 82.5, 71.25, 12.5), ambiguity="sclera"),
        "EyeTruth": EyeTruth(header=HEADER, iris=EllipseMsg(960.25, 540.5, 82.5, 71.25, 12.5),
                             iris_center_px=(960.0, 540.0), center_mm=(0.5, -0.25, 100.0), normal=(0.0, 0.0, -1.0),
                             eyeball_center_mm=(0.5, -0.25, 110.45), iris_radius_mm=5.9),
        "ArmTarget": ArmTarget(header=HEADER, tcp=POSE, source_seq=41),
        "ArmState": ArmState(header=HEADER, mode="tracking", tcp=POSE, target=POSE, enabled=True, connected=True,
                             distance_mm=210.0, error_deg=0.5),
        "ArmEnable": ArmEnable(header=HEADER, enable=True, operator="nurse-1"),
        "Health": Health(header=HEADER, service="detect", counters={"received.image": 10}, rates_hz={"image": 30.0}),
    }


def main() -> None:
    here = Path(__file__).parent
    for name, msg in samples().items():
        payload, encoding = encode(msg)
        (here / f"{name}.v{type(msg).MAJOR}.msgpack").write_bytes(payload)
        print(f"{name}: {len(payload)} bytes, {encoding}")


if __name__ == "__main__":
    main()

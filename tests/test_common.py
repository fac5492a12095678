"""Keys, settings precedence, calibration files, frame <-> message conversion."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest

from schemas import CompressedImage, Header, RawImage, decode, encode
from services.capture.config import CaptureConfig
from services.common.calibration import CalibrationError, intrinsics_of, parse_calibration, ros_camera_info_yaml
from services.common.errors import BadInput
from services.common.geometry import Intrinsics
from services.common.images import frame_to_jpeg, frame_to_raw, image_to_array
from services.common.settings import load_settings
from services.common.topics import Keys


def test_keys_follow_the_design() -> None:
    k = Keys("or2", "scope")
    assert k.topic("image") == "irisnav/or2/scope/image"
    assert k.topic("eye") == "irisnav/or2/scope/eye"
    assert k.topic("arm/enable") == "irisnav/or2/arm/enable"
    assert k.alive("detect") == "irisnav/or2/alive/detect"
    assert k.everything() == "irisnav/or2/**"
    assert k.topic_of("irisnav/or2/scope/iris") == "iris"
    assert k.topic_of("irisnav/or9/scope/iris") is None


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "or 1", "$"])
def test_key_names_reject_wildcards_and_separators(bad: str) -> None:
    with pytest.raises(ValueError, match="may only contain"):
        Keys(cell=bad)
    with pytest.raises(KeyError, match="unknown topic"):
        Keys().topic("images")


def test_settings_precedence_defaults_file_flags(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[capture]\nrate = 15.0\nframes = 7\ntransport = "jpeg"\n')
    cfg = load_settings(CaptureConfig, f, {"frames": 3, "rate": None}, section="capture")
    assert (cfg.rate, cfg.frames, cfg.transport, cfg.jpeg_quality) == (15.0, 3, "jpeg", 90)


def test_settings_name_the_unknown_or_mistyped_key(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[capture]\nframez = 3\n")
    with pytest.raises(BadInput, match="unknown field `framez`"):
        load_settings(CaptureConfig, f, section="capture")
    f.write_text('[capture]\nframes = "three"\n')
    with pytest.raises(BadInput, match=r"\$\.frames"):
        load_settings(CaptureConfig, f, section="capture")
    with pytest.raises(BadInput, match="jpeg_quality 0"):
        load_settings(CaptureConfig, None, {"jpeg_quality": 0})
    with pytest.raises(BadInput, match="does not exist"):
        load_settings(CaptureConfig, tmp_path / "missing.toml")


INTR = Intrinsics(1920, 1080, 1400.0, 1401.0, 959.5, 539.5, (0.01, -0.02, 0.0, 0.0, 0.0))


def test_ros_camera_info_round_trip() -> None:
    cal = parse_calibration(ros_camera_info_yaml(INTR))
    assert intrinsics_of(cal) == INTR
    assert cal.distortion_model == "plumb_bob" and len(cal.P) == 12


def test_opencv_yaml_and_json_calibration(tmp_path: Path) -> None:
    for ext in ("yaml", "json"):
        p = tmp_path / f"cal.{ext}"
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 640)
        fs.write("image_height", 360)
        fs.write("camera_matrix", INTR.K * 0.5 + np.diag([0, 0, 0.5]))
        fs.write("distortion_coefficients", np.zeros((1, 5)))
        fs.release()
        cal = parse_calibration(p.read_text())
        assert (cal.width, cal.height) == (640, 360)
        assert cal.K[0] == pytest.approx(700.0) and cal.K[5] == pytest.approx(269.75)


@pytest.mark.parametrize(
    "text, reason",
    [
        ("image_width: 640\nimage_height: 480\n", "camera_matrix"),
        ("image_width: 640\ncamera_matrix: {data: [1,0,0,0,1,0,0,0,1]}\n", "image_height"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [1, 2]}\n", "expected 9"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [-1,0,0,0,1,0,0,0,1]}\n", "focal"),
        ("[1, 2", "not YAML"),
        ("- 1\n- 2\n", "mapping"),
    ],
)
def test_bad_calibrations_name_the_problem(text: str, reason: str) -> None:
    with pytest.raises(CalibrationError, match=reason):
        parse_calibration(text)


def test_frames_round_trip_raw_and_jpeg() -> None:
    img = np.random.default_rng(1).integers(0, 255, (36, 64, 3), dtype=np.uint8)
    h = Header(seq=3, stamp_ns=9)
    raw = frame_to_raw(img, h)
    got = decode(RawImage, *encode(raw))
    assert np.array_equal(image_to_array(got), img)
    gray = img[:, :, 0].copy()
    assert np.array_equal(image_to_array(decode(RawImage, *encode(frame_to_raw(gray, h)))), gray)
    smooth = cv2.GaussianBlur(img, (0, 0), 3)
    jpg = decode(CompressedImage, *encode(frame_to_jpeg(smooth, h, 95)))
    assert np.abs(image_to_array(jpg).astype(int) - smooth).mean() < 3.0


def test_capture_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="source"):
        msgspec.convert({"source": "nothing"}, CaptureConfig).validate()
    assert json.loads(msgspec.json.encode(CaptureConfig()))["transport"] == "raw"


def test_service_main_bad_input_is_status_2_and_ctrl_c_a_clean_stop_unless_a_tool_keeps_it() -> None:
    import argparse

    from services.common.run import service_main

    def interrupted(_args: argparse.Namespace) -> int:
        raise KeyboardInterrupt

    def bad(_args: argparse.Namespace) -> int:
        raise BadInput("no such file")

    parser = argparse.ArgumentParser()
    assert service_main("t", bad, parser, []) == BadInput.exit_code
    assert service_main("t", interrupted, parser, []) == 0
    with pytest.raises(KeyboardInterrupt):
        service_main("t", interrupted, parser, [], interrupt_is_stop=False)

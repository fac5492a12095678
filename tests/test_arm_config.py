"""Arm settings: defaults work, every bad value names its setting, unknown settings are refused."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from services.arm.config import ArmConfig, ArmConfigError
from services.arm.node import ArmNode
from services.common.transforms import rpy_to_matrix


def test_defaults_are_valid_and_match_the_issue() -> None:
    cfg = ArmConfig()
    cfg.validate()
    assert (cfg.standoff_mm, cfg.v_max_mm_s, cfg.w_max_deg_s, cfg.stale_ms) == (210.0, 50.0, 20.0, 150.0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("standoff_mm", -1.0),
        ("v_max_mm_s", 0.0),
        ("w_max_deg_s", math.nan),
        ("a_max_mm_s2", -5.0),
        ("alpha_max_deg_s2", math.inf),
        ("stale_ms", 0.0),
        ("min_confidence", 1.5),
        ("max_gaze_angle_deg", 95.0),
        ("max_jump_mm", -1.0),
        ("max_jump_deg", 0.0),
        ("servo_lookahead_s", 0.5),
        ("servo_gain", 50.0),
        ("rtde_frequency_hz", 1000.0),
        ("connect_timeout_s", 0.0),
        ("smoothing_tau_s", -0.1),
        ("reacquire_after_s", -0.5),
        ("reacquire_eyeball_mm", math.nan),
        ("reacquire_spread_deg", -1.0),
        ("workspace_min_mm", (0.0, 0.0, math.nan)),
        ("hand_eye_rpy_deg", (0.0, math.inf, 0.0)),
    ],
)
def test_bad_value_names_itself(field: str, value: object) -> None:
    cfg = msgspec.structs.replace(ArmConfig(), **{field: value})
    with pytest.raises(ArmConfigError, match=f"^{field}"):
        cfg.validate()
    with pytest.raises(ArmConfigError, match=f"^{field}"):
        ArmNode(cfg)  # the service refuses to start


def test_cross_field_rules() -> None:
    with pytest.raises(ArmConfigError, match="max_eye_distance_mm"):
        ArmConfig(min_eye_distance_mm=300.0, max_eye_distance_mm=200.0).validate()
    with pytest.raises(ArmConfigError, match="standoff_mm"):
        ArmConfig(standoff_mm=500.0).validate()
    with pytest.raises(ArmConfigError, match="workspace_min_mm"):
        ArmConfig(workspace_min_mm=(0.0, 0.0, 0.0), workspace_max_mm=(1.0, 1.0, 0.0)).validate()
    with pytest.raises(ArmConfigError, match="reconnect_max_s"):
        ArmConfig(reconnect_initial_s=5.0, reconnect_max_s=1.0).validate()
    with pytest.raises(ArmConfigError, match="host"):
        ArmConfig(host=" ").validate()


def test_hand_eye_matrix_must_be_rigid() -> None:
    scaled = tuple(tuple(2.0 if i == j and i < 3 else float(i == j) for j in range(4)) for i in range(4))
    with pytest.raises(ArmConfigError, match="hand_eye_matrix"):
        ArmConfig(hand_eye_matrix=scaled).validate()  # type: ignore[arg-type]


def test_hand_eye_from_xyz_rpy_and_from_matrix_agree() -> None:
    cfg = ArmConfig(hand_eye_xyz_mm=(10.0, -5.0, 60.0), hand_eye_rpy_deg=(1.0, -2.0, 90.0))
    T = cfg.hand_eye()
    assert np.allclose(T[:3, :3], rpy_to_matrix(*np.radians([1.0, -2.0, 90.0])))
    assert np.allclose(T[:3, 3], [10.0, -5.0, 60.0])
    rows = tuple((float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in T)
    as_matrix = ArmConfig(hand_eye_matrix=rows)
    as_matrix.validate()
    assert np.allclose(as_matrix.hand_eye(), T)


def test_unknown_and_mistyped_settings_are_refused() -> None:
    with pytest.raises(msgspec.ValidationError, match="stale_msec"):
        msgspec.convert({"stale_msec": 100}, ArmConfig)
    with pytest.raises(msgspec.ValidationError, match="backend"):
        msgspec.convert({"backend": "kuka"}, ArmConfig)

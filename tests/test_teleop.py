"""SO101 → Piper teleoperation mapping, saturation reporting, buttons and mode-dependent intent."""

from __future__ import annotations

import math

import pytest

from controller.config_loader import ConfigError, from_mapping
from controller.hardware import FollowerState, JointLimits, LeaderState
from controller.teleop import HELD, TeleopConfig, Teleoperation, gripper_pct_for, leader_for, map_leader
from controller.types import ControlMode

LIMITS = JointLimits()


def _leader(joints, pct=100.0) -> LeaderState:
    return LeaderState(tuple(joints), pct, 0.0)


def test_documented_joint_mapping_and_held_j4():
    cfg = TeleopConfig()
    leader = _leader((0.1, 0.2, -0.3, 0.4, -0.5), pct=50.0)
    held = (9.0, 9.0, 9.0, 0.25, 9.0, 9.0)
    target = map_leader(cfg, LIMITS, leader, held)
    # pan→j1, lift→j2, elbow→j3, j4 held, wrist_flex→j5, wrist_roll→j6; offsets at mid-range.
    assert target.joints_rad == pytest.approx((0.1, 1.57 + 0.2, -1.4835 - 0.3, 0.25, 0.4, -0.5))
    assert target.leader_gripper_mm == pytest.approx(35.0)
    assert target.saturated == ()


def test_inverse_mapping_round_trips():
    cfg = TeleopConfig(sign=(-1.0, 1.0, 1.0, 1.0, -1.0, -1.0), gain=(0.9, 1.0, 1.1, 1.0, 1.0, 2.0))
    follower = (0.3, 1.4, -1.2, 0.0, 0.7, -0.2)
    leader = leader_for(cfg, follower)
    target = map_leader(cfg, LIMITS, _leader(leader), follower)
    assert target.joints_rad == pytest.approx(follower)
    assert gripper_pct_for(cfg, 35.0) == pytest.approx(50.0)
    assert gripper_pct_for(cfg, 90.0) == 100.0


def test_targets_beyond_the_follower_limits_are_saturated_and_reported():
    cfg = TeleopConfig()
    target = map_leader(cfg, LIMITS, _leader((3.0, 0.0, 2.0, 0.0, 0.0), pct=130.0), (0.0,) * 6)
    assert target.joints_rad[0] == pytest.approx(LIMITS.upper_rad[0])
    assert target.joints_rad[2] == pytest.approx(LIMITS.upper_rad[2])
    assert target.saturated == ("j1", "j3")
    assert target.leader_gripper_mm == pytest.approx(70.0)
    LIMITS.check(target.joints_rad)  # what teleop sends is always acceptable to the follower


def test_teleop_config_validation():
    with pytest.raises(ConfigError, match="source"):
        from_mapping(TeleopConfig, {"source": [0, 1, 2, HELD, 3, 3]})
    with pytest.raises(ConfigError, match="sign"):
        from_mapping(TeleopConfig, {"sign": [1, 1, 1, 1, 1, 0.5]})
    with pytest.raises(ConfigError, match="gain"):
        from_mapping(TeleopConfig, {"gain": [1, 1, 1, 1, 1, 0]})


def _teleop(mode: ControlMode) -> Teleoperation:
    follower = FollowerState((0.0, 1.2, -1.1, 0.3, 0.9, 0.0), 70.0, 0.0, True, False, 0.0)
    return Teleoperation(TeleopConfig(), LIMITS, mode, follower)


def test_j4_is_held_at_its_value_when_teleop_starts():
    teleop = _teleop(ControlMode.REFLEX)
    target = teleop.target(_leader((0.0, 0.0, 0.0, 0.0, 0.0)))
    assert target.joints_rad[3] == pytest.approx(0.3)


def test_manual_mode_buttons_own_the_gripper():
    teleop = _teleop(ControlMode.MANUAL)
    teleop.target(_leader((0.0,) * 5, pct=0.0))  # the leader gripper squeezed shut: ignored by the reflex
    teleop.buttons.press_close(3)
    teleop.buttons.press_open()
    intent = teleop.intent()
    assert intent.mode is ControlMode.MANUAL and intent.manual_steps == 2
    assert teleop.intent().manual_steps == 0  # presses are consumed once
    assert teleop.buttons.total_presses == 4


def test_reflex_mode_leader_gripper_is_the_intent_and_presses_are_dropped():
    teleop = _teleop(ControlMode.REFLEX)
    teleop.target(_leader((0.0,) * 5, pct=10.0))
    teleop.buttons.press_close(2)
    intent = teleop.intent()
    assert intent.mode is ControlMode.REFLEX and intent.manual_steps == 0
    assert intent.leader_gripper_mm == pytest.approx(7.0)
    teleop.set_mode(ControlMode.MANUAL)
    assert teleop.intent().manual_steps == 0  # nothing saved up from reflex mode
    assert math.isfinite(teleop.intent().leader_gripper_mm)

"""The whole live station in real-device mode against the wire-level fakes: the SO101 leader on a
pty servo bus, the Piper follower on piper_sdk over python-can's virtual bus with a fake firmware,
four UVC cameras from video files. Collects an episode end to end, then faults a device."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from controller.config_loader import from_mapping
from controller.hardware.fakes.piper_firmware import FakePiperFirmware
from controller.hardware.fakes.servo_bus import FakeServoBus
from controller.hardware.fakes.video import VideoFileCapture
from controller.hardware.so101_leader import LeaderCalibration, MotorCalibration
from controller.hardware.so101_leader.leader import JOINTS
from controller.reflex import ReflexConfig
from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig
from controller.station_config import StationConfig
from server.runtime import RuntimeConfig, RuntimeConflict, StationRuntime

_channels = itertools.count()
ARM_MIDDLE = 2047
GRIPPER_OPEN, GRIPPER_CLOSED = 2600, 1500
SLOW_HOST = {"stale_after_s": 3.0, "connect_timeout_s": 10.0}


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 30.0) -> str:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h))
    assert writer.isOpened(), "FFV1 (lossless) must be available in OpenCV's FFmpeg backend"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return str(path)


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("cams")
    rng = np.random.default_rng(3)
    scene = [rng.integers(0, 255, (120, 160, 3), dtype=np.uint8) for _ in range(10)]
    out = {"front_camera": _write_video(root / "front.avi", scene),
           "wrist_camera": _write_video(root / "wrist.avi", scene[::-1])}
    for k, side in enumerate(("tactile_left", "tactile_right")):
        gel = GelRenderer(RendererConfig(), seed=40 + k)
        frames = [gel.render(ContactState.no_contact()) for _ in range(45)]
        out[side] = _write_video(root / f"{side}.avi", frames)
    return out


@pytest.fixture()
def rig(tmp_path, videos):
    channel = f"station-e2e-{next(_channels)}-{time.monotonic_ns()}"
    firmware = FakePiperFirmware(channel, adapter_faults=True)
    servos = FakeServoBus()
    servos.set_actual({1: ARM_MIDDLE, 2: ARM_MIDDLE, 3: ARM_MIDDLE, 4: ARM_MIDDLE, 5: ARM_MIDDLE,
                       6: GRIPPER_OPEN})
    cal_dir = tmp_path / "calibration"
    motors = {name: MotorCalibration(sid, 0, 0, ARM_MIDDLE - 500, ARM_MIDDLE + 500)
              for sid, name in enumerate(JOINTS[:5], start=1)}
    motors["gripper"] = MotorCalibration(6, 0, 0, GRIPPER_CLOSED, GRIPPER_OPEN)
    LeaderCalibration(motors).save(cal_dir / "so101_leader" / "e2e.json")
    station = from_mapping(StationConfig, {
        "devices": {"follower": "piper", "leader": "so101", "front_camera": "uvc",
                    "wrist_camera": "uvc", "tactile_left": "uvc", "tactile_right": "uvc"},
        "hardware": {
            "follower": {"can_name": channel, "bustype": "virtual", "judge_flag": False,
                         "feedback_timeout_s": 0.3},  # a shared 2-core host delays the SDK thread
            "leader": {"device_id": "e2e", "calibration_dir": str(cal_dir),
                       "bus": {"port": servos.port, "timeout_s": 0.1}},
            # Generous staleness: the shared test host can starve a capture thread for a second.
            "front_camera": {"path": videos["front_camera"], "width": 160, "height": 120, **SLOW_HOST},
            "wrist_camera": {"path": videos["wrist_camera"], "width": 160, "height": 120, **SLOW_HOST},
            "tactile_left": {"path": videos["tactile_left"], **SLOW_HOST},
            "tactile_right": {"path": videos["tactile_right"], **SLOW_HOST},
        },
    })
    factories = {name: (lambda cfg: VideoFileCapture(cfg.path, fps=30.0)) for name in videos}
    # The shared 2-core test host can starve the tactile threads for several periods; a 1 s
    # staleness horizon keeps the reflex from faulting on that (the device faults are what is tested).
    reflex = ReflexConfig(stale_after_periods=25.0)
    runtime = StationRuntime(RuntimeConfig(data_dir=tmp_path / "data", station=station, reflex=reflex),
                             capture_factories=factories)
    try:
        runtime.start()
        yield runtime, firmware, servos
    finally:
        runtime.stop()
        servos.close()
        firmware.close()


def _wait(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_collect_an_episode_with_real_drivers_end_to_end(rig):
    runtime, firmware, servos = rig
    state = runtime.session_state()
    backends = {d["backend"] for n, d in state["devices"].items() if n != "sim_world"}
    assert backends == {"piper", "so101", "uvc"}
    assert all(d["fault"] is None and d["connected"] for d in state["devices"].values())
    assert state["devices"]["tactile_left"]["negotiated"].startswith("320x240")
    with pytest.raises(RuntimeConflict, match="real SO101"):
        runtime.set_leader([0.0] * 5, 50.0)
    with pytest.raises(RuntimeConflict, match="simulated leader"):
        runtime.run_scripted(record=True, task="x")

    servos.set_actual({1: ARM_MIDDLE + 400})  # the leader is away from the follower: arming refused
    with pytest.raises(RuntimeConflict, match="j1 would jump"):
        runtime.arm()
    servos.set_actual({1: ARM_MIDDLE})
    runtime.arm()
    runtime.start_recording("pick up the cup", operator="e2e")
    for k in range(1, 16):  # the operator turns the leader's shoulder pan slowly
        servos.set_actual({1: ARM_MIDDLE + 8 * k})
        time.sleep(0.1)
    # session_state() hands back its last snapshot (``busy``) while the teleop thread holds the lock
    # for more than 50 ms, which a loaded host does: that snapshot may predate the recording.
    assert _wait(lambda: (rec := runtime.session_state()["recording"]) is not None and rec["frames"] >= 10,
                 10.0)
    summary = runtime.stop_recording()
    assert summary["frames"] >= 10
    assert "suggested_outcome" not in summary  # no simulated scene to judge
    # The real follower was driven through the SDK's joint frames towards the leader's pan.
    assert firmware.received.get(0x155, 0) > 10 and firmware.joint_targets[0] > 1000
    episodes = runtime.episodes()
    assert len(episodes) == 1 and episodes[0]["length_frames"] == summary["frames"]
    data_files = list(runtime.dataset_root.rglob("*.parquet"))
    videos = list(runtime.dataset_root.rglob("*.mp4"))
    assert data_files and len(videos) >= 4


@pytest.mark.parametrize("fault", ["silent", "bus_off"])
def test_a_can_fault_faults_the_reflex_within_two_ticks_and_reconnect_recovers(rig, fault):
    runtime, firmware, servos = rig
    runtime.arm()
    servos.set_actual({6: GRIPPER_CLOSED})  # the operator closes the leader: the reflex closes
    rig_ = runtime._rig
    closing = _wait(lambda: (r := rig_.loop.latest()) is not None and r.state == "closing", 10.0)
    seen = [(r.state, r.events, r.metrics.error) for r in rig_.loop.history(300) if r.events]
    assert closing, seen
    before = rig_.loop.latest().step
    if fault == "silent":
        firmware.silent = True  # CAN cable pulled: no more feedback frames
    else:
        firmware.bus_off()  # the SocketCAN bus-off error frame; sends fail from now on
    assert _wait(lambda: runtime.session_state()["devices"]["follower"]["fault"] is not None, 2.0)
    faulted_at = rig_.station.faults.since("follower")
    assert _wait(lambda: rig_.loop.latest().state == "fault", 2.0)
    history = [r for r in rig_.loop.history(200) if r.step >= before]
    first_fault = next(r for r in history if r.state == "fault")
    ticks_after = [r for r in history if r.t_s >= faulted_at and r.step <= first_fault.step]
    assert len(ticks_after) <= 2, [(r.step, r.t_s, r.state) for r in ticks_after]
    assert any(e.startswith("fault:") for e in first_fault.events)
    # From the fault on, the gripper command never closes further.
    frozen = first_fault.command.position_mm
    time.sleep(0.3)
    later = [r for r in rig_.loop.history(50) if r.step > first_fault.step]
    assert later and all(r.command.position_mm >= frozen - 1e-9 for r in later)
    with pytest.raises(RuntimeConflict, match="device fault"):
        runtime.arm()

    if fault == "bus_off":
        assert "bus-off" in runtime.session_state()["devices"]["follower"]["fault"]
        firmware.recover()  # the kernel's restart-ms
    firmware.silent = False
    assert runtime.reconnect() == {}
    servos.set_actual({6: GRIPPER_OPEN})
    runtime.arm()  # re-arms the reflex too
    assert _wait(lambda: rig_.loop.latest().state in ("idle", "releasing"), 5.0)
    assert runtime.session_state()["devices"]["follower"]["fault"] is None


def test_an_unplugged_leader_is_a_fault_that_stops_the_follower_from_moving(rig):
    runtime, firmware, servos = rig
    runtime.arm()
    time.sleep(0.2)
    servos.unplugged = True
    assert _wait(lambda: runtime.session_state()["devices"]["leader"]["fault"] is not None, 2.0)
    sent = firmware.received.get(0x155, 0)
    time.sleep(0.3)
    assert firmware.received.get(0x155, 0) == sent  # no joint commands without a leader reading
    servos.unplugged = False
    runtime.reconnect("leader")
    assert runtime.session_state()["devices"]["leader"]["fault"] is None


def test_requests_do_not_queue_behind_a_blocked_leader_read(rig):
    """The tick reads the real devices outside the runtime lock: while the leader's serial read
    hangs, state-changing requests still go through."""
    import threading

    runtime, _firmware, _servos = rig
    runtime.arm()
    leader = runtime._rig.station.leader
    original = leader.read_state
    entered, release = threading.Event(), threading.Event()

    def hanging_read():
        entered.set()
        release.wait(20.0)
        return original()

    leader.read_state = hanging_read
    try:
        assert entered.wait(5.0), "the tick never read the leader"
        done = threading.Event()
        threading.Thread(target=lambda: (runtime.disarm(), done.set()), daemon=True).start()
        assert done.wait(10.0), "disarm waited for the tick's blocked leader read"
        assert not release.is_set() and runtime.session_state()["armed"] is False
    finally:
        release.set()
        leader.read_state = original

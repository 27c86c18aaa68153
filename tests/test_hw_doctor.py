"""``reflex-station doctor`` and ``calibrate leader`` against the fakes (in process: the virtual CAN
bus and the pty live in this process)."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np

from controller.hardware.doctor import run_doctor
from controller.hardware.fakes.piper_firmware import FakePiperFirmware
from controller.hardware.fakes.servo_bus import FakeServoBus
from controller.hardware.fakes.video import VideoFileCapture
from controller.station_config import load_station_config
from server.cli import main


def _toml(tmp_path, body: str):
    path = tmp_path / "station.toml"
    path.write_text(body)
    return str(path)


def test_doctor_checks_each_configured_device_and_prints_the_fix(tmp_path):
    video = tmp_path / "front.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120))
    for k in range(60):
        writer.write(np.full((120, 160, 3), k, dtype=np.uint8))
    writer.release()
    channel = f"doctor-{time.monotonic_ns()}"
    with FakeServoBus(ids=(1, 2, 3, 4, 6)) as servos, FakePiperFirmware(channel):
        config = _toml(tmp_path, f"""
[devices]
follower = "piper"
leader = "so101"
front_camera = "uvc"
wrist_camera = "uvc"

[hardware.follower]
can_name = "{channel}"
bustype = "virtual"
judge_flag = false
feedback_timeout_s = 0.3

[hardware.leader]
calibration_dir = "{tmp_path / 'cal'}"
[hardware.leader.bus]
port = "{servos.port}"
timeout_s = 0.3  # generous: the shared test host can delay the fake bus thread

[hardware.front_camera]
path = "{video}"

[hardware.wrist_camera]
path = "/dev/v4l/by-id/usb-missing-wrist-video-index0"
""")
        inventory, checks = run_doctor(
            load_station_config(config), grab_s=0.5,
            capture_factories={"front_camera": lambda c: VideoFileCapture(c.path, fps=30.0)},
        )
    out = "\n".join(inventory + [line for c in checks for line in c.lines()])
    assert "serial ports:" in out and "CAN interfaces:" in out and "cameras:" in out
    assert "[FAIL] leader: servos 5 did not answer (answered: 1:STS3215" in out
    assert "[FAIL] leader calibration: missing" in out and "reflex-station calibrate leader" in out
    assert "[ok] follower: feedback j1..j6" in out and "Hz" in out
    assert "[ok] front_camera:" in out and "negotiated 160x120 @ 30 fps MJPG" in out and "measured" in out
    assert "[FAIL] wrist_camera: /dev/v4l/by-id/usb-missing-wrist-video-index0 does not exist" in out
    assert "fix: set [hardware.wrist_camera] path" in out


def test_doctor_names_missing_can_and_wrong_baud(tmp_path, capsys):
    with FakeServoBus() as servos:
        config = _toml(tmp_path, f"""
[devices]
follower = "piper"
leader = "so101"
[hardware.follower]
can_name = "can-nonexistent9"
[hardware.leader.bus]
port = "{servos.port}"
baudrate = 500000
timeout_s = 0.02
""")
        # a pty has no baud rate, so every rate "works": the servos answer at the configured one
        assert main(["doctor", "--config", config, "--grab-s", "0.1"]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] follower: CAN interface can-nonexistent9 not found" in out
    assert "ip link set can-nonexistent9 up type can bitrate 1000000" in out
    assert "[ok] leader: 6 servos answered" in out


def test_calibrate_leader_saves_the_per_device_file(tmp_path, capsys):
    with FakeServoBus() as servos:
        servos.set_actual({sid: 1800 + 50 * sid for sid in range(1, 7)})
        config = _toml(tmp_path, f"""
[hardware.leader]
device_id = "bench-leader"
calibration_dir = "{tmp_path / 'cal'}"
[hardware.leader.bus]
port = "{servos.port}"
timeout_s = 0.2
""")
        import threading

        stop = threading.Event()

        def sweep():  # the operator moves every joint once the homing pose has been read
            while servos.servos[1].registers["Homing_Offset"] == 0 and not stop.is_set():
                time.sleep(0.005)
            k = 0
            while not stop.is_set():
                k += 1
                servos.set_actual({sid: 1800 + 50 * sid + (200 if k % 2 else -200) for sid in range(1, 7)})
                time.sleep(0.02)

        mover = threading.Thread(target=sweep, daemon=True)
        mover.start()
        try:
            code = main(["calibrate", "leader", "--config", config, "--no-prompt", "--quiet",
                         "--sweep-s", "1.0"])
        finally:
            stop.set()
            mover.join(1.0)
    captured = capsys.readouterr()
    out = captured.out
    assert code == 0, captured.err
    path = tmp_path / "cal" / "so101_leader" / "bench-leader.json"
    assert f"saved {path}" in out
    data = json.loads(path.read_text())
    assert data["shoulder_pan"]["id"] == 1 and data["gripper"]["id"] == 6
    assert data["shoulder_pan"]["homing_offset"] == 1850 - 2047
    assert data["wrist_roll"]["range_min"] == 0 and data["wrist_roll"]["range_max"] == 4095
    assert data["elbow_flex"]["range_max"] - data["elbow_flex"]["range_min"] >= 300

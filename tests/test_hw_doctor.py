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


def test_doctor_names_missing_can(tmp_path, capsys):
    with FakeServoBus() as servos:
        config = _toml(tmp_path, f"""
[devices]
follower = "piper"
leader = "so101"
[hardware.follower]
can_name = "can-nonexistent9"
[hardware.leader.bus]
port = "{servos.port}"
timeout_s = 0.2
""")
        assert main(["doctor", "--config", config, "--grab-s", "0.1"]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] follower: CAN interface can-nonexistent9 not found" in out
    assert "ip link set can-nonexistent9 up type can bitrate 1000000" in out
    assert "[ok] leader: 6 servos answered" in out


def test_pty_carries_the_baud_rate_the_client_sets():
    """The baud scan's fake relies on this: a Linux pty master reads back the slave's line speed."""
    import serial

    from controller.hardware.fakes.servo_bus import pty_line_baud

    with FakeServoBus() as servos:
        for baud in (115_200, 128_000, 1_000_000):  # 128 000 is a non-standard rate (termios2 BOTHER)
            port = serial.Serial(servos.port, baud, timeout=0)
            try:
                assert pty_line_baud(servos._master) == baud
            finally:
                port.close()


def test_doctor_baud_scan_finds_the_rate_the_servos_answer_at(tmp_path, capsys):
    # The servos answer only at 115 200 baud (the pty carries the rate the driver sets).
    with FakeServoBus(baudrate=115_200) as servos:
        config = _toml(tmp_path, f"""
[devices]
leader = "so101"
[hardware.leader.bus]
port = "{servos.port}"
baudrate = 1000000
timeout_s = 0.05
""")
        assert main(["doctor", "--config", config, "--grab-s", "0.1"]) == 1
        heard = list(servos.bauds_heard)
    out = capsys.readouterr().out
    assert "[FAIL] leader: no servo answered on" in out and "at 1000000 baud" in out
    assert "fix: the servos answer at 115200 baud: set [hardware.leader.bus] baudrate = 115200" in out
    # the scan really changed the line rate: configured rate first, then the codes' rates in order
    assert heard[0] == 1_000_000 and heard[-1] == 115_200 and 500_000 in heard


def test_doctor_baud_scan_with_nothing_answering_says_to_power_the_bus(tmp_path, capsys):
    with FakeServoBus(baudrate=9_600) as servos:  # a rate the STS3215 codes do not have
        config = _toml(tmp_path, f"""
[devices]
leader = "so101"
[hardware.leader.bus]
port = "{servos.port}"
timeout_s = 0.02
""")
        assert main(["doctor", "--config", config, "--grab-s", "0.1"]) == 1
    out = capsys.readouterr().out
    assert "no servo answered" in out and "power the servo bus" in out


def _ip_json(name: str, state: str, bitrate: int | None, kind: str = "can") -> str:
    """``ip -details -json link show NAME`` as iproute2 prints it for a SocketCAN adapter
    (trimmed to the fields the doctor reads plus their neighbours)."""
    info_data: dict = {"ctrlmode": [], "state": state, "berr_counter": {"tx": 0, "rx": 0}, "restart_ms": 0}
    if bitrate is not None:
        info_data["bittiming"] = {"bitrate": bitrate, "sample_point": "0.875", "tq": 125,
                                  "prop_seg": 6, "phase_seg1": 7, "phase_seg2": 2, "sjw": 1, "brp": 10}
    return json.dumps([{"ifindex": 5, "ifname": name, "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"],
                        "mtu": 16, "qdisc": "pfifo_fast", "operstate": "UP", "link_type": "can",
                        "linkinfo": {"info_kind": kind, "info_data": info_data}}])


def _can_view(tmp_path, interfaces: dict[str, tuple[str, str, int | None]]):
    """A /sys/class/net tree (``type`` 280 = ARPHRD_CAN, ``operstate``) beside an Ethernet port,
    and recorded ``ip`` output per interface."""
    from controller.hardware.doctor import CanSystemView

    root = tmp_path / "sys-class-net"
    (root / "eth0").mkdir(parents=True)
    (root / "eth0" / "type").write_text("1\n")
    (root / "eth0" / "operstate").write_text("up\n")
    for name, (operstate, _, _) in interfaces.items():
        (root / name).mkdir()
        (root / name / "type").write_text("280\n")
        (root / name / "operstate").write_text(operstate + "\n")
    calls: list[str] = []

    def ip_details(name: str) -> str:
        calls.append(name)
        _, state, bitrate = interfaces[name]
        return _ip_json(name, state, bitrate)

    return CanSystemView(sys_class_net=root, ip_details=ip_details), calls


def _follower_config(tmp_path):
    return load_station_config(_toml(tmp_path, """
[devices]
follower = "piper"
[hardware.follower]
can_name = "can0"
"""))


def _doctor_lines(config, view) -> str:
    inventory, checks = run_doctor(config, grab_s=0.1, can_view=view)
    return "\n".join(inventory + [line for c in checks for line in c.lines()])


def test_doctor_can_missing_can0_lists_what_is_there(tmp_path):
    view, _ = _can_view(tmp_path, {"can1": ("up", "ERROR-ACTIVE", 1_000_000)})
    out = _doctor_lines(_follower_config(tmp_path), view)
    assert "CAN interfaces: can1 (up, ERROR-ACTIVE, 1000000 bit/s)" in out  # eth0 is not CAN
    assert "[FAIL] follower: CAN interface can0 not found (present: can1)" in out
    assert ("fix: plug in the Piper's USB-CAN adapter, then sudo ip link set can0 up type can bitrate "
            "1000000 (or piper_sdk's can_activate.sh)") in out


def test_doctor_can_interface_down(tmp_path):
    view, _ = _can_view(tmp_path, {"can0": ("down", "STOPPED", 1_000_000)})
    out = _doctor_lines(_follower_config(tmp_path), view)
    assert "[FAIL] follower: can0 is down" in out
    assert "fix: sudo ip link set can0 up type can bitrate 1000000" in out


def test_doctor_can_wrong_bitrate(tmp_path):
    view, calls = _can_view(tmp_path, {"can0": ("up", "ERROR-ACTIVE", 500_000)})
    out = _doctor_lines(_follower_config(tmp_path), view)
    assert "can0" in calls
    assert "[FAIL] follower: can0 runs at 500000 bit/s, the Piper at 1 Mbit/s" in out
    assert "fix: sudo ip link set can0 down; sudo ip link set can0 up type can bitrate 1000000" in out


def test_doctor_can_bus_off_and_error_passive(tmp_path):
    view, _ = _can_view(tmp_path, {"can0": ("up", "BUS-OFF", 1_000_000)})
    out = _doctor_lines(_follower_config(tmp_path), view)
    assert "[FAIL] follower: can0 is bus-off" in out and "restart-ms 100" in out and "termination" in out
    view, _ = _can_view(tmp_path / "b", {"can0": ("up", "ERROR-PASSIVE", 1_000_000)})
    out = _doctor_lines(_follower_config(tmp_path), view)
    assert "[FAIL] follower: can0 is error-passive" in out and "fix: check termination" in out


def test_parse_ip_can_details_of_unparsable_output_is_empty():
    from controller.hardware.doctor import parse_ip_can_details

    assert parse_ip_can_details("") == {} and parse_ip_can_details("Device \"can0\" does not exist.") == {}
    assert parse_ip_can_details(_ip_json("vcan0", "", None, kind="vcan"))["bitrate"] is None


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

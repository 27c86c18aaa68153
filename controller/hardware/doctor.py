"""``reflex-station doctor``: what hardware is there, does every configured device answer, and how to
fix what does not.

It lists serial ports, CAN interfaces and cameras, then checks each device whose backend is real:
the leader (port, permissions, a ping of every servo, a baud-rate scan when none answers, the
calibration file), the follower (``can0`` present, up, at 1 Mbit/s, not bus-off; one feedback frame
and its rate) and each camera (stable path, permissions, frames grabbed for ``grab_s`` and the real
fps against the requested one). Each problem comes with its fix.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.hardware.interfaces import DeviceError
from controller.station_config import Backend, StationConfig


@dataclass(frozen=True, slots=True)
class Check:
    device: str
    ok: bool
    detail: str
    fix: str = ""

    def lines(self) -> list[str]:
        out = [f"[{'ok' if self.ok else 'FAIL'}] {self.device}: {self.detail}"]
        if self.fix:
            out.append(f"       fix: {self.fix}")
        return out


# --- inventory ------------------------------------------------------------------------------------


def serial_ports() -> list[str]:
    from serial.tools import list_ports

    ports = [f"{p.device} ({p.description})" for p in list_ports.comports()]
    ports += [f"{p} -> {os.path.realpath(p)}" for p in sorted(glob.glob("/dev/serial/by-id/*"))]
    return ports


def ip_details_json(name: str) -> str:
    """``ip -details -json link show NAME`` (iproute2), or "" when ``ip`` is missing or fails."""
    if shutil.which("ip") is None:
        return ""
    try:
        return subprocess.run(["ip", "-details", "-json", "link", "show", name], capture_output=True,
                              text=True, timeout=2.0, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


@dataclass(frozen=True, slots=True)
class CanSystemView:
    """Where the CAN inventory comes from: ``/sys/class/net`` and ``ip -details -json link``.
    Injected in tests with a directory tree and recorded ``ip`` output."""

    sys_class_net: Path = Path("/sys/class/net")
    ip_details: Callable[[str], str] = ip_details_json

    def interfaces(self) -> list[dict[str, Any]]:
        """SocketCAN interfaces (``type`` 280, ARPHRD_CAN) with operstate, controller state and
        bitrate when ``ip`` reports them."""
        out = []
        for net in sorted(self.sys_class_net.glob("*")):
            try:
                if (net / "type").read_text().strip() != "280":
                    continue
                operstate = (net / "operstate").read_text().strip()
            except OSError:
                continue
            info: dict[str, Any] = {"name": net.name, "operstate": operstate}
            info.update(parse_ip_can_details(self.ip_details(net.name)))
            out.append(info)
        return out


def parse_ip_can_details(raw: str) -> dict[str, Any]:
    """``state`` (ERROR-ACTIVE, ERROR-PASSIVE, BUS-OFF…), ``bitrate`` and ``kind`` (can, vcan)
    from iproute2's JSON; {} when it does not parse."""
    try:
        link = json.loads(raw)[0].get("linkinfo", {})
    except (ValueError, IndexError, AttributeError):
        return {}
    data = link.get("info_data") or {}
    return {"kind": link.get("info_kind"), "state": data.get("state"),
            "bitrate": (data.get("bittiming") or {}).get("bitrate")}


def can_interfaces(view: CanSystemView | None = None) -> list[dict[str, Any]]:
    return (view or CanSystemView()).interfaces()


def cameras() -> list[str]:
    stable = [f"{p} -> {os.path.realpath(p)}" for p in sorted(glob.glob("/dev/v4l/by-id/*"))]
    return stable + sorted(glob.glob("/dev/video*"))


# --- device checks --------------------------------------------------------------------------------


def check_leader(config: StationConfig) -> list[Check]:
    from controller.hardware.feetech import FeetechBus, FeetechBusConfig
    from controller.hardware.feetech.protocol import BAUD_CODES

    cfg = config.hardware.leader
    port = cfg.bus.port
    if not os.path.exists(port):
        fix = "plug the SO101 board in; set [hardware.leader.bus] port to its /dev/serial/by-id/ path"
        return [Check("leader", False, f"serial port {port} does not exist", fix)]
    if not os.access(port, os.R_OK | os.W_OK):
        return [Check("leader", False, f"no permission to open {port}",
                      "sudo usermod -aG dialout $USER (then log in again)")]
    checks: list[Check] = []
    bus = FeetechBus(cfg.bus, "leader")
    try:
        bus.connect()
    except DeviceError as exc:
        fix = "check the cable and that no other program holds the port"
        return [Check("leader", False, exc.reason, fix)]
    try:
        answered, missing = [], []
        for sid in cfg.motor_ids:
            try:
                model = bus.ping(sid)
                answered.append(f"{sid}:{'STS3215' if model == 777 else model}")
            except DeviceError:
                missing.append(sid)
    finally:
        bus.close()
    if not answered:
        found = None
        for baud in BAUD_CODES.values():
            if baud == cfg.bus.baudrate:
                continue
            probe = FeetechBus(FeetechBusConfig(port=port, baudrate=baud, timeout_s=0.02, retries=0))
            try:
                probe.connect()
                probe.ping(cfg.motor_ids[0])
                found = baud
            except DeviceError:
                pass
            finally:
                probe.close()
            if found:
                break
        fix = (f"the servos answer at {found} baud: set [hardware.leader.bus] baudrate = {found}"
               if found else "power the servo bus (the SO101 board needs its 5 V supply) and check the ids")
        checks.append(Check("leader", False, f"no servo answered on {port} at {cfg.bus.baudrate} baud", fix))
        return checks
    if missing:
        checks.append(Check("leader", False, f"servos {', '.join(map(str, missing))} did not answer "
                            f"(answered: {', '.join(answered)})",
                            "check the daisy-chain cable to those servos and their ids"))
    else:
        detail = f"{len(answered)} servos answered on {port}: {', '.join(answered)}"
        checks.append(Check("leader", True, detail))
    if cfg.calibration_path.exists():
        checks.append(Check("leader calibration", True, str(cfg.calibration_path)))
    else:
        checks.append(Check("leader calibration", False, f"missing {cfg.calibration_path}",
                            "reflex-station calibrate leader --config <station.toml>"))
    return checks


def check_follower(config: StationConfig, can_view: CanSystemView | None = None) -> list[Check]:
    from controller.hardware.piper import PiperFollower

    cfg = config.hardware.follower
    if cfg.bustype == "socketcan":
        ifaces = {i["name"]: i for i in can_interfaces(can_view)}
        iface = ifaces.get(cfg.can_name)
        up = f"sudo ip link set {cfg.can_name} up type can bitrate 1000000"
        activate = f"{up} (or piper_sdk's can_activate.sh)"
        if iface is None:
            return [Check("follower", False, f"CAN interface {cfg.can_name} not found "
                          f"(present: {', '.join(ifaces) or 'none'})",
                          f"plug in the Piper's USB-CAN adapter, then {activate}")]
        if iface["operstate"] == "down":
            return [Check("follower", False, f"{cfg.can_name} is down", activate)]
        if iface.get("bitrate") not in (None, 1_000_000):
            detail = f"{cfg.can_name} runs at {iface['bitrate']} bit/s, the Piper at 1 Mbit/s"
            return [Check("follower", False, detail, f"sudo ip link set {cfg.can_name} down; {activate}")]
        if iface.get("state") == "BUS-OFF":
            fix = (f"check termination (120 Ω at each end) and wiring, then sudo ip link set {cfg.can_name} "
                   f"down; {up} restart-ms 100 (the kernel then recovers from bus-off by itself)")
            return [Check("follower", False, f"{cfg.can_name} is bus-off", fix)]
        if iface.get("state") == "ERROR-PASSIVE":
            fix = "check termination (120 Ω at each end), the cable and that the arm is powered"
            return [Check("follower", False, f"{cfg.can_name} is error-passive (frames are not acknowledged)",
                          fix)]
    follower = PiperFollower(cfg, config.joint_limits, config.gripper_limits)
    try:
        follower.connect()
        state = follower.read_state()
        time.sleep(0.5)  # let the SDK's rate counters settle
        joint_hz, gripper_hz = follower.feedback_hz()
    except DeviceError as exc:
        fix = "power the arm; check the CAN cable is on the arm's port"
        return [Check("follower", False, exc.reason, fix)]
    finally:
        follower.close()
    detail = (f"feedback j1..j6 = {', '.join(f'{v:.3f}' for v in state.joints_rad)} rad, gripper "
              f"{state.gripper_opening_mm:.1f} mm; joints {joint_hz:.0f} Hz, gripper {gripper_hz:.0f} Hz")
    if min(joint_hz, gripper_hz) < cfg.min_feedback_hz:
        return [Check("follower", False, detail + f" (< {cfg.min_feedback_hz:g} Hz)",
                      "the host misses CAN frames: close other CAN readers, check the CPU load")]
    return [Check("follower", True, detail)]


def check_camera(name: str, config: StationConfig, grab_s: float = 1.0,
                 capture_factory: Any = None) -> list[Check]:
    backend = getattr(config.devices, name)
    if backend is Backend.REALSENSE:
        from controller.hardware.realsense import RealSenseCamera

        cam: Any = RealSenseCamera(config.hardware.wrist_realsense, name)
        path = f"RealSense {config.hardware.wrist_realsense.serial}"
    else:
        from controller.hardware.opencv_camera import OpenCVCamera

        cam_cfg = getattr(config.hardware, name)
        path = cam_cfg.path
        if not os.path.exists(path):
            listing = ", ".join(glob.glob("/dev/v4l/by-id/*")) or "none"
            fix = f"set [hardware.{name}] path to one of: {listing}"
            return [Check(name, False, f"{path} does not exist", fix)]
        if not os.access(path, os.R_OK):
            return [Check(name, False, f"no permission to read {path}", "sudo usermod -aG video $USER")]
        cam = OpenCVCamera(cam_cfg, name, capture_factory=capture_factory)
    checks: list[Check] = []
    if path.startswith("/dev/video"):
        checks.append(Check(name, False, f"{path} is numbered by plug order and can swap with another camera",
                            "use its /dev/v4l/by-id/... path"))
    try:
        cam.connect()
        first = cam.latest_frame()
        t0 = time.monotonic()
        time.sleep(grab_s)
        last = cam.latest_frame()
        elapsed = time.monotonic() - t0
    except DeviceError as exc:
        return [*checks, Check(name, False, exc.reason, "check the cable and that no other program uses it")]
    finally:
        cam.close()
    frames = 0 if first is None or last is None else last.seq - first.seq
    fps = frames / elapsed if elapsed > 0 else 0.0
    negotiated = getattr(cam, "negotiated", None)
    mode = negotiated.describe() if negotiated is not None else "?"
    wanted = getattr(cam.config, "fps", None)
    detail = f"{path}: negotiated {mode}, measured {fps:.1f} fps"
    if wanted and fps < 0.8 * wanted:
        checks.append(Check(name, False, detail + f" (asked {wanted:g})",
                            "use MJPG, a lower resolution, or another USB controller (bandwidth)"))
    else:
        checks.append(Check(name, True, detail))
    return checks


def run_doctor(config: StationConfig, grab_s: float = 1.0,
               capture_factories: dict[str, Any] | None = None,
               can_view: CanSystemView | None = None) -> tuple[list[str], list[Check]]:
    """(inventory lines, checks of the configured real devices); ``capture_factories`` replace
    ``cv2.VideoCapture`` per camera and ``can_view`` the system's CAN view (tests)."""
    inventory = ["serial ports: " + (", ".join(serial_ports()) or "none"),
                 "CAN interfaces: " + (", ".join(
                     f"{i['name']} ({i['operstate']}" + (f", {i['state']}" if i.get("state") else "")
                     + (f", {i['bitrate']} bit/s" if i.get("bitrate") else "") + ")"
                     for i in can_interfaces(can_view)) or "none"),
                 "cameras: " + (", ".join(cameras()) or "none")]
    checks: list[Check] = []
    devices = config.devices
    if devices.leader is Backend.SO101:
        checks += check_leader(config)
    if devices.follower is Backend.PIPER:
        checks += check_follower(config, can_view)
    for name in ("front_camera", "wrist_camera", "tactile_left", "tactile_right"):
        if getattr(devices, name) is not Backend.SIM:
            checks += check_camera(name, config, grab_s, (capture_factories or {}).get(name))
    simulated = devices.simulated()
    if simulated:
        checks.append(Check("simulated", True, ", ".join(simulated)))
    return inventory, checks

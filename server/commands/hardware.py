"""``reflex-station doctor`` and ``reflex-station calibrate leader`` (registered in ``server.cli``)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def _load(path: str | None):
    from controller.station_config import StationConfig, load_station_config

    return StationConfig() if path is None else load_station_config(path)


def _run_doctor(args: argparse.Namespace) -> int:
    from controller.config_loader import ConfigError
    from controller.hardware.doctor import run_doctor
    from server.cli import EXIT_MISMATCH, EXIT_OK, fail

    try:
        config = _load(args.config)
    except ConfigError as exc:
        return fail("doctor", str(exc))
    inventory, checks = run_doctor(config, grab_s=args.grab_s)
    for line in inventory:
        print(line)
    for check in checks:
        for line in check.lines():
            print(line)
    bad = [c for c in checks if not c.ok]
    print(f"{len(checks) - len(bad)} ok, {len(bad)} problem(s)")
    return EXIT_MISMATCH if bad else EXIT_OK


def _run_calibrate(args: argparse.Namespace) -> int:
    from controller.config_loader import ConfigError
    from controller.hardware.feetech import FeetechBus
    from controller.hardware.interfaces import DeviceError
    from controller.hardware.so101_leader import calibrate_leader
    from controller.hardware.so101_leader.calibration import CalibrationFileError
    from controller.hardware.so101_leader.leader import JOINTS
    from server.cli import EXIT_OK, fail

    try:
        config = _load(args.config)
    except ConfigError as exc:
        return fail("calibrate", str(exc))
    cfg = config.hardware.leader
    bus = FeetechBus(cfg.bus, "leader")

    def wait_middle() -> None:
        print("Hold the leader in the middle of every joint's range (gripper half open).")
        if not args.no_prompt:
            input("Press Enter when it is there... ")
        print(f"Now move every joint through its whole range for {args.sweep_s:g} s (wrist_roll: any).")

    def show(ticks: dict[str, int]) -> None:
        if not args.quiet:
            print("\r" + " ".join(f"{k}={v:4d}" for k, v in ticks.items()), end="", file=sys.stderr)

    try:
        bus.connect()
        try:
            calibration = calibrate_leader(bus, JOINTS, cfg.motor_ids, wait_middle=wait_middle,
                                           sweep_s=args.sweep_s, on_sample=show)
        finally:
            bus.close()
    except (DeviceError, CalibrationFileError) as exc:
        return fail("calibrate", str(exc))
    calibration.save(cfg.calibration_path)
    print()
    for name, m in calibration.motors.items():
        print(f"{name:>14}: id {m.id} homing_offset {m.homing_offset:+5d} range {m.range_min}..{m.range_max}")
    print(f"saved {cfg.calibration_path}")
    return EXIT_OK


def register(subparsers: Any) -> None:
    doctor = subparsers.add_parser(
        "doctor", help="list serial ports, CAN interfaces and cameras; check every configured device",
        description="Inventory of the hardware this machine sees, then a check of each device the "
        "station TOML selects (servo pings, one Piper feedback frame, camera frames and real fps), "
        "each problem with its fix. Exit 0: all ok; 1: problems printed; 2: bad config.",
    )
    doctor.add_argument("--config", help="station TOML (default: the simulated station)")
    doctor.add_argument("--grab-s", type=float, default=1.0, help="seconds of frames per camera")
    doctor.set_defaults(handler=_run_doctor)

    calibrate = subparsers.add_parser("calibrate", help="calibrate a device (the SO101 leader)")
    calibrate.add_argument("device", choices=["leader"])
    calibrate.add_argument("--config", help="station TOML with [hardware.leader]")
    calibrate.add_argument("--sweep-s", type=float, default=20.0, help="seconds to sweep the joints")
    calibrate.add_argument("--no-prompt", action="store_true", help="do not wait for Enter")
    calibrate.add_argument("--quiet", action="store_true", help="no live readout")
    calibrate.set_defaults(handler=_run_calibrate)

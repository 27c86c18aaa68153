"""Hardware driver speed against the wire-level fakes (no hardware needed).

Prints: the SO101 leader's 6-servo sync-read time over a pty (the host-side cost of one leader
reading; a real USB adapter adds 1–16 ms, hardware.md §1.6), the Piper feedback rate the SDK
measures against the fake firmware (200 Hz sent), and ``read_state`` cost (the loop calls it every
tick), beside ``benchmarks/machine_reference.py``'s fixed workload. Run:
``PYTHONPATH=. python benchmarks/bench_hardware.py``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine_reference import measure_reference
from controller.hardware.fakes.piper_firmware import FakePiperFirmware
from controller.hardware.fakes.servo_bus import FakeServoBus
from controller.hardware.feetech import FeetechBus, FeetechBusConfig
from controller.hardware.interfaces import GripperLimits, JointLimits
from controller.hardware.piper import PiperFollower, PiperFollowerConfig


def bench_sync_read(n: int = 300) -> list[float]:
    with FakeServoBus() as servos:
        bus = FeetechBus(FeetechBusConfig(port=servos.port, timeout_s=0.1))
        bus.connect()
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            bus.sync_read("Present_Position", (1, 2, 3, 4, 5, 6))
            times.append((time.perf_counter() - t0) * 1e3)
        bus.close()
    return times


def bench_piper(seconds: float = 2.0) -> tuple[float, float, float]:
    channel = f"bench-{time.monotonic_ns()}"
    with FakePiperFirmware(channel):
        follower = PiperFollower(PiperFollowerConfig(can_name=channel, bustype="virtual", judge_flag=False,
                                                     feedback_timeout_s=0.5), JointLimits(), GripperLimits())
        follower.connect()
        time.sleep(seconds)
        joint_hz, gripper_hz = follower.feedback_hz()
        t0 = time.perf_counter()
        for _ in range(1000):
            follower.read_state()
        read_us = (time.perf_counter() - t0) * 1e3
        follower.close()
    return joint_hz, gripper_hz, read_us


def main() -> None:
    print(measure_reference().line())
    times = bench_sync_read()
    q = statistics.quantiles(times, n=100)
    print(f"SO101 6-servo sync-read over a pty: median {statistics.median(times):.3f} ms, "
          f"p99 {q[98]:.3f} ms ({len(times)} reads)")
    joint_hz, gripper_hz, read_us = bench_piper()
    print(f"Piper feedback via piper_sdk on virtual CAN (fake firmware aims at 200 Hz): joints "
          f"{joint_hz:.0f} Hz, gripper {gripper_hz:.0f} Hz; read_state {read_us:.1f} µs per call")
    print(measure_reference().line())


if __name__ == "__main__":
    main()

"""The RealSense driver's real code path against a fake ``pyrealsense2`` in ``sys.modules``.

What the fake's API was checked against (``controller/hardware/fakes/realsense.py``):

- librealsense ``rs_pipeline.h`` (docs.ros.org librealsense2 API, ``rs2_pipeline_wait_for_frames``):
  "timeout_ms: Max time in milliseconds to wait until an exception will be thrown"; pyrealsense2
  surfaces that exception as ``RuntimeError``, whose text public code matches as
  ``"Frame didn't arrive within <ms>"`` (and reports for unplugged cameras too);
  ``rs2_pipeline_try_wait_for_frames`` is the non-raising variant (not used); the ``rs2::pipeline``
  member list (docs.ros.org librealsense2 ``classrs2_1_1pipeline-members``) gives
  ``wait_for_frames(unsigned int timeout_ms=RS2_DEFAULT_TIMEOUT)``, ``start(const config&)``,
  ``stop()``, ``get_active_profile()`` (the fake's default, 15000 ms, is that constant);
- public pyrealsense2 code: ``cfg.enable_stream(rs.stream.color, 640, 480, rs.format.bgr8, 30)``,
  ``profile = pipeline.start(cfg)``, ``profile.get_stream(rs.stream.color).as_video_stream_profile()``
  with ``width() height() fps() format()``, ``frames.get_color_frame()``,
  ``np.asanyarray(color.get_data())``;
- lerobot's RealSense camera (hardware.md §3.1): ``enable_device(serial)``, serial as the stable id.
"""

from __future__ import annotations

import sys
import time

import pytest

from controller.assembly import build_devices
from controller.config_loader import from_mapping
from controller.hardware.fakes.realsense import FakeRealSenseCamera
from controller.hardware.interfaces import Camera, DeviceError
from controller.hardware.realsense import RealSenseCamera, RealSenseCameraConfig
from controller.sim.station import RealtimeDriver
from controller.station_config import StationConfig

SERIAL = "123456789012"


@pytest.fixture()
def realsense(monkeypatch):
    device = FakeRealSenseCamera(SERIAL)
    monkeypatch.setitem(sys.modules, "pyrealsense2", device.module())
    return device


def _camera(**overrides) -> RealSenseCamera:
    fields = {"serial": SERIAL, "stale_after_s": 0.1, "wait_timeout_ms": 50, **overrides}
    return RealSenseCamera(RealSenseCameraConfig(**fields))


def _time_to_fault(cam: RealSenseCamera, timeout_s: float = 3.0) -> tuple[float, str]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            cam.latest_frame()
        except DeviceError as exc:
            return time.monotonic() - t0, exc.reason
        time.sleep(0.005)
    return float("inf"), ""


def test_streams_frames_and_reports_the_negotiated_mode(realsense):
    cam = _camera()
    assert isinstance(cam, Camera)
    cam.connect()
    try:
        assert cam.negotiated is not None and cam.negotiated.describe() == "640x480 @ 30 fps bgr8"
        first = cam.latest_frame()
        time.sleep(0.3)
        later = cam.latest_frame()
        assert first is not None and later is not None and later.seq > first.seq
        assert later.image.shape == (480, 640, 3) and not later.image.flags.writeable
        assert 15.0 < cam.measured_fps() < 40.0
    finally:
        cam.close()
    assert realsense.started == 1 and realsense.stopped == 1


def test_an_unresolvable_rate_falls_back_to_what_the_link_offers_and_says_so(realsense):
    cam = _camera(width=1280, height=720, fps=30)  # this camera offers 1280x720 at 15 fps only
    cam.connect()
    try:
        assert cam.negotiated.describe() == "1280x720 @ 15 fps bgr8"
    finally:
        cam.close()


def test_a_size_the_camera_lacks_and_a_wrong_serial_are_refused_with_the_reason(realsense):
    with pytest.raises(DeviceError, match=r"800x600 BGR8 not available \(Couldn't resolve requests\)"):
        _camera(width=800, height=600).connect()
    with pytest.raises(DeviceError, match=r"not found .*rs-enumerate-devices"):
        _camera(serial="999").connect()


def test_a_stall_faults_within_the_stale_horizon_and_recovers_on_reconnect(realsense):
    cam = _camera()
    cam.connect()
    try:
        time.sleep(0.1)
        realsense.stalled = True  # wait_for_frames now times out (RuntimeError); device still listed
        latency, reason = _time_to_fault(cam)
        # the fault budget: stale_after_s plus two 25 Hz ticks, plus 0.15 s for a loaded test host
        assert latency < 0.1 + 0.08 + 0.15 and "no new frame" in reason
        time.sleep(0.4)  # 5 consecutive 50 ms timeouts latch the error
        with pytest.raises(DeviceError, match=r"consecutive frame timeouts .*Frame didn't arrive within 50"):
            cam.latest_frame()
        realsense.stalled = False
        cam.close()
        cam.connect()
        assert cam.latest_frame() is not None
    finally:
        cam.close()


def test_unplug_latches_at_the_first_timeout_and_close_never_hangs(realsense):
    cam = _camera(stale_after_s=2.0)  # staleness would be slow: the device list tells first
    cam.connect()
    realsense.unplugged = True
    latency, reason = _time_to_fault(cam)
    # one 50 ms wait_for_frames timeout, two ticks, 0.15 s for a loaded host: far below stale_after_s
    assert latency < 0.05 + 0.08 + 0.15 and "unplugged (gone from the device list" in reason
    t0 = time.monotonic()
    cam.close()
    assert time.monotonic() - t0 < 0.5
    with pytest.raises(DeviceError, match="not found"):
        cam.connect()


def test_the_station_assembly_wires_a_realsense_wrist_camera(realsense):
    config = from_mapping(StationConfig, {
        "devices": {"wrist_camera": "realsense"},
        "hardware": {"wrist_realsense": {"serial": SERIAL, "stale_after_s": 0.2}},
    })
    devices = build_devices(config)
    assert isinstance(devices.wrist_camera, RealSenseCamera)
    driver = RealtimeDriver(devices.sim)  # real drivers share the wall-paced station clock
    driver.start()
    devices.wrist_camera.connect()
    try:
        status = devices.status()["wrist_camera"]
        assert status["backend"] == "realsense" and status["negotiated"] == "640x480 @ 30 fps bgr8"
        realsense.stalled = True
        deadline = time.monotonic() + 2.0
        while "wrist_camera" not in devices.faults.active():
            assert time.monotonic() < deadline
            devices.poll_cameras()
            time.sleep(0.04)
        realsense.stalled = False
        devices.reconnect("wrist_camera")
        assert devices.faults.active() == {}
    finally:
        driver.stop()
        devices.close_all()

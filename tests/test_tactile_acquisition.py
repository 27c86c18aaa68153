"""Background tactile workers, the non-blocking dual pipeline, parallel processing, live calibration."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest

from controller.sim.tactile_render import ContactState, GelRenderer
from controller.tactile import (
    CalibrationError,
    DualTactilePipeline,
    DualTactileProcessor,
    SensorCalibration,
    SensorWorker,
    TactileConfig,
    TactileProcessor,
    calibrate,
    calibrate_from_source,
)
from controller.types import Frame, SideMetrics

CONFIG = TactileConfig()
WAIT_S = 10.0  # generous: the machine running the tests may be loaded


def _wait_until(condition: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


class RenderedSource:
    """Frame source over a renderer: ``push`` makes a new frame the latest one."""

    def __init__(self, seed: int) -> None:
        self.renderer = GelRenderer(seed=seed)
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._seq = 0
        self.calls = 0

    def push(self, state: ContactState) -> Frame:
        self._seq += 1
        frame = Frame(self.renderer.render(state), self._seq, 0.04 * self._seq)
        with self._lock:
            self._latest = frame
        return frame

    def latest_frame(self) -> Frame | None:
        with self._lock:
            self.calls += 1
            return self._latest


Calibrations = tuple[SensorCalibration, SensorCalibration]
Sources = tuple[RenderedSource, RenderedSource]


class BlockingSource:
    """A camera read that hangs until released."""

    def __init__(self) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()

    def latest_frame(self) -> Frame | None:
        self.entered.set()
        self.release.wait(30.0)
        return None


class FailingSource:
    def latest_frame(self) -> Frame | None:
        raise RuntimeError("camera unplugged")


class ExplodingProcessor:
    sensor = "left"

    def process(self, frame: Frame | None) -> SideMetrics:
        raise ZeroDivisionError("bug in processing")


@pytest.fixture(scope="module")
def calibrations() -> Calibrations:
    result = []
    for name, seed in (("left", 1), ("right", 2)):
        source = RenderedSource(seed)
        frames = [source.push(ContactState.no_contact()) for _ in range(CONFIG.calibration_frames)]
        result.append(calibrate(frames, CONFIG, name))
    return result[0], result[1]


@pytest.fixture
def sources() -> Sources:
    return RenderedSource(1), RenderedSource(2)


@pytest.fixture
def pipeline(calibrations: Calibrations,
             sources: Sources) -> Iterator[DualTactilePipeline]:
    left = SensorWorker(sources[0], TactileProcessor(calibrations[0], CONFIG))
    right = SensorWorker(sources[1], TactileProcessor(calibrations[1], CONFIG))
    pipe = DualTactilePipeline(left, right)
    yield pipe
    pipe.stop()


def test_before_the_first_frame_latest_is_failed_with_no_frame_yet(pipeline: DualTactilePipeline) -> None:
    pipeline.start()
    metrics = pipeline.latest()
    assert not metrics.valid
    assert "no frame yet" in (metrics.left.error or "")
    assert "no frame yet" in (metrics.right.error or "")


def test_workers_process_new_frames_and_latest_pairs_them(pipeline: DualTactilePipeline,
                                                          sources: Sources) -> None:
    pipeline.start()
    left_frame = sources[0].push(ContactState(normal_force_n=0.3, cx=0.4))
    right_frame = sources[1].push(ContactState(normal_force_n=0.2, cx=-0.4))
    assert _wait_until(lambda: pipeline.latest().left.seq == left_frame.seq
                       and pipeline.latest().right.seq == right_frame.seq)
    metrics = pipeline.latest()
    assert metrics.valid
    assert metrics.left.cop_x > 0.2 and metrics.right.cop_x < -0.2
    assert metrics.left.fn > metrics.right.fn > 1.0
    assert metrics.t_s == pytest.approx(min(left_frame.t_host_s, right_frame.t_host_s))


def test_a_frame_is_processed_once_however_often_it_is_polled(
        pipeline: DualTactilePipeline, sources: Sources) -> None:
    pipeline.start()
    sources[0].push(ContactState(normal_force_n=0.3))
    assert _wait_until(lambda: pipeline.left.processed_count == 1)
    polls = sources[0].calls
    assert _wait_until(lambda: sources[0].calls > polls + 20)  # polled again and again ...
    assert pipeline.left.processed_count == 1  # ... but the same seq is not processed twice
    sources[0].push(ContactState(normal_force_n=0.4))
    assert _wait_until(lambda: pipeline.left.processed_count == 2)


def test_latest_never_waits_for_a_hanging_camera(calibrations: Calibrations,
                                                 sources: Sources) -> None:
    blocking = BlockingSource()
    left = SensorWorker(blocking, TactileProcessor(calibrations[0], CONFIG))
    right = SensorWorker(sources[1], TactileProcessor(calibrations[1], CONFIG))
    pipeline = DualTactilePipeline(left, right)
    pipeline.start()
    try:
        assert blocking.entered.wait(WAIT_S)  # the left worker is now stuck inside the camera read
        results: list[object] = []
        reader = threading.Thread(target=lambda: results.append(pipeline.latest()))
        reader.start()
        reader.join(WAIT_S)
        assert not reader.is_alive(), "latest() blocked on the camera read"
        assert "no frame yet" in (results[0].left.error or "")  # type: ignore[attr-defined]
    finally:
        blocking.release.set()
        assert pipeline.stop()


def test_source_exception_becomes_failed_metrics_and_worker_keeps_running(
        calibrations: Calibrations) -> None:
    worker = SensorWorker(FailingSource(), TactileProcessor(calibrations[0], CONFIG))
    worker.start()
    try:
        assert _wait_until(lambda: "camera unplugged" in (worker.latest().error or ""))
        assert not worker.latest().valid
        assert worker.running
        assert worker.error_count >= 1
    finally:
        assert worker.stop()
    assert not worker.running


def test_processing_exception_becomes_failed_metrics(sources: Sources) -> None:
    worker = SensorWorker(sources[0], ExplodingProcessor(), name="left")  # type: ignore[arg-type]
    worker.start()
    try:
        frame = sources[0].push(ContactState(normal_force_n=0.2))
        assert _wait_until(lambda: worker.latest().seq == frame.seq)
        metrics = worker.latest()
        assert not metrics.valid
        assert "ZeroDivisionError: bug in processing" in (metrics.error or "")
        assert worker.running
    finally:
        worker.stop()


def test_bad_frame_from_the_source_is_reported(calibrations: Calibrations) -> None:
    class WrongShapeSource:
        def latest_frame(self) -> Frame | None:
            return Frame(GelRenderer(seed=1).background[:100], 1, 0.0)

    worker = SensorWorker(WrongShapeSource(), TactileProcessor(calibrations[0], CONFIG))
    worker.start()
    try:
        assert _wait_until(lambda: "shape" in (worker.latest().error or ""))
    finally:
        worker.stop()


def test_dual_processor_matches_sequential_processing(
        calibrations: Calibrations) -> None:
    left_source, right_source = RenderedSource(5), RenderedSource(6)
    pairs = []
    for k in range(8):
        shear = 0.4 * k if k < 6 else 3.5  # growing shear, then a jump (slip)
        pairs.append((left_source.push(ContactState(normal_force_n=0.1 + 0.04 * k, shear_x_px=shear)),
                      right_source.push(ContactState(normal_force_n=0.3, cy=0.2, shear_y_px=-shear))))
    pairs.append((None, right_source.push(ContactState.no_contact())))
    sequential_left = TactileProcessor(calibrations[0], CONFIG)
    sequential_right = TactileProcessor(calibrations[1], CONFIG)
    expected = [(sequential_left.process(a), sequential_right.process(b)) for a, b in pairs]
    with DualTactileProcessor(TactileProcessor(calibrations[0], CONFIG),
                              TactileProcessor(calibrations[1], CONFIG)) as dual:
        got = [dual.process(a, b) for a, b in pairs]
    for metrics, (left, right) in zip(got, expected, strict=True):
        assert metrics.left == left or (metrics.left.error == left.error and left.error is not None)
        assert metrics.right == right
    assert any(m.slip for m in got)


def test_dual_processor_reports_a_processing_bug_as_a_failed_side(
        calibrations: Calibrations) -> None:
    source = RenderedSource(7)
    with DualTactileProcessor(TactileProcessor(calibrations[0], CONFIG),
                              ExplodingProcessor()) as dual:  # type: ignore[arg-type]
        metrics = dual.process(source.push(ContactState(normal_force_n=0.2)), None)
    assert metrics.left.valid
    assert "bug in processing" in (metrics.right.error or "")


def test_calibrate_from_source_collects_distinct_frames() -> None:
    source = RenderedSource(9)
    source.push(ContactState.no_contact())

    def sleep(_: float) -> None:
        source.push(ContactState.no_contact())  # the camera delivers while we wait

    calibration = calibrate_from_source(source, CONFIG, "left", sleep=sleep)
    assert calibration.frames_used == CONFIG.calibration_frames
    assert calibration.sensor == "left"


def test_calibrate_from_source_times_out_when_frames_stop() -> None:
    source = RenderedSource(10)
    for _ in range(5):
        source.push(ContactState.no_contact())
    now = [0.0]

    def sleep(seconds: float) -> None:
        now[0] += seconds  # injected clock: no real waiting

    with pytest.raises(CalibrationError, match=r"got 1 of 30 frames within 2 s") as info:
        calibrate_from_source(source, CONFIG, "right", timeout_s=2.0, clock=lambda: now[0], sleep=sleep)
    assert info.value.sensor == "right"


def test_calibrate_from_source_reports_a_failing_camera() -> None:
    with pytest.raises(CalibrationError, match="camera unplugged"):
        calibrate_from_source(FailingSource(), CONFIG, "left", clock=lambda: 0.0, sleep=lambda _: None)


def test_worker_rejects_a_non_positive_poll_interval(calibrations: Calibrations, sources: Sources) -> None:
    with pytest.raises(ValueError, match="poll_interval_s"):
        SensorWorker(sources[0], TactileProcessor(calibrations[0], CONFIG), poll_interval_s=0.0)


def _catch_up_pipeline(calibrations: Calibrations, sources: Sources,
                       left_processor: object | None = None) -> DualTactilePipeline:
    def worker(side: int, processor: object | None) -> SensorWorker:
        return SensorWorker(sources[side], processor or TactileProcessor(calibrations[side], CONFIG),  # type: ignore[arg-type]
                            catch_up_processor=TactileProcessor(calibrations[side], CONFIG))
    return DualTactilePipeline(worker(0, left_processor), worker(1, None))


def test_fresh_provider_processes_a_waiting_frame_when_the_worker_is_behind(
        calibrations: Calibrations, sources: Sources) -> None:
    """Workers not started = workers stalled: the loop's provider processes the arrived frames."""
    pipeline = _catch_up_pipeline(calibrations, sources)
    now = [0.0]
    provide = pipeline.fresh_provider(lambda: now[0], catch_up_after_s=0.04)
    first = (sources[0].push(ContactState(normal_force_n=0.3)), sources[1].push(ContactState.no_contact()))
    now[0] = first[0].t_host_s + 0.01
    metrics = provide()
    assert (metrics.left.seq, metrics.right.seq) == (first[0].seq, first[1].seq)
    assert metrics.left.valid and metrics.left.fn > metrics.right.fn
    assert pipeline.left.caught_up_count == pipeline.right.caught_up_count == 1
    # No newer frame: nothing is processed again, whatever the age.
    now[0] += 1.0
    assert provide().left.seq == first[0].seq
    assert pipeline.left.caught_up_count == 1
    # Fresh enough metrics are used as they are even when a newer frame is waiting.
    second = sources[0].push(ContactState(normal_force_n=0.3, shear_x_px=2.0))
    now[0] = first[0].t_host_s + 0.03
    assert provide().left.seq == first[0].seq
    now[0] = second.t_host_s + 0.001  # first is now 41 ms old
    caught = provide().left
    assert caught.seq == second.seq
    assert pipeline.left.caught_up_count == 2
    # The slip change is measured against the frame before (the published one), as the worker would.
    reference = TactileProcessor(calibrations[0], CONFIG)
    reference.process(first[0])
    assert caught.shear_change_px == pytest.approx(reference.process(second).shear_change_px)
    assert caught.shear_change_px > 0.0


def test_fresh_provider_without_a_catch_up_processor_is_latest(pipeline: DualTactilePipeline,
                                                               sources: Sources) -> None:
    frame = sources[0].push(ContactState(normal_force_n=0.3))
    metrics = pipeline.fresh_provider(lambda: frame.t_host_s + 1.0, 0.04)()
    assert "no frame yet" in (metrics.left.error or "")


class GatedProcessor:
    """A processor that blocks inside ``process`` until released (a worker stalled mid-frame)."""

    def __init__(self, inner: TactileProcessor) -> None:
        self.inner = inner
        self.sensor = inner.sensor
        self.entered = threading.Event()
        self.release = threading.Event()

    def process(self, frame: Frame | None) -> SideMetrics:
        self.entered.set()
        self.release.wait(30.0)
        return self.inner.process(frame)


def test_catch_up_never_waits_for_a_worker_stalled_mid_frame(calibrations: Calibrations,
                                                             sources: Sources) -> None:
    gated = GatedProcessor(TactileProcessor(calibrations[0], CONFIG))
    pipeline = _catch_up_pipeline(calibrations, sources, left_processor=gated)
    worker = pipeline.left
    frame = sources[0].push(ContactState(normal_force_n=0.3))
    worker.start()
    try:
        assert gated.entered.wait(WAIT_S)
        t0 = time.monotonic()
        metrics = worker.latest_within(frame.t_host_s + 1.0, 0.04)
        assert time.monotonic() - t0 < 2.0
        assert metrics.valid and metrics.seq == frame.seq and metrics.fn > 0.0
        assert worker.caught_up_count == 1
        gated.release.set()
        assert _wait_until(lambda: worker.processed_count == 1)
        assert worker.latest() == metrics  # the worker's late result for the same frame is not newer
        # An older frame's late result never replaces a newer one either.
        newer = sources[0].push(ContactState(normal_force_n=0.2))
        assert _wait_until(lambda: worker.latest().seq == newer.seq)
    finally:
        gated.release.set()
        worker.stop()


def test_fresh_provider_rejects_a_non_positive_catch_up_age(pipeline: DualTactilePipeline) -> None:
    with pytest.raises(ValueError, match="catch_up_after_s"):
        pipeline.fresh_provider(time.monotonic, 0.0)

"""Rendering the simulated image streams in a second process gives the very same frames, and fails
loudly — never hangs — when that process fails."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Iterator

import numpy as np
import pytest

from controller.sim.episode import EpisodeConfig, EpisodeRunner, FrameRecord
from controller.sim.render_process import (
    ALL_STREAMS,
    CAMERAS_ONLY,
    MIN_RING,
    SLOTS_PER_STREAM,
    RenderProcess,
    RenderProcessError,
    decode_payload,
    encode_payload,
)
from controller.sim.station import STREAMS, ReadGrid, SimStation, StationHardware
from controller.sim.tactile_render import ContactState
from controller.station_config import StationConfig
from controller.types import ControlMode


@pytest.fixture(scope="module")
def hardware() -> StationHardware:
    return StationHardware()


@pytest.fixture(scope="module")
def all_streams() -> Iterator[RenderProcess]:
    with RenderProcess(StationConfig(), ALL_STREAMS) as renderer:
        renderer.prepare("plastic_cup")
        yield renderer


def _station_frames(hardware: StationHardware, renderer: RenderProcess | None) -> dict[str, list[np.ndarray]]:
    """Every frame of the four streams over 1.5 s of a scripted closing gripper."""
    station = SimStation(seed=4, hardware=hardware)
    station.connect_all()
    station.follower.enable()
    if renderer is not None:
        station.render_ahead(renderer)
    frames: dict[str, list[np.ndarray]] = {name: [] for name in STREAMS}
    last = dict.fromkeys(STREAMS, -1)
    t = 0.0
    while t < 1.5:
        t += 0.01
        if abs(t - 0.5) < 0.005:
            station.follower.command_gripper(20.0, 1.0)
        station.advance_to(t)
        for name in STREAMS:
            for frame in getattr(station, name).frames_after(last[name]):
                frames[name].append(frame.image)
                last[name] = frame.seq
    return frames


@pytest.mark.parametrize("groups", [ALL_STREAMS, CAMERAS_ONLY], ids=["all-streams", "cameras-only"])
def test_a_render_process_draws_the_same_frames(hardware: StationHardware, all_streams: RenderProcess,
                                                groups) -> None:
    local = _station_frames(hardware, None)
    if groups is ALL_STREAMS:
        remote = _station_frames(hardware, all_streams)
    else:
        with RenderProcess(StationConfig(), groups) as renderer:
            remote = _station_frames(hardware, renderer)
    for name in STREAMS:
        assert len(local[name]) == len(remote[name]) >= 40
        for a, b in zip(local[name], remote[name], strict=True):
            assert a.shape == b.shape and np.array_equal(a, b), name
        assert not remote[name][-1].flags.writeable  # frames are read-only, like local ones


def _grid_reads(hardware: StationHardware, renderer: RenderProcess | None, grid: ReadGrid,
                off_grid: bool = False) -> tuple[SimStation, list[tuple[str, int, bytes]]]:
    """The two cameras read with ``latest_frame`` on ``grid`` for 2 s (with ``off_grid`` also
    halfway between), rendered ahead only where a grid read returns the frame."""
    station = SimStation(seed=4, hardware=hardware)
    station.connect_all()
    station.follower.enable()
    cameras = ("front_camera", "wrist_camera")
    if renderer is not None:
        station.render_ahead(renderer, cameras, grid, cameras)
    reads = []
    times = [grid.start_s + k * grid.period_s for k in range(60)]
    if off_grid:
        times = sorted([*times, *(t + 0.5 * grid.period_s for t in times)])
    closing = False
    for t in times:
        if t >= 0.7 and not closing:
            station.follower.command_gripper(20.0, 1.0)
            closing = True
        station.advance_to(t)
        for name in cameras:
            frame = getattr(station, name).latest_frame()
            if frame is not None:
                reads.append((name, frame.seq, frame.image.tobytes()))
    return station, reads


def test_frames_that_no_read_returns_are_not_rendered_ahead(hardware: StationHardware,
                                                            all_streams: RenderProcess,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    submitted: list[tuple[str, int]] = []
    submit = all_streams.submit

    def counted(stream, cup_name, payload, seq):
        submitted.append((stream, seq))
        return submit(stream, cup_name, payload, seq)

    monkeypatch.setattr(all_streams, "submit", counted)
    # Reads 1 ms after a front frame's nominal arrival (latency 50 ms + phase 4 ms): the jitter
    # often delays a frame past its read, and the next frame then overtakes it.
    grid = ReadGrid(0.055, 1.0 / 30.0)
    _, local = _grid_reads(hardware, None, grid)
    station, remote = _grid_reads(hardware, all_streams, grid)
    assert remote == local and len(local) > 100
    front = station.front_camera
    assert front.skipped_unread > 3 and front.misjudged == 0
    read = {(name, seq) for name, seq, _ in local}
    assert read <= set(submitted)
    # Only the last frames (their reads would come after the end) are drawn and not read.
    assert len(set(submitted) - read) <= 6
    # Reads the schedule did not announce get their frames all the same (drawn in this process).
    _, local = _grid_reads(hardware, None, grid, off_grid=True)
    station, remote = _grid_reads(hardware, all_streams, grid, off_grid=True)
    assert remote == local
    assert station.front_camera.misjudged >= 1


class Digest:
    """Episode sink hashing every image as it comes (an episode's frames are ~0.8 GB)."""

    def __init__(self) -> None:
        self.sha = hashlib.sha1()
        self.frames = 0

    def __call__(self, record: FrameRecord) -> None:
        self.frames += 1
        for key in sorted(record.images):
            frame = record.images[key]
            if frame is not None:
                self.sha.update(key.encode())
                self.sha.update(frame.image.tobytes())


def test_an_episode_with_a_render_process_is_the_same_episode(hardware: StationHardware,
                                                              all_streams: RenderProcess) -> None:
    config = EpisodeConfig(mode=ControlMode.REFLEX, seed=2)
    local_digest, remote_digest = Digest(), Digest()
    local = EpisodeRunner(config, hardware=hardware).run(local_digest)
    runner = EpisodeRunner(config, hardware=hardware, renderer=all_streams)
    remote = runner.run(remote_digest)
    assert remote.outcome == local.outcome and remote.frames == local.frames == local_digest.frames > 100
    assert remote_digest.sha.hexdigest() == local_digest.sha.hexdigest()
    # The cameras' frames that no record reads were not drawn; every frame a record read was.
    assert all(stream.misjudged == 0 for stream in runner.station.streams)
    assert runner.station.front_camera.skipped_unread > 0


def test_a_failed_render_raises_with_the_workers_traceback(all_streams: RenderProcess) -> None:
    result = all_streams.submit("front_camera", "plastic_cup", "not a world snapshot", 7)
    with pytest.raises(RenderProcessError, match="front_camera frame 7 failed") as info:
        result()
    assert "Traceback" in str(info.value)
    # The worker keeps serving the next frames.
    station = SimStation(seed=1)
    ok = all_streams.submit("front_camera", "plastic_cup", station.world.snapshot(), 8)
    assert ok().shape == (480, 640, 3)


def test_a_dead_render_process_is_reported_not_waited_for() -> None:
    renderer = RenderProcess(StationConfig(), CAMERAS_ONLY)
    try:
        renderer._workers[0].process.kill()  # the worker dies (OOM killer, a crash)
        renderer._workers[0].process.join(10.0)
        station = SimStation(seed=1)
        t0 = time.monotonic()
        with pytest.raises(RenderProcessError, match="not answering"):
            renderer.submit("front_camera", "plastic_cup", station.world.snapshot(), 0)()
        assert time.monotonic() - t0 < 20.0
    finally:
        renderer.close()
    with pytest.raises(RenderProcessError, match="closed"):
        renderer.submit("front_camera", "plastic_cup", None, 1)


def test_render_process_arguments_are_checked(hardware: StationHardware, all_streams: RenderProcess) -> None:
    with pytest.raises(ValueError, match="render groups"):
        RenderProcess(StationConfig(), (("front_camera", "thermal_camera"),))
    with pytest.raises(ValueError, match="two render groups"):
        RenderProcess(StationConfig(), (("front_camera",), ("front_camera",)))
    with pytest.raises(ValueError, match="unknown object"):
        all_streams.prepare("mug")
    other = StationConfig()
    other = type(other)(sim=type(other.sim)(seed=99))
    with pytest.raises(ValueError, match="different station config"):
        SimStation(other).render_ahead(all_streams)


def test_jobs_are_encoded_without_loss() -> None:
    station = SimStation(seed=3)
    station.connect_all()
    station.follower.enable()
    station.follower.command_gripper(30.0, 1.0)
    station.advance_to(0.3)
    snapshot = station.world.snapshot()
    assert decode_payload(encode_payload(snapshot)) == snapshot
    state = ContactState(0.31, 0.1, -0.2, 0.3, 0.35, 0.05, 0.4, -0.1)
    assert decode_payload(encode_payload(state)) == state
    assert decode_payload(encode_payload("anything else")) == "anything else"


def _tactile_frame(renderer: RenderProcess, seq: int) -> np.ndarray:
    state = ContactState(0.2 + 0.001 * seq, 0.0, 0.0, 0.25, 0.36)
    return renderer.submit("tactile_left", "plastic_cup", state, seq)()


def test_a_frame_held_by_its_reader_is_never_drawn_over(all_streams: RenderProcess) -> None:
    # Frames are views of their slot, leased while any view of them lives; a reader that holds
    # more than the leasable slots gets copies, so the ring never runs short.
    held = []
    copied0 = all_streams.copied
    for seq in range(2 * SLOTS_PER_STREAM):
        frame = _tactile_frame(all_streams, seq)
        assert not frame.flags.writeable
        if seq == 0:
            with pytest.raises(ValueError):
                frame.flags.writeable = True  # a read-only mapping: nobody writes a slot through it
        held.append((frame, frame.copy()))
    assert all_streams.copied - copied0 >= 2 * SLOTS_PER_STREAM - (SLOTS_PER_STREAM - MIN_RING)
    part = held[0][0][100:120]  # a part of a leased frame keeps its slot leased too
    expected = held[0][1][100:120]
    for frame, copy in held:
        assert np.array_equal(frame, copy)
    held.clear()
    copied1 = all_streams.copied
    for seq in range(2 * SLOTS_PER_STREAM, 4 * SLOTS_PER_STREAM):
        _tactile_frame(all_streams, seq)  # read and dropped at once: views again, no copies
    assert all_streams.copied == copied1
    assert np.array_equal(part, expected)


def test_frames_outlive_their_render_process() -> None:
    with RenderProcess(StationConfig(), (("tactile_left",),)) as renderer:
        frame = _tactile_frame(renderer, 5)
        copy = frame.copy()
    assert np.array_equal(frame, copy)

"""The simulated station: one world, its six devices and the clock they share.

``SimStation.advance_to(t)`` steps the world and lets every image stream take the exposures that
fall due, so the devices see a consistent time line. Two ways to drive it:

* headless (``controller.sim.episode``): the caller advances simulated time as fast as it can and
  uses ``now_s`` as the injected clock of the control loop — much faster than real time;
* live (``RealtimeDriver``): a thread advances the world with the wall clock, and the devices are read
  by the station's own threads exactly like real hardware.

All device state is guarded by ``lock`` (re-entrant), so both modes are safe.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.config_loader import validate_tree
from controller.sim.devices import (
    FrameStream,
    SimFollowerArm,
    SimLeaderArm,
    contact_state,
    unavailable_backend,
)
from controller.sim.hardware import STREAM_TAGS, STREAMS, StationHardware
from controller.sim.render_process import RenderProcess
from controller.sim.scenario import Scenario, sample_scenario
from controller.sim.seeds import Stream, episode_rng
from controller.sim.world import SimWorld, WorldSnapshot
from controller.station_config import StationConfig


@dataclass(frozen=True, slots=True)
class ReadGrid:
    """A reader's schedule: it reads at ``advance_to(start_s + k * period_s)``, k = 0, 1, ...
    (the headless runner's frame records)."""

    start_s: float
    period_s: float


class SimStation:
    """World + follower, leader, front and wrist cameras and the two tactile sensors."""

    def __init__(
        self,
        config: StationConfig | None = None,
        scenario: Scenario | None = None,
        seed: int | None = None,
        hardware: StationHardware | None = None,
        simulate_all: bool = False,
    ) -> None:
        """``simulate_all``: build every device simulated whatever ``[devices]`` says (the assembly,
        ``controller.assembly.build_devices``, then uses only the ones selected as ``sim``)."""
        self.config = config or (hardware.config if hardware is not None else StationConfig())
        validate_tree(self.config)
        if hardware is not None and hardware.config != self.config:
            raise ValueError("the shared StationHardware was built for a different station config")
        for device in ("follower", "leader", "front_camera", "wrist_camera", "tactile_left", "tactile_right"):
            backend = getattr(self.config.devices, device)
            if backend.value != "sim" and not simulate_all:
                raise unavailable_backend(device, backend.value)
        sim = self.config.sim
        self.seed = sim.seed if seed is None else seed
        # The devices' identity (gel texture, camera noise banks and their per-frame windows) comes
        # from the station seed: the same physical sensors serve every episode of a session, so one
        # tactile calibration is valid for all of them. The episode seed drives the world.
        self.hardware = hardware or StationHardware(self.config)
        self.hardware_seed = sim.seed
        self.scenario = scenario or sample_scenario(self.seed, sim.object, sim.disturbance)
        self.lock = threading.RLock()
        self.world = SimWorld(self.scenario, sim.world, seed=self.seed)
        cup = self.scenario.cup
        pad = sim.world.pad
        self.follower = SimFollowerArm(
            self, self.config.joint_limits, self.config.gripper_limits, sim.follower_feedback_hz
        )
        self.leader = SimLeaderArm(self)
        self._snapshot_step = -1
        self._snapshot: WorldSnapshot | None = None

        def timing_rng(name: str) -> np.random.Generator:
            # The episode's own delivery draws (jitter, drops), independent of the mode.
            return episode_rng(self.seed, Stream.FRAMES, STREAM_TAGS[name])

        def camera(name: str, cfg) -> FrameStream:
            render = self.hardware.stream_renderer(name, cup)
            return FrameStream(
                self, name, cfg.fps, cfg.latency_s, cfg.phase_s, render, self._shared_snapshot,
                cfg.timing, timing_rng(name),
            )

        def tactile(name: str, left: bool, cfg) -> FrameStream:
            gel = self.scenario.gel_left if left else self.scenario.gel_right

            scaled = gel.gain != 1.0 or gel.drift_per_s != 0.0

            def capture() -> object:
                contact = self.world.contacts()[0 if left else 1]
                # This gel's response today: the image shows gain(t) x the force (the renderer's
                # depth is linear in it by default); only in contact (``ContactState.in_contact``).
                touching = (contact.normal_force_n > 0.0 and contact.semi_width_m > 0.0
                            and contact.semi_length_m > 0.0)
                gain = gel.gain_at(self.world.t_s) if scaled and touching else None
                return contact_state(contact, pad, mirror=not left, gain=gain)

            render = self.hardware.stream_renderer(name, cup)
            stream = FrameStream(
                self, name, cfg.fps, cfg.latency_s, cfg.phase_s, render, capture, cfg.timing, timing_rng(name)
            )
            # exposed for cache statistics
            stream.gel = self.hardware.tactile_left if left else self.hardware.tactile_right  # type: ignore[attr-defined]
            return stream

        self.front_camera = camera("front_camera", sim.front_camera)
        self.wrist_camera = camera("wrist_camera", sim.wrist_camera)
        self.tactile_left = tactile("tactile_left", True, sim.tactile_left)
        self.tactile_right = tactile("tactile_right", False, sim.tactile_right)
        self.streams = (self.front_camera, self.wrist_camera, self.tactile_left, self.tactile_right)
        self._step_hooks: list[Callable[[], None]] = []
        self._renderer: RenderProcess | None = None
        for stream in self.streams:
            stream.expose(self.world.t_s)

    @property
    def now_s(self) -> float:
        """Station time (s): the simulated clock every device and the control loop share."""
        return self.world.t_s

    def clock(self) -> float:
        return self.world.t_s

    def connect_all(self) -> None:
        for device in (self.follower, self.leader, *self.streams):
            device.connect()

    def close_all(self) -> None:
        for device in (self.follower, self.leader, *self.streams):
            device.close()

    def render_ahead(self, renderer: RenderProcess | None, streams: tuple[str, ...] = STREAMS,
                     sampled_at: ReadGrid | None = None, sampled: tuple[str, ...] = ()) -> None:
        """Render the exposures of ``streams`` in ``renderer`` (a process of this station config)
        as they are taken — for headless runs that read every frame; None: render on first read.

        ``sampled``: those of ``streams`` read only by ``latest_frame`` on the grid ``sampled_at``;
        their frames that no read of the grid will return (a newer one arrives first) are not
        rendered ahead (drawn here if read after all: the same frame either way)."""
        if renderer is not None and renderer.config != self.config:
            raise ValueError("the render process was started for a different station config")
        cup_name = self.scenario.cup.name
        if renderer is not None:
            streams = tuple(n for n in streams if n in renderer.streams)
        self._renderer = renderer
        read_between = None if sampled_at is None else self._read_between(sampled_at)
        for name in streams:
            stream: FrameStream = getattr(self, name)
            if renderer is None:
                stream.render_ahead(None)
            else:
                stream.render_ahead(
                    lambda payload, seq, name=name: renderer.submit(name, cup_name, payload, seq),
                    read_between if name in sampled else None,
                )

    def _read_between(self, grid: ReadGrid) -> Callable[[float, float], bool]:
        """Whether a read on ``grid`` falls at a station time ``now`` with ``arrival <= now + 1e-12
        < next_arrival`` (``FrameStream.latest_frame``'s test), ``now`` being the time of the physics
        step ``advance_to`` stops at for each grid time."""
        dt, start, period = self.world.dt_s, grid.start_s, grid.period_s

        def read_between(arrival_s: float, next_arrival_s: float) -> bool:
            k = max(0, math.floor((arrival_s - start) / period) - 1)
            while True:
                now = self._physics_step_at(start + k * period) * dt  # world.t_s there
                if now + 1e-12 >= next_arrival_s:
                    return False
                if now + 1e-12 >= arrival_s:
                    return True
                k += 1

        return read_between

    def add_step_hook(self, hook: Callable[[], None]) -> None:
        """Run ``hook()`` after every physics step (under the lock); used by recorders of ground truth."""
        self._step_hooks.append(hook)

    def _shared_snapshot(self) -> WorldSnapshot:
        # Both cameras exposing on the same physics step share one snapshot.
        if self._snapshot_step != self.world.steps or self._snapshot is None:
            self._snapshot = self.world.snapshot()
            self._snapshot_step = self.world.steps
        return self._snapshot

    def _physics_step_at(self, t_s: float) -> int:
        """The physics step ``advance_to(t_s)`` stops at."""
        return round(t_s * self.world.config.physics_hz)

    def advance_to(self, t_s: float) -> None:
        """Step the world to ``t_s``, taking every exposure that falls due on the way."""
        world = self.world
        target = self._physics_step_at(t_s)
        streams = self.streams
        hooks = self._step_hooks
        with self.lock:
            next_exposure = min(stream.next_capture_s for stream in streams)
            dt = world.dt_s
            while world.steps < target:
                world.step()
                now = world.steps * dt  # world.t_s
                if now + 1e-12 >= next_exposure:
                    for stream in streams:
                        if stream.next_capture_s <= now + 1e-12:
                            stream.expose(now)
                    next_exposure = min(stream.next_capture_s for stream in streams)
                for hook in hooks:
                    hook()
            if self._renderer is not None:
                self._renderer.flush()  # the exposures just taken go to the render process at once


class RealtimeDriver:
    """Advances a ``SimStation`` with the wall clock on a background thread (live station).

    ``rate`` scales simulated time against the wall clock (1.0 = real time). When the host stalls (a
    garbage collection, a busy CPU) the world catches up by at most ``max_catch_up_s`` and drops the
    rest (counted in ``dropped_s``): the simulated world pauses rather than leaps. A leap would age
    every tactile frame at once by the stall — no real sensor does that — and fault the reflex on a
    stale frame that only the simulator made stale. The default is half a 25 Hz control period.
    """

    def __init__(
        self,
        station: SimStation,
        rate: float = 1.0,
        tick_s: float = 0.002,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        max_catch_up_s: float = 0.02,
    ) -> None:
        if rate <= 0 or tick_s <= 0 or max_catch_up_s <= 0:
            raise ValueError("rate, tick_s and max_catch_up_s must be > 0")
        self._station = station
        self._rate = rate
        self._tick_s = tick_s
        self._clock = clock
        self._sleep = sleep
        self._max_catch_up_s = max_catch_up_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.dropped_s = 0.0
        """Simulated time skipped because the host fell more than ``max_catch_up_s`` behind."""

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("realtime driver already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-world", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        try:
            wall0 = self._clock()
            sim0 = self._station.now_s
            while not self._stop.is_set():
                wanted = sim0 + (self._clock() - wall0) * self._rate - self.dropped_s
                behind = wanted - self._station.now_s
                if behind > self._max_catch_up_s:
                    self.dropped_s += behind - self._max_catch_up_s
                    wanted = self._station.now_s + self._max_catch_up_s
                self._station.advance_to(wanted)
                self._sleep(self._tick_s)
        except BaseException as exc:  # kept for the owner to report; the thread must not die silently
            self.error = exc

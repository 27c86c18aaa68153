"""Simulated devices implementing ``controller.hardware.interfaces`` on top of a ``SimStation``.

They behave like the real ones where the station can tell: a follower that must be connected and
enabled before it moves and that refuses out-of-range targets, a leader read with encoder
quantization, cameras and tactile sensors that deliver a new frame at their own rate and phase,
``latency_s`` after exposure, stamped with the host arrival time and a growing sequence number.
Frames are rendered lazily from the world snapshot taken at exposure time, so an unread frame costs
nothing and a read one looks exactly as it would have (rendering is a pure function of the snapshot
and the frame's seed).
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, replace
from typing import Any, Protocol

import cv2
import numpy as np

from controller.hardware.interfaces import (
    DeviceError,
    DeviceStateError,
    FollowerState,
    GripperLimits,
    JointLimits,
    LeaderState,
    NotConnectedError,
    check_joint_count,
)
from controller.sim.contact import FingerContact, PadConfig
from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig
from controller.sim.timing import IDEAL_TIMING, StreamTiming
from controller.sim.world import SimWorld
from controller.types import Frame


class StationCore(Protocol):
    """What a simulated device needs of the station it belongs to (``SimStation`` is one).

    A protocol, not the class, so that this module does not refer back to ``station`` (which builds
    these devices).
    """

    lock: AbstractContextManager[Any]  # held around every world access
    world: SimWorld

    @property
    def now_s(self) -> float: ...  # the simulated clock (s)

_SO101_TICK_RAD = 2.0 * math.pi / 4096.0  # STS3215: 4096 ticks per revolution
_PIPER_JOINT_RES_RAD = math.radians(0.001)  # JointCtrl / feedback unit: 0.001 degree


class _Connectable:
    def __init__(self, name: str) -> None:
        self.name = name
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _require_connected(self, action: str) -> None:
        if not self._connected:
            raise NotConnectedError(self.name, f"cannot {action}: not connected (call connect() first)")


class SimFollowerArm(_Connectable):
    """Piper follower on the simulated world: connect → enable → command; e-stop latches."""

    def __init__(
        self,
        station: StationCore,
        joint_limits: JointLimits,
        gripper_limits: GripperLimits,
        feedback_hz: float = 200.0,
        name: str = "follower",
    ) -> None:
        super().__init__(name)
        joint_limits.validate()
        gripper_limits.validate()
        self._station = station
        self.joint_limits = joint_limits
        self.gripper_limits = gripper_limits
        self._feedback_period_s = 1.0 / feedback_hz
        self._gripper_sample: tuple[int, float, float] | None = None
        self._enabled = False
        self._estopped = False

    def connect(self) -> None:
        super().connect()
        with self._station.lock:
            self._station.world.set_enabled(False)
        self._enabled = False

    def close(self) -> None:
        if self._connected:
            with self._station.lock:
                self._station.world.set_enabled(False)
        self._enabled = False
        super().close()

    def enable(self) -> None:
        self._require_connected("enable")
        with self._station.lock:
            self._station.world.set_enabled(True)
        self._enabled = True
        self._estopped = False

    def disable(self) -> None:
        self._require_connected("disable")
        with self._station.lock:
            self._station.world.set_enabled(False)
        self._enabled = False

    def emergency_stop(self) -> None:
        self._require_connected("emergency-stop")
        with self._station.lock:
            self._station.world.emergency_stop()
        self._enabled = False
        self._estopped = True

    def _require_commandable(self, action: str) -> None:
        self._require_connected(action)
        if self._estopped:
            raise DeviceStateError(
                self.name, f"cannot {action}: emergency stop is latched (enable() to resume)"
            )
        if not self._enabled:
            raise DeviceStateError(self.name, f"cannot {action}: the arm is disabled (call enable() first)")

    def command_joints(self, joints_rad: Sequence[float]) -> None:
        self._require_commandable("command joints")
        check_joint_count(joints_rad, 6, self.name)
        targets = self.joint_limits.check(joints_rad, self.name)
        with self._station.lock:
            self._station.world.command_joints(targets)

    def command_gripper(self, opening_mm: float, effort_nm: float) -> None:
        self._require_commandable("command the gripper")
        opening, effort = self.gripper_limits.check(opening_mm, effort_nm, self.name)
        with self._station.lock:
            self._station.world.command_gripper(opening, effort)

    def read_state(self) -> FollowerState:
        self._require_connected("read the state")
        with self._station.lock:
            world = self._station.world
            q = world.arm.q
            joints = tuple(round(v / _PIPER_JOINT_RES_RAD) * _PIPER_JOINT_RES_RAD for v in q)
            sample = math.floor(world.t_s / self._feedback_period_s + 1e-9)
            t = sample * self._feedback_period_s
            # One noisy gripper reading per feedback frame, however often it is read: the noise
            # stream then depends on time only, not on how many readers the mode has.
            if self._gripper_sample is None or self._gripper_sample[0] != sample:
                opening = world.gripper.measured_opening_mm()
                effort = world.gripper.measured_effort_nm(world.squeeze_force_n)
                self._gripper_sample = (sample, opening, effort)
            _, opening, effort = self._gripper_sample
        return FollowerState(joints, opening, effort, self._enabled, self._estopped, t)


class SimLeaderArm(_Connectable):
    """SO101 leader whose pose is set by a simulated operator (``set_pose``) and read like the bus."""

    def __init__(self, station: StationCore, name: str = "leader") -> None:
        super().__init__(name)
        self._station = station
        self._lock = threading.Lock()
        self._joints: tuple[float, ...] = (0.0,) * 5
        self._gripper_pct = 100.0

    def set_pose(self, joints_rad: Sequence[float], gripper_pct: float) -> None:
        """Where the (simulated) operator's hand holds the leader now."""
        check_joint_count(joints_rad, 5, self.name)
        with self._lock:
            self._joints = tuple(float(v) for v in joints_rad)
            self._gripper_pct = min(100.0, max(0.0, float(gripper_pct)))

    def read_state(self) -> LeaderState:
        self._require_connected("read the state")
        with self._lock:
            joints, pct = self._joints, self._gripper_pct
        quantized = tuple(round(v / _SO101_TICK_RAD) * _SO101_TICK_RAD for v in joints)
        return LeaderState(quantized, round(pct * 40.95) / 40.95, self._station.now_s)


@dataclass(slots=True)
class _Exposure:
    seq: int
    t_capture_s: float
    t_arrival_s: float
    payload: Any
    image: np.ndarray | None = None
    result: Callable[[], np.ndarray] | None = None
    """Waits for the frame rendered elsewhere (``render_ahead``)."""
    unread: bool = False
    """Not rendered ahead: the reader's schedule said no read returns it."""


RenderAhead = Callable[[Any, int], Callable[[], np.ndarray]]
"""``submit(payload, seq)`` starts rendering a frame elsewhere and returns ``result()``."""
ReadBetween = Callable[[float, float], bool]
"""``read_between(arrival_s, next_arrival_s)``: whether a read falls while a frame is the newest."""




class FrameStream(_Connectable):
    """Frames exposed at ``phase_s + k / fps``, arriving ``latency_s`` later, rendered on first read.

    With ``render_ahead(submit)`` every exposure is handed to ``submit`` as it is taken (a render
    process, ``controller.sim.render_process``), and a read waits for that frame instead of drawing it.
    """

    def __init__(
        self,
        station: StationCore,
        name: str,
        fps: float,
        latency_s: float,
        phase_s: float,
        render: Callable[[Any, int], np.ndarray],
        capture: Callable[[], Any],
        timing: StreamTiming = IDEAL_TIMING,
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__(name)
        timing.validate()
        self._station = station
        self.period_s = 1.0 / fps
        self.latency_s = latency_s
        self.timing = timing
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._last_arrival_s = -math.inf
        self.dropped = 0
        self.phase_s = phase_s
        self._render = render
        self._capture = capture
        self._next_index = 0
        self.next_capture_s = phase_s
        """Exposure time of the next frame (kept as a plain attribute: checked after every physics step)."""
        reach_s = latency_s + 10.0 * timing.jitter_mean_s
        self._pending: deque[_Exposure] = deque(maxlen=max(4, math.ceil(reach_s * fps) + 3))
        self._render_lock = threading.Lock()
        self._render_ahead: RenderAhead | None = None
        self._read_between: ReadBetween | None = None
        self._deliveries: deque[float | None] = deque()
        """Arrival times (None: dropped) of the frames from ``_next_index`` on, drawn ahead."""
        self.rendered = 0
        self.skipped_unread = 0
        """Exposures not rendered ahead: ``read_between`` said no read returns them."""
        self.misjudged = 0
        """Frames read although ``read_between`` said no read would return them (drawn here)."""

    def render_ahead(self, submit: RenderAhead | None, read_between: ReadBetween | None = None) -> None:
        """Hand each exposure taken from now on to ``submit`` (None: render on first read).

        ``read_between(arrival_s, next_arrival_s)``: whether the reader will call ``latest_frame``
        while a frame is the newest arrived one (the reader's schedule, for a stream read only by
        ``latest_frame``); a frame it says no to is not submitted (nothing reads it), and is drawn
        here should it be read after all. None: every exposure is submitted.
        """
        self._render_ahead = submit
        self._read_between = read_between if submit is not None else None

    def _delivery(self, ahead: int) -> float | None:
        """Arrival time of frame ``_next_index + ahead`` (None: dropped), drawn in frame order."""
        deliveries = self._deliveries
        timing = self.timing
        while len(deliveries) <= ahead:
            index = self._next_index + len(deliveries)
            arrival = self.phase_s + index * self.period_s + self.latency_s
            if timing.jitter_mean_s > 0.0 or timing.drop_probability > 0.0:
                # Two draws per frame whatever happens, so the stream's draws never depend on drops.
                extra, lost = self._rng.exponential(timing.jitter_mean_s or 1.0), self._rng.random()
                arrival += extra if timing.jitter_mean_s > 0.0 else 0.0
                if lost < timing.drop_probability:
                    deliveries.append(None)
                    continue
            arrival = max(arrival, self._last_arrival_s)
            self._last_arrival_s = arrival
            deliveries.append(arrival)
        return deliveries[ahead]

    def _next_arrival(self) -> float:
        """Arrival time of the first frame after ``_next_index`` that is not dropped."""
        ahead = 1
        while True:
            arrival = self._delivery(ahead)
            if arrival is not None:
                return arrival
            ahead += 1

    def expose(self, now_s: float) -> None:
        """Called by the station after each physics step: take every exposure that is due."""
        while self.next_capture_s <= now_s + 1e-12:
            t = self.next_capture_s
            arrival = self._delivery(0)
            if arrival is None:
                self.dropped += 1
            else:
                exposure = _Exposure(self._next_index, t, arrival, self._capture())
                submit = self._render_ahead
                if submit is not None:
                    if self._read_between is None or self._read_between(arrival, self._next_arrival()):
                        exposure.result = submit(exposure.payload, exposure.seq)
                    else:
                        exposure.unread = True
                        self.skipped_unread += 1
                self._pending.append(exposure)
            self._deliveries.popleft()
            self._next_index += 1
            self.next_capture_s = self.phase_s + self._next_index * self.period_s

    def _frame(self, exposure: _Exposure) -> Frame:
        with self._render_lock:
            if exposure.image is None:
                if exposure.result is not None:
                    exposure.image = exposure.result()
                else:
                    exposure.image = self._render(exposure.payload, exposure.seq)
                    exposure.image.flags.writeable = False
                    self.misjudged += exposure.unread
                self.rendered += 1
        return Frame(image=exposure.image, seq=exposure.seq, t_host_s=exposure.t_arrival_s)

    def latest_frame(self) -> Frame | None:
        self._require_connected("read a frame")
        now = self._station.now_s
        with self._station.lock:
            chosen = None
            for exposure in reversed(self._pending):
                if exposure.t_arrival_s <= now + 1e-12:
                    chosen = exposure
                    break
        return None if chosen is None else self._frame(chosen)

    def latest_seq(self) -> int:
        """Sequence number of the newest arrived frame (-1 before the first), without rendering it."""
        now = self._station.now_s
        with self._station.lock:
            for exposure in reversed(self._pending):
                if exposure.t_arrival_s <= now + 1e-12:
                    return exposure.seq
        return -1

    def frames_after(self, seq: int) -> list[Frame]:
        """Every arrived frame newer than ``seq``, oldest first (a reader that must see each frame,
        like the tactile worker thread, uses this in the headless runner)."""
        self._require_connected("read frames")
        now = self._station.now_s
        with self._station.lock:
            ready = [e for e in self._pending if e.seq > seq and e.t_arrival_s <= now + 1e-12]
        return [self._frame(e) for e in ready]


def contact_state(
    contact: FingerContact, pad: PadConfig, mirror: bool, gain: float | None = None
) -> ContactState:
    """Renderer input for one pad. Image x runs across the pad (mirrored for the right pad, which
    faces the other way), image y along the finger towards its tip; both in normalized units.
    ``gain``: the gel's response today, multiplying the force (None: nominal)."""
    if not contact.in_contact:
        return ContactState.no_contact()
    sign = -1.0 if mirror else 1.0
    half_w, half_h = 0.5 * pad.width_m, 0.5 * pad.height_m
    px_per_m = 1.0 / pad.metres_per_px
    return ContactState(
        normal_force_n=contact.normal_force_n if gain is None else contact.normal_force_n * gain,
        cx=max(-1.5, min(1.5, sign * contact.center_x_m / half_w)),
        cy=max(-1.5, min(1.5, contact.center_z_m / half_h)),
        rx=contact.semi_width_m / half_w,
        ry=contact.semi_length_m / half_h,
        angle_rad=sign * contact.axis_angle_rad,
        shear_x_px=sign * contact.shear_x_m * px_per_m,
        shear_y_px=contact.shear_z_m * px_per_m,
    )


def quantize_contact(state: ContactState) -> ContactState:
    """Round a contact state to below what the sensor resolves so that a steady grasp renders from a
    cache: 2 mN of force (ΔF_n ≈ 0.02, about the proxy's frame-to-frame noise in contact), 1/250 of the pad's
    half-size (≈ 0.05 mm), 0.05 px of shear (a sixth of the slip threshold's 0.3 px floor), 0.2°."""
    if not state.in_contact:
        return state
    return ContactState(
        normal_force_n=round(state.normal_force_n * 500.0) / 500.0,
        cx=round(state.cx * 250.0) / 250.0,
        cy=round(state.cy * 250.0) / 250.0,
        rx=round(state.rx * 250.0) / 250.0,
        ry=round(state.ry * 250.0) / 250.0,
        angle_rad=round(state.angle_rad * 286.5) / 286.5,
        shear_x_px=round(state.shear_x_px * 20.0) / 20.0,
        shear_y_px=round(state.shear_y_px * 20.0) / 20.0,
    )


class CachedGelRenderer:
    """``GelRenderer`` with its noise-free shading cached per (quantized) contact state.

    The gel renderer's noise is a windowed bank of Gaussian fields added to a deterministic noise-free
    image. A held grasp repeats the same contact state for many frames, so the shading is rendered
    once (by ``GelRenderer`` with ``noise_sigma = 0``) and each frame adds its own window of a noise
    bank drawn from the configured ``noise_sigma`` — the same image statistics as ``GelRenderer`` with
    noise, at the cost of two saturating additions for a repeated state. A small LRU (``cache_size``
    states) also catches a grasp that flickers between neighbouring states (inertial loads shifting
    force between the fingers while the arm moves).
    """

    _BANK = 8
    _PAD = 32

    def __init__(self, config: RendererConfig, seed: int, cache_size: int = 16) -> None:
        config.validate()
        if cache_size < 1:
            raise ValueError("cache_size must be >= 1")
        self.config = config
        self.cache_size = cache_size
        self._clean = GelRenderer(replace(config, noise_sigma=0.0), seed)
        rng = np.random.default_rng([seed, 0x7AC])
        h, w = config.height, config.width
        noise = np.rint(rng.normal(0.0, config.noise_sigma, (self._BANK, h + self._PAD, w, 3)))
        self._noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)
        self._cache: OrderedDict[ContactState, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()  # one renderer may serve stations on different threads
        self.cache_hits = 0
        self.renders = 0

    def render(self, state: ContactState, frame_seed: int, out: np.ndarray | None = None) -> np.ndarray:
        """The frame of ``state``; drawn into ``out`` (HxWx3 uint8) when given."""
        key = quantize_contact(state)
        with self._lock:
            clean = self._cache.get(key)
            if clean is None:
                clean = self._clean.render(key)
                self._cache[key] = clean
                if len(self._cache) > self.cache_size:
                    self._cache.popitem(last=False)
                self.renders += 1
            else:
                self._cache.move_to_end(key)
                self.cache_hits += 1
        if self.config.noise_sigma <= 0.0:
            if out is None:
                return clean.copy()
            np.copyto(out, clean)
            return out
        mixed = (frame_seed * 2654435761 + 0x85EBCA6B) & 0xFFFFFFFF
        k = mixed % self._BANK
        dy = (mixed >> 8) % (self._PAD + 1)
        h = self.config.height
        # The first add writes the new frame (no separate copy of the cached shading).
        image = cv2.add(clean, self._noise_pos[k, dy : dy + h], dst=out)
        cv2.subtract(image, self._noise_neg[k, dy : dy + h], dst=image)
        return image


def unavailable_backend(device: str, backend: str) -> DeviceError:
    """Error for a real backend asked of the simulated station alone."""
    return DeviceError(
        device,
        f"backend {backend!r} is a real device, not simulated; build the station with "
        "controller.assembly.build_devices, which wires real and simulated devices",
    )

"""The 25 Hz control loop: paces the reflex controller on absolute deadlines, records every step.

Deadlines are absolute on the injected monotonic clock (``deadline_k = t0 + k * period_s``), so a slow
tick never shifts the ones after it. A tick that starts more than ``overrun_tolerance_s`` after its
deadline is an overrun; when whole periods were missed the loop skips to the next future deadline and
counts each skipped deadline as an overrun too (catching up with a burst of back-to-back ticks would
feed the gripper commands computed from stale timing).

Each tick reads the latest inputs from non-blocking providers, steps the controller, hands the
command to a non-blocking sink and then publishes a ``StepRecord`` to a ring buffer, to latest-only
subscriptions and to the CSV step log (enqueue only). Nothing on the loop thread waits for a consumer.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Protocol

from controller.config_loader import require, to_mapping
from controller.reflex import ReflexMemory
from controller.ring import RingBuffer, SampleHub, Subscription
from controller.steplog import StepLogHeader, StepLogWriter, StepRecord
from controller.types import GripperCommand, GripperState, OperatorIntent, TactileMetrics

__all__ = [
    "ControlLoop",
    "DeadlineSchedule",
    "LoopConfig",
    "LoopError",
    "LoopStats",
    "StepRecord",
    "Subscription",
    "header_for",
]


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """Pacing and recording of the control loop.

    ``period_s`` control period (0.04 s = 25 Hz); ``ring_size`` step records kept in memory;
    ``freq_window`` periods averaged for the reported loop frequency; ``log_path`` CSV step log (None:
    no log); ``spin_s`` final busy-wait before each deadline (sleep wake-up is late by up to a few
    hundred microseconds under load, spinning the last stretch removes that; 0 disables it);
    ``overrun_tolerance_s`` lateness a tick may have before it counts as an overrun; ``realtime``
    try SCHED_FIFO at ``realtime_priority`` for the loop thread (silently falls back when not
    permitted; ``ControlLoop.stats.realtime`` says whether it worked); ``log_flush_interval_s`` how
    often the log writer flushes to disk.
    """

    period_s: float = 0.04
    ring_size: int = 500
    freq_window: int = 25
    log_path: Path | None = None
    spin_s: float = 0.002
    overrun_tolerance_s: float = 0.004
    realtime: bool = True
    realtime_priority: int = 10
    log_flush_interval_s: float = 0.5

    def validate(self) -> None:
        require(math.isfinite(self.period_s) and self.period_s > 0, "period_s", "must be > 0")
        require(self.ring_size >= 1, "ring_size", "must be >= 1")
        require(self.freq_window >= 1, "freq_window", "must be >= 1")
        require(0 <= self.spin_s < self.period_s, "spin_s", "must be >= 0 and < period_s")
        require(0 <= self.overrun_tolerance_s < self.period_s, "overrun_tolerance_s",
                "must be >= 0 and < period_s")
        require(1 <= self.realtime_priority <= 99, "realtime_priority", "must be 1..99 (SCHED_FIFO)")
        require(self.log_flush_interval_s > 0, "log_flush_interval_s", "must be > 0")


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Counters since the loop was created. ``overruns = late_ticks + skipped_periods``."""

    ticks: int = 0
    overruns: int = 0
    late_ticks: int = 0
    skipped_periods: int = 0
    max_lateness_s: float = 0.0
    realtime: bool = False
    running: bool = False


class LoopError(RuntimeError):
    """The loop cannot run as asked (already running, closed, or no log header available)."""


class StepController(Protocol):
    """What the loop needs of the reflex controller (``controller.reflex.ReflexController``)."""

    def step(self, metrics: TactileMetrics, intent: OperatorIntent, gripper_state: GripperState,
             t_s: float) -> Any: ...


class DeadlineSchedule:
    """Absolute deadlines ``t0 + k * period_s`` with skip-ahead when whole periods were missed.

    Pure bookkeeping: the caller supplies the times, so it is testable without any clock.
    """

    def __init__(self, t0_s: float, period_s: float) -> None:
        self.t0_s = t0_s
        self.period_s = period_s
        self.index = 0  # index of the next deadline to run

    def deadline(self, index: int | None = None) -> float:
        return self.t0_s + (self.index if index is None else index) * self.period_s

    def plan(self, now_s: float) -> tuple[float, int]:
        """Deadline the next tick should wait for at ``now_s`` and how many deadlines were skipped.

        Late by less than a period: run that deadline now (the caller judges the lateness).
        Late by a whole period or more: jump to the first deadline at or after ``now_s``.
        """
        late_s = now_s - self.deadline()
        skipped = 0
        if late_s >= self.period_s:
            target = math.ceil((now_s - self.t0_s) / self.period_s)
            # The division may round either way; settle on the first deadline not before now.
            while self.deadline(target) < now_s:
                target += 1
            while target - 1 > self.index and self.deadline(target - 1) >= now_s:
                target -= 1
            skipped = target - self.index
            self.index = target
        return self.deadline(), skipped

    def advance(self) -> None:
        self.index += 1


def header_for(controller: Any, loop_config: LoopConfig | None = None,
               meta: dict[str, Any] | None = None) -> StepLogHeader:
    """Step-log header describing ``controller``: its config, thresholds and initial opening.

    A replay rebuilds a fresh ``ReflexController(config, thresholds, initial_opening_mm)``, so the
    controller must not have been stepped yet; otherwise the log could never replay and this raises.
    """
    try:
        reflex_config = controller.config
        thresholds = controller.thresholds
    except AttributeError as exc:
        raise LoopError(f"controller cannot describe itself for the step log: {exc}") from None
    opening = getattr(controller, "initial_opening_mm", None)
    memory = getattr(controller, "memory", None)
    if opening is None and isinstance(memory, ReflexMemory):
        # A fresh controller's memory is ReflexMemory.initial(config, opening) with the opening as
        # the commanded position; anything else means it has already run.
        opening = memory.commanded_mm
        if memory != ReflexMemory.initial(reflex_config, opening):
            raise LoopError("controller has already been stepped: its step log would not replay "
                            "(give the loop a fresh ReflexController)")
    if opening is None:
        raise LoopError("controller exposes neither initial_opening_mm nor a ReflexMemory")
    return StepLogHeader(
        reflex_config=to_mapping(reflex_config),
        thresholds=to_mapping(thresholds),
        initial_opening_mm=float(opening),
        loop_config=None if loop_config is None else to_mapping(loop_config),
        meta=dict(meta or {}),
    )


def _value(x: Any) -> str:
    return str(x.value) if isinstance(x, Enum) else str(x)


def _try_realtime(priority: int, thread_id: int = 0) -> bool:
    """SCHED_FIFO for thread ``thread_id`` (Linux TID; 0: the calling thread). False if refused."""
    setter = getattr(os, "sched_setscheduler", None)
    policy = getattr(os, "SCHED_FIFO", None)
    if setter is None or policy is None:
        return False
    try:
        setter(thread_id, policy, os.sched_param(priority))
    except (OSError, ValueError):
        return False
    return True


class ControlLoop:
    """Runs ``controller.step`` once per period on its own thread (``start``/``stop``) or on demand.

    All effects are injected: ``clock`` (monotonic seconds), ``sleep``, the latest-value providers
    ``tactile``, ``intent``, ``gripper`` (each must return immediately) and the ``actuate`` sink
    (must not block); ``actuate_arm`` (optional, must not block) receives the arm joint targets a
    controller output carries in ``arm_joints_rad`` (a policy rollout, ``controller.deploy``).
    ``run_steps(n)`` runs n unpaced ticks on the caller's thread (tests and the
    faster-than-real-time simulator, which advances its own clock); ``run_paced(n)`` runs n ticks on
    deadlines on the caller's thread, exactly as the loop thread does.

    With ``config.log_path`` the loop opens (at its first run) and closes a ``StepLogWriter`` whose
    header describes the controller; a writer passed as ``log`` is used as is and stays the caller's
    to close. For a replayable log the controller must be fresh (never stepped) when the loop
    starts, and the loop must be its only user. A provider or controller exception stops the loop;
    it is kept in ``error``.
    """

    def __init__(
        self,
        config: LoopConfig,
        controller: StepController,
        *,
        tactile: Callable[[], TactileMetrics],
        intent: Callable[[], OperatorIntent],
        gripper: Callable[[], GripperState],
        actuate: Callable[[GripperCommand], None],
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        log: StepLogWriter | None = None,
        log_meta: dict[str, Any] | None = None,
        actuate_arm: Callable[[tuple[float, ...]], None] | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self._controller = controller
        self._tactile = tactile
        self._intent = intent
        self._gripper = gripper
        self._actuate = actuate
        self._actuate_arm = actuate_arm
        self._clock = clock
        self._sleep = sleep
        self._log = log
        self._log_meta = log_meta
        self._owns_log = False
        self._ring: RingBuffer[StepRecord] = RingBuffer(config.ring_size)
        self._hub: SampleHub[StepRecord] = SampleHub()
        self._periods: deque[float] = deque(maxlen=config.freq_window)
        self._step = 0
        self._prev_start_s: float | None = None
        self._stats = LoopStats()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._run_lock = threading.Lock()  # one runner at a time (thread or synchronous)
        self._closed = False
        self.error: BaseException | None = None

    # --- observation ------------------------------------------------------------------------------

    @property
    def stats(self) -> LoopStats:
        return self._stats

    @property
    def steps(self) -> int:
        """Ticks run so far (the next record's ``step``)."""
        return self._step

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def log_path(self) -> Path | None:
        return None if self._log is None else self._log.path

    def history(self, last: int | None = None) -> list[StepRecord]:
        """The newest ``ring_size`` records (or the newest ``last``), oldest first."""
        return self._ring.snapshot(last)

    def latest(self) -> StepRecord | None:
        return self._ring.latest()

    def subscribe(self) -> Subscription[StepRecord]:
        """Latest-only mailbox of step records; a slow reader skips records, the loop never waits."""
        return self._hub.subscribe()

    # --- running ----------------------------------------------------------------------------------

    def run_steps(self, n: int) -> list[StepRecord]:
        """Run ``n`` ticks back to back (no sleeping); time comes from the injected clock."""
        records = []
        with self._running_on_caller():
            for _ in range(n):
                start = self._clock()
                records.append(self._tick(start, start))
        return records

    def run_paced(self, n: int) -> list[StepRecord]:
        """Run ``n`` ticks on absolute deadlines on the caller's thread (the first one immediately)."""
        records: list[StepRecord] = []
        with self._running_on_caller():
            self._paced(n, records.append)
        return records

    def start(self, max_steps: int | None = None) -> None:
        """Run paced on a new thread until ``stop`` (or for ``max_steps`` ticks)."""
        self._check_open()
        if not self._run_lock.acquire(blocking=False):
            raise LoopError("control loop is already running")
        try:
            self._ensure_log()
        except BaseException:
            self._run_lock.release()
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, args=(max_steps,),
                                        name="reflex-loop", daemon=True)
        self._thread.start()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the loop thread to finish (after ``max_steps``); True when it has."""
        thread = self._thread
        if thread is None:
            return True
        thread.join(timeout_s)
        return not thread.is_alive()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop thread (if any), then flush and close the log and subscriptions."""
        self._stop.set()
        if not self.join(timeout_s):
            raise LoopError(f"control loop thread did not stop within {timeout_s} s")
        self.close()

    def close(self) -> None:
        """Release the log (flushing it) and wake every subscriber. Idempotent."""
        if self._closed:
            return
        if self.running:
            self._stop.set()
            self.join()
        self._closed = True
        self._hub.close_all()
        if self._log is not None and self._owns_log:
            self._log.close()

    def __enter__(self) -> ControlLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals --------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise LoopError("control loop is closed")

    def _ensure_log(self) -> None:
        if self._log is None and self.config.log_path is not None:
            header = header_for(self._controller, self.config, self._log_meta)
            self._log = StepLogWriter(self.config.log_path, header, self.config.log_flush_interval_s)
            self._owns_log = True
            if self.config.realtime and self._log.native_id is not None:
                # The writer shares the GIL with the loop: if a CPU-bound process preempted it while
                # it held the GIL, the loop would wait. A FIFO priority just below the loop's keeps
                # its short bursts from being preempted; it writes 25 rows/s, so it cannot hog a core.
                _try_realtime(max(1, self.config.realtime_priority - 1), self._log.native_id)

    @contextmanager
    def _running_on_caller(self) -> Iterator[None]:
        self._check_open()
        if not self._run_lock.acquire(blocking=False):
            raise LoopError("control loop is already running")
        try:
            self._ensure_log()
            yield
        finally:
            self._run_lock.release()

    def _thread_main(self, max_steps: int | None) -> None:
        try:
            realtime = _try_realtime(self.config.realtime_priority) if self.config.realtime else False
            self._stats = _replace(self._stats, realtime=realtime, running=True)
            self._paced(max_steps, None)
        except BaseException as exc:
            self.error = exc
        finally:
            self._stats = _replace(self._stats, running=False)
            self._run_lock.release()

    def _paced(self, n: int | None, sink: Callable[[StepRecord], None] | None) -> None:
        clock, period, tolerance = self._clock, self.config.period_s, self.config.overrun_tolerance_s
        schedule = DeadlineSchedule(clock(), period)
        done = 0
        while (n is None or done < n) and not self._stop.is_set():
            deadline, skipped = schedule.plan(clock())
            self._wait_until(deadline)
            start = clock()
            lateness = start - deadline
            late = lateness > tolerance
            if skipped or late:
                s = self._stats
                self._stats = _replace(
                    s,
                    overruns=s.overruns + skipped + int(late),
                    late_ticks=s.late_ticks + int(late),
                    skipped_periods=s.skipped_periods + skipped,
                )
            if lateness > self._stats.max_lateness_s:
                self._stats = _replace(self._stats, max_lateness_s=lateness)
            record = self._tick(start, deadline)
            if sink is not None:
                sink(record)
            schedule.advance()
            done += 1

    def _wait_until(self, deadline_s: float) -> None:
        # Hybrid wait: the OS sleep wakes late by a variable amount, so sleep to spin_s before the
        # deadline and busy-wait the rest. With spin_s == 0 the sleep goes all the way.
        spin = self.config.spin_s
        remaining = deadline_s - self._clock()
        if remaining > spin:
            self._sleep(remaining - spin)
        if spin > 0:
            clock = self._clock
            while clock() < deadline_s:
                pass

    def _tick(self, start_s: float, deadline_s: float) -> StepRecord:
        metrics = self._tactile()
        intent = self._intent()
        gripper = self._gripper()
        out = self._controller.step(metrics, intent, gripper, start_s)
        self._actuate(out.command)
        arm = getattr(out, "arm_joints_rad", None)
        if arm is not None and self._actuate_arm is not None:
            self._actuate_arm(arm)
        compute_s = self._clock() - start_s

        if self._prev_start_s is None:
            period_s = math.nan
        else:
            period_s = start_s - self._prev_start_s
            self._periods.append(period_s)
        self._prev_start_s = start_s
        total = sum(self._periods)
        loop_hz = len(self._periods) / total if self._periods and total > 0 else math.nan

        record = StepRecord(
            step=self._step, t_s=start_s, tick_start_s=start_s, deadline_s=deadline_s,
            compute_s=compute_s, period_s=period_s, loop_hz=loop_hz, overruns=self._stats.overruns,
            metrics=metrics, intent=intent, gripper=gripper, command=out.command,
            state=_value(out.state), action=_value(out.action), events=tuple(out.events),
            intent_closed=bool(out.intent_closed),
        )  # fmt: skip
        self._step += 1
        self._stats = _replace(self._stats, ticks=self._stats.ticks + 1)
        self._ring.append(record)
        self._hub.publish(record)
        if self._log is not None:
            self._log.write(record)
        return record


def _replace(stats: LoopStats, **changes: Any) -> LoopStats:
    # Stats are swapped as a whole immutable object so readers on other threads never see a mix.
    return dataclasses.replace(stats, **changes)

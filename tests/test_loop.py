"""Control loop: absolute deadlines, overruns and skips on a fake clock, threads, ring, subscriptions."""

from __future__ import annotations

import threading

import pytest

from controller.config_loader import ConfigError, from_mapping
from controller.loop import ControlLoop, DeadlineSchedule, LoopConfig, LoopError
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    SideMetrics,
    TactileMetrics,
)

PERIOD = 0.04


class FakeClock:
    """Monotonic clock on an integer-nanosecond grid: repeated sleeps land exactly on deadlines."""

    def __init__(self, start_s: float = 0.0, tick_on_read_s: float = 0.0) -> None:
        self.ns = round(start_s * 1e9)
        self.tick_on_read_ns = round(tick_on_read_s * 1e9)
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        now = self.ns / 1e9
        self.ns += self.tick_on_read_ns
        return now

    def sleep(self, dt_s: float) -> None:
        self.sleeps.append(dt_s)
        if dt_s > 0:
            self.ns += round(dt_s * 1e9)

    def advance(self, dt_s: float) -> None:
        self.ns += round(dt_s * 1e9)


class World:
    """Toy closed-loop plant: contact starts below 60 mm, F_n grows 1 per mm of squeeze.

    The leader closes at step 5 and opens at step 90; a slip burst hits steps 60-62. ``work_s``
    maps a step to the compute time its actuation takes (advances the fake clock);
    ``advance_s`` is added after every actuation (simulator style, for unpaced runs).
    """

    def __init__(self, clock: FakeClock, advance_s: float = 0.0, work_s: dict[int, float] | None = None):
        self.clock = clock
        self.advance_s = advance_s
        self.work_s = work_s or {}
        self.k = -1
        self.opening_mm = 70.0
        self.commands: list[GripperCommand] = []

    def _side(self, fn: float, squeeze: float, change: float, cop: float) -> SideMetrics:
        return SideMetrics(fn=fn, contact_area=min(1.0, 0.05 * squeeze), cop_x=cop, cop_y=-0.1 * cop,
                           shear_x_px=0.1 * squeeze, shear_y_px=-0.05 * squeeze, shear_change_px=change,
                           slip=change > 0.3, seq=self.k, t_s=self.clock())

    def tactile(self) -> TactileMetrics:
        self.k += 1
        squeeze = max(0.0, 60.0 - self.opening_mm)
        change = 1.2 if 60 <= self.k < 63 else 0.01
        return TactileMetrics(self._side(squeeze, squeeze, change, 0.02),
                              self._side(1.1 * squeeze, squeeze, 0.01, -0.03))

    def intent(self) -> OperatorIntent:
        return OperatorIntent(ControlMode.REFLEX, 10.0 if 5 <= self.k < 90 else 60.0)

    def gripper(self) -> GripperState:
        return GripperState(self.opening_mm, 0.2, self.clock())

    def actuate(self, command: GripperCommand) -> None:
        self.commands.append(command)
        delta = command.position_mm - self.opening_mm
        self.opening_mm += max(-5.0, min(5.0, delta))
        self.clock.advance(self.work_s.get(self.k, 0.0) + self.advance_s)


def make_loop(world: World, **config: object) -> ControlLoop:
    config.setdefault("realtime", False)
    config.setdefault("spin_s", 0.0)
    controller = ReflexController(ReflexConfig(), ReflexThresholds.default())
    return ControlLoop(LoopConfig(**config), controller, tactile=world.tactile, intent=world.intent,
                       gripper=world.gripper, actuate=world.actuate, clock=world.clock,
                       sleep=world.clock.sleep)


# --- config -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(("changes", "field"), [
    ({"period_s": 0.0}, "period_s"),
    ({"period_s": -0.04}, "period_s"),
    ({"ring_size": 0}, "ring_size"),
    ({"freq_window": 0}, "freq_window"),
    ({"spin_s": 0.05}, "spin_s"),
    ({"spin_s": -0.001}, "spin_s"),
    ({"overrun_tolerance_s": 0.04}, "overrun_tolerance_s"),
    ({"realtime_priority": 0}, "realtime_priority"),
    ({"log_flush_interval_s": 0.0}, "log_flush_interval_s"),
])  # fmt: skip
def test_invalid_loop_config_names_the_field(changes, field):
    with pytest.raises(ConfigError) as info:
        LoopConfig(**changes).validate()
    assert info.value.field == field
    with pytest.raises(ConfigError) as info:
        from_mapping(LoopConfig, changes, "loop")
    assert info.value.field == f"loop.{field}"


def test_loop_rejects_invalid_config_at_construction():
    clock = FakeClock()
    with pytest.raises(ConfigError, match="period_s"):
        make_loop(World(clock), period_s=0.0)


def test_default_loop_config_is_25_hz_and_valid():
    config = LoopConfig()
    config.validate()
    assert config.period_s == pytest.approx(1 / 25)


# --- deadline bookkeeping ---------------------------------------------------------------------------


def test_schedule_runs_a_slightly_late_deadline_and_skips_whole_missed_periods():
    sched = DeadlineSchedule(10.0, PERIOD)
    assert sched.plan(10.0) == (10.0, 0)
    sched.advance()
    deadline, skipped = sched.plan(10.07)  # 30 ms late for 10.04: run it now, late
    assert deadline == pytest.approx(10.04) and skipped == 0
    sched.advance()
    deadline, skipped = sched.plan(10.205)  # 10.08, 10.12, 10.16, 10.20 all passed
    assert skipped == 4
    assert deadline == pytest.approx(10.24)
    assert deadline > 10.205


def test_skip_lands_on_the_first_deadline_not_before_now():
    sched = DeadlineSchedule(0.0, 0.25)  # exactly representable times
    sched.advance()  # next deadline 0.25
    assert sched.plan(0.75) == (0.75, 2)  # 0.25 and 0.5 missed; 0.75 is due right now
    sched.advance()
    assert sched.plan(1.8) == (2.0, 4)  # 1.0, 1.25, 1.5, 1.75 missed


# --- pacing on a fake clock -------------------------------------------------------------------------


def test_paced_ticks_sit_on_absolute_deadlines_and_a_slow_tick_does_not_shift_later_ones():
    clock = FakeClock(100.0)
    world = World(clock, work_s={3: 0.030})  # tick 3 takes 30 ms: still inside its period
    loop = make_loop(world)
    records = loop.run_paced(10)
    starts = [r.tick_start_s for r in records]
    assert starts == pytest.approx([100.0 + k * PERIOD for k in range(10)], abs=1e-9)
    assert [r.deadline_s for r in records] == pytest.approx(starts, abs=1e-9)
    assert records[3].compute_s == pytest.approx(0.030, abs=1e-9)
    assert loop.stats.overruns == 0
    # Tick 4 slept only the 10 ms left, not a full period after the slow tick (tick 0 never sleeps).
    assert clock.sleeps[3] == pytest.approx(0.010, abs=1e-9)
    assert clock.sleeps[2] == pytest.approx(PERIOD, abs=1e-9)


def test_late_tick_counts_an_overrun_and_the_next_tick_returns_to_schedule():
    clock = FakeClock()
    world = World(clock, work_s={3: 0.050})  # 10 ms into tick 4's period: late beyond tolerance
    loop = make_loop(world, overrun_tolerance_s=0.004)
    records = loop.run_paced(8)
    assert records[4].tick_start_s == pytest.approx(0.17, abs=1e-9)
    assert records[4].deadline_s == pytest.approx(0.16, abs=1e-9)
    assert records[5].tick_start_s == pytest.approx(0.20, abs=1e-9)
    stats = loop.stats
    assert (stats.overruns, stats.late_ticks, stats.skipped_periods) == (1, 1, 0)
    assert stats.max_lateness_s == pytest.approx(0.010, abs=1e-9)
    assert [r.overruns for r in records] == [0, 0, 0, 0, 1, 1, 1, 1]


def test_lateness_within_tolerance_is_not_an_overrun():
    clock = FakeClock()
    loop = make_loop(World(clock, work_s={2: 0.043}), overrun_tolerance_s=0.004)
    loop.run_paced(5)
    assert loop.stats.overruns == 0
    assert loop.stats.max_lateness_s == pytest.approx(0.003, abs=1e-9)


def test_missed_whole_periods_are_skipped_and_counted():
    clock = FakeClock()
    world = World(clock, work_s={3: 0.100})  # tick 3 starts 0.12, ends 0.22: 0.16 and 0.20 missed
    loop = make_loop(world)
    records = loop.run_paced(7)
    assert records[4].deadline_s == pytest.approx(0.24, abs=1e-9)
    assert records[4].tick_start_s == pytest.approx(0.24, abs=1e-9)
    assert [r.step for r in records] == list(range(7))
    assert records[6].deadline_s == pytest.approx(0.32, abs=1e-9)
    stats = loop.stats
    assert (stats.skipped_periods, stats.late_ticks, stats.overruns) == (2, 0, 2)
    assert records[4].period_s == pytest.approx(0.12, abs=1e-9)


def test_hybrid_wait_sleeps_to_spin_margin_then_spins_to_the_deadline():
    clock = FakeClock(tick_on_read_s=1e-6)  # spinning needs a clock that moves when read
    loop = make_loop(World(clock), spin_s=0.002)
    records = loop.run_paced(4)
    assert all(r.tick_start_s >= r.deadline_s for r in records)
    assert all(r.tick_start_s - r.deadline_s < 1e-5 for r in records)
    # Every sleep stopped short of the deadline by the spin margin (less the clock reads since).
    assert clock.sleeps and all(0.037 < s < 0.038 for s in clock.sleeps)


def test_unpaced_run_steps_takes_time_from_the_injected_clock_and_never_sleeps():
    clock = FakeClock(5.0)
    world = World(clock, advance_s=PERIOD)
    loop = make_loop(world)
    records = loop.run_steps(30)
    assert clock.sleeps == []
    assert [r.t_s for r in records] == pytest.approx([5.0 + k * PERIOD for k in range(30)], abs=1e-9)
    assert records[0].period_s != records[0].period_s  # NaN: no previous tick
    assert records[10].period_s == pytest.approx(PERIOD, abs=1e-9)
    assert records[29].loop_hz == pytest.approx(25.0)


def test_moving_average_frequency_uses_the_configured_window():
    clock = FakeClock()
    world = World(clock, advance_s=PERIOD, work_s={k: PERIOD for k in range(10, 20)})  # 80 ms ticks
    loop = make_loop(world, freq_window=5)
    records = loop.run_steps(30)
    assert records[9].loop_hz == pytest.approx(25.0)
    assert records[16].loop_hz == pytest.approx(12.5)  # window holds only 80 ms periods
    assert records[29].loop_hz == pytest.approx(25.0)


# --- thread -----------------------------------------------------------------------------------------


def test_threaded_run_matches_run_steps_on_the_same_inputs():
    sync_world = World(FakeClock(), advance_s=PERIOD)
    expected = make_loop(sync_world).run_steps(100)

    thread_clock = FakeClock()
    thread_world = World(thread_clock)
    loop = make_loop(thread_world, ring_size=200)
    loop.start(max_steps=100)
    assert loop.join(timeout_s=30.0), "loop thread did not finish"
    assert loop.error is None
    got = loop.history()
    loop.stop()

    assert len(got) == 100
    assert [r.t_s for r in got] == [r.t_s for r in expected]
    for a, b in zip(expected, got, strict=True):
        assert (a.command, a.state, a.action, a.events, a.intent_closed) == \
            (b.command, b.state, b.action, b.events, b.intent_closed)
    assert {r.state for r in got} >= {"idle", "closing", "holding", "slip_correction", "releasing"}
    assert loop.stats.ticks == 100 and loop.stats.overruns == 0 and not loop.stats.running


def test_start_twice_is_refused_and_closed_loop_cannot_run():
    gate = threading.Event()
    clock = FakeClock()
    world = World(clock)

    def slow_sleep(dt_s: float) -> None:
        gate.wait(5.0)
        clock.sleep(dt_s)

    loop = ControlLoop(LoopConfig(realtime=False, spin_s=0.0),
                       ReflexController(ReflexConfig(), ReflexThresholds.default()),
                       tactile=world.tactile, intent=world.intent, gripper=world.gripper,
                       actuate=world.actuate, clock=clock, sleep=slow_sleep)
    loop.start()
    try:
        with pytest.raises(LoopError, match="already running"):
            loop.start()
        with pytest.raises(LoopError, match="already running"):
            loop.run_steps(1)
    finally:
        gate.set()
        loop.stop()
    with pytest.raises(LoopError, match="closed"):
        loop.run_steps(1)


def test_provider_exception_stops_the_thread_and_is_kept():
    clock = FakeClock()
    world = World(clock)
    calls = {"n": 0}

    def tactile() -> TactileMetrics:
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("camera thread died")
        return world.tactile()

    loop = ControlLoop(LoopConfig(realtime=False, spin_s=0.0),
                       ReflexController(ReflexConfig(), ReflexThresholds.default()),
                       tactile=tactile, intent=world.intent, gripper=world.gripper,
                       actuate=world.actuate, clock=clock, sleep=clock.sleep)
    loop.start()
    assert loop.join(timeout_s=30.0)
    assert isinstance(loop.error, RuntimeError)
    assert loop.steps == 3
    loop.stop()


def test_realtime_disabled_is_reported_as_not_realtime():
    loop = make_loop(World(FakeClock()), realtime=False)
    loop.start(max_steps=2)
    assert loop.join(timeout_s=30.0)
    assert loop.stats.realtime is False
    loop.stop()


# --- ring buffer and subscriptions ------------------------------------------------------------------


def test_ring_buffer_keeps_the_newest_records_in_order():
    loop = make_loop(World(FakeClock(), advance_s=PERIOD), ring_size=10)
    loop.run_steps(25)
    assert [r.step for r in loop.history()] == list(range(15, 25))
    assert [r.step for r in loop.history(3)] == [22, 23, 24]
    latest = loop.latest()
    assert latest is not None and latest.step == 24


def test_subscriber_gets_only_the_latest_record_and_counts_the_skipped_ones():
    loop = make_loop(World(FakeClock(), advance_s=PERIOD))
    first, second = loop.subscribe(), loop.subscribe()
    loop.run_steps(5)
    got = first.get(timeout_s=0)
    assert got is not None and got.step == 4
    assert first.dropped == 4
    assert first.get(timeout_s=0) is None  # nothing newer yet
    loop.run_steps(1)
    assert first.get(timeout_s=0).step == 5
    assert second.get(timeout_s=0).step == 5
    assert second.dropped == 5


def test_blocked_subscriber_does_not_slow_the_loop():
    loop = make_loop(World(FakeClock(), advance_s=PERIOD))
    stuck = loop.subscribe()  # its consumer takes one record, then hangs forever
    release = threading.Event()

    def consumer() -> None:
        stuck.get(timeout_s=10.0)
        release.wait(30.0)

    reader = threading.Thread(target=consumer, daemon=True)
    reader.start()
    done = threading.Event()
    runner = threading.Thread(target=lambda: (loop.run_steps(500), done.set()), daemon=True)
    runner.start()
    try:
        assert done.wait(30.0), "loop was held up by a blocked subscriber"
        assert loop.steps == 500
        assert stuck.dropped >= 498
    finally:
        release.set()
        reader.join(5.0)


def test_slow_subscriber_thread_sees_increasing_steps_and_the_final_one():
    clock = FakeClock()
    world = World(clock)
    loop = make_loop(world)
    sub = loop.subscribe()
    seen: list[int] = []
    sleeper = threading.Event()

    def consumer() -> None:
        while True:
            record = sub.get(timeout_s=10.0)
            if record is None:
                return
            seen.append(record.step)
            sleeper.wait(0.002)  # slower than the fake-clock loop

    reader = threading.Thread(target=consumer, daemon=True)
    reader.start()
    loop.start(max_steps=300)
    assert loop.join(timeout_s=30.0)
    # Every record was either read or overwritten unread; none is queued behind the single slot.
    for _ in range(1000):
        if sub.delivered + sub.dropped == 300:
            break
        sleeper.wait(0.01)
    loop.stop()  # closes the subscription, ending the consumer
    reader.join(10.0)
    assert not reader.is_alive()
    assert sub.delivered + sub.dropped == 300
    assert seen == sorted(set(seen)) and seen[-1] == 299
    assert len(seen) == sub.delivered


def test_close_wakes_a_subscriber_blocked_in_get():
    loop = make_loop(World(FakeClock(), advance_s=PERIOD))
    sub = loop.subscribe()
    result: list[object] = []
    reader = threading.Thread(target=lambda: result.append(sub.get()), daemon=True)
    reader.start()
    sub.close()
    reader.join(10.0)
    assert not reader.is_alive() and result == [None]
    loop.run_steps(2)  # a closed subscription is no longer fed
    assert sub.get(timeout_s=0) is None and sub.dropped == 0


def test_log_requires_a_fresh_controller(tmp_path):
    clock = FakeClock()
    world = World(clock, advance_s=PERIOD)
    controller = ReflexController(ReflexConfig(), ReflexThresholds.default())
    controller.step(world.tactile(), world.intent(), world.gripper(), 0.0)
    controller.step(world.tactile(), OperatorIntent(ControlMode.REFLEX, 5.0), world.gripper(), 0.04)
    loop = ControlLoop(LoopConfig(realtime=False, spin_s=0.0, log_path=tmp_path / "log.csv"), controller,
                       tactile=world.tactile, intent=world.intent, gripper=world.gripper,
                       actuate=world.actuate, clock=clock, sleep=clock.sleep)
    with pytest.raises(LoopError, match="already been stepped"):
        loop.run_steps(1)

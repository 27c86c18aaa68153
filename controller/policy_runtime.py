"""Running a policy at its own rate: rollout schedules, the policy thread and a replay baseline.

Imports no torch: it talks to any object with the training contract's interface (``spec`` with
``camera_keys``, ``state_dim``, ``action_dim``, ``chunk_size``, ``uses_tactile``, ``checkpoint_id``,
``action_period_s``, and ``predict_chunk(obs) -> (chunk_size, 7)`` float32 in physical units), e.g.
``policy.inference``'s ``LoadedPolicy`` or ``ReplayPolicy`` below.

A chunk's entries are spaced ``spec.action_period_s`` apart in time (a policy trained on a 30 fps
dataset predicts one action per 1/30 s), which need not be the schedule's tick period. Each chunk is
resampled onto the schedule's tick grid (``resample_chunk``: entry j is the chunk's action for j tick
periods after the observation, linearly interpolated) before the schedule uses it, so an action is
executed at the time it was predicted for and the arm moves at the demonstrations' speed, whatever the
schedule's rate. A spec without ``action_period_s`` (or None) keeps one entry per tick.

Rollout schedules (``RolloutSchedule``), usable with any policy:

* ``ensemble`` — ACT's deployment: a full policy update every period (``ACT_SCHEDULE``: 15 Hz, the
  paper's "15 Hz full policy-update loop"), each query's chunk fed to a temporal ensembler (ACT's
  weights exp(-m·i), i = 0 the oldest prediction, m = 0.01 as in ACT);
* ``chunk`` — the paper's π0.5 mode (``PI05_SCHEDULE``): query once, execute ``n_action_steps`` (10)
  actions at ``rate_hz`` (20 Hz), then re-query synchronously; while the query runs the previous
  action stays the latest (nothing is executed from a stale plan).

``PolicyRunner.step`` is one policy tick on the caller's thread (the headless evaluation calls it on
the simulated clock: deterministic). ``PolicyThread`` runs the same runner on its own thread at the
schedule's rate and publishes a ``controller.deploy.PolicyFeed`` that the 25 Hz loop reads without
waiting; a policy that raises stops the thread with the error in the feed, a slow one simply
publishes late (the loop's staleness check turns that into a fault).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol

import numpy as np

from controller.config_loader import require
from controller.deploy import PolicyAction, PolicyFeed
from controller.types import Frame

ACTION_DIM = 7
TIMESTAMP_KEY = "timestamp"
"""Seconds since the rollout started, added to every observation (as LeRobot frames carry it);
learned policies ignore it, the open-loop ``ReplayPolicy`` reads only it."""
STATE_KEY = "observation.state"


class PolicySpecLike(Protocol):
    camera_keys: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_size: int
    uses_tactile: bool
    checkpoint_id: str
    # action_period_s: float | None — seconds between chunk entries; read with getattr (older specs
    # lack it), see ``resample_chunk``.


class PolicyLike(Protocol):
    spec: PolicySpecLike

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


class PolicyOutputError(RuntimeError):
    """The policy returned something that is not a finite (n, 7) chunk."""


@dataclass(frozen=True, slots=True)
class RolloutSchedule:
    kind: Literal["ensemble", "chunk"]
    rate_hz: float
    n_action_steps: int = 1
    """``chunk``: actions executed from one query before the next (``ensemble`` ignores it)."""
    ensemble_m: float = 0.01
    """``ensemble``: ACT's temporal-ensembling weight decay (weights exp(-m·i))."""

    def validate(self) -> None:
        require(self.kind in ("ensemble", "chunk"), "kind", "must be 'ensemble' or 'chunk'")
        require(
            math.isfinite(self.rate_hz) and 0.5 <= self.rate_hz <= 100.0, "rate_hz", "must be 0.5..100 Hz"
        )
        require(self.n_action_steps >= 1, "n_action_steps", "must be >= 1")
        require(self.ensemble_m >= 0, "ensemble_m", "must be >= 0")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


ACT_SCHEDULE = RolloutSchedule("ensemble", 15.0, ensemble_m=0.01)
PI05_SCHEDULE = RolloutSchedule("chunk", 20.0, n_action_steps=10)
SCHEDULES: dict[str, RolloutSchedule] = {"act": ACT_SCHEDULE, "pi05": PI05_SCHEDULE}


class TemporalEnsembler:
    """ACT's temporal ensembling over overlapping chunks, in numpy (same rule as the training
    contract's ``policy.inference.TemporalEnsembler``): ``update(chunk)`` once per step with that
    step's new chunk returns the weighted mean of every stored prediction for this step, weights
    exp(-m·i) with i = 0 the oldest."""

    def __init__(self, chunk_size: int, m: float = 0.01) -> None:
        require(chunk_size >= 1, "chunk_size", "must be >= 1")
        self.chunk_size = chunk_size
        self.m = m
        self._chunks: deque[tuple[np.ndarray, int]] = deque()

    def reset(self) -> None:
        self._chunks.clear()

    def update(self, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64)
        # Age every stored chunk by one step, dropping those with no prediction left for now.
        self._chunks = deque((c, age + 1) for c, age in self._chunks if age + 1 < len(c))
        self._chunks.append((chunk[: self.chunk_size], 0))
        preds = np.stack([c[age] for c, age in self._chunks])  # oldest first
        weights = np.exp(-self.m * np.arange(len(preds)))
        return (weights[:, None] * preds).sum(axis=0) / weights.sum()


def resample_chunk(chunk: np.ndarray, action_period_s: float | None, tick_s: float) -> np.ndarray:
    """``chunk`` (entries ``action_period_s`` apart, entry 0 at the observation) on the tick grid:
    row j is the action for ``j * tick_s`` after the observation (linear interpolation between the
    neighbouring entries), for every j whose time the chunk covers. None or an equal period: as is."""
    chunk = np.asarray(chunk)
    if action_period_s is None or math.isclose(action_period_s, tick_s, rel_tol=1e-9):
        return chunk
    require(math.isfinite(action_period_s) and action_period_s > 0, "action_period_s", "must be > 0")
    horizon = (len(chunk) - 1) * action_period_s
    x = np.arange(math.floor(horizon / tick_s + 1e-9) + 1) * (tick_s / action_period_s)
    lo = np.minimum(np.floor(x + 1e-9).astype(int), len(chunk) - 1)
    hi = np.minimum(lo + 1, len(chunk) - 1)
    frac = np.clip(x - lo, 0.0, 1.0)[:, None]
    return chunk[lo] * (1.0 - frac) + chunk[hi] * frac


def observation(
    state: Sequence[float], frames: Mapping[str, Frame | None], camera_keys: Sequence[str], t_rollout_s: float
) -> dict[str, np.ndarray]:
    """The policy's input: ``observation.state`` (7,) float32, each camera key as uint8 HxWx3 RGB
    (station frames are BGR), and the rollout time. ``frames`` maps ``front``/``wrist`` (or the full
    key) to the latest frame; a missing frame raises ``KeyError`` naming it."""
    obs: dict[str, np.ndarray] = {
        STATE_KEY: np.asarray(state, dtype=np.float32),
        TIMESTAMP_KEY: np.asarray(t_rollout_s, dtype=np.float64),
    }
    for key in camera_keys:
        short = key.rsplit(".", 1)[-1]
        frame = frames.get(key) or frames.get(short)
        if frame is None:
            raise KeyError(f"no {short} camera frame yet for {key}")
        obs[key] = np.ascontiguousarray(frame.image[..., ::-1])
    return obs


class PolicyRunner:
    """One policy under one schedule; ``step`` is one policy tick. Not thread-safe (one caller)."""

    def __init__(
        self,
        policy: PolicyLike,
        schedule: RolloutSchedule,
        wall_clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        schedule.validate()
        self.policy = policy
        self.schedule = schedule
        self._wall = wall_clock
        self._action_period_s: float | None = getattr(policy.spec, "action_period_s", None)
        self._ensembler = TemporalEnsembler(policy.spec.chunk_size, schedule.ensemble_m)
        self._queue: deque[np.ndarray] = deque()
        self._seq = 0
        self.queries = 0
        self.last_inference_s = math.nan
        self.total_inference_s = 0.0

    @property
    def needs_query(self) -> bool:
        return self.schedule.kind == "ensemble" or not self._queue

    def reset(self) -> None:
        self._ensembler.reset()
        self._queue.clear()

    def _query(self, observe: Callable[[], dict[str, np.ndarray]]) -> tuple[np.ndarray, float]:
        obs = observe()
        t0 = self._wall()
        chunk = self.policy.predict_chunk(obs)
        inference_s = self._wall() - t0
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != ACTION_DIM:
            raise PolicyOutputError(f"predict_chunk returned shape {chunk.shape}, expected (n, {ACTION_DIM})")
        if not np.isfinite(chunk).all():
            raise PolicyOutputError("predict_chunk returned a non-finite action")
        self.queries += 1
        self.last_inference_s = inference_s
        self.total_inference_s += inference_s
        # Entry j of what the schedule sees = the action for j ticks from now (not j chunk entries).
        return resample_chunk(chunk, self._action_period_s, self.schedule.period_s), inference_s

    def step(self, t_s: float, observe: Callable[[], dict[str, np.ndarray]]) -> PolicyAction:
        """The action for this tick (querying the policy if the schedule says so); ``t_s`` is the
        station-clock time stamped on the action. Exceptions from the policy propagate."""
        inference_s, queried = 0.0, False
        if self.schedule.kind == "ensemble":
            chunk, inference_s = self._query(observe)
            action = self._ensembler.update(chunk)
            queried = True
        else:
            if not self._queue:
                chunk, inference_s = self._query(observe)
                self._queue.extend(chunk[: self.schedule.n_action_steps])
                queried = True
            action = self._queue.popleft()
        self._seq += 1
        values = [float(v) for v in action]
        return PolicyAction(self._seq, t_s, tuple(values[:6]), values[6], inference_s, queried)


@dataclass(frozen=True, slots=True)
class PolicyStats:
    """Telemetry of a running policy (wall-clock figures)."""

    running: bool
    actions: int
    queries: int
    rate_hz: float
    """Actions per second over the last ``window`` actions (NaN until two)."""
    last_inference_s: float
    mean_inference_s: float
    error: str | None


class PolicyThread:
    """Runs a ``PolicyRunner`` on its own thread at the schedule's rate; ``feed()`` never blocks.

    ``clock`` is the station clock (stamps actions, so the loop's staleness check compares like with
    like) and ``sleep`` sleeps station seconds. Ticks are paced on absolute deadlines; a tick that
    took longer than a period (a slow query) is followed at once by the next, skipping the missed
    deadlines rather than bursting."""

    def __init__(
        self,
        runner: PolicyRunner,
        observe: Callable[[float], dict[str, np.ndarray]],
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        wall_clock: Callable[[], float] = time.perf_counter,
        window: int = 30,
    ) -> None:
        self.runner = runner
        self._observe = observe
        self._clock = clock
        self._sleep = sleep
        self._wall = wall_clock
        self._feed = PolicyFeed()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._times: deque[float] = deque(maxlen=window)
        self._actions = 0
        self._t0_s = 0.0

    def feed(self) -> PolicyFeed:
        return self._feed  # one reference read: the loop thread never waits on this thread

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("policy thread already started")
        self._t0_s = self._clock()
        self._thread = threading.Thread(target=self._main, name="policy", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Ask the thread to stop; True once it has (a query in progress finishes first)."""
        self._stop.set()
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> PolicyStats:
        times = list(self._times)
        rate = (
            (len(times) - 1) / (times[-1] - times[0])
            if len(times) >= 2 and times[-1] > times[0]
            else math.nan
        )
        r = self.runner
        return PolicyStats(
            running=self.running,
            actions=self._actions,
            queries=r.queries,
            rate_hz=rate,
            last_inference_s=r.last_inference_s,
            mean_inference_s=r.total_inference_s / r.queries if r.queries else math.nan,
            error=self._feed.error,
        )

    def _main(self) -> None:
        period = self.runner.schedule.period_s
        next_s = self._clock()
        while not self._stop.is_set():
            now = self._clock()
            if next_s > now:
                self._sleep(next_s - now)
                if self._stop.is_set():
                    break
            try:
                t = self._clock()
                action = self.runner.step(t, lambda t=t: self._observe(t - self._t0_s))
            except Exception as exc:  # the policy's failure is reported, never raised into the loop
                self._feed = PolicyFeed(self._feed.action, f"{type(exc).__name__}: {exc}")
                return
            # Stamped when it is published (after the query): the loop's staleness check and the
            # command latency count from when the action became available.
            self._feed = PolicyFeed(replace(action, t_s=self._clock()), None)
            self._actions += 1
            self._times.append(self._wall())
            next_s += period
            now = self._clock()
            if now - next_s >= period:  # a slow tick: skip the missed deadlines
                next_s = now


@dataclass(frozen=True, slots=True)
class ReplaySpec:
    camera_keys: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_size: int
    uses_tactile: bool
    checkpoint_id: str
    action_period_s: float | None = None


class ReplayPolicy:
    """Open-loop playback of a recorded episode's actions (a baseline, and a policy for tests).

    It honours the policy interface: each ``predict_chunk`` returns the next ``chunk_size`` recorded
    actions, spaced ``step_s`` apart from the observation's rollout time (``timestamp``), so under
    either schedule the arm retraces the demonstration at its recorded speed. It reads no camera and
    no state: it is blind, which is what makes it a baseline.
    """

    def __init__(
        self,
        actions: np.ndarray,
        fps: float,
        step_s: float,
        chunk_size: int = 10,
        checkpoint_id: str = "replay",
    ) -> None:
        actions = np.asarray(actions, dtype=np.float32)
        require(
            actions.ndim == 2 and actions.shape[1] == ACTION_DIM and len(actions) >= 1,
            "actions",
            f"must be (n >= 1, {ACTION_DIM})",
        )
        require(fps > 0 and step_s > 0 and chunk_size >= 1, "fps", "fps, step_s and chunk_size must be > 0")
        self.actions = actions
        self.fps = float(fps)
        self.step_s = float(step_s)
        self.spec = ReplaySpec((), ACTION_DIM, ACTION_DIM, int(chunk_size), False, checkpoint_id, self.step_s)

    @property
    def duration_s(self) -> float:
        return len(self.actions) / self.fps

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t = float(obs[TIMESTAMP_KEY])
        times = t + self.step_s * np.arange(self.spec.chunk_size)
        index = np.clip(np.round(times * self.fps).astype(int), 0, len(self.actions) - 1)
        return self.actions[index].copy()


def schedule_for(name: str, overrides: Mapping[str, Any] | None = None) -> RolloutSchedule:
    """A preset by name (``act``, ``pi05``), optionally with fields replaced."""
    if name not in SCHEDULES:
        raise ValueError(f"unknown schedule {name!r} (known: {', '.join(sorted(SCHEDULES))})")
    schedule = SCHEDULES[name]
    if overrides:
        schedule = replace(schedule, **dict(overrides))
    schedule.validate()
    return schedule


__all__ = [
    "ACT_SCHEDULE",
    "PI05_SCHEDULE",
    "SCHEDULES",
    "PolicyLike",
    "PolicyOutputError",
    "PolicyRunner",
    "PolicyStats",
    "PolicyThread",
    "ReplayPolicy",
    "RolloutSchedule",
    "TemporalEnsembler",
    "observation",
    "resample_chunk",
    "schedule_for",
]

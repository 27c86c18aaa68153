"""Headless episodes: the simulated station driven by the real control code, faster than real time.

One episode = tactile calibration (fingers open, no contact, like the real start-up) followed by a
scripted pick-and-place. The same pieces run as on the robot: ``controller.tactile`` processes every
tactile frame as it arrives (what ``SensorWorker`` does on the live station), the 25 Hz
``ControlLoop`` steps the ``ReflexController`` on an injected clock (the station's simulated time),
teleoperation maps the leader onto the follower at 30 Hz, and the follower is driven only through
its device interface. The timeline is event-ordered on the simulated clock:

* physics every ``1 / physics_hz`` (500 Hz), image exposures at each stream's own rate and phase;
* tactile frames processed on arrival (30 fps per sensor, ``latency_s`` after exposure);
* control ticks at 25 Hz;
* operator + teleop + recording at 30 Hz (the dataset rate).

``EpisodeRunner.frames()`` yields one ``FrameRecord`` per 30 Hz frame — the follower's 7-D state,
the realized 7-D action, the leader command, the four images, the tactile metrics and the controller
state — so a dataset recorder can be plugged in; ``run()`` just consumes them and returns the
``EpisodeResult`` with the suggested outcome label. The action is *realized*: the follower's measured
joints and gripper opening one frame later (where the commanded motion, reflex corrections included,
actually took the robot; paper §Method "Collection-time role").
"""

from __future__ import annotations

import math
import operator
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path

from controller.assembly import build_control, build_devices, calibrate_tactile, open_station
from controller.config_loader import require, validate_tree
from controller.hardware.interfaces import FollowerState, LeaderState
from controller.loop import ControlLoop, LoopConfig, StepRecord
from controller.reflex import ReflexConfig, ReflexThresholds
from controller.sim.cup import CupModel
from controller.sim.operators import CARRY_PHASES, OperatorConfig, OperatorView, Phase, ScriptedOperator
from controller.sim.outcome import (
    EpisodeOutcome,
    OutcomeThresholds,
    RegimeStats,
    judge_outcome,
    tactile_regime,
)
from controller.sim.render_process import RenderProcess
from controller.sim.scenario import SceneVariation, sample_scenario
from controller.sim.seeds import Stream, episode_rng
from controller.sim.station import STREAMS, ReadGrid, SimStation, StationHardware
from controller.sim.world import CupMode
from controller.station_config import StationConfig
from controller.tactile import TactileConfig, TactileProcessor
from controller.types import ControlMode, Frame, GripperCommand, GripperState, SideMetrics, TactileMetrics

IMAGE_KEYS = ("front", "wrist", "tactile_left", "tactile_right")


@dataclass(frozen=True, slots=True)
class EpisodeConfig:
    mode: ControlMode = ControlMode.REFLEX
    seed: int = 0
    object_name: str = "plastic_cup"
    disturbance: bool = False
    station: StationConfig = field(default_factory=StationConfig)
    reflex: ReflexConfig = field(default_factory=ReflexConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    variation: SceneVariation = field(default_factory=SceneVariation)
    cup: CupModel | None = None
    """Nominal cup instead of ``object_name``'s preset (its ``name`` must still name a preset: the
    cameras take that type's look; the shape they draw is the episode's cup); None: the preset."""
    """Cup-to-cup and gel scatter drawn per seed (``SceneVariation.none()`` for the nominal cup)."""
    outcome: OutcomeThresholds = field(default_factory=OutcomeThresholds)
    record_hz: float = 30.0
    control_period_s: float = 0.04
    settle_after_s: float = 0.6
    """Simulated time after the operator finishes, so a released cup can land before judging."""
    max_duration_s: float = 40.0
    render_images: bool = True
    """Read (and so render) the two RGB cameras every frame; tactile images are always rendered."""
    step_log_path: Path | None = None
    """The control loop's CSV step log (``reflex-station replay`` reproduces it); None: no log."""

    def validate(self) -> None:
        require(self.seed >= 0, "seed", "must be >= 0")
        require(1.0 <= self.record_hz <= 120.0, "record_hz", "must be 1..120 Hz")
        require(self.control_period_s > 0, "control_period_s", "must be > 0")
        require(self.settle_after_s >= 0, "settle_after_s", "must be >= 0")
        require(self.max_duration_s > 5.0, "max_duration_s", "must be > 5 s")


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """Everything a dataset recorder needs at one 30 Hz frame."""

    index: int
    t_s: float
    state: tuple[float, ...]
    """Follower 7-D state: j1..j6 (rad) and gripper opening (mm), measured at ``t_s``."""
    action: tuple[float, ...]
    """Realized 7-D action: the follower's measured state one frame later."""
    leader: LeaderState
    leader_target_rad: tuple[float, ...]
    leader_gripper_mm: float
    saturated: tuple[str, ...]
    images: dict[str, Frame | None]
    tactile: TactileMetrics | None
    controller_state: str
    reflex_action: str
    events: tuple[str, ...]
    gripper_command: GripperCommand | None
    mode: str
    phase: str
    true_force_n: float
    cup_mode: str


@dataclass(frozen=True, slots=True)
class EpisodeResult:
    seed: int
    mode: str
    object_name: str
    disturbance: bool
    outcome: EpisodeOutcome
    regime: RegimeStats
    """Tactile regime over the frames from grasp onset to release (where the grasp is formed)."""
    duration_s: float
    frames: int
    wall_s: float
    control_steps: int
    manual_presses: int
    disturbance_peak_n: float | None
    events: dict[str, int]

    @property
    def speed_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf

    def as_dict(self) -> dict[str, object]:
        return {
            "seed": self.seed,
            "mode": self.mode,
            "object": self.object_name,
            "disturbance": self.disturbance,
            **self.outcome.as_dict(),
            **self.regime.as_dict(),
            "duration_s": round(self.duration_s, 3),
            "frames": self.frames,
            "wall_s": round(self.wall_s, 3),
            "speed_factor": round(self.speed_factor, 2),
            "control_steps": self.control_steps,
            "manual_presses": self.manual_presses,
            "disturbance_peak_n": None
            if self.disturbance_peak_n is None
            else round(self.disturbance_peak_n, 3),
            "events": dict(self.events),
        }


class EpisodeError(RuntimeError):
    """The episode could not run (e.g. tactile calibration refused)."""


class EpisodeRunner:
    """Runs one simulated episode; iterate ``frames()`` (or call ``run()``) exactly once."""

    def __init__(
        self,
        config: EpisodeConfig,
        wall_clock: Callable[[], float] = time.perf_counter,
        hardware: StationHardware | None = None,
        renderer: RenderProcess | None = None,
    ) -> None:
        """``hardware``: the simulated sensors of an earlier episode on the same station config; its
        renderers and tactile calibration are reused (the calibration phase still elapses, so the
        episode's timeline and frames are unchanged). ``renderer``: a render process for this
        station config that draws the images while this process steps the episode (same frames)."""
        validate_tree(config)
        if not config.station.devices.all_sim:
            raise EpisodeError(
                "headless episodes run faster than real time on the simulated station only; set every "
                "[devices] backend to 'sim' (real devices run in the live station: `reflex-station serve`)"
            )
        self.config = config
        self.hardware = hardware or StationHardware(config.station)
        self._wall = wall_clock
        self.scenario = sample_scenario(
            config.seed, config.object_name, config.disturbance, variation=config.variation, cup=config.cup
        )
        self.devices = build_devices(config.station, scenario=self.scenario, seed=config.seed,
                                     hardware=self.hardware)
        assert self.devices.sim is not None
        self.station: SimStation = self.devices.sim
        self.result: EpisodeResult | None = None
        self._renderer = renderer
        self._used = False

    # --- set-up ------------------------------------------------------------------------------------

    def _calibrate(self) -> tuple[TactileProcessor, TactileProcessor, ReflexThresholds]:
        try:
            cal = calibrate_tactile(self.devices, self.config.tactile, reuse=self.hardware.calibration)
        except ValueError as exc:  # CalibrationError
            raise EpisodeError(str(exc)) from exc
        self.hardware.calibration = (cal.left, cal.right)
        self._calibration = cal
        thresholds = ReflexThresholds.from_noise(self.config.reflex, cal.left.noise, cal.right.noise)
        self._tactile_seq = dict(cal.last_seq)
        return (
            TactileProcessor(cal.left, self.config.tactile),
            TactileProcessor(cal.right, self.config.tactile),
            thresholds,
        )

    # --- the episode ---------------------------------------------------------------------------------

    def run(self, sink: Callable[[FrameRecord], None] | None = None) -> EpisodeResult:
        for record in self.frames():
            if sink is not None:
                sink(record)
        assert self.result is not None
        return self.result

    def frames(self) -> Iterator[FrameRecord]:
        if self._used:
            raise EpisodeError("an EpisodeRunner runs one episode; make a new one")
        self._used = True
        cfg = self.config
        wall0 = self._wall()
        st = self.station
        open_station(self.devices, st.config, cfg.reflex)
        left_proc, right_proc, thresholds = self._calibrate()
        # Every frame of these streams is read from here on: with a render process, render each as
        # it is exposed.
        streams = STREAMS if cfg.render_images else ("tactile_left", "tactile_right")
        # The cameras are read by the 30 Hz records only (``_record``, from ``t_start`` on): a frame
        # that a newer one overtakes between two records is never read, so it is not drawn.
        st.render_ahead(self._renderer, streams, ReadGrid(st.now_s, 1.0 / cfg.record_hz),
                        ("front_camera", "wrist_camera"))
        try:
            yield from self._calibrated_frames(left_proc, right_proc, thresholds, wall0)
        finally:
            st.render_ahead(None, streams)

    def _calibrated_frames(
        self,
        left_proc: TactileProcessor,
        right_proc: TactileProcessor,
        thresholds: ReflexThresholds,
        wall0: float,
    ) -> Iterator[FrameRecord]:
        cfg = self.config
        st = self.station
        world = st.world
        sensors = {"left": st.tactile_left, "right": st.tactile_right}
        procs = {"left": left_proc, "right": right_proc}
        latest: dict[str, SideMetrics] = {side: SideMetrics.failed("no frame yet") for side in sensors}

        def refresh_tactile() -> None:
            for side, sensor in sensors.items():
                for frame in sensor.frames_after(self._tactile_seq[side]):
                    latest[side] = procs[side].process(frame)
                    self._tactile_seq[side] = frame.seq

        follower = st.follower
        initial = follower.read_state()
        control = build_control(st.config, cfg.reflex, self._calibration, cfg.mode, initial)
        teleop, controller = control.teleop, control.controller

        def gripper_state() -> GripperState:
            s = follower.read_state()
            return GripperState(s.gripper_opening_mm, s.gripper_effort_nm, s.t_s)

        loop = ControlLoop(
            LoopConfig(period_s=cfg.control_period_s, realtime=False, spin_s=0.0, log_path=cfg.step_log_path),
            controller,
            tactile=lambda: TactileMetrics(latest["left"], latest["right"]),
            intent=teleop.intent,
            gripper=gripper_state,
            actuate=lambda cmd: follower.command_gripper(cmd.position_mm, cmd.effort_nm),
            clock=st.clock,
            sleep=lambda _s: None,
        )
        operator = ScriptedOperator(
            self.scenario,
            cfg.mode,
            st.config.teleop,
            st.config.joint_limits,
            tuple(initial.joints_rad),
            episode_rng(cfg.seed, Stream.OPERATOR_PATH),
            cfg.operator,
            human_rng=episode_rng(cfg.seed, Stream.OPERATOR_NOISE),
        )
        t_start = st.now_s
        frame_dt = 1.0 / cfg.record_hz
        ctrl_dt = cfg.control_period_s
        k_frame = k_ctrl = 0
        last_record: StepRecord | None = None
        done_at: float | None = None
        pending: FrameRecord | None = None
        fn_series: list[float] = []
        event_counts: dict[str, int] = {}
        frames = 0
        end_s = t_start + cfg.max_duration_s
        while True:
            t_frame = t_start + k_frame * frame_dt
            t_ctrl = t_start + k_ctrl * ctrl_dt
            if t_ctrl <= t_frame:
                st.advance_to(t_ctrl)
                refresh_tactile()
                last_record = loop.run_steps(1)[0]
                for event in last_record.events:
                    key = event.split(":", 1)[0]
                    event_counts[key] = event_counts.get(key, 0) + 1
                k_ctrl += 1
                continue
            st.advance_to(t_frame)
            refresh_tactile()
            state = follower.read_state()
            view = self._view(state, last_record)
            joints, pct = operator.update(view, teleop.buttons)
            if operator.place_started:
                world.start_disturbance()
            st.leader.set_pose(joints, pct)
            leader = st.leader.read_state()
            target = teleop.target(leader)
            follower.command_joints(target.joints_rad)
            record = self._record(
                frames, t_frame - t_start, state, leader, target, last_record, operator.phase
            )
            if pending is not None:
                yield _with_action(pending, state)
            pending = record
            frames += 1
            if operator.phase in CARRY_PHASES or operator.phase in (
                Phase.GRASP,
                Phase.SET_DOWN,
                Phase.RELEASE,
            ):
                metrics = last_record.metrics if last_record is not None else None
                fn_series.append(metrics.fn_min if metrics is not None and metrics.valid else math.nan)
            k_frame += 1
            if operator.done and done_at is None:
                done_at = t_frame
            if (done_at is not None and t_frame - done_at >= cfg.settle_after_s) or t_frame >= end_s:
                break
        final_state = follower.read_state()
        if pending is not None:
            yield _with_action(pending, final_state)
        loop.close()
        outcome = judge_outcome(world, cfg.outcome)
        regime = tactile_regime(fn_series, frame_dt)
        push = self.scenario.disturbance
        self.result = EpisodeResult(
            seed=cfg.seed,
            mode=cfg.mode.value,
            object_name=cfg.object_name,
            disturbance=cfg.disturbance,
            outcome=outcome,
            regime=regime,
            duration_s=st.now_s - t_start,
            frames=frames,
            wall_s=self._wall() - wall0,
            control_steps=k_ctrl,
            manual_presses=teleop.buttons.total_presses,
            disturbance_peak_n=None if push is None or not world.disturbance_started else push.peak_n,
            events=event_counts,
        )
        st.close_all()

    # --- helpers -------------------------------------------------------------------------------------

    def _view(self, state: FollowerState, record: StepRecord | None) -> OperatorView:
        return operator_view(self.station, state, record)

    def _record(
        self,
        index: int,
        t_s: float,
        state: FollowerState,
        leader: LeaderState,
        target,
        record: StepRecord | None,
        phase: Phase,
    ) -> FrameRecord:
        st = self.station
        images: dict[str, Frame | None] = {
            "front": st.front_camera.latest_frame() if self.config.render_images else None,
            "wrist": st.wrist_camera.latest_frame() if self.config.render_images else None,
            "tactile_left": st.tactile_left.latest_frame(),
            "tactile_right": st.tactile_right.latest_frame(),
        }
        world = st.world
        return FrameRecord(
            index=index,
            t_s=t_s,
            state=state.as_vector(),
            action=state.as_vector(),
            leader=leader,
            leader_target_rad=target.joints_rad,
            leader_gripper_mm=target.leader_gripper_mm,
            saturated=target.saturated,
            images=images,
            tactile=record.metrics if record is not None else None,
            controller_state=record.state if record is not None else "idle",
            reflex_action=record.action if record is not None else "none",
            events=record.events if record is not None else (),
            gripper_command=record.command if record is not None else None,
            mode=self.config.mode.value,
            phase=phase.value,
            true_force_n=world.squeeze_force_n,
            cup_mode=world.mode.value,
        )


def operator_view(station: SimStation, state: FollowerState, record: StepRecord | None) -> OperatorView:
    """What a simulated operator perceives now: the GUI (the latest control record's metrics and
    state), the follower's measured gripper and what the cameras show of the cup (ground truth, which
    the operator models perceive through their own delays and errors). Shared by the headless runner
    and the live station's scripted operator, so both see exactly the same."""
    world = station.world
    cup = world.cup
    metrics = record.metrics if record is not None else None
    valid = metrics is not None and metrics.valid
    tcp = world.tcp_position_m
    opening = state.gripper_opening_mm
    grasp_h: float | None = None
    if world.mode is CupMode.GRASPED and world.grasp is not None:
        grasp_h = world.grasp.grasp_height_m()
        pad_h = grasp_h
    else:
        pad_h = tcp[2] - world.cup_bottom[2]
    near = (
        world.mode in (CupMode.ON_TABLE, CupMode.GRASPED)
        and 0.0 <= pad_h <= cup.height_m
        and math.hypot(tcp[0] - world.cup_bottom[0], tcp[1] - world.cup_bottom[1]) < 0.02
    )
    diameter_mm = 1e3 * cup.diameter_at(pad_h)
    gap = 0.5 * (opening - diameter_mm) if near else math.nan
    track = world.track
    return OperatorView(
        t_s=world.t_s,
        fn_min=metrics.fn_min if valid else math.nan,
        fn_max=metrics.fn_max if valid else math.nan,
        slip=bool(metrics.slip) if valid else False,
        reflex_state=record.state if record is not None else "idle",
        gripper_opening_mm=opening,
        cup_gap_mm=gap,
        dent_visible=world.squeeze_force_n >= cup.visible_deformation_n or world.damage.irreversible,
        migration_mm=1e3 * track.max_slide_m,
        tilt_deg=math.degrees(track.max_tilt_rad),
        grasp_height_m=grasp_h,
        cup_diameter_mm=diameter_mm,
        rim_diameter_mm=1e3 * cup.top_diameter_m,
    )


_RECORD_FIELDS = tuple(f.name for f in fields(FrameRecord))
_record_values = operator.attrgetter(*_RECORD_FIELDS)
_I_ACTION = _RECORD_FIELDS.index("action")


def _with_action(record: FrameRecord, next_state: FollowerState) -> FrameRecord:
    # ``dataclasses.replace`` without its per-field Python loop (once per 30 Hz frame).
    values = list(_record_values(record))
    values[_I_ACTION] = next_state.as_vector()
    return FrameRecord(*values)


def run_episode(config: EpisodeConfig, sink: Callable[[FrameRecord], None] | None = None) -> EpisodeResult:
    return EpisodeRunner(config).run(sink)

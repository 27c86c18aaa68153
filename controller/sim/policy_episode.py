"""Headless policy rollouts: the simulated station driven by a policy instead of the scripted operator.

Same set-up and clocks as ``controller.sim.episode`` (tactile calibration first, physics at 500 Hz,
tactile frames processed on arrival, the 25 Hz ``ControlLoop``, 30 Hz recording), with the operator
and teleoperation replaced by a policy:

* policy ticks at the rollout schedule's rate (``controller.policy_runtime``), called synchronously on
  the simulated clock, so a rollout is deterministic under a seed (inference takes no simulated time;
  its wall time is measured and reported);
* the control loop's controller is ``controller.deploy.DeployController``: arm targets go to the
  follower's ``command_joints`` (range-checked; a refused target is counted and the arm holds), the
  gripper follows the policy (``policy_only``) or the arbiter + reflex (``policy_arbiter``).

The stick disturbance has no operator phase to start from: it is armed the first time the cup is held
``disturbance_lift_m`` above the table within ``disturbance_place_radius_m`` of the place target
(horizontally) — the moment the operator's place phase begins in the scripted runs — and fires after
the scenario's randomized delay. The trial ends ``settle_after_s`` after a lifted cup is no longer
grasped (set down, dropped or tipped) or at ``duration_s``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

from controller.arbiter import ArbiterConfig, RuntimeMode
from controller.deploy import DeployConfig, DeployController, PolicyAction, PolicyFeed
from controller.hardware.interfaces import DeviceError, FollowerState
from controller.loop import ControlLoop, LoopConfig, StepRecord
from controller.policy_runtime import PolicyLike, PolicyRunner, RolloutSchedule, observation
from controller.sim.episode import EpisodeConfig, EpisodeResult, EpisodeRunner, FrameRecord
from controller.sim.outcome import judge_outcome, tactile_regime
from controller.sim.world import CupMode
from controller.tactile import TactileProcessor
from controller.types import GripperCommand, GripperState, OperatorIntent, SideMetrics, TactileMetrics

MODE_NAMES = {RuntimeMode.POLICY_ONLY: "policy", RuntimeMode.POLICY_ARBITER: "policy_arbiter"}
"""Episode collection mode per runtime mode (``storage.metadata.CollectionMode`` values)."""


@dataclass(frozen=True, slots=True)
class RolloutConfig:
    mode: RuntimeMode = RuntimeMode.POLICY_ARBITER
    arbiter: ArbiterConfig = field(default_factory=ArbiterConfig)
    duration_s: float = 20.0
    """Longest trial (simulated s); a scripted pick-and-place takes about 9–14 s."""
    disturbance_lift_m: float = 0.02
    disturbance_place_radius_m: float = 0.05
    camera_images: bool = True
    """Render the RGB cameras every frame (needed for recording; the policy's cameras are always
    rendered)."""


@dataclass(frozen=True, slots=True)
class RolloutStats:
    policy_actions: int
    policy_queries: int
    mean_inference_s: float
    arm_refused: int
    gripper_refused: int
    reflex_latches: int
    reflex_releases: int
    faults: tuple[str, ...]


class PolicyEpisodeRunner(EpisodeRunner):
    """One policy rollout in the simulated station; iterate ``frames()`` or call ``run()`` once.

    ``config`` (an ``EpisodeConfig``) gives the scene: seed, object, disturbance, station; its
    ``mode`` (an operator mode) is not used."""

    def __init__(
        self,
        config: EpisodeConfig,
        policy: PolicyLike,
        schedule: RolloutSchedule,
        rollout: RolloutConfig | None = None,
        **kwargs,
    ) -> None:
        rollout = rollout or RolloutConfig()
        super().__init__(
            replace(
                config,
                render_images=rollout.camera_images,
                max_duration_s=max(config.max_duration_s, rollout.duration_s),
            ),
            **kwargs,
        )
        self.policy = policy
        self.schedule = schedule
        self.rollout = rollout
        self.runner = PolicyRunner(policy, schedule)
        self.stats: RolloutStats | None = None
        self.mode_name = MODE_NAMES[rollout.mode]

    def _calibrated_frames(
        self, left_proc: TactileProcessor, right_proc: TactileProcessor, thresholds, wall0: float
    ) -> Iterator[FrameRecord]:
        cfg, ro = self.config, self.rollout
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
        limits = st.config.gripper_limits
        feed_box = [PolicyFeed()]
        deploy = DeployController(
            DeployConfig(
                mode=ro.mode,
                arbiter=ro.arbiter,
                gripper_min_mm=limits.opening_min_mm,
                gripper_max_mm=limits.opening_max_mm,
                effort_nm=cfg.reflex.effort_nm,
            ),
            cfg.reflex,
            thresholds,
            feed=lambda: feed_box[0],
            enabled=lambda: True,
            initial_opening_mm=initial.gripper_opening_mm,
        )
        arm_refused = [0]

        def command_arm(joints: tuple[float, ...]) -> None:
            try:
                follower.command_joints(joints)
            except DeviceError:  # CommandRangeError: refused, never clamped; the arm holds
                arm_refused[0] += 1

        def command_gripper(cmd: GripperCommand) -> None:
            follower.command_gripper(cmd.position_mm, cmd.effort_nm)

        def gripper_state() -> GripperState:
            s = follower.read_state()
            return GripperState(s.gripper_opening_mm, s.gripper_effort_nm, s.t_s)

        loop = ControlLoop(
            LoopConfig(period_s=cfg.control_period_s, realtime=False, spin_s=0.0, log_path=None),
            deploy,
            tactile=lambda: TactileMetrics(latest["left"], latest["right"]),
            intent=lambda: OperatorIntent(cfg.mode, math.nan),
            gripper=gripper_state,
            actuate=command_gripper,
            actuate_arm=command_arm,
            clock=st.clock,
            sleep=lambda _s: None,
        )
        cameras = {"front": st.front_camera, "wrist": st.wrist_camera}
        keys = tuple(self.policy.spec.camera_keys)
        t_start = st.now_s

        def observe() -> dict:
            frames = {}
            for key in keys:
                short = key.rsplit(".", 1)[-1]
                frames[short] = cameras[short].latest_frame()
            state = follower.read_state()
            return observation(state.as_vector(), frames, keys, st.now_s - t_start)

        frame_dt = 1.0 / cfg.record_hz
        ctrl_dt = cfg.control_period_s
        pol_dt = self.schedule.period_s
        k_frame = k_ctrl = k_pol = 0
        last_record: StepRecord | None = None
        pending: FrameRecord | None = None
        fn_series: list[float] = []
        event_counts: dict[str, int] = {}
        frames = 0
        lifted = False
        released_at: float | None = None
        end_s = t_start + ro.duration_s
        target = (self.scenario.place_x_m, self.scenario.place_y_m)
        while True:
            t_frame = t_start + k_frame * frame_dt
            t_ctrl = t_start + k_ctrl * ctrl_dt
            t_pol = t_start + k_pol * pol_dt
            if t_pol <= min(t_ctrl, t_frame):
                st.advance_to(t_pol)
                if feed_box[0].error is None:
                    try:
                        action = self.runner.step(st.now_s, observe)
                        feed_box[0] = PolicyFeed(action, None)
                    except Exception as exc:  # the policy failed: the deploy path holds the gripper
                        feed_box[0] = PolicyFeed(feed_box[0].action, f"{type(exc).__name__}: {exc}")
                k_pol += 1
                continue
            if t_ctrl <= t_frame:
                st.advance_to(t_ctrl)
                refresh_tactile()
                last_record = loop.run_steps(1)[0]
                for event in last_record.events:
                    key = event.split(":", 1)[0] if not event.startswith(("arbiter:", "deploy")) else event
                    event_counts[key] = event_counts.get(key, 0) + 1
                k_ctrl += 1
                continue
            st.advance_to(t_frame)
            refresh_tactile()
            state = follower.read_state()
            bottom = world.cup_bottom
            if world.mode is CupMode.GRASPED and bottom[2] >= ro.disturbance_lift_m:
                lifted = True
                if math.hypot(bottom[0] - target[0], bottom[1] - target[1]) <= ro.disturbance_place_radius_m:
                    world.start_disturbance()
            if lifted and world.mode is not CupMode.GRASPED and released_at is None:
                released_at = t_frame
            record = self._policy_record(
                frames, t_frame - t_start, state, last_record, deploy, feed_box[0].action
            )
            if pending is not None:
                yield replace(pending, action=state.as_vector())
            pending = record
            frames += 1
            if world.mode is CupMode.GRASPED:
                metrics = last_record.metrics if last_record is not None else None
                fn_series.append(metrics.fn_min if metrics is not None and metrics.valid else math.nan)
            k_frame += 1
            if (released_at is not None and t_frame - released_at >= cfg.settle_after_s) or t_frame >= end_s:
                break
        final_state = follower.read_state()
        if pending is not None:
            yield replace(pending, action=final_state.as_vector())
        loop.close()
        outcome = judge_outcome(world, cfg.outcome)
        regime = tactile_regime(fn_series, frame_dt)
        push = self.scenario.disturbance
        memory = deploy.memory
        faults = tuple(k.split(":", 1)[1] for k in event_counts if k.startswith("deploy_fault:"))
        r = self.runner
        self.stats = RolloutStats(
            policy_actions=r._seq,
            policy_queries=r.queries,
            mean_inference_s=r.total_inference_s / r.queries if r.queries else math.nan,
            arm_refused=arm_refused[0],
            gripper_refused=memory.refused,
            reflex_latches=event_counts.get("arbiter:latch", 0),
            reflex_releases=event_counts.get("arbiter:release", 0),
            faults=faults,
        )
        self.result = EpisodeResult(
            seed=cfg.seed,
            mode=self.mode_name,
            object_name=cfg.object_name,
            disturbance=cfg.disturbance,
            outcome=outcome,
            regime=regime,
            duration_s=st.now_s - t_start,
            frames=frames,
            wall_s=self._wall() - wall0,
            control_steps=k_ctrl,
            manual_presses=0,
            disturbance_peak_n=None if push is None or not world.disturbance_started else push.peak_n,
            events=event_counts,
        )
        st.close_all()

    def _policy_record(
        self,
        index: int,
        t_s: float,
        state: FollowerState,
        record: StepRecord | None,
        deploy: DeployController,
        action: PolicyAction | None,
    ) -> FrameRecord:
        """``leader_target_rad``/``leader_gripper_mm`` carry the policy's newest action (the command
        that drives the arm in place of the leader)."""
        st = self.station
        images = {
            "front": st.front_camera.latest_frame() if self.config.render_images else None,
            "wrist": st.wrist_camera.latest_frame() if self.config.render_images else None,
            "tactile_left": st.tactile_left.latest_frame(),
            "tactile_right": st.tactile_right.latest_frame(),
        }
        out = deploy.last
        leader = st.leader.read_state()
        joints = tuple(action.joints_rad) if action is not None else tuple(state.joints_rad)
        return FrameRecord(
            index=index,
            t_s=t_s,
            state=state.as_vector(),
            action=state.as_vector(),
            leader=leader,
            leader_target_rad=joints,
            leader_gripper_mm=action.gripper_mm if action is not None else math.nan,
            saturated=(),
            images=images,
            tactile=record.metrics if record is not None else None,
            controller_state=record.state if record is not None else "idle",
            reflex_action=record.action if record is not None else "none",
            events=record.events if record is not None else (),
            gripper_command=record.command if record is not None else None,
            mode=self.mode_name,
            phase=out.phase.value if out is not None else "waiting",
            true_force_n=st.world.squeeze_force_n,
            cup_mode=st.world.mode.value,
        )

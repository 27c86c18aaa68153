"""Simulated station plumbing: real-time driver, sensor model vs the tactile pipeline, outcome rules."""

from __future__ import annotations

import itertools
import math
import threading

import pytest

from controller.sim.contact import FingerContact, PadConfig
from controller.sim.devices import CachedGelRenderer, contact_state, quantize_contact
from controller.sim.outcome import Outcome, RegimeConfig, judge_outcome, tactile_regime
from controller.sim.scenario import sample_scenario
from controller.sim.station import RealtimeDriver, SimStation
from controller.sim.tactile_render import ContactState, RendererConfig
from controller.sim.world import CupMode, SimWorld
from controller.tactile import TactileConfig, TactileProcessor, calibrate
from controller.types import Frame


def test_realtime_driver_follows_the_injected_wall_clock():
    station = SimStation(seed=1)
    wall = [100.0]
    lock = threading.Lock()
    advanced = threading.Event()

    def clock() -> float:
        with lock:
            return wall[0]

    def sleep(_s: float) -> None:
        with lock:
            wall[0] += 0.01  # every tick of the driver, 10 ms of wall time pass
        if station.now_s >= 0.5:
            advanced.set()

    driver = RealtimeDriver(station, rate=1.0, clock=clock, sleep=sleep)
    driver.start()
    assert advanced.wait(10.0)
    driver.stop()
    assert driver.error is None and not driver.running
    with lock:
        elapsed = wall[0] - 100.0
    # Simulated time tracks wall time to within one driver tick and one physics step.
    assert station.now_s == pytest.approx(elapsed, abs=0.011 + station.world.dt_s)


def test_realtime_driver_pauses_the_world_through_a_host_stall_instead_of_leaping():
    """A 300 ms host stall (GC, busy CPU) must not age every sensor frame at once: the world advances
    by at most ``max_catch_up_s`` and the rest of the stall is dropped and counted."""
    station = SimStation(seed=1)
    wall = [100.0]
    ticks = [0]
    done = threading.Event()
    steps: list[float] = []

    def clock() -> float:
        return wall[0]

    def sleep(_s: float) -> None:
        steps.append(station.now_s)
        ticks[0] += 1
        wall[0] += 0.3 if ticks[0] == 20 else 0.005  # one stall of 300 ms among 5 ms ticks
        if ticks[0] >= 40:
            done.set()
            threading.Event().wait(1.0)  # park until stop() (the test reads the counters)

    driver = RealtimeDriver(station, rate=1.0, clock=clock, sleep=sleep)  # the default bound
    driver.start()
    assert done.wait(10.0)
    driver.stop()
    assert driver.error is None
    advances = [b - a for a, b in itertools.pairwise(steps)]
    assert max(advances) <= 0.02 + station.world.dt_s + 1e-9
    assert driver.dropped_s == pytest.approx(0.3 - 0.02, abs=0.006)


def test_sim_tactile_sensor_and_pipeline_give_fn_about_ten_times_newtons():
    """The reflex thresholds assume F_n ≈ 10 × N (onset 1.5 ≈ 0.15 N, protection 4.5 ≈ 0.45 N)."""
    pad = PadConfig()
    renderer = CachedGelRenderer(RendererConfig(), seed=5)
    config = TactileConfig()
    frames = [Frame(renderer.render(ContactState.no_contact(), i), i, i / 30) for i in range(30)]
    processor = TactileProcessor(calibrate(frames, config, "left"), config)
    seq = 100
    for force in (0.1, 0.15, 0.25, 0.35, 0.45):
        s = pad.patch_scale(force)
        contact = FingerContact(
            force, 0.0, 0.0015, pad.patch_width_m * s, pad.patch_length_m * s, 0.0, 0.0, 0.0
        )
        processor.reset()
        seq += 1
        metrics = processor.process(
            Frame(renderer.render(contact_state(contact, pad, mirror=False), seq), seq, 9.0)
        )
        assert 6.5 <= metrics.fn / force <= 13.5, (force, metrics.fn)


def test_contact_state_mirrors_the_right_pad_and_places_off_centre_patches():
    pad = PadConfig()
    contact = FingerContact(0.2, 0.004, 0.0015, 0.003, 0.0036, 0.1, 1e-4, 5e-5)
    left = contact_state(contact, pad, mirror=False)
    right = contact_state(contact, pad, mirror=True)
    assert left.cx == pytest.approx(0.004 / 0.012) and right.cx == pytest.approx(-left.cx)
    assert left.cy == right.cy == pytest.approx(0.0015 / 0.009)
    assert left.shear_x_px == pytest.approx(-right.shear_x_px) and left.shear_x_px == pytest.approx(
        1e-4 / 75e-6
    )
    assert left.angle_rad == pytest.approx(-right.angle_rad)
    assert contact_state(FingerContact.none(), pad, mirror=False) == ContactState.no_contact()
    q = quantize_contact(left)
    assert abs(q.normal_force_n - left.normal_force_n) <= 0.001
    assert abs(q.shear_x_px - left.shear_x_px) <= 0.025


def test_cached_renderer_reuses_shading_but_not_noise():
    renderer = CachedGelRenderer(RendererConfig(), seed=2)
    state = ContactState(0.2, 0.1, -0.1, 0.25, 0.4)
    a = renderer.render(state, 1)
    b = renderer.render(state, 2)
    assert renderer.renders == 1 and renderer.cache_hits == 1
    assert (a != b).any()  # fresh noise window
    assert abs(float(a.mean()) - float(b.mean())) < 0.5


def test_outcome_rules_follow_the_paper_taxonomy():
    world = SimWorld(sample_scenario(0))
    assert judge_outcome(world).label is Outcome.DROP  # never lifted: the object was not carried
    world.track.lifted = True
    world.cup_bottom = [world.scenario.place_x_m + 0.005, world.scenario.place_y_m, 0.0]
    world.track.release_height_m = 0.001
    assert judge_outcome(world).label is Outcome.STABLE
    world.track.max_tilt_rad = math.radians(8.0)
    outcome = judge_outcome(world)
    assert outcome.label is Outcome.LOOSE and outcome.reasons == ("tilted_in_grasp",)
    world.track.max_tilt_rad = 0.0
    world.track.release_height_m = 0.012
    assert judge_outcome(world).reasons == ("unstable_placement",)
    world.track.release_height_m = 0.0
    world.damage.damage = 1.2
    outcome = judge_outcome(world)
    assert (
        outcome.label is Outcome.LOOSE and outcome.deformed and "irreversible_deformation" in outcome.reasons
    )
    world.damage.damage = 0.0
    world.cup_bottom = [world.scenario.place_x_m + 0.08, world.scenario.place_y_m, 0.0]
    assert judge_outcome(world).reasons == ("off_target",)
    world.mode = CupMode.TIPPED
    world.track.lost_in_air = True
    assert judge_outcome(world).label is Outcome.DROP


def test_tactile_regime_counts_cq_near_frames_and_runs():
    series = [0.0, 1.0, 1.6, 2.0, 2.5, 3.0, 3.2, 2.4, math.nan, 2.4] + [2.41] * 12 + [5.0]
    stats = tactile_regime(series, 1 / 30, RegimeConfig())
    assert stats.cq_frames == 20
    assert stats.near_frames == 17  # band 1.71..3.11: not 1.6, 3.2 or 5.0
    assert stats.longest_near_run == 13 and stats.has_run(10)
    assert stats.near_fraction_of_cq == pytest.approx(17 / 20)

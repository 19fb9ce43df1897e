"""The simulated robot and tracker, exercised only through the driver interfaces the sequencer
uses (built by the registry, as a cell config would). Real threads and clocks, no mocks."""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.special import chdtri   # chi-square quantiles

from drivers.base import (DriverError, DriverSpec, LimitError, RobotDriver, RobotFault, RobotState,
                          TrackerDriver, TrackerFailure, TrackerFailureKind, TrackerReading)
from drivers.registry import DriverContext, open_robot, open_tracker
from drivers.motion import MotionModel
from drivers.sim.clock import SimClock
from drivers.sim.scene import SimScene
from drivers.sim.world import SimWorld
from solver.model import RobotModel

ROBOT = Path(__file__).resolve().parents[1] / "plans" / "robots" / "irb2600.yaml"
WORLD_SEED = 7                      # the conftest `world` fixture's seed
HOME = np.zeros(6)
LONG_S = 60.0                         # a timeout no test move comes near


@dataclass(frozen=True)
class Cell:
    """One simulated cell: the shared scene and the two drivers on it, connected."""

    scene: SimScene
    robot: RobotDriver
    tracker: TrackerDriver


def make_cell(nominal: RobotModel, world: SimWorld, time_scale: float = 0.0,
              robot: dict[str, Any] | None = None, tracker: dict[str, Any] | None = None) -> Cell:
    scene = SimScene(world, SimClock(time_scale))
    context = DriverContext(nominal, scene)
    arm = open_robot(DriverSpec("sim", robot or {}), context)
    laser = open_tracker(DriverSpec("sim", tracker or {}), context)
    arm.connect()
    laser.connect()
    return Cell(scene, arm, laser)


def truth(world: SimWorld, readings_deg: np.ndarray, target: int) -> np.ndarray:
    """Where SMR ``target`` (1-based) really is when the encoders read ``readings_deg``."""
    return world.true_points(np.radians(readings_deg)[None, :], [target - 1])[0]


@pytest.fixture(scope="module")
def facing(nominal: RobotModel, world: SimWorld) -> np.ndarray:
    """Encoder readings (deg) of a pose where SMR 1 faces the tracker: random poses are tried
    until a measurement aimed at the true position comes back as a reading."""
    cell = make_cell(nominal, world)
    for q in np.degrees(world.random_configurations(400, np.random.default_rng(1))):
        readings = cell.robot.move_to(q, LONG_S)
        if isinstance(cell.tracker.measure(1, truth(world, readings, 1), 5.0), TrackerReading):
            return readings
    raise AssertionError("no random pose has SMR 1 facing the tracker")


def at(cell: Cell, joints_deg: np.ndarray) -> np.ndarray:
    return cell.robot.move_to(joints_deg, LONG_S)


# ===================================================================================== robot

def test_moves_reach_targets_and_read_whole_encoder_counts(nominal: RobotModel, world: SimWorld) -> None:
    counts = 1000.0
    cell = make_cell(nominal, world, robot={"counts_per_deg": counts})
    assert cell.robot.status().state is RobotState.READY
    for target in ([10.12345, -20.98765, 30.55555, 45.00049, -60.3, 90.70001],
                   [-170.00004, 150.1234, -175.9999, 399.99951, 119.00051, -0.00049]):
        readings = cell.robot.move_to(target, LONG_S)
        assert np.all(np.abs(readings - target) <= 0.5 / counts + 1e-12)       # within one count
        assert np.allclose(readings * counts, np.round(readings * counts), rtol=0, atol=1e-6)
        assert np.array_equal(cell.robot.read_joints(), readings)
        status = cell.robot.status()
        assert status.state is RobotState.READY and status.faults == ()
        assert np.array_equal(status.joints_deg, readings)


def test_out_of_limit_target_is_refused_with_the_scene_untouched(nominal: RobotModel,
                                                                  world: SimWorld) -> None:
    cell = make_cell(nominal, world)
    assert cell.robot.limits.upper_deg[1] == 155.0 and cell.robot.limits.lower_deg[4] == -120.0
    start = at(cell, [5.0, 10.0, -10.0, 20.0, 30.0, 40.0])
    spent = cell.scene.clock.simulated_s
    for bad in ([5.0, 155.5, -10.0, 20.0, 30.0, 40.0], [5.0, 10.0, -10.0, 20.0, -120.01, 40.0],
                [5.0, 10.0, -10.0, 20.0, 30.0], [5.0, math.nan, -10.0, 20.0, 30.0, 40.0]):
        with pytest.raises(LimitError):
            cell.robot.move_to(bad, LONG_S)
        joints, moving = cell.scene.joints()
        assert np.array_equal(joints, start) and not moving
        assert cell.scene.clock.simulated_s == spent
        assert cell.robot.status().state is RobotState.READY


@pytest.mark.parametrize("options", [{}, {"speed_deg_s": [20, 20, 20, 40, 40, 60],
                                          "accel_deg_s2": [40, 40, 40, 80, 80, 120], "settle_s": 0.2}])
def test_move_duration_on_the_clock_is_the_motion_model(nominal: RobotModel, world: SimWorld,
                                                        options: dict[str, Any]) -> None:
    cell = make_cell(nominal, world, robot=options)
    limits = cell.robot.limits
    if not options:   # a campaign's reduced speed: ~30 % of the IRB 2600's axis maxima
        assert limits.speed_deg_s == (50.0, 50.0, 50.0, 100.0, 100.0, 150.0)
        assert limits.accel_deg_s2 == (150.0, 150.0, 150.0, 300.0, 300.0, 450.0)
    model = MotionModel.of(limits.speed_deg_s, limits.accel_deg_s2, options.get("settle_s", 0.05))
    start = cell.robot.read_joints()
    for target in ([90.0, 0, 0, 0, 0, 0], [90.0, 0.5, 0, 0, 0, 0], [-30.0, 40, -60, 200, -90, 300],
                   [-30.0, 40, -60, 200, -90, 300]):
        before = cell.scene.clock.simulated_s
        readings = cell.robot.move_to(target, LONG_S)
        spent = cell.scene.clock.simulated_s - before
        assert spent == pytest.approx(model.duration(start, target), abs=1e-9)
        start = readings


def test_stop_from_another_thread_leaves_the_arm_part_way(nominal: RobotModel, world: SimWorld) -> None:
    cell = make_cell(nominal, world, time_scale=0.05)
    start = at(cell, [-90.0, 0, 0, 0, 0, 0])
    target = np.array([90.0, 0, 0, 0, 0, 0])
    limits = cell.robot.limits
    model = MotionModel.of(limits.speed_deg_s, limits.accel_deg_s2)
    duration = model.duration(start, target)                  # ~3.9 s simulated, ~0.2 s real
    before = cell.scene.clock.simulated_s
    stopper = threading.Timer(0.05, cell.robot.stop)
    stopper.start()
    with pytest.raises(RobotFault) as fault:
        cell.robot.move_to(target, LONG_S)
    stopper.join()
    assert fault.value.code == "stopped"
    waited = cell.scene.clock.simulated_s - before
    assert 0.0 < waited < duration
    readings = cell.robot.read_joints()
    assert -90.0 < readings[0] < 90.0
    assert np.allclose(readings, model.position(start, target, waited), atol=0.5e-4 + 1e-9)
    assert cell.robot.status().state is RobotState.STOPPED
    assert not cell.scene.joints()[1]
    # a stop is not a fault: the next move simply goes
    assert np.allclose(cell.robot.move_to(target, LONG_S), target)
    assert cell.robot.status().state is RobotState.READY


def test_protective_stop_fires_once_and_holds_until_reset(nominal: RobotModel, world: SimWorld) -> None:
    cell = make_cell(nominal, world, robot={"protective_stop_at_move": 2})
    limits = cell.robot.limits
    model = MotionModel.of(limits.speed_deg_s, limits.accel_deg_s2)
    start = at(cell, [0.0, 0, 0, 0, 0, 0])                                    # move 1
    target = np.array([60.0, 30, -30, 90, 45, 120])
    before = cell.scene.clock.simulated_s
    with pytest.raises(RobotFault) as fault:                                   # move 2
        cell.robot.move_to(target, LONG_S)
    assert fault.value.code == "protective_stop"
    profile = model.duration(start, target) - model.settle_s
    assert cell.scene.clock.simulated_s - before == pytest.approx(profile / 2)
    halfway = cell.robot.read_joints()                   # a symmetric profile: half the way too
    assert np.allclose(halfway, (start + target) / 2, atol=0.5e-4 + 1e-9)
    status = cell.robot.status()
    assert status.state is RobotState.FAULT and any("protective_stop" in f for f in status.faults)

    spent = cell.scene.clock.simulated_s
    with pytest.raises(RobotFault) as again:                                   # latched
        cell.robot.move_to(target, LONG_S)
    assert again.value.code == "protective_stop"
    assert np.array_equal(cell.scene.joints()[0], halfway) and cell.scene.clock.simulated_s == spent

    cell.robot.reset_fault()
    assert cell.robot.status().state is RobotState.READY and cell.robot.status().faults == ()
    for goal in (target, start, target, start):                               # never again
        assert np.allclose(cell.robot.move_to(goal, LONG_S), goal)


def test_a_move_longer_than_the_timeout_stops_at_the_timeout(nominal: RobotModel, world: SimWorld) -> None:
    cell = make_cell(nominal, world)
    limits = cell.robot.limits
    model = MotionModel.of(limits.speed_deg_s, limits.accel_deg_s2)
    start = cell.robot.read_joints()
    target = np.array([80.0, 0, 0, 0, 0, 0])
    duration = model.duration(start, target)
    before = cell.scene.clock.simulated_s
    with pytest.raises(RobotFault) as fault:
        cell.robot.move_to(target, 0.5)
    assert fault.value.code == "timeout"
    assert cell.scene.clock.simulated_s - before == pytest.approx(0.5)
    assert np.allclose(cell.robot.read_joints(), model.position(start, target, 0.5), atol=0.5e-4 + 1e-9)
    assert cell.robot.status().state is RobotState.STOPPED
    # the same move with just enough time arrives
    here = cell.robot.read_joints()
    assert np.allclose(cell.robot.move_to(target, model.duration(here, target) + 1e-6), target)


def test_robot_needs_a_connection_and_a_scene(nominal: RobotModel, world: SimWorld) -> None:
    with pytest.raises(DriverError):
        open_robot(DriverSpec("sim"), DriverContext(nominal, None))
    robot = open_robot(DriverSpec("sim"), DriverContext(nominal, SimScene(world)))
    assert robot.status().state is RobotState.DISCONNECTED
    for call in (lambda: robot.move_to(HOME, LONG_S), robot.read_joints):
        with pytest.raises(RobotFault) as fault:
            call()
        assert fault.value.code == "disconnected"
    with robot:
        assert np.allclose(robot.move_to([1.0, 2, 3, 4, 5, 6], LONG_S), [1, 2, 3, 4, 5, 6])
    with pytest.raises(RobotFault) as fault:
        robot.read_joints()
    assert fault.value.code == "disconnected"


# =================================================================================== tracker

def test_readings_match_the_noise_model(nominal: RobotModel, world: SimWorld, facing: np.ndarray) -> None:
    cell = make_cell(nominal, world)
    readings = at(cell, facing)
    true = truth(world, readings, 1)
    sigma = float(world.noise.sigma_mm(true[None])[0])
    n = 800
    got = [cell.tracker.measure(1, true, 5.0, attempt=a) for a in range(n)]
    assert all(isinstance(r, TrackerReading) for r in got)
    first = got[0]
    assert first.target == 1 and first.attempt == 0 and all(type(v) is float for v in first.xyz_mm)
    assert first.offset_mm == 0.0 and first.duration_s == pytest.approx(1.0)
    assert all(r.sigma_mm == pytest.approx(sigma) for r in got)
    err = np.array([r.xyz_mm for r in got]) - true
    assert np.all(np.abs(err.mean(axis=0)) < 4.0 * sigma / math.sqrt(n))
    lo, hi = chdtri(n - 1, [0.9995, 0.0005])             # two-sided 99.9 % band of (n-1) s^2 / sigma^2
    ratio = (n - 1) * err.var(axis=0, ddof=1) / sigma**2
    assert np.all((lo < ratio) & (ratio < hi)), ratio / (n - 1)
    # the same (pose, SMR, attempt) reads the same, whenever it is asked
    assert cell.tracker.measure(1, true, 5.0, attempt=17).xyz_mm == got[17].xyz_mm


def test_a_prediction_beyond_the_search_radius_is_not_found(nominal: RobotModel, world: SimWorld,
                                                            facing: np.ndarray) -> None:
    cell = make_cell(nominal, world)
    true = truth(world, at(cell, facing), 1)
    off = lambda mm: true + np.array([0.6, 0.0, 0.8]) * mm   # noqa: E731  (a unit direction)

    before = cell.scene.clock.simulated_s
    miss = cell.tracker.measure(1, off(20.0), 10.0)
    assert isinstance(miss, TrackerFailure) and miss.kind is TrackerFailureKind.NOT_FOUND
    assert miss.duration_s == pytest.approx(4.0 * (10.0 / 50.0) ** 2)       # searched all 10 mm
    assert cell.scene.clock.simulated_s - before == pytest.approx(miss.duration_s)
    hit = cell.tracker.measure(1, off(12.0), 15.0)
    assert isinstance(hit, TrackerReading) and hit.offset_mm == pytest.approx(12.0)

    # the search radius is capped at max_search_radius_mm (50): asking for 100 does not reach 60
    capped = cell.tracker.measure(1, off(60.0), 100.0)
    assert isinstance(capped, TrackerFailure) and capped.kind is TrackerFailureKind.NOT_FOUND
    assert capped.duration_s == pytest.approx(4.0)
    assert isinstance(cell.tracker.measure(1, off(45.0), 100.0), TrackerReading)

    narrow = make_cell(nominal, world, tracker={"max_search_radius_mm": 30.0})
    at(narrow, facing)
    assert isinstance(narrow.tracker.measure(1, off(45.0), 100.0), TrackerFailure)


def test_search_time_grows_with_the_offset(nominal: RobotModel, world: SimWorld,
                                           facing: np.ndarray) -> None:
    cell = make_cell(nominal, world, tracker={"measure_s": 0.5, "search_s_at_max_radius": 6.0})
    true = truth(world, at(cell, facing), 1)
    durations = []
    for offset in (0.0, 5.0, 15.0, 30.0, 45.0):
        before = cell.scene.clock.simulated_s
        reading = cell.tracker.measure(1, true + [0.0, offset, 0.0], 50.0)
        assert isinstance(reading, TrackerReading)
        assert reading.duration_s == pytest.approx(0.5 + 6.0 * (offset / 50.0) ** 2)
        assert cell.scene.clock.simulated_s - before == pytest.approx(reading.duration_s)
        durations.append(reading.duration_s)
    assert durations == sorted(durations) and len(set(durations)) == len(durations)


def test_an_smr_turned_away_is_outside_acceptance(nominal: RobotModel, world: SimWorld,
                                                  facing: np.ndarray) -> None:
    for options in ({"smr_normals": [[0.0, 0.0, -1.0]] * 3}, {"acceptance_deg": 0.0}):
        cell = make_cell(nominal, world, tracker=options)
        true = truth(world, at(cell, facing), 1)
        result = cell.tracker.measure(1, true, 5.0)
        assert isinstance(result, TrackerFailure)
        assert result.kind is TrackerFailureKind.OUTSIDE_ACCEPTANCE


def test_random_failures_follow_their_rates_and_are_keyed(nominal: RobotModel, world: SimWorld,
                                                          facing: np.ndarray) -> None:
    n, p = 600, 0.2
    for option, kind in (("beam_break_rate", TrackerFailureKind.BEAM_BROKEN),
                         ("not_found_rate", TrackerFailureKind.NOT_FOUND)):
        cell = make_cell(nominal, world, tracker={option: p})
        true = truth(world, at(cell, facing), 1)
        outcome = {a: cell.tracker.measure(1, true, 5.0, attempt=a) for a in range(n)}
        failed = [a for a, r in outcome.items() if isinstance(r, TrackerFailure)]
        assert all(outcome[a].kind is kind for a in failed)
        assert abs(len(failed) - n * p) < 4.0 * math.sqrt(n * p * (1 - p)), len(failed)

        # a fresh tracker asked in another order, with other measurements and a trip away from
        # the pose in between, gives every (pose, SMR, attempt) the same outcome
        other = make_cell(nominal, world, tracker={option: p})
        at(other, facing)
        order = np.random.default_rng(5).permutation(n)[:150]
        for i, a in enumerate(order):
            if i % 50 == 25:
                at(other, HOME)
                other.tracker.measure(2, true, 5.0, attempt=int(a))
                at(other, facing)
            again = other.tracker.measure(1, true, 5.0, attempt=int(a))
            assert type(again) is type(outcome[a])
            if isinstance(again, TrackerReading):
                assert again.xyz_mm == outcome[a].xyz_mm
            else:
                assert again.kind is outcome[a].kind


def test_disconnect_lasts_until_reset(nominal: RobotModel, world: SimWorld, facing: np.ndarray) -> None:
    cell = make_cell(nominal, world, tracker={"disconnect_at_measurement": 3})
    true = truth(world, at(cell, facing), 1)
    kinds = []
    for _ in range(4):
        r = cell.tracker.measure(1, true, 5.0)
        kinds.append(r.kind if isinstance(r, TrackerFailure) else "reading")
    assert kinds == ["reading", "reading", TrackerFailureKind.DISCONNECTED, TrackerFailureKind.DISCONNECTED]
    cell.tracker.reset()
    assert all(isinstance(cell.tracker.measure(1, true, 5.0, attempt=a), TrackerReading) for a in range(5))

    unplugged = open_tracker(DriverSpec("sim"), DriverContext(nominal, cell.scene))
    result = unplugged.measure(1, true, 5.0)
    assert isinstance(result, TrackerFailure) and result.kind is TrackerFailureKind.DISCONNECTED


def test_measuring_while_the_arm_moves_breaks_the_beam(nominal: RobotModel, world: SimWorld,
                                                       facing: np.ndarray) -> None:
    cell = make_cell(nominal, world, time_scale=0.05)
    readings = at(cell, facing)
    true = truth(world, readings, 1)
    away = readings.copy()
    away[0] = readings[0] + (120.0 if readings[0] < 0 else -120.0)          # ~2.8 s, ~0.14 s real
    mover = threading.Thread(target=cell.robot.move_to, args=(away, LONG_S))
    mover.start()
    deadline = time.monotonic() + 5.0
    while cell.robot.status().state is not RobotState.MOVING and time.monotonic() < deadline:
        time.sleep(0.001)
    result = cell.tracker.measure(1, true, 5.0)
    mover.join()
    assert isinstance(result, TrackerFailure) and result.kind is TrackerFailureKind.BEAM_BROKEN
    at(cell, readings)
    assert isinstance(cell.tracker.measure(1, true, 5.0), TrackerReading)

"""The Universal Robots driver against the simulated UR controller, over real sockets.

``ur-rtde`` (Universal Robots' community client, C++) is the independent check of the
simulator's RTDE and Dashboard: its constructor holds the GIL while it blocks, so its simulator
runs in a child process, on a random 127.x.y.z address (ur-rtde always dials port 30004).
The driver's tests run the simulator in-process on free loopback ports; nothing is mocked.
"""
from __future__ import annotations

import contextlib
import json
import random
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pytest
import yaml

from drivers.base import DriverError, DriverSpec, LimitError, RobotFault, RobotState
from drivers.registry import DriverContext, open_robot
from drivers.sim.clock import SimClock
from drivers.sim.scene import SimScene
from drivers.sim.ur import UrSimulator, UrSimulatorOptions
from drivers.sim.world import make_world
from drivers.ur import secondary
from drivers.ur.robot import UrRobot
from solver.robotfile import load_robot
from support import (KILL_TIME_SCALE, REPO, RUN_TIMEOUT_S, Procs, kill, random_seed, recorded_measurements,
                     segment_names, stderr_of, wait_for, wait_until)

UR5 = REPO / "plans" / "robots" / "ur5.yaml"
UR_PLAN = REPO / "plans" / "ur5.yaml"                 # 100 configurations
UR_QUICK = REPO / "plans" / "ur5-quick.yaml"          # 10 configurations
SIM_UR = REPO / "plans" / "cells" / "sim-ur.yaml"
ONE_COUNT_DEG = 1e-4                                  # the simulated encoders' resolution


@pytest.fixture(scope="module")
def ur5():
    return load_robot(UR5)


@pytest.fixture
def make_cell(ur5) -> Iterator[Callable[..., tuple[UrSimulator, UrRobot, SimScene]]]:
    """A simulated UR controller on free loopback ports and a connected UR driver."""
    with contextlib.ExitStack() as stack:
        def make(driver: dict[str, Any] | None = None, time_scale: float = 0.0,
                 **faults: Any) -> tuple[UrSimulator, UrRobot, SimScene]:
            scene = SimScene(make_world(ur5, seed=0), SimClock(time_scale))
            context = DriverContext(ur5, scene)
            sim = stack.enter_context(UrSimulator(context, UrSimulatorOptions(**faults)))
            robot = open_robot(DriverSpec("ur", {**sim.driver_options(), **(driver or {})}), context)
            assert isinstance(robot, UrRobot)
            stack.enter_context(robot)
            return sim, robot, scene
        yield make


TARGETS = [[10.0, -30.0, 45.0, -20.0, 90.0, 5.0], [-45.5, -60.25, 100.0, 30.0, -90.0, 180.0],
           [0.0, -90.0, 0.0, -90.0, 0.0, 0.0]]


# ------------------------------------------------------------------ ur-rtde, the independent client

CHILD = """
import json, sys
import numpy as np
from drivers.registry import DriverContext
from drivers.sim.clock import SimClock
from drivers.sim.scene import SimScene
from drivers.sim.ur import UrSimulator
from drivers.sim.world import make_world
from solver.robotfile import load_robot
robot = load_robot(sys.argv[2])
scene = SimScene(make_world(robot, seed=0), SimClock(0.0), joints_deg=np.array(json.loads(sys.argv[3])))
sim = UrSimulator(DriverContext(robot, scene), UrSimulator.Options(unlock_delay_s=float(sys.argv[4])),
                  host=sys.argv[1], port=29999)
sim.start()
print(json.dumps(np.radians(scene.joints()[0]).tolist()), flush=True)
for line in sys.stdin:
    getattr(sim, line.strip())()
    print("done", flush=True)
sim.close()
"""


@pytest.fixture
def child_simulator() -> Iterator[tuple[str, list[float], Callable[[str], None]]]:
    """The simulator in a child process on 127.x.y.z:29999/30002/30004; (host, actual_q in rad,
    operator(action))."""
    rng = random.Random()
    joints = [12.5, -35.0, 60.0, -25.0, 80.0, 7.5]
    for _ in range(5):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(2, 254)}"
        proc = subprocess.Popen([sys.executable, "-c", CHILD, host, str(UR5), json.dumps(joints), "0"], cwd=REPO,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stdout is not None and proc.stdin is not None
        line = proc.stdout.readline()
        if line:
            break
        proc.wait()                       # address in use (another worker): another address
    else:
        pytest.fail(f"the simulator did not start: {proc.stderr.read() if proc.stderr else ''}")

    def operator(action: str) -> None:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(action + "\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "done"
    try:
        yield host, json.loads(line), operator
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_ur_rtde_receive_interface_reads_the_simulated_arm(child_simulator) -> None:
    """ur-rtde's RTDEReceiveInterface asks for its 58 variables in one output setup and refuses
    a controller that lacks any; against the simulator it reads the arm's joints and modes."""
    rtde_receive = pytest.importorskip("rtde_receive", reason="ur-rtde is the independent client")
    host, actual_q, operator = child_simulator
    receiver = rtde_receive.RTDEReceiveInterface(host)
    try:
        assert receiver.isConnected()
        assert np.allclose(receiver.getActualQ(), actual_q, atol=1e-12)
        assert receiver.getRobotMode() == 7 and receiver.getSafetyMode() == 1       # RUNNING, NORMAL
        assert receiver.getRuntimeState() == 1                                        # STOPPED
        operator("press_estop")
        deadline = time.monotonic() + 5
        while receiver.getSafetyMode() != 7 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert receiver.getSafetyMode() == 7 and receiver.getRobotMode() == 3   # ROBOT_EMERGENCY_STOP, POWER_OFF
        assert receiver.getSafetyStatusBits() & (1 << 6) and receiver.getSafetyStatusBits() & (1 << 7)
    finally:
        receiver.disconnect()


def test_ur_rtde_dashboard_client_reads_identity_and_modes(child_simulator) -> None:
    dashboard_client = pytest.importorskip("dashboard_client", reason="ur-rtde is the independent client")
    host, _, operator = child_simulator
    client = dashboard_client.DashboardClient(host)
    client.connect()
    try:
        assert client.polyscopeVersion() == "5.11.1.108318"
        assert client.getSerialNumber() == "20185500571"
        assert client.getRobotModel() == "UR5"
        assert client.isInRemoteControl() is True
        assert client.robotmode() == "Robotmode: RUNNING"
        operator("protective_stop")
        assert client.safetystatus() == "Safetystatus: PROTECTIVE_STOP"
        client.unlockProtectiveStop()                    # raises unless "Protective stop releasing"
        assert client.safetystatus() == "Safetystatus: NORMAL"
    finally:
        client.disconnect()


# ------------------------------------------------------------------------ the driver, moving

def test_driver_moves_to_targets_and_reports_identity(make_cell) -> None:
    sim, robot, scene = make_cell()
    for target in TARGETS:
        reached = robot.move_to(np.array(target), timeout_s=10.0)
        assert np.allclose(reached, target, atol=ONE_COUNT_DEG)
        assert np.allclose(scene.joints()[0], target, atol=ONE_COUNT_DEG)      # the arm is there
        assert np.allclose(robot.read_joints(), reached)
    reached = robot.move_to(np.array(TARGETS[0]), timeout_s=10.0, speed_scale=0.25)
    assert np.allclose(reached, TARGETS[0], atol=ONE_COUNT_DEG)
    # the script is movej in radians with the configured speed (scaled) and the done register
    assert "movej([0.17453292519943295," in sim.scripts[-1] and "write_output_integer_register(24," in sim.scripts[-1]
    assert f"v={float(np.radians(30.0 * 0.25))!r}" in sim.scripts[-1]
    assert robot.status().state is RobotState.READY
    identity = robot.identity()
    assert (identity.vendor, identity.model, identity.serial, identity.firmware) == \
        ("Universal Robots", "UR5", "20185500571", "5.11.1.108318")
    check = robot.preflight()
    assert check.ok, check.items
    assert {i.name: i.value for i in check.items}["robot mode"] == "RUNNING"
    sim.power_off()
    check = robot.preflight()
    items = {i.name: i for i in check.items}
    assert not check.ok and not items["robot mode"].ok and items["robot mode"].value == "POWER_OFF"


def test_stop_mid_move_sends_stopj_and_the_arm_halts(make_cell) -> None:
    """In real time: stop() from another thread ends a move in progress with RobotFault
    ("stopped"), the controller ran stopj, the arm rests short of the target and moves again."""
    from concurrent.futures import ThreadPoolExecutor
    sim, robot, scene = make_cell(time_scale=1.0)
    target = np.array([90.0, 0.0, 0.0, 0.0, 0.0, 0.0])          # 3 s at 30 deg/s
    with ThreadPoolExecutor(1) as pool:
        moving = pool.submit(robot.move_to, target, 20.0)
        assert wait_for(lambda: scene.joints()[1], timeout_s=10.0)          # the arm is moving
        started = time.monotonic()
        robot.stop()
        with pytest.raises(RobotFault) as fault:
            moving.result(timeout=10)
    assert fault.value.code == "stopped" and time.monotonic() - started < 2.0
    assert wait_for(lambda: not scene.joints()[1], timeout_s=5.0)
    assert 0.0 <= scene.joints()[0][0] < 89.0 and "stopj" in sim.scripts[-1]      # short of the target
    assert robot.status().state is RobotState.STOPPED
    robot.reset_fault()
    small = scene.joints()[0] + np.array([1.0, 0, 0, 0, 0, 0])
    assert np.allclose(robot.move_to(small, timeout_s=20.0), small, atol=ONE_COUNT_DEG)


def test_out_of_limit_target_is_refused_and_nothing_is_sent(make_cell) -> None:
    sim, robot, _ = make_cell()
    with pytest.raises(LimitError, match="joint 2"):
        robot.move_to(np.array([0.0, 400.0, 0.0, 0.0, 0.0, 0.0]), timeout_s=10.0)
    with pytest.raises(LimitError):
        robot.move_to(np.array([0.0, float("nan"), 0.0, 0.0, 0.0, 0.0]), timeout_s=10.0)
    assert sim.scripts == [] and sim.moves == 0


def test_the_simulator_refuses_other_urscript_with_a_runtime_exception(make_cell) -> None:
    """Anything but movej / write_output_integer_register / stopj is answered on the secondary
    interface with a runtime-exception robot message, as the controller does, and nothing moves."""
    sim, _, scene = make_cell()
    with socket.create_connection(("127.0.0.1", sim.ports[1]), timeout=5) as conn:
        kind, body = secondary.read_packet(conn)                     # the version message first
        assert kind == secondary.ROBOT_MESSAGE and secondary.parse_message(body)[0] == secondary.MSG_VERSION
        conn.sendall(b"def evil():\n  set_digital_out(0, True)\nend\n")
        kind, body = secondary.read_packet(conn)
        message, text = secondary.parse_message(body)
        assert message == secondary.MSG_RUNTIME_EXCEPTION and "set_digital_out" in text and "line 2" in text
    assert sim.moves == 0 and np.allclose(scene.joints()[0], 0.0)


def test_every_reply_is_bounded() -> None:
    """A peer that sends a Dashboard line without end, or a secondary packet claiming a
    gigabyte, is a protocol error after a bounded read, not a growing buffer."""
    from drivers.ur.dashboard import MAX_LINE, DashboardClient, DashboardError
    with socket.create_server(("127.0.0.1", 0)) as server:
        def talk() -> None:
            conn, _ = server.accept()
            with conn:
                conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
                conn.recv(100)
                with contextlib.suppress(OSError):
                    conn.sendall(b"x" * (4 * MAX_LINE))
                    conn.recv(100)
        import threading
        peer = threading.Thread(target=talk, daemon=True)
        peer.start()
        client = DashboardClient("127.0.0.1", server.getsockname()[1], timeout_s=5.0)
        with pytest.raises(DashboardError, match="longer than"):
            client.request("robotmode")
        client.close()
        peer.join(timeout=5)
    a, b = socket.socketpair()
    with a, b:
        a.sendall(secondary.HEADER.pack(10 ** 9, secondary.ROBOT_MESSAGE))
        with pytest.raises(secondary.SecondaryError, match="outside"):
            secondary.read_packet(b)


# ------------------------------------------------------------------------------ the fault matrix

def test_lost_connection_mid_move_is_disconnected_and_reset_reconnects(make_cell) -> None:
    sim, robot, _ = make_cell(disconnect_at_move=2)
    robot.move_to(np.array(TARGETS[0]), timeout_s=10.0)
    with pytest.raises(RobotFault) as fault:
        robot.move_to(np.array(TARGETS[1]), timeout_s=10.0)
    assert fault.value.code == "disconnected"
    assert robot.status().state is RobotState.DISCONNECTED
    robot.reset_fault()                                  # reconnects: a lost link may be re-established
    reached = robot.move_to(np.array(TARGETS[1]), timeout_s=10.0)
    assert np.allclose(reached, TARGETS[1], atol=ONE_COUNT_DEG)


def test_protective_stop_is_not_unlocked_by_the_driver(make_cell) -> None:
    sim, robot, scene = make_cell(protective_stop_at_move=1)
    with pytest.raises(RobotFault) as fault:
        robot.move_to(np.array(TARGETS[1]), timeout_s=10.0)
    assert fault.value.code == "protective_stop"
    halfway = scene.joints()[0]
    assert not np.allclose(halfway, TARGETS[1], atol=1.0) and not np.allclose(halfway, 0.0, atol=1.0)
    for _ in range(2):                                    # it stays until a person unlocks it
        with pytest.raises(RobotFault, match="protective stop") as again:
            robot.reset_fault()
        assert again.value.code == "protective_stop"
    assert sim.safety_mode == 3
    with pytest.raises(RobotFault, match="reset_fault"):
        robot.move_to(np.array(TARGETS[1]), timeout_s=10.0)
    sim.unlock_protective_stop()                          # the operator, on the pendant
    robot.reset_fault()
    assert np.allclose(robot.move_to(np.array(TARGETS[1]), timeout_s=10.0), TARGETS[1], atol=ONE_COUNT_DEG)


def test_protective_stop_unlocked_through_the_dashboard_only_when_the_option_says_so(make_cell) -> None:
    """With the option the driver unlocks it, waiting out the controller's 5 s refusal."""
    sim, robot, _ = make_cell(driver={"unlock_protective_stop": True}, protective_stop_at_move=1,
                              unlock_delay_s=1.0)
    with pytest.raises(RobotFault, match="protective_stop"):
        robot.move_to(np.array(TARGETS[0]), timeout_s=10.0)
    started = time.monotonic()
    robot.reset_fault()
    assert sim.safety_mode == 1 and time.monotonic() - started >= 1.0
    assert np.allclose(robot.move_to(np.array(TARGETS[0]), timeout_s=10.0), TARGETS[0], atol=ONE_COUNT_DEG)


def test_power_off_mid_move_is_motors_off_until_powered_on(make_cell) -> None:
    sim, robot, _ = make_cell(power_off_at_move=1)
    with pytest.raises(RobotFault) as fault:
        robot.move_to(np.array(TARGETS[0]), timeout_s=10.0)
    assert fault.value.code == "motors_off"
    with pytest.raises(RobotFault) as again:
        robot.reset_fault()
    assert again.value.code == "motors_off" and sim.robot_mode == 3
    sim.power_on()
    robot.reset_fault()
    assert np.allclose(robot.move_to(np.array(TARGETS[0]), timeout_s=10.0), TARGETS[0], atol=ONE_COUNT_DEG)


def test_power_on_option_powers_on_and_releases_the_brakes(make_cell) -> None:
    sim, robot, _ = make_cell(driver={"power_on": True}, power_off_at_move=1)
    with pytest.raises(RobotFault, match="motors_off"):
        robot.move_to(np.array(TARGETS[0]), timeout_s=10.0)
    robot.reset_fault()                                  # "power on", "brake release" on the Dashboard
    assert sim.robot_mode == 7
    assert np.allclose(robot.move_to(np.array(TARGETS[0]), timeout_s=10.0), TARGETS[0], atol=ONE_COUNT_DEG)


def test_emergency_stop_holds_until_released_and_powered_on(make_cell) -> None:
    sim, robot, _ = make_cell(driver={"power_on": True}, estop_at_move=1)
    with pytest.raises(RobotFault) as fault:
        robot.move_to(np.array(TARGETS[0]), timeout_s=10.0)
    assert fault.value.code == "emergency_stop"
    with pytest.raises(RobotFault) as again:             # even with power_on: the button is pressed
        robot.reset_fault()
    assert again.value.code == "emergency_stop" and sim.robot_mode == 3
    sim.release_estop()                                   # the operator releases the button
    robot.reset_fault()                                   # power_on: the driver powers on
    assert sim.robot_mode == 7
    assert np.allclose(robot.move_to(np.array(TARGETS[0]), timeout_s=10.0), TARGETS[0], atol=ONE_COUNT_DEG)


def test_script_error_is_a_controller_error_with_the_controllers_text(make_cell) -> None:
    sim, robot, scene = make_cell(script_error_at_move=1)
    with pytest.raises(RobotFault) as fault:
        robot.move_to(np.array(TARGETS[0]), timeout_s=10.0)
    assert fault.value.code == "controller_error" and "runtime error" in fault.value.detail
    assert np.allclose(scene.joints()[0], 0.0)           # nothing moved
    robot.reset_fault()                                   # the controller is healthy: cleared
    assert np.allclose(robot.move_to(np.array(TARGETS[0]), timeout_s=10.0), TARGETS[0], atol=ONE_COUNT_DEG)


def test_scripts_ignored_in_local_mode_time_out_and_stop(make_cell) -> None:
    sim, robot, _ = make_cell(remote_control=False)
    started = time.monotonic()
    with pytest.raises(RobotFault) as fault:
        robot.move_to(np.array(TARGETS[0]), timeout_s=0.5)
    assert fault.value.code == "timeout" and time.monotonic() - started < 5
    assert wait_for(lambda: "stopj" in sim.scripts[-1])             # the driver stopped the arm
    items = {i.name: i for i in robot.preflight().items}
    assert not items["remote control"].ok and "Remote Control" in items["remote control"].reason


def test_unreachable_controller_is_a_clear_driver_error(ur5) -> None:
    from support import free_port
    scene = SimScene(make_world(ur5, seed=0), SimClock(0.0))
    robot = open_robot(DriverSpec("ur", {"host": "127.0.0.1", "dashboard_port": free_port(),
                                         "connect_timeout_s": 1.0}), DriverContext(ur5, scene))
    started = time.monotonic()
    with pytest.raises(DriverError, match="Dashboard server at 127.0.0.1"):
        robot.connect()
    assert time.monotonic() - started < 5
    check = robot.preflight()
    assert not check.ok and check.items[0].name == "reachable"


# ------------------------------------------------------------------------------- campaigns

def cell(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cell.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def readings(campaign: Path) -> list[tuple[str, str]]:
    rows = (campaign / "measurements.csv").read_text().splitlines()[1:]
    return [tuple(r.split(",")[:2]) for r in rows]


def events(campaign: Path) -> list[dict]:
    from cell.record.segment_reader import list_segments, read_segment
    return [m.message for p in list_segments(campaign / "log") for m in read_segment(p).messages
            if m.topic.endswith("campaign/event")]


def faulty_config(tmp_path: Path, **faults: int) -> Path:
    config = yaml.safe_load(SIM_UR.read_text())
    config["simulation"]["devices"]["ur"] = dict(faults)
    path = tmp_path / "sim-ur-faulty.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def in_process(plan: Path, campaign: Path, config_path: Path, resume: bool = False) -> Any:
    """``cell run`` (or ``cell resume``) of ``plan`` in this process, without solving."""
    from cell.config import load_config
    from cell.runner import RunOptions, resume_store, run_campaign, start_campaign
    config = load_config(config_path)
    store = resume_store(campaign) if resume else start_campaign(plan, campaign, config, config_path=config_path)
    try:
        return run_campaign(store, config, RunOptions(solve=False), resumed=resume)
    finally:
        store.release()


@pytest.mark.parametrize("fault, code", [("protective_stop_at_move", "protective_stop"),
                                         ("estop_at_move", "emergency_stop"),
                                         ("power_off_at_move", "motors_off")])
def test_a_stop_a_person_must_clear_pauses_the_campaign_and_resume_loses_nothing(
        tmp_path: Path, fault: str, code: str) -> None:
    campaign = tmp_path / "campaign"
    result = in_process(UR_QUICK, campaign, faulty_config(tmp_path, **{fault: 4}))
    assert result.state == "paused" and result.reason == code, result.detail
    assert yaml.safe_load((campaign / "campaign.yaml").read_text())["state"] == "paused"
    faults = [e for e in events(campaign) if e["kind"] == "robot_fault"]
    assert faults and faults[0]["reason"] == code and faults[0]["detail"] and faults[0]["pose"] is not None
    before = sorted(set(recorded_measurements(campaign)))
    assert 0 < len(before) < 10
    # the operator cleared it (a fresh controller: released, unlocked, powered): resume finishes
    resumed = in_process(UR_QUICK, campaign, SIM_UR, resume=True)
    assert resumed.state == "finished", resumed.detail
    keys = readings(campaign)
    assert len(keys) == len(set(keys)) == 10
    assert set(before) <= {(int(p), int(m)) for p, m in keys}


@pytest.mark.parametrize("fault, code", [("disconnect_at_move", "disconnected"),
                                         ("script_error_at_move", "controller_error")])
def test_a_fault_the_driver_may_clear_is_reset_and_the_campaign_finishes(
        tmp_path: Path, fault: str, code: str) -> None:
    campaign = tmp_path / "campaign"
    result = in_process(UR_QUICK, campaign, faulty_config(tmp_path, **{fault: 4}))
    assert result.state == "finished", result.detail
    faults = [e for e in events(campaign) if e["kind"] == "robot_fault"]
    assert len(faults) == 1 and faults[0]["reason"] == code
    keys = readings(campaign)
    assert len(keys) == len(set(keys)) == 10


def test_the_ur_cell_measures_what_the_simulated_cell_measures(tmp_path: Path) -> None:
    """The same plan through sim.yaml (the simulated robot driver) and sim-ur.yaml (the UR
    driver over the wire to the simulated controller, same world): the same measurements, so
    every RTDE package's joints belong with its done register."""
    sim, ur = tmp_path / "sim", tmp_path / "ur"
    assert in_process(UR_QUICK, sim, REPO / "plans" / "cells" / "sim.yaml").state == "finished"
    assert in_process(UR_QUICK, ur, SIM_UR).state == "finished"
    assert (ur / "measurements.csv").read_bytes() == (sim / "measurements.csv").read_bytes()


def _killed_and_resumed(procs: Procs, tmp_path: Path, plan: Path, kills: int, time_scale: float) -> tuple[bytes, bytes]:
    """(uninterrupted, SIGKILLed ``kills`` times at random instants and resumed) measurements.csv
    of ``plan`` through sim-ur.yaml at ``time_scale``."""
    rng = random.Random(random_seed())
    total = len(yaml.safe_load(plan.read_text())["configurations"])
    reference = tmp_path / "reference"                # the same data at any time scale
    assert in_process(plan, reference, SIM_UR).state == "finished"
    doc = yaml.safe_load(plan.read_text())
    span = (len(doc["configurations"]) * doc["dwell_s"] + 30.0) * time_scale      # measuring, roughly
    campaign = tmp_path / "campaign"
    args: tuple = ("run", plan, "--campaign", campaign, "--config", SIM_UR)
    for n in range(kills):
        before = segment_names(campaign) if campaign.exists() else []
        done = len(set(recorded_measurements(campaign))) if campaign.exists() else 0
        proc = procs.start(f"{args[0]}{n}", *args, "--no-solve", "--time-scale", time_scale)
        assert wait_until(lambda: len(segment_names(campaign)) > len(before), RUN_TIMEOUT_S, proc), stderr_of(proc)
        # somewhere in the first half of what is left, so the run has not finished by then
        delay = rng.uniform(0.05, 0.5) * span * (1 - done / total)
        try:
            proc.wait(timeout=delay)
            pytest.fail(f"run {n} finished before its kill at {delay:.2f} s")
        except subprocess.TimeoutExpired:
            kill(proc)
        args = ("resume", campaign)
    rc, err = procs.run("last", *args, "--no-solve", "--time-scale", time_scale)
    assert rc == 0 and "finished" in err, err
    return (reference / "measurements.csv").read_bytes(), (campaign / "measurements.csv").read_bytes()


def test_quick_ur_campaign_killed_and_resumed_measures_the_same(procs: Procs, tmp_path: Path) -> None:
    reference, resumed = _killed_and_resumed(procs, tmp_path, UR_QUICK, kills=1, time_scale=0.02)
    assert resumed == reference


@pytest.mark.slow
def test_hundred_configuration_ur_campaign_finishes_and_resumes_identically(procs: Procs, tmp_path: Path) -> None:
    campaign = tmp_path / "full"
    run = cell("run", str(UR_PLAN), "--campaign", str(campaign), "--config", str(SIM_UR), "--no-solve")
    assert run.returncode == 0, run.stderr
    assert "100/100" in run.stdout + run.stderr and "100 readings" in run.stdout + run.stderr
    assert len(set(readings(campaign))) == 100
    reference, resumed = _killed_and_resumed(procs, tmp_path, UR_PLAN, kills=3, time_scale=KILL_TIME_SCALE)
    assert resumed == reference


def test_a_pulled_cable_drops_the_connections_of_one_instant(make_cell, monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulated disconnect drops every port's connections as they were at one instant: a
    client that reconnects when it notices the first drop keeps its new connection. Severed a
    port at a time, the driver's reconnect after the secondary port's drop was sometimes cut by
    the RTDE port's turn on a busy machine, and the faulty cell paused as disconnected (CI)."""
    sim, robot, _ = make_cell()
    _, secondary_port, rtde_port = sim.ports
    rtde_server = sim._servers[2]
    reconnected: list[socket.socket] = []
    shutdown = socket.socket.shutdown

    def reconnect_on_the_first_drop(conn: socket.socket, how: int) -> None:
        # the secondary port's drop is the first a client notices: it reconnects before the rest go
        if not reconnected and conn.getsockname()[1] == secondary_port:
            before = len(rtde_server.clients)
            reconnected.append(socket.create_connection((sim.host, rtde_port), timeout=5.0))
            assert wait_until(lambda: len(rtde_server.clients) > before, 5.0)
        shutdown(conn, how)

    monkeypatch.setattr(socket.socket, "shutdown", reconnect_on_the_first_drop)
    sim.sever_connections()
    monkeypatch.undo()
    [late] = reconnected
    late.settimeout(0.5)
    with pytest.raises(socket.timeout):         # still open: RTDE sends nothing unasked
        late.recv(1)
    late.close()
    assert wait_until(lambda: robot.status().state is RobotState.DISCONNECTED, 5.0)   # the others dropped


def test_the_shipped_faulty_ur_cell_pauses_on_its_protective_stop_and_resumes(tmp_path: Path) -> None:
    campaign = tmp_path / "campaign"
    result = in_process(UR_PLAN, campaign, REPO / "plans" / "cells" / "sim-ur-faulty.yaml")
    assert result.state == "paused" and result.reason == "protective_stop", result.detail
    reasons = [e["reason"] for e in events(campaign) if e["kind"] == "robot_fault"]
    assert reasons[0] == "disconnected" and reasons[-1] == "protective_stop"
    resumed = cell("resume", str(campaign), "--config", str(SIM_UR), "--no-solve")    # the CLI's resume
    assert resumed.returncode == 0 and "finished" in resumed.stderr, resumed.stderr
    keys = readings(campaign)
    assert len(keys) == len(set(keys)) == 100


def test_the_real_ur_example_config_loads() -> None:
    from cell.config import load_config
    config = load_config(REPO / "plans" / "cells" / "ur.yaml")
    assert config.robot.spec().interface == "ur" and not config.simulation.devices

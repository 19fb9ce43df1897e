"""Joint-space errors beyond gravity: periodic (gear/encoder eccentricity) and backlash terms,
the model combinations that choose them, and the approach each reading carries."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from cell.campaign import CampaignStore
from support import REPO, RUN_TIMEOUT_S, stderr_of
from drivers.sim.world import JointFaults, make_world
from solver.calibrate import calibrate, model_of, with_model
from solver.compliance import compliance_for
from solver.errors import InputError
from solver.joint_errors import BACKLASH_RAMP_RAD, backlash_for, direction, periodic_for
from solver.kinematics import identification_jacobian, point_positions
from solver.measurements import Measurements, in_order_approach, measurements_csv, read_measurements
from solver.methods import PHYSICAL_PARTS, model_name, parse_model
from solver.model import se3_exp
from solver.result import load_calibrated_model, write_result
from solver.robotfile import load_robot
from solver.uncertainty import cramer_rao_rms_mm

ROBOT = Path(__file__).resolve().parents[1] / "plans" / "robots" / "irb2600.yaml"

# An IRB 2600 with gear eccentricity on joints 1-3 and play in shoulder and elbow (deg):
# per joint A1, phase1, A2, phase2; play is the full dead band (the joint lags by half of it).
FAULTS = JointFaults(periodic_deg=((0.01, 30, 0.005, -40), (0.015, 80, 0, 0), (0.01, -60, 0.004, 10),
                                   (0, 0, 0, 0), (0, 0, 0, 0), (0, 0, 0, 0)),
                     play_deg=(0, 0.03, 0.04, 0, 0, 0))


def held_out_error_mm(model, held: Measurements, true_held: np.ndarray) -> float:
    predicted = point_positions(model, held.q, held.smr, held.approach)
    return float(np.sqrt(np.mean(np.sum((predicted - true_held) ** 2, axis=1))))


def test_joint_error_columns_of_the_jacobian_are_exact(nominal) -> None:
    rng = np.random.default_rng(7)
    model = replace(nominal, compliance=compliance_for(nominal), periodic=periodic_for(nominal),
                    backlash=backlash_for(nominal))
    names = model.parameter_names()
    assert {"per.j3.s1", "per.j3.c2", "bl.j2"} <= set(names)
    model = model.retract(rng.normal(0, 1e-2, len(names)) * model.parameter_scale() * 1e3)
    model = model.with_base(se3_exp(np.array([0.1, 0.2, 1.0]), np.array([3000.0, 200.0, -500.0])))
    q = rng.uniform(-2, 2, (30, 6))
    approach = q + rng.choice([-1.0, 1.0], q.shape) * rng.uniform(0.3, 2.0, q.shape) * BACKLASH_RAMP_RAD
    smr = rng.integers(0, 3, 30)
    _, J = identification_jacobian(model, q, smr, approach=approach)
    for c in (i for i, n in enumerate(names) if n.split(".")[0] in ("comp", "per", "bl")):
        step = np.zeros(len(names))
        step[c] = 1e-3 * model.parameter_scale()[c]
        fd = (point_positions(model.retract(step), q, smr, approach)
              - point_positions(model.retract(-step), q, smr, approach)) / (2 * step[c])
        assert np.abs(fd - J[:, :, c]).max() <= 1e-6 * max(np.abs(J[:, :, c]).max(), 1e-12), names[c]


def test_backlash_design_is_zero_without_a_move_and_ramps_tiny_ones() -> None:
    moves = np.radians([0.0, 1e-4, 0.005, -0.005, 0.01, 0.02, -3.0])
    assert direction(moves).tolist() == pytest.approx([0.0, 1e-4 / 0.01, 0.5, -0.5, 1.0, 1.0, -1.0])


def test_layout_names_and_units_of_the_joint_error_blocks(nominal) -> None:
    model = with_model(nominal, Measurements(np.zeros(1, int), np.zeros(1, int), np.zeros((1, 6)), np.zeros((1, 3))),
                       parse_model("periodic+backlash"))
    layout = model.layout
    assert layout.names[layout.periodic][:4] == ("per.j1.s1", "per.j1.c1", "per.j1.s2", "per.j1.c2")
    assert layout.names[layout.backlash] == tuple(f"bl.j{i}" for i in range(1, 7))
    assert layout.joint_errors == slice(layout.periodic.start, layout.backlash.stop)
    assert layout.unit("bl.j2") == "deg" and layout.unit("per.j3.s1") == "deg"
    assert layout.file_value("bl.j2", np.radians(0.02)) == pytest.approx(0.02)
    assert layout.scale[layout.backlash] == pytest.approx(1e-3)     # one milliradian
    assert model.compliance is None and layout.compliance.stop == layout.compliance.start


@pytest.mark.parametrize("text, parts", [
    ("geometric", ()), ("compliance", ("compliance",)), ("periodic+backlash", ("periodic", "backlash")),
    ("backlash+compliance+periodic", PHYSICAL_PARTS), ("geometric+periodic", ("periodic",)),
])
def test_model_combinations_parse_to_their_parts(text: str, parts: tuple[str, ...]) -> None:
    assert parse_model(text) == parts
    assert parse_model(model_name(parts)) == parts


@pytest.mark.parametrize("text, word", [("periodc", "periodc"), ("periodic+periodic", "twice"),
                                        ("", "empty"), ("compliance+", "''")])
def test_bad_model_combinations_are_refused_by_name(nominal, text: str, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        parse_model(text)
    data = Measurements(np.zeros(1, int), np.zeros(1, int), np.zeros((1, 6)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=word):
        calibrate(nominal, data, "sum", model=text)


def test_geometric_fit_leaves_periodic_and_backlash_errors_and_the_right_model_reaches_the_floor(nominal) -> None:
    """Truth with eccentricity on joints 1-3 and play in joints 2-3: the geometric model stays
    far above the tracker's Cramér–Rao floor, each part alone too, and periodic+backlash reaches
    it and finds the play (h = -play / 2)."""
    world = make_world(nominal, seed=0, faults=FAULTS)
    fit, true_fit = world.dataset(150, 0)
    held, true_held = world.dataset(300, 50, first_pose=10_001)
    sigma = world.noise.sigma_mm(true_fit)
    errors, floors = {}, {}
    for model in ("geometric", "periodic", "backlash", "periodic+backlash"):
        result = calibrate(nominal, fit, "sum", model=model)
        errors[model] = held_out_error_mm(result.model, held, true_held)
        floors[model] = cramer_rao_rms_mm(result.model, result.identified, fit, sigma, held)
    assert errors["geometric"] >= 30 * floors["geometric"], (errors, floors)
    assert min(errors["periodic"], errors["backlash"]) >= 10 * floors["periodic+backlash"], (errors, floors)
    assert errors["periodic+backlash"] <= 1.3 * floors["periodic+backlash"], (errors, floors)
    h = np.degrees(result.model.backlash.coefficients)
    assert h[1:3] == pytest.approx([-0.015, -0.02], abs=2e-3)
    assert np.abs(h[[0, 3, 4]]).max() < 3e-3


def test_csv_without_approach_columns_is_in_measurement_order(tmp_path: Path) -> None:
    rows = ["pose,smr,q1,q2,x,y,z",
            "5,1,10,20,100,0,0", "5,2,10,20,0,100,0", "3,1,11,19,100,0,0", "9,1,12,25,100,0,0"]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    data = read_measurements(tmp_path / "m.csv")
    assert np.degrees(data.approach).round(9).tolist() == [[10, 20], [10, 20], [10, 20], [11, 19]]
    # a selection keeps each pose's approach (fixed when the file is read)
    assert np.degrees(data.of_poses([9]).approach).round(9).tolist() == [[11, 19]]


def test_approach_columns_round_trip_and_are_all_or_none(tmp_path: Path) -> None:
    q = np.radians([[10.0, 20.0], [11.0, 19.0]])
    came = np.radians([[0.0, 0.0], [12.0, 18.0]])       # a start position and a resumed campaign
    data = Measurements(np.array([1, 2]), np.array([0, 0]), q, np.array([[100.0, 0, 0], [0, 100.0, 0]]), came)
    text = measurements_csv(data)
    assert text.splitlines()[0] == "pose,smr,q1,q2,x,y,z,from_q1,from_q2"
    (tmp_path / "m.csv").write_text(text)
    assert np.allclose(read_measurements(tmp_path / "m.csv").approach, came, atol=1e-12)
    plain = Measurements(data.pose, data.smr, q, data.xyz)           # in order: the plain layout
    assert measurements_csv(plain).splitlines()[0] == "pose,smr,q1,q2,x,y,z"
    (tmp_path / "bad.csv").write_text("pose,smr,q1,q2,x,y,z,from_q1\n1,1,10,20,100,0,0,3\n")
    with pytest.raises(InputError) as err:
        read_measurements(tmp_path / "bad.csv")
    assert err.value.line == 1 and err.value.field == "from_q2" and "bad.csv" in str(err.value)
    (tmp_path / "split.csv").write_text("pose,smr,q1,q2,x,y,z,from_q1,from_q2\n"
                                        "1,1,10,20,100,0,0,3,4\n1,2,10,20,0,100,0,3,5\n")
    with pytest.raises(InputError) as err:
        read_measurements(tmp_path / "split.csv")
    assert err.value.line == 3 and "approach" in str(err.value)


def test_in_order_approach_follows_first_appearance() -> None:
    pose = np.array([4, 4, 2, 7, 2])
    q = np.array([[1.0], [1.0], [2.0], [3.0], [2.0]])
    assert in_order_approach(pose, q).ravel().tolist() == [1.0, 1.0, 1.0, 2.0, 1.0]


def test_calibrated_periodic_and_backlash_round_trip_through_calibration_yaml(nominal, tmp_path: Path) -> None:
    world = make_world(nominal, seed=3, faults=FAULTS)
    fit, _ = world.dataset(80, 3)
    result = calibrate(nominal, fit, "sum", model="compliance+periodic+backlash")
    write_result(result, tmp_path / "calibration.yaml")
    loaded = load_calibrated_model(tmp_path / "calibration.yaml")
    assert model_of(loaded) == "compliance+periodic+backlash"          # what recalibration re-fits
    assert loaded.parameter_names() == result.model.parameter_names()
    assert np.allclose(loaded.parameter_vector()[loaded.layout.joint_errors],
                       result.model.parameter_vector()[result.model.layout.joint_errors], rtol=0, atol=1e-15)
    expected = point_positions(result.model, fit.q, fit.smr, fit.approach)
    assert np.abs(point_positions(loaded, fit.q, fit.smr, fit.approach) - expected).max() < 1e-9
    doc = yaml.safe_load((tmp_path / "calibration.yaml").read_text())
    h = doc["robot"]["backlash"]["coefficients"]["bl.j3"]              # degrees, as a person reads it
    assert h == pytest.approx(np.degrees(result.model.backlash.coefficients[2]))


@pytest.mark.parametrize("block, where, words", [
    ("transmission: [[1, 0], [0, 1]]\n", "transmission", "row has 2"),
    ("transmission: [[1, 0, 0, 0, 0, 0]]\n", "transmission", "1 rows"),
    ("transmission: [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 0, 0, 1, 0, 0], "
     "[0, 0, 0, 1, 1, 0], [0, 0, 0, 2, 2, 0]]\n", "transmission", "not invertible"),
    ("transmission: [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 0, 0, 1, 0, 0], "
     "[0, 0, 0, 0, 1, 0], [0, 0, 0, 1, 1]]\n", "transmission", "row has 5"),
    ("joint_errors_on: motor\n", "joint_errors_on", "transmission"),
    ("joint_errors_on: gears\n", "joint_errors_on", "joint"),
])
def test_bad_transmission_names_its_line(tmp_path: Path, block: str, where: str, words: str) -> None:
    path = tmp_path / "robot.yaml"
    text = ROBOT.read_text()
    path.write_text(text + block)
    with pytest.raises(InputError) as err:
        load_robot(path)
    line = len(text.splitlines()) + 1
    assert f"{path}:{line}" in str(err.value) and where in str(err.value) and words in str(err.value), str(err.value)


def test_coupled_wrist_backlash_is_found_on_the_motors(nominal) -> None:
    """A differential wrist (motor 5 turns joints 4 and 5, motor 6 all three) whose motors have
    play: the motor-side backlash model reaches the Cramér–Rao floor and finds the play; the
    same model on the joints cannot express it and stays >= 5x worse."""
    coupling = np.eye(6)
    coupling[4, 3] = coupling[5, 3] = coupling[5, 4] = 1.0
    rows = [[float(v) for v in row] for row in coupling]
    coupled = replace(nominal, extra={**nominal.extra, "transmission": rows})
    on_joints = replace(coupled, extra={**coupled.extra, "joint_errors_on": "joint"})
    world = make_world(coupled, seed=0, faults=JointFaults(play_deg=(0, 0, 0, 0.04, 0.05, 0.06),
                                                           transmission=tuple(map(tuple, rows))))
    fit, true_fit = world.dataset(150, 0)
    held, true_held = world.dataset(300, 50, first_pose=10_001)
    motor = calibrate(coupled, fit, "sum", model="backlash")
    joint = calibrate(on_joints, fit, "sum", model="backlash")
    assert motor.model.backlash.side == "motor" and "bl.m5" in motor.identified
    assert joint.model.backlash.side == "joint" and "bl.j5" in joint.identified
    floor = cramer_rao_rms_mm(motor.model, motor.identified, fit, world.noise.sigma_mm(true_fit), held)
    errors = {label: held_out_error_mm(r.model, held, true_held) for label, r in (("motor", motor), ("joint", joint))}
    assert errors["motor"] <= 1.3 * floor, (errors, floor)
    assert errors["joint"] >= 5 * errors["motor"], errors
    assert np.degrees(motor.model.backlash.coefficients[3:]) == pytest.approx([-0.02, -0.025, -0.03], abs=2e-3)


def test_a_campaign_records_where_each_configuration_was_approached_from(finished_campaign: Path) -> None:
    """The sequencer approaches each configuration from the plan's configuration before it (the
    first from where the robot stood: the simulated arm starts at zero) and records it;
    measurements.csv carries it in from_q* and reads back to it. A stopped and resumed campaign
    (the arm back at zero) approaches the same way, so its file is the uninterrupted run's."""
    campaign = finished_campaign            # `cell run QUICK --no-solve`, exit 0
    header = (campaign / "measurements.csv").read_text().splitlines()[0].split(",")
    assert header[:14] == ["pose", "smr", *[f"q{i}" for i in range(1, 7)], "x", "y", "z",
                           "from_q1", "from_q2", "from_q3"]
    data = read_measurements(campaign / "measurements.csv")
    assert data.approach_recorded          # from_q read back: the record's, not the row order's guess
    store = CampaignStore(campaign)
    plan = store.plan()
    readings = store.record(plan).readings
    joints = {pose: r.joints_deg for (pose, _), r in readings.items()}
    came = {pose: r.approach_deg for (pose, _), r in readings.items()}
    ids = [int(p) for p in plan.ids]
    assert came[ids[0]] == [0.0] * 6
    for before, pose in zip(ids, ids[1:]):
        assert came[pose] == joints[before], pose
    for pose in data.pose_ids():
        row = np.flatnonzero(data.pose == pose)[0]
        assert np.degrees(data.approach[row]) == pytest.approx(came[int(pose)], abs=1e-9)


def test_the_command_line_takes_model_combinations_and_refuses_bad_ones(nominal, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from cell.cli import main
    world = make_world(nominal, seed=5, faults=FAULTS)
    data, _ = world.dataset(40, 5)
    (tmp_path / "measurements.csv").write_text(measurements_csv(data))
    (tmp_path / "robot.yaml").write_text(ROBOT.read_text())
    with pytest.raises(SystemExit) as exit_:
        main(["solve", str(tmp_path), "--model", "periodic+gears"])
    assert exit_.value.code == 2 and "'gears'" in capsys.readouterr().err
    assert not (tmp_path / "calibration.yaml").exists()
    assert main(["solve", str(tmp_path), "--method", "sum", "--model", "backlash+periodic"]) == 0
    doc = yaml.safe_load((tmp_path / "calibration.yaml").read_text())
    assert {"per.j2.s1", "bl.j3"} <= set(doc["identified"]) and doc["robot"]["backlash"]["side"] == "joint"


def test_run_options_store_the_canonical_model_and_refuse_a_bad_one() -> None:
    from cell.intent import RunOptions, RunRequest
    assert RunRequest.of({"model": "periodic+compliance"}).model == "compliance+periodic"
    assert RunOptions(model="geometric+backlash").model == "backlash"
    with pytest.raises(InputError) as err:
        RunRequest.of({"model": "compliance+compliance"}, source="daemon")
    assert err.value.field == "--model" and "twice" in str(err.value) and "daemon" in str(err.value)


@pytest.mark.parametrize("model", ["periodic+backlash", "compliance"])
def test_a_campaign_with_joint_errors_is_solved_reported_and_exported(procs, tmp_path: Path, model: str) -> None:
    """The report and parameter table set the calibration against a nominal of the same layout
    (the terms at zero); they refused any joint-error model before."""
    campaign = tmp_path / "campaign"
    proc = procs.start("run", "run", REPO / "plans" / "irb2600-quick.yaml", "--campaign", campaign,
                       "--time-scale", 0, "--method", "sum", "--model", model)
    assert proc.wait(timeout=RUN_TIMEOUT_S) == 0, stderr_of(proc)
    assert (campaign / "report" / "index.html").exists()
    rows = {line.split(",")[0]: line.split(",") for line in (campaign / "parameters.csv").read_text().splitlines()}
    first = "per.j1.s1" if model != "compliance" else next(n for n in rows if n.startswith("comp."))
    assert first in rows and float(rows[first][1]) == 0.0           # nominal: the term at zero
    if model != "compliance":
        assert rows["bl.j2"][5] == "deg"


WRIST = ((1, 0, 0, 0, 0, 0), (0, 1, 0, 0, 0, 0), (0, 0, 1, 0, 0, 0), (0, 0, 0, 1, 0, 0), (0, 0, 0, 1, 1, 0),
         (0, 0, 0, 1, 1, 1))


def coupled_robot(nominal, side: str | None = None):
    extra = {**nominal.extra, "transmission": [list(map(float, r)) for r in WRIST]}
    return replace(nominal, extra=extra if side is None else {**extra, "joint_errors_on": side})


def test_motor_side_columns_of_the_jacobian_are_exact(nominal) -> None:
    rng = np.random.default_rng(8)
    robot = coupled_robot(nominal)
    robot = replace(robot, extra={**robot.extra, "compliant_joints": [2, 4, 5]})
    model = replace(robot, compliance=compliance_for(robot), periodic=periodic_for(robot), backlash=backlash_for(robot))
    names = model.parameter_names()
    # motor 4 turns joints 4-6 (T^-1: q5 = m5 - m4), motor 5 joints 5-6: their bodies from there on
    assert {"comp.m4.l4.wx", "comp.m5.l5.m", "per.m6.s1", "bl.m5"} <= set(names)
    assert "comp.m5.l4.wx" not in names
    model = model.retract(rng.normal(0, 1e-2, len(names)) * model.parameter_scale() * 1e3)
    model = model.with_base(se3_exp(np.array([0.1, 0.2, 1.0]), np.array([3000.0, 200.0, -500.0])))
    q = rng.uniform(-2, 2, (20, 6))
    approach = q + rng.uniform(-0.5, 0.5, q.shape)
    smr = rng.integers(0, 3, 20)
    _, J = identification_jacobian(model, q, smr, approach=approach)
    for c in (i for i, n in enumerate(names) if n.split(".")[0] in ("comp", "per", "bl")):
        step = np.zeros(len(names))
        step[c] = 0.1 * model.parameter_scale()[c]      # central differences: exact but for rounding
        fd = (point_positions(model.retract(step), q, smr, approach)
              - point_positions(model.retract(-step), q, smr, approach)) / (2 * step[c])
        assert np.abs(fd - J[:, :, c]).max() <= 1e-6 * max(np.abs(J[:, :, c]).max(), 1e-12), names[c]


def test_coupled_wrist_compliance_is_found_on_the_motors(nominal, tmp_path: Path) -> None:
    """A differential wrist whose motors' gears bend under an off-axis tool: compliance on the
    motors reaches the Cramér–Rao floor, on the joints it stays >= 10x above; the motor-side
    result round-trips through calibration.yaml."""
    from drivers.sim.world import OFF_AXIS_TOOL_MASSES, JointCompliance
    coupled = coupled_robot(nominal)
    bends = JointCompliance(masses=OFF_AXIS_TOOL_MASSES, stiffness_nm_per_rad=(5e5, 4e5, 3e5, 2e4, 2e4, 1e4),
                            transmission=WRIST)
    world = make_world(coupled, seed=0, compliance=bends)
    fit, true_fit = world.dataset(100, 0)
    held, true_held = world.dataset(300, 50, first_pose=10_001)
    motor = calibrate(coupled, fit, "sum", model="compliance")
    joint = calibrate(coupled_robot(nominal, "joint"), fit, "sum", model="compliance")
    assert motor.model.compliance.side == "motor" and joint.model.compliance.side == "joint"
    floor = cramer_rao_rms_mm(motor.model, motor.identified, fit, world.noise.sigma_mm(true_fit), held)
    errors = {label: held_out_error_mm(r.model, held, true_held) for label, r in (("motor", motor), ("joint", joint))}
    assert errors["motor"] <= 1.3 * floor, (errors, floor)
    assert errors["joint"] >= 10 * errors["motor"], errors
    write_result(motor, tmp_path / "calibration.yaml")
    loaded = load_calibrated_model(tmp_path / "calibration.yaml")
    assert loaded.compliance.side == "motor" and loaded.parameter_names() == motor.model.parameter_names()
    assert np.abs(point_positions(loaded, held.q, held.smr) - point_positions(motor.model, held.q, held.smr)).max() < 1e-9

"""``--model auto`` fits backlash only to a recorded approach (``solver.selection.auto_candidates``):
on readings whose approach is inferred from the row order its backlash candidates are left out,
and the reason says so; on recorded readings of an arm with play it still finds the play. A
backlash model the user names is fitted as asked, with a warning when the approach is inferred."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from support import REPO
from drivers.sim.world import JointFaults, make_world
from solver.measurements import Measurements, measurements_csv
from solver.methods import AUTO_CANDIDATES, parse_model
from solver.model import RobotModel
from solver.robotfile import load_robot
from solver.selection import solve

ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"
PLAY_DEG = (0, 0.05, 0.06, 0, 0, 0)          # shoulder and elbow: the joint lags by half of it
WITH_BACKLASH = [c for c in AUTO_CANDIDATES if "backlash" in parse_model(c)]


@pytest.fixture(scope="module")
def nominal() -> RobotModel:
    return load_robot(ROBOT)


@pytest.fixture(scope="module")
def readings(nominal: RobotModel) -> tuple[Measurements, Measurements]:
    """An arm with play, measured in random order (so the order says nothing of position): the
    readings with their approach recorded, and the same readings as a file without from_q gives
    them, whose approach, inferred from the row order, is here the very same numbers."""
    world = make_world(nominal, seed=0, faults=JointFaults(play_deg=PLAY_DEG))
    recorded, _ = world.dataset(80, 0)
    inferred = Measurements(recorded.pose, recorded.smr, recorded.q, recorded.xyz)
    assert recorded.approach_recorded and not inferred.approach_recorded
    assert np.array_equal(recorded.approach, inferred.approach)
    return recorded, inferred


def test_auto_finds_simulated_backlash_where_the_approach_is_recorded(nominal, readings) -> None:
    result = solve(nominal, readings[0], "sum", model="auto")
    sel = result.selection
    assert sel is not None and "backlash" in parse_model(sel.chosen), sel.reason
    assert set(WITH_BACKLASH[:3]) <= {c.model for c in sel.candidates}
    assert "left out" not in sel.reason
    h = np.degrees(result.model.backlash.coefficients)
    assert h[1:3] == pytest.approx([-0.025, -0.03], abs=3e-3)


def test_auto_leaves_backlash_out_where_the_approach_is_inferred_and_says_why(nominal, readings) -> None:
    result = solve(nominal, readings[1], "sum", model="auto")
    sel = result.selection
    assert sel is not None and result.model.backlash is None
    assert not any("backlash" in parse_model(c.model) for c in sel.candidates)
    assert "backlash" not in parse_model(sel.chosen)
    left_out = sel.reason.split("; ")[-1]
    assert left_out.startswith(f"the backlash candidates ({', '.join(WITH_BACKLASH)}) were left out: ")
    assert "do not record where each configuration was approached from" in left_out and "from_q" in left_out


def test_a_named_backlash_model_is_fitted_with_a_warning_when_the_approach_is_inferred(
        nominal, readings, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cell.cli import main
    (tmp_path / "robot.yaml").write_text(ROBOT.read_text())
    for data, warned in ((readings[1], True), (readings[0], False)):
        (tmp_path / "measurements.csv").write_text(measurements_csv(data))
        assert main(["solve", str(tmp_path), "--method", "sum", "--model", "backlash"]) == 0
        out = " ".join("".join(capsys.readouterr()).split())
        assert ("warning: backlash fits backlash to an approach inferred from the row order" in out) is warned, out
        assert "bl.j3" in (tmp_path / "calibration.yaml").read_text()

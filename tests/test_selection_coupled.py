"""``--model auto``'s candidates and search (solver.selection): a coupled 7-joint arm's model is
found by the search itself (tools/study_coupled.py on a small case), the fast search's folds are
the fits ``solver.calibrate`` makes, and the periodic term's order is a model of its own."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from drivers.sim.world import JointFaults, make_world
from solver.calibrate import calibrate
from solver.methods import parse_model
from solver.robotfile import load_robot, robot_to_dict
from solver.selection import calibrate_combined

from support import REPO

UR5 = REPO / "plans" / "robots" / "ur5.yaml"


def test_auto_finds_the_coupled_drive_model_on_a_small_case() -> None:
    """tools/study_coupled.py, 150 poses: the search chooses motor-space compliance + first
    harmonic + motor-space backlash + residual (the injected errors), and the held-out error is
    at the noise floor; bad arguments exit 2 with one line."""
    out = subprocess.run([sys.executable, str(REPO / "tools" / "study_coupled.py"), "--poses", "150",
                          "--held-out", "100"], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "chose compliance+periodic1+backlash+residual: the truth's structure: yes" in out.stdout, out.stdout
    assert "truth found in 1 of 1 cases; held-out at the noise floor in 1 of 1" in out.stdout, out.stdout
    table = [line.split() for line in out.stdout.splitlines() if line.startswith("  geometric ")]
    assert table and float(table[0][1]) > 0.5            # geometric alone is far off (mm)
    bad = subprocess.run([sys.executable, str(REPO / "tools" / "study_coupled.py"), "--poses", "5"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and not bad.stdout


def test_fast_folds_are_the_least_squares_fits_of_each_candidate() -> None:
    """Fold for fold, the fast search's CV RMSE of every physical candidate is that of a full LM
    fit by solver.calibrate on the fold's training poses (the exact search), to 0.2 % (the
    compliance Jacobian's geometric columns are approximate, solver.compliance: both fits stop
    within what that leaves; without compliance they agree to 1e-5), with the same identified
    parameters, the same choice and the same final fit."""
    ur5 = load_robot(UR5)
    faults = JointFaults(periodic_deg=((0.01, 30, 0.004, -40), (0.015, 80, 0, 0), (0.01, -60, 0.004, 10),
                                       (0, 0, 0, 0), (0, 0, 0, 0), (0, 0, 0, 0)),
                         play_deg=(0.0, 0.03, 0.04, 0.0, 0.0, 0.0))
    world = make_world(ur5, seed=5, compliance=True, faults=faults)
    data, _ = world.dataset(60, 5)
    candidates = ("geometric", "periodic1", "compliance", "periodic+backlash", "compliance+periodic1+backlash")
    fast = calibrate_combined(ur5, data, "auto", method="sum", candidates=candidates)
    exact = calibrate_combined(ur5, data, "auto", method="sum", candidates=candidates, search="exact")
    assert fast.selection is not None and exact.selection is not None
    for a, b in zip(fast.selection.candidates, exact.selection.candidates):
        assert a.model == b.model
        np.testing.assert_allclose(a.fold_rmse_mm, b.fold_rmse_mm, rtol=2e-3, err_msg=a.model)
        assert a.n_parameters == b.n_parameters, a.model
    assert fast.selection.chosen == exact.selection.chosen == fast.model_name
    np.testing.assert_array_equal(fast.model.parameter_vector(), exact.model.parameter_vector())


def test_the_first_harmonic_alone_is_a_model_and_a_robot_file_keeps_it(tmp_path) -> None:
    """``periodic1``: two coefficients per joint, fitted, written as ``harmonics: 1`` and read
    back; it and ``periodic`` are one term, so a model names one of them."""
    ur5 = load_robot(UR5)
    world = make_world(ur5, seed=6, faults=JointFaults(periodic_deg=((0.01, 30, 0, 0),) * 6))
    data, _ = world.dataset(60, 6)
    result = calibrate(ur5, data, "sum", model="periodic1")
    names = result.model.parameter_names()
    assert [n for n in names if n.startswith("per.j1.")] == ["per.j1.s1", "per.j1.c1"]
    assert result.model_name == "periodic1"
    import yaml
    from solver.calibrate import model_of
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(robot_to_dict(result.model, include_base=True)))
    assert "harmonics: 1" in path.read_text()
    back = load_robot(path)
    assert model_of(back) == "periodic1"
    np.testing.assert_allclose(back.parameter_vector(), result.model.parameter_vector(), atol=1e-12)
    with pytest.raises(ValueError, match="periodic term twice"):
        parse_model("periodic+periodic1")
    assert replace(result.model).layout is result.model.layout


def test_the_search_does_not_depend_on_its_workers() -> None:
    """The fast search's folds run as tasks on forked worker processes (solver.selection.WORKERS):
    one worker (the caller itself) and three give the same fold RMSEs, the same choice and the
    same model, bit for bit."""
    ur5 = load_robot(UR5)
    world = make_world(ur5, seed=8, faults=JointFaults(periodic_deg=((0.01, 30, 0.004, -40), (0.015, 80, 0, 0),
                                                                     (0, 0, 0, 0), (0, 0, 0, 0), (0, 0, 0, 0),
                                                                     (0, 0, 0, 0))))
    data, _ = world.dataset(80, 8)
    candidates = ("geometric", "periodic", "geometric+residual", "periodic+residual")
    one, three = (calibrate_combined(ur5, data, "auto", method="sum", candidates=candidates, workers=w)
                  for w in (1, 3))
    assert one.selection is not None and three.selection is not None
    assert [c.model for c in one.selection.candidates] == [c.model for c in three.selection.candidates]
    for a, b in zip(one.selection.candidates, three.selection.candidates):
        np.testing.assert_array_equal(a.fold_rmse_mm, b.fold_rmse_mm, err_msg=a.model)
    assert one.model_name == three.model_name
    np.testing.assert_array_equal(one.model.parameter_vector(), three.model.parameter_vector())

"""``--model auto`` is honest cross-validation (solver.selection): every fit a fold's score depends
on, the residual's hyperparameters included, sees that fold's training poses only, and the
held-out poses take part in neither the selection nor any fit.

The real fitting functions run; a recorder around them (``monkeypatch``, same arguments, same
results) notes which poses each call was given, in this process (``workers=1``)."""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import solver.selection as selection
from support import REPO
from drivers.sim.world import SimWorld, make_world, with_smooth_error
from solver.measurements import Measurements
from solver.methods import AUTO_CANDIDATES as CANDIDATES_ALL
from solver.model import RobotModel
from solver.robotfile import load_robot

UR5 = REPO / "plans" / "robots" / "ur5.yaml"
CANDIDATES = ("geometric", "compliance", "geometric+residual", "compliance+residual")


@pytest.fixture(scope="module")
def ur5() -> RobotModel:
    return load_robot(UR5)


@pytest.fixture(scope="module")
def world(ur5: RobotModel) -> SimWorld:
    return make_world(ur5, seed=21)


def smooth_readings(world: SimWorld, n: int, seed: int, amplitude: float) -> Measurements:
    data, _ = world.dataset(n, seed)
    return with_smooth_error(world, data, amplitude)


class Recorder:
    """Wraps the fitting functions ``solver.selection`` calls and records the pose ids each saw."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, data: Measurements) -> None:
        self._pose_of = {tuple(np.round(q, 12)): int(p) for q, p in zip(data.q, data.pose)}
        self.hyper: list[tuple[object, frozenset[int]]] = []        # (result, poses it was fitted on)
        self.residual: list[tuple[object, frozenset[int]]] = []     # (hyperparameters used, poses)
        self.calibrate: list[frozenset[int]] = []                   # poses fitted (data less holdout)
        self.basis_fits = 0
        find, fit, calibrate = selection.find_hyperparameters, selection.fit_residual, selection.calibrate

        def find_spy(q, residual_mm, *args, **kwargs):
            out = find(q, residual_mm, *args, **kwargs)
            self.hyper.append((out, self.poses_of_joints(q)))
            return out

        def fit_spy(model, data, hyper=None, residuals=None):
            self.residual.append((hyper, frozenset(int(p) for p in data.pose)))
            if residuals is not None:      # the caller's pose residuals are those of these readings
                np.testing.assert_array_equal(residuals[0], data.joints_by_pose()[0])
            return fit(model, data, hyper, residuals)

        def calibrate_spy(nominal, data, *args, **kwargs):
            holdout = kwargs.get("holdout", 0)
            held = set() if isinstance(holdout, int) else {int(p) for p in holdout}
            self.calibrate.append(frozenset(int(p) for p in data.pose) - held)
            return calibrate(nominal, data, *args, **kwargs)

        basis_fit = selection.LengthScaleBasis.fit

        def basis_spy(basis, residual_mm, *args, **kwargs):
            # a fold's other residual candidates: the fold's kernel length scales (a fit above),
            # amplitude and noise fitted on the basis's poses
            out = basis_fit(basis, residual_mm, *args, **kwargs)
            self.hyper.append((out, self.poses_of_joints(basis.q)))
            self.basis_fits += 1
            return out

        monkeypatch.setattr(selection, "find_hyperparameters", find_spy)
        monkeypatch.setattr(selection.LengthScaleBasis, "fit", basis_spy)
        monkeypatch.setattr(selection, "fit_residual", fit_spy)
        monkeypatch.setattr(selection, "calibrate", calibrate_spy)

    def poses_of_joints(self, q: np.ndarray) -> frozenset[int]:
        return frozenset(self._pose_of[tuple(np.round(row, 12))] for row in np.asarray(q))


def test_every_residual_a_fold_scores_has_hyperparameters_fitted_on_its_own_training_poses(
        ur5: RobotModel, world: SimWorld, monkeypatch: pytest.MonkeyPatch) -> None:
    data = smooth_readings(world, 60, 3, 0.15)
    rec = Recorder(monkeypatch, data)
    # residual candidates only: every fold scores both (none is left out for a physical score),
    # the second by the fold's shared length scales
    # workers=1: the recorder sees the calls of this process (a forked worker's would be its own)
    result = selection.calibrate_combined(ur5, data, "auto", method="sum", candidates=CANDIDATES[2:], workers=1)
    assert result.selection is not None
    folds = selection.fold_pose_ids(data.pose_ids(), selection.FOLDS)
    everything = frozenset(int(p) for p in data.pose_ids())
    fold_fits = [(h, poses) for h, poses in rec.residual if poses != everything]
    # one residual per fold a +residual candidate was scored on, each on a fold's training set
    # (the search scores the residual only where it can matter, and stops what cannot win)
    scored = sum(c.fold_rmse_mm.size for c in result.selection.candidates if c.model.endswith("+residual"))
    assert len(fold_fits) == scored >= selection.FOLDS
    assert {everything - poses for _, poses in fold_fits} == {frozenset(int(p) for p in f) for f in folds}
    source = {id(h): poses for h, poses in rec.hyper}
    for hyper, poses in fold_fits:
        assert hyper is not None and id(hyper) in source, "a fold's hyperparameters come from a fit"
        leaked = source[id(hyper)] - poses
        assert not leaked, f"hyperparameters of a fold were fitted on {len(leaked)} of its test poses"
    assert rec.basis_fits, "the folds' shared length-scale basis was exercised"


def test_held_out_poses_take_part_in_neither_selection_nor_fitting(
        ur5: RobotModel, world: SimWorld, monkeypatch: pytest.MonkeyPatch) -> None:
    data = smooth_readings(world, 70, 4, 0.15)
    held = data.pose_ids()[::7]
    # held-out readings wildly wrong: were they used anywhere, every number would show it
    wild = replace(data, xyz=data.xyz + 50.0 * np.isin(data.pose, held)[:, None])
    rec = Recorder(monkeypatch, wild)
    result = selection.calibrate_combined(ur5, wild, "auto", method="sum", holdout=held, candidates=CANDIDATES,
                                          workers=1)
    monkeypatch.undo()
    held_set = {int(p) for p in held}
    assert rec.calibrate and rec.hyper and rec.residual
    for poses in [*rec.calibrate, *(p for _, p in rec.hyper), *(p for _, p in rec.residual)]:
        assert not poses & held_set
    # and the outcome is that of the same run on data without the held-out poses at all
    clean = selection.calibrate_combined(ur5, data.select(~np.isin(data.pose, held)), "auto", method="sum",
                                         candidates=CANDIDATES)
    assert result.selection is not None and clean.selection is not None
    assert result.selection.chosen == clean.selection.chosen
    assert result.selection.n_poses == clean.selection.n_poses == len(data.pose_ids()) - len(held)
    for a, b in zip(result.selection.candidates, clean.selection.candidates):
        np.testing.assert_array_equal(a.fold_rmse_mm, b.fold_rmse_mm)
    np.testing.assert_array_equal(result.model.parameter_vector(), clean.model.parameter_vector())
    if result.residual is not None:
        assert clean.residual is not None
        np.testing.assert_array_equal(result.residual.inputs_rad, clean.residual.inputs_rad)
        np.testing.assert_array_equal(result.residual.targets_mm, clean.residual.targets_mm)
    assert sorted(result.holdout_poses) == sorted(held_set)
    assert result.metrics["validation"].rmse_mm > 40            # the wild poses judge, never choose


def test_positions_a_fold_keeps_are_its_own_models_on_its_own_readings(
        ur5: RobotModel, world: SimWorld, monkeypatch: pytest.MonkeyPatch) -> None:
    """The fast search keeps the point positions a fold's physical fit computed anyway
    (``solver.selection._PhysicalFit``) for its residual's training targets and for its
    ``+residual`` test RMSE. Recomputed here from scratch, they are that candidate's model on
    that fold's training readings (no test pose among them) and on its test readings: positions
    of another fold's readings or of another candidate's model would fail the comparison."""
    from solver.kinematics import point_positions
    from solver.residual import pose_residuals
    data = smooth_readings(world, 60, 3, 0.15)
    tests = {frozenset(int(p) for p in f) for f in selection.fold_pose_ids(data.pose_ids(), selection.FOLDS)}
    everything = frozenset(int(p) for p in data.pose_ids())
    seen = {"targets": 0, "scores": 0}
    fit, rmse = selection.fit_residual, selection._rmse

    def fit_spy(model, train, hyper=None, residuals=None):
        if residuals is not None:
            poses = frozenset(int(p) for p in train.pose)
            # a fold's training poses, or (the final fit's, given what its hyperparameters saw) all
            assert poses == everything or everything - poses in tests, "a fold's training poses"
            q, r = pose_residuals(model, train)
            np.testing.assert_array_equal(residuals[0], q)
            np.testing.assert_array_equal(residuals[1], r)
            seen["targets"] += poses != everything
        return fit(model, train, hyper, residuals)

    def rmse_spy(model, residual, test, points=None):
        if points is not None:                   # a score from kept positions
            assert frozenset(int(p) for p in test.pose) in tests, "a fold's test poses"
            np.testing.assert_array_equal(points, point_positions(model, test.q, test.smr, test.approach))
            seen["scores"] += 1
        return rmse(model, residual, test, points)

    monkeypatch.setattr(selection, "fit_residual", fit_spy)
    monkeypatch.setattr(selection, "_rmse", rmse_spy)
    result = selection.calibrate_combined(ur5, data, "auto", method="sum", candidates=CANDIDATES, workers=1)
    assert result.selection is not None
    # two +residual candidates per fold train on kept positions; every candidate is scored from them
    assert seen == {"targets": 2 * selection.FOLDS, "scores": 4 * selection.FOLDS}


def test_study_tool_runs_and_counts_the_choices() -> None:
    """Smoke test of tools/study_nested_cv.py (the small-smooth-error study) on two small cases."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, str(REPO / "tools" / "study_nested_cv.py"), "--cases", "2", "--poses", "40"],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.split() and line.split()[0].isdigit()]
    assert [r[0] for r in rows] == ["1", "2"] and all(r[2] in ("geometric", "geometric+residual") for r in rows)
    assert f"+residual chosen in {sum(r[2] != 'geometric' for r in rows)} of 2 cases" in out.stdout
    assert all(r[7] in ("yes", "no") for r in rows)
    assert f"nearer the truth in {sum(r[7] == 'yes' for r in rows)}" in out.stdout
    bad = subprocess.run([sys.executable, str(REPO / "tools" / "study_nested_cv.py"), "--cases", "0"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and not bad.stdout


# four seeds of auto on a simulated data set through the tool: in the slow suite
@pytest.mark.slow
def test_accuracy_real_reports_auto_per_hyperparameter_seed(world: SimWorld, tmp_path: Path) -> None:
    """tools/accuracy_real.py --hyper-seeds on a stand-in of the UR5 data set's layout: one row per
    seed with the chosen model, its held-out RMSE and the wall time."""
    import csv
    import subprocess
    import sys
    R, t = world.true.base[:3, :3], world.true.base[:3, 3]
    for name, n, seed, first in (("3D_UR5_uncalibrated_grid_cleaned.csv", 60, 1, 1),
                                 ("3D_UR5_uncalibrated_random_cleaned.csv", 10, 2, 5001)):
        data, _ = world.dataset(n, seed, first_pose=first)
        measured = (data.xyz - t) @ R                          # robot base frame, as the data set
        with (tmp_path / name).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step_order", "x_t", "y_t", "z_t", "x_dif", "y_dif", "z_dif", *[f"joint_{i}" for i in range(1, 7)]])
            for k in range(len(data)):
                w.writerow([k, *(measured[k] - 0.5), 0.5, 0.5, 0.5, *np.degrees(data.q[k])])
    out = subprocess.run([sys.executable, str(REPO / "tools" / "accuracy_real.py"), str(tmp_path), "--methods", "sum",
                          "--models", "geometric", "--hyper-seeds", "0", "3"],
                         capture_output=True, text=True, cwd=REPO, timeout=600, env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stderr
    title = out.stdout.index("per seed of the hyperparameter subset")
    rows = [[c.strip() for c in line.strip("│").split("│")] for line in out.stdout[title:].splitlines()
            if line.startswith("│") and line.strip("│ ")[:1].isdigit()]
    assert [r[0] for r in rows] == ["0", "3"]
    for r in rows:
        assert r[1] in CANDIDATES_ALL and float(r[3]) > 0 and float(r[5]) > 0


def test_a_folds_shared_start_is_every_candidates_own_start_on_its_own_training_readings(
        ur5: RobotModel, world: SimWorld) -> None:
    """Every physical candidate of a fold starts from the fold's geometric fit with its terms at
    zero (``solver.selection._Fold.start``), so the first chord step's projected residual is
    computed once per fold (``start_qtr``) and the compliance joints are the superset's. Here
    each candidate's start is rebuilt as ``solver.calibrate.with_model`` builds it, and its
    projected residual recomputed from its own points on that fold's own training readings: bit
    for bit the shared one; another fold's, or one at another model (the registered nominal,
    the superset before the fit), would fail."""
    from solver.calibrate import with_model
    from solver.kinematics import point_positions
    from solver.methods import parse_model
    data = smooth_readings(world, 60, 3, 0.15)
    physicals = ("geometric", "periodic1", "compliance", "periodic", "compliance+periodic1", "compliance+periodic")
    terms = tuple(dict.fromkeys(t for p in physicals for t in selection._term_parts(p)))
    fits = dict(method="sum", qp="osqp", distance_tol_mm=None, loss="outlier")
    folds = [selection._linearise_task(ur5, data, ids, terms, fits)
             for ids in selection.fold_pose_ids(data.pose_ids(), selection.FOLDS)]
    for fold in folds:
        train = fold.train
        for p in physicals:
            start = fold.start(p)
            built = with_model(fold.geometric.model, train, parse_model(p))
            assert start.layout.names == built.layout.names
            np.testing.assert_array_equal(start.parameter_vector(), built.parameter_vector())
            if built.compliance is not None:
                assert start.compliance is not None and start.compliance.joints == built.compliance.joints
            own = fold.q.T @ ((point_positions(built, train.q, train.smr, train.approach) - train.xyz).ravel()
                              * fold.root)
            np.testing.assert_array_equal(own, fold.start_qtr)
    assert not any(np.allclose(a.start_qtr, b.start_qtr) for i, a in enumerate(folds) for b in folds[:i])


def test_the_final_residual_is_trained_on_the_final_physical_fits_own_residuals(
        ur5: RobotModel, world: SimWorld) -> None:
    """The final fit's residual reuses the pose residuals its hyperparameters were fitted to
    (``solver.selection.with_residual``'s ``residuals``): its training targets are, bit for bit,
    those of the returned physical model on the calibration readings (the held-out poses out),
    for a named model and for ``auto``'s choice; a fold's, or another model's, would differ."""
    from solver.residual import pose_residuals
    data = smooth_readings(world, 60, 5, 0.15)
    held = data.pose_ids()[::10]
    fit = data.select(~np.isin(data.pose, held))
    for model in ("periodic1+residual", "auto"):
        result = selection.calibrate_combined(ur5, data, model, method="sum", holdout=held, workers=1,
                                              candidates=("geometric+residual", "periodic1+residual"))
        assert result.residual is not None, model
        q, r = pose_residuals(result.model, fit)
        np.testing.assert_array_equal(result.residual.inputs_rad, q)
        np.testing.assert_array_equal(result.residual.targets_mm, r)

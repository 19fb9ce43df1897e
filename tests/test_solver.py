"""The solver against a known truth: the simulated IRB 2600 with geometric errors and tracker noise."""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.world import SimWorld, make_world
from solver.calibrate import calibrate, holdout_poses, with_model
from solver.compliance import compliance_for
from solver.identifiability import analyse
from solver.joint_errors import backlash_for, periodic_for
from solver.kinematics import grid_jacobian, identification_jacobian, point_positions
from solver.lm import levenberg_marquardt
from solver.measurements import Measurements
from solver.metrics import evaluate
from solver.minimax import DistanceConstraints, MinimaxProblem, minimax_sqp
from solver.model import RobotModel, se3_exp
from solver.objectives import point_residuals, pose_residuals
from solver.qp import kkt_residual, solve_osqp, solve_primal_dual
from solver.registration import register
from solver.robotfile import load_robot
from solver.uncertainty import covariance, predicted_rms_mm

ROBOT = Path(__file__).resolve().parent.parent / "plans" / "robots" / "irb2600.yaml"


def perturbed(model: RobotModel, rng: np.random.Generator) -> RobotModel:
    """Every parameter off nominal and a real base transform ~3 m away."""
    return model.retract(rng.normal(0, 1e-2, len(model.parameter_names()))) \
        .with_base(se3_exp(np.array([0.1, -0.2, 2.0]), np.array([2500.0, 1200.0, -400.0])))


def floor_mm(world: SimWorld, true_xyz: np.ndarray, n_params: int) -> float:
    """sqrt(3) sigma sqrt((n - p) / n) with sigma the RMS per-axis noise of these readings."""
    sigma = world.noise.sigma_mm(true_xyz)
    n = 3 * true_xyz.shape[0]
    return float(np.sqrt(3 * np.mean(sigma ** 2) * (n - n_params) / n))


# ------------------------------------------------------------------------- kinematics

@pytest.mark.parametrize("convention", ["dh", "mdh"])
def test_jacobian_matches_central_differences(nominal: RobotModel, convention: str) -> None:
    rng = np.random.default_rng(7)
    model = replace(perturbed(nominal, rng), convention=convention)
    q = rng.uniform(-2.5, 2.5, (40, 6))
    smr = rng.integers(0, 3, 40)
    p, J = identification_jacobian(model, q, smr)
    assert np.allclose(p, point_positions(model, q, smr), atol=1e-12)
    h = 1e-6
    for c in range(J.shape[2]):
        e = np.zeros(J.shape[2])
        e[c] = h
        fd = (point_positions(model.retract(e), q, smr) - point_positions(model.retract(-e), q, smr)) / (2 * h)
        # central differences on ~3000 mm coordinates carry ~1e-7 rounding per unit step
        assert np.abs(fd - J[:, :, c]).max() < 2e-6 * max(1.0, np.abs(J[:, :, c]).max()), model.parameter_names()[c]


def test_jacobian_per_pose_equals_per_reading(nominal: RobotModel) -> None:
    rng = np.random.default_rng(3)
    model = perturbed(nominal, rng)
    q = rng.uniform(-2, 2, (25, 6))
    pose_of_row = np.repeat(np.arange(25), 3)
    smr = np.tile(np.arange(3), 25)
    p1, J1 = identification_jacobian(model, q, smr, pose_of_row)
    p2, J2 = identification_jacobian(model, q[pose_of_row], smr)
    assert np.array_equal(p1, p2) and np.array_equal(J1, J2)


@pytest.mark.parametrize("on_grid", [True, False])
def test_jacobian_of_chosen_columns_is_those_of_the_whole(nominal: RobotModel, on_grid: bool) -> None:
    """Asked for some columns, in any order, the Jacobian holds exactly those of the whole, the
    joint errors' columns too when the theta columns they are made from are not asked for."""
    rng = np.random.default_rng(4)
    model = perturbed(nominal, rng)
    model = replace(model, compliance=compliance_for(model), periodic=periodic_for(model), backlash=backlash_for(model))
    model = model.retract(rng.normal(0, 1e-3, model.layout.size) * model.parameter_scale() * 1e3)
    q = rng.uniform(-2, 2, (25, 6))
    approach = q + rng.normal(0, 0.05, q.shape)
    pose_of_row, smr = np.repeat(np.arange(25), 3), np.tile(np.arange(3), 25)
    if not on_grid:
        keep = rng.permutation(75)[:50]
        pose_of_row, smr = pose_of_row[keep], smr[keep]
    p, J = identification_jacobian(model, q, smr, pose_of_row, approach)
    layout = model.layout
    thetas = set(layout.joint_columns["theta"].tolist())
    no_theta = np.array([c for c in range(layout.size) if c not in thetas])
    assert no_theta.size < layout.size and layout.joint_errors.stop > layout.joint_errors.start
    smr_partly = np.array([layout.smr_blocks[1].start + 2, layout.smr_blocks[0].start, 3])
    for columns in (no_theta, no_theta[::-1], rng.permutation(layout.size)[:17], smr_partly,
                    np.arange(layout.joint_errors.start, layout.joint_errors.stop), np.zeros(0, dtype=int)):
        p_c, J_c = identification_jacobian(model, q, smr, pose_of_row, approach, columns)
        assert np.array_equal(p_c, p) and np.array_equal(J_c, J[:, :, columns]), columns
    for bad in (np.array([0, 0]), np.array([layout.size]), np.array([-1]), np.array([0.0])):
        with pytest.raises(ValueError, match="columns"):
            identification_jacobian(model, q, smr, pose_of_row, approach, bad)


# ------------------------------------------------------------------- identifiability

def test_irb2600_with_base_and_three_smrs_has_33_identifiable(nominal: RobotModel) -> None:
    world = make_world(nominal, seed=11)
    data, _ = world.dataset(100, 11)
    start = register(nominal, data)
    _, J = point_residuals(data)(start)
    ident = analyse(J, start.parameter_scale(), start.parameter_names())
    assert ident.rank == 33
    fixed = {f.name: f.reason for f in ident.fixed}
    assert len(fixed) == 40 - 33
    # joint 2 carries beta: of d2 / d3 (shifts along the parallel axes) exactly one is held,
    # and the base frame absorbs joint 1's d and theta (or they absorb it)
    assert ("j2.d" in fixed) != ("j3.d" in fixed)
    assert ("j1.d" in fixed) or ("base.z" in fixed)
    assert all("dependent" in why or "does not move" in why for why in fixed.values())


def _three_ways(monkeypatch: pytest.MonkeyPatch, *args, **kwargs) -> list:
    """``analyse`` by the normal equations (the default cut-off's way), by the pivoted QR of
    the row blocks' triangles (TSQR) and by the pivoted QR of every row at once."""
    import solver.identifiability as identifiability
    ways = [analyse(*args, **kwargs)]
    with monkeypatch.context() as m:
        m.setattr(identifiability, "GRAM_RESOLVES", np.inf)
        ways.append(analyse(*args, **kwargs))
        m.setattr(identifiability, "TSQR_ROWS", 10**9)
        ways.append(analyse(*args, **kwargs))
    return ways


def _alike(ways: list, J: np.ndarray) -> None:
    first = ways[0]
    JtJ = J.T @ J                                    # what LM's first step takes
    for ident in ways:
        assert ident.identified.tolist() == first.identified.tolist()
        assert [(f.name, f.reason) for f in ident.fixed] == [(f.name, f.reason) for f in first.fixed]
        assert ident.condition_number == pytest.approx(first.condition_number, rel=1e-6)
        assert ident.gram is not None and np.abs(ident.gram - JtJ).max() < 1e-12 * np.abs(JtJ).max()


def test_identifiability_by_normal_equations_or_qr_says_the_same(nominal: RobotModel,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The normal equations' pivoted Cholesky, the pivoted QR of the row blocks' triangles (above
    TSQR_ROWS) and that of every row at once give the same identified set, the same reasons
    (exact dependence and barely resolved told apart alike) and condition number."""
    import solver.identifiability as identifiability
    world = make_world(nominal, seed=12)
    data, _ = world.dataset(700, 12)                 # 6,300 rows: above TSQR_ROWS
    start = register(nominal, data)
    _, J = point_residuals(data)(start)
    rng = np.random.default_rng(1)
    J[:, 17] = J[:, 3] - 0.5 * J[:, 9] + 1e-6 * np.abs(J[:, 3]).max() * rng.normal(size=J.shape[0])
    assert J.shape[0] > identifiability.TSQR_ROWS
    ways = _three_ways(monkeypatch, J, start.parameter_scale(), start.parameter_names(),
                       preference=start.layout.preference)
    _alike(ways, J)
    assert any("not resolved" in f.reason for f in ways[0].fixed)
    assert any("linearly dependent" in f.reason for f in ways[0].fixed)


def test_an_exact_dependence_on_a_barely_resolved_set_is_told_from_the_jacobian(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Of an exactly dependent column the normal equations keep ~1e-8 of the largest pivot (the
    square root of their rounding), which would read as "not resolved"; what the identified
    columns leave of it is measured on the Jacobian, so it is "linearly dependent", as the QR
    says, here beside a pair the data resolve only to ~1e-4 (condition ~7,000)."""
    rng = np.random.default_rng(2)
    J = rng.normal(size=(3000, 4))
    J[:, 1] = J[:, 0] + 1.5e-4 * rng.normal(size=3000)
    J[:, 3] = 2.0 * J[:, 0] - 3.0 * J[:, 1] + J[:, 2]
    ways = _three_ways(monkeypatch, J, np.ones(4), ["a", "b", "c", "d"])
    _alike(ways, J)
    assert ways[0].condition_number > 1e3
    assert [f.reason.split(":")[0] for f in ways[0].fixed] == ["linearly dependent"]


@pytest.mark.parametrize("seed", range(6))
def test_pivoted_cholesky_is_lapacks(seed: int) -> None:
    """numpy's pivoted Cholesky (the sum fit imports no scipy) takes LAPACK dpstrf's pivots in its
    order, stops at the same rank and gives its R to rounding: on full-rank, rank-deficient and
    badly scaled Gram matrices, with a near tie, an exact zero column and the stop at the
    identifiability cut-off."""
    from scipy.linalg import lapack
    from solver.identifiability import pivoted_cholesky
    rng = np.random.default_rng(seed)
    for P, r in ((1, 1), (8, 8), (40, 33), (45, 45), (30, 12), (60, 59)):
        X = rng.normal(size=(300, r)) @ rng.normal(size=(r, P)) * rng.lognormal(0, 2, size=P)
        if P > 3:
            X[:, 1] = X[:, 0] * (1 - 1e-9)       # a near tie: the larger is taken first
            X[:, 2] = 0.0                        # a column that moves nothing
        a = X.T @ X
        stop = (1e-4 * np.sqrt(a.diagonal().max())) ** 2
        U, piv, rank, _ = lapack.dpstrf(a, tol=stop, lower=0)
        R, perm = pivoted_cholesky(a, stop)
        assert R.shape == (rank, rank)
        assert perm.tolist() == (piv - 1).tolist()[:rank] + perm[rank:].tolist()
        assert sorted(perm.tolist()) == list(range(P))
        assert np.abs(R - np.triu(U[:rank, :rank])).max() <= 1e-13 * np.abs(R).max()
        assert np.abs(R.T @ R - a[np.ix_(perm[:rank], perm[:rank])]).max() <= 1e-12 * np.abs(a).max()
    assert pivoted_cholesky(np.array([[np.nan]]), 0.0)[0].shape == (0, 0)     # nothing positive is left


def test_single_smr_observes_no_other_smr(nominal: RobotModel) -> None:
    world = make_world(nominal, seed=5)
    data, _ = world.dataset(60, 5)
    start = register(nominal, data)
    one = data.of_smrs([0])
    _, J = point_residuals(one)(start)
    ident = analyse(J, start.parameter_scale(), start.parameter_names())
    fixed = {f.name: f.reason for f in ident.fixed}
    for k in (2, 3):
        for axis in "xyz":
            assert fixed[f"smr{k}.{axis}"] == "does not move the readings used"
    assert ident.rank < 33


# -------------------------------------------------------------------- registration

def test_registration_needs_no_guess_and_ignores_a_wrong_one(nominal: RobotModel) -> None:
    world = make_world(nominal, seed=2)
    data, _ = world.dataset(50, 2)
    wrong = nominal.with_base(se3_exp(np.array([0.0, 0.0, 3.0]), np.array([-9000.0, 4000.0, 100.0])))
    for start in (nominal, wrong):
        registered = register(start, data)
        # nominal kinematics are off by ~mm, so the frame lands within a few mm / mrad of truth
        assert np.linalg.norm(registered.base[:3, 3] - world.true.base[:3, 3]) < 20.0
        rel = registered.base[:3, :3].T @ world.true.base[:3, :3]
        assert np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)) < 0.01
    result = calibrate(wrong, data, "sum")
    assert result.metrics["calibrated"].rmse_mm < 0.05


def test_lm_damping_does_not_grow_with_the_readings(nominal: RobotModel) -> None:
    """The same readings twice over (a design matrix scaled by 2, the same minimum) take the
    same steps, and from the registered start the near-linear sum problem converges in the few
    Gauss-Newton steps it needs, to the minimum a much tighter LM finds. (The starting damping
    was 1e-6 of the largest diagonal *times* the diagonal, so it grew with the readings: 8
    steps at 10,000 poses, 5 at 200 vs 3 at 10.)"""
    world = make_world(nominal, seed=4)
    data, _ = world.dataset(200, 4)
    twice = Measurements(np.r_[data.pose, data.pose + 10**6], np.r_[data.smr, data.smr],
                         np.r_[data.q, data.q], np.r_[data.xyz, data.xyz], np.r_[data.approach, data.approach])
    start = register(nominal, data)
    free = analyse(point_residuals(data)(start)[1], start.parameter_scale(), start.parameter_names(),
                   preference=start.layout.preference).identified
    once, doubled = (levenberg_marquardt(start, point_residuals(d), free) for d in (data, twice))
    assert once.iterations == doubled.iterations <= 3
    tight = levenberg_marquardt(start, point_residuals(data), free, ftol=1e-15, xtol=1e-15, gtol=0.0)
    x, x_tight = once.model.parameter_vector(), tight.model.parameter_vector()
    assert np.abs((x - x_tight) / start.parameter_scale()).max() < 1e-6     # mm / mrad
    assert abs(once.cost / tight.cost - 1) < 1e-10


def test_lm_evaluates_each_trial_into_the_iterates_jacobian_memory(nominal: RobotModel) -> None:
    """The iterate's Jacobian is let go once its normal equations are formed, so every trial is
    written into the one buffer (no fresh pages, one Jacobian held, not two), and the answer is
    the same as evaluating the objective afresh."""
    world = make_world(nominal, seed=5)
    data, _ = world.dataset(300, 5)
    start = register(nominal, data)
    objective = point_residuals(data)
    free = analyse(objective(start)[1], start.parameter_scale(), start.parameter_names()).identified
    buffers = []

    def recording(model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        r, J = objective(model, columns)
        buffers.append(J.__array_interface__["data"][0])
        return r, J
    done = levenberg_marquardt(start, recording, free)
    assert done.converged and len(buffers) >= 3 and len(set(buffers)) == 1
    r, J = objective(done.model)
    assert np.array_equal(done.residuals, r) and np.array_equal(done.jacobian, J[:, free])


@pytest.mark.parametrize("parts", [(), ("compliance", "periodic", "backlash")])
def test_lm_on_the_free_columns_is_the_fit_on_whole_jacobians(nominal: RobotModel, parts: tuple[str, ...]) -> None:
    """LM asks its objective for the free columns alone (solver.lm.ResidualFn), starting, as a
    calibration does, from the whole start Jacobian and its J^T J: the same iterates, steps and
    stop as from whole Jacobians with the free columns taken out afterwards, and the free columns
    at the solution. With joint errors the theta columns their columns are made from are held
    (j1.theta, j6.theta) while the error columns are free."""
    world = make_world(nominal, seed=6)
    data, _ = world.dataset(300, 6)
    initial = register(with_model(nominal, data, parts), data)
    objective = point_residuals(data)
    first = objective(initial)
    ident = analyse(first[1], initial.parameter_scale(), initial.parameter_names(),
                    preference=initial.layout.preference)
    free, layout = ident.identified, initial.layout
    held = set(range(layout.size)) - set(free.tolist())
    assert held and (not parts or (held & set(layout.joint_columns["theta"].tolist())
                                   and set(range(layout.joint_errors.start, layout.joint_errors.stop)) & set(free.tolist())))
    asked: list[np.ndarray | None] = []

    def compact(model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        asked.append(columns)
        return objective(model, columns)

    def whole(model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        r, J = objective(model)
        return r, J if columns is None else J[:, columns]
    fit = levenberg_marquardt(initial, compact, free, start=[first], gram=ident.gram)
    reference = levenberg_marquardt(initial, whole, free, start=[objective(initial)], gram=ident.gram)
    assert asked and all(c is not None and np.array_equal(c, free) for c in asked)
    assert fit.iterations == reference.iterations >= 2 and fit.reason == reference.reason
    np.testing.assert_allclose(fit.model.parameter_vector(), reference.model.parameter_vector(), rtol=1e-13, atol=1e-13)
    r, J = objective(fit.model)
    assert fit.jacobian.shape == (r.size, free.size)
    np.testing.assert_allclose(fit.jacobian, J[:, free], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fit.residuals, r, rtol=0, atol=1e-12)


@pytest.mark.parametrize("robot", ["irb2600.yaml", "tx2-90.yaml"])
def test_grid_normal_equations_are_those_of_the_jacobian(robot: str) -> None:
    """``kinematics.grid_jacobian`` (J^T J and J^T r from 6 rows a pose, no J) equals the
    identification Jacobian's, to rounding: every column, SMR offsets and base included, and a
    shuffled subset (SMR coordinates and base rotations among them), on the DH and the MDH chain,
    at a model away from nominal (so no length or angle is zero), with the same residuals and
    column norms of products J E; and the identifiability test on them is the Jacobian's."""
    nominal = load_robot(ROBOT.parent / robot)
    rng = np.random.default_rng(11)
    model = perturbed(nominal, rng)
    world = make_world(nominal, seed=3)
    data, _ = world.dataset(2500, 3)              # two walk blocks and a part
    q_pose, pose_of_row = data.joints_by_pose()
    n_smr = model.n_smrs
    assert np.array_equal(pose_of_row * n_smr + data.smr, np.arange(len(data)))
    target = data.xyz.reshape(-1, n_smr, 3)
    size = model.layout.size
    for columns in (None, rng.permutation(size)[: size - 6], np.array([size - 1, 3, size - 5, model.layout.base.start + 4])):
        p, J = identification_jacobian(model, q_pose, data.smr, pose_of_row, None, columns)
        J = J.reshape(-1, J.shape[2])
        r = (p - data.xyz).ravel()
        trial = grid_jacobian(model, q_pose, target, columns, products=False)     # what LM's trials take
        r_ne, gram, jtr = trial.residuals, trial.gram, trial.gradient
        assert np.array_equal(r_ne, r)
        reference = J.T @ J
        np.testing.assert_allclose(gram, reference, rtol=0, atol=1e-13 * np.abs(reference).max())
        np.testing.assert_allclose(jtr, J.T @ r, rtol=0, atol=1e-13 * np.abs(J.T @ r).max())
        E = rng.standard_normal((J.shape[1], 4))
        E[:, 0] = 0.0
        E[:2, 0] = 1.0, -1.0                       # a near-cancelling combination
        grid = grid_jacobian(model, q_pose, target, columns)
        np.testing.assert_allclose(grid.product_norms(E), np.linalg.norm(J @ E, axis=0), rtol=1e-12)
    # the identifiability test on the grid's normal equations and products: the Jacobian's, an
    # exact dependence (held at ~1e-16) among them
    start = register(nominal, data)
    p, J = identification_jacobian(start, q_pose, data.smr, pose_of_row)
    J = J.reshape(-1, J.shape[2])
    args = (start.parameter_scale(), start.parameter_names())
    by_matrix = analyse(J, *args, preference=start.layout.preference)
    by_grid = analyse(grid_jacobian(start, q_pose, target), *args, preference=start.layout.preference)
    assert any("linearly dependent" in f.reason for f in by_matrix.fixed)
    assert np.array_equal(by_grid.identified, by_matrix.identified) and by_grid.fixed == by_matrix.fixed
    assert by_grid.condition_number == pytest.approx(by_matrix.condition_number, rel=1e-9)
    with pytest.raises(ValueError, match="decided on the Jacobian"):
        analyse(grid_jacobian(start, q_pose, target), *args, tol=1e-8)
    finer = analyse(grid_jacobian(start, q_pose, target), *args, tol=1e-8, dense=lambda: J)
    assert np.array_equal(finer.identified, analyse(J, *args, tol=1e-8).identified)


def test_lm_on_normal_equations_is_the_fit_on_jacobians(nominal: RobotModel) -> None:
    """The sum objective hands LM its trials' normal equations without J (``normal_equations``):
    the same iterations, stop and fit, to rounding, as LM on the Jacobians of the same objective
    (its ``normal_equations`` hidden), SMR offsets free; the result's Jacobian, evaluated when
    asked for, is the Jacobian at the solution, and its J^T J the result's ``gram``. Readings
    that are not every SMR at every pose, and joint-error models, are left to the Jacobians."""
    world = make_world(nominal, seed=6)
    data, _ = world.dataset(300, 6)
    initial = register(nominal, data)
    objective = point_residuals(data)
    first = objective(initial)
    ident = analyse(first[1], initial.parameter_scale(), initial.parameter_names(),
                    preference=initial.layout.preference)
    free = ident.identified
    assert len(set(range(initial.layout.smr_blocks[0].start, initial.layout.size)) & set(free.tolist())) >= 6
    calls: list[int] = []

    def jacobians_only(model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        calls.append(1)
        return objective(model, columns)
    fit = levenberg_marquardt(initial, objective, free, start=[first], gram=ident.gram)
    reference = levenberg_marquardt(initial, jacobians_only, free, start=[objective(initial)], gram=ident.gram)
    assert calls and fit.iterations == reference.iterations >= 2 and fit.reason == reference.reason
    grid = objective.grid(initial)                                               # type: ignore[attr-defined]
    from_grid = levenberg_marquardt(initial, objective, free, start=[(grid.residuals, grid)])
    assert from_grid.iterations == fit.iterations and from_grid.reason == fit.reason
    np.testing.assert_allclose(from_grid.model.parameter_vector(), fit.model.parameter_vector(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fit.model.parameter_vector(), reference.model.parameter_vector(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fit.cost, reference.cost, rtol=1e-12)
    r, J = objective(fit.model, free)
    np.testing.assert_allclose(fit.jacobian, J, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fit.gram, J.T @ J, rtol=1e-12, atol=1e-9)
    # off the grid (an SMR's reading missing) and with joint errors: no normal equations
    assert objective.normal_equations(initial, free) is not None                 # type: ignore[attr-defined]
    assert point_residuals(data.select(np.arange(1, len(data)))).normal_equations(initial, free) is None   # type: ignore[attr-defined]
    with_errors = register(with_model(nominal, data, ("periodic",)), data)
    assert objective.normal_equations(with_errors, free) is None                  # type: ignore[attr-defined]


def test_lm_refuses_a_jacobian_without_the_columns_it_asked_for(nominal: RobotModel) -> None:
    """An objective that ignores ``columns`` would pair derivatives with the wrong parameters."""
    world = make_world(nominal, seed=6)
    data, _ = world.dataset(30, 6)
    objective = point_residuals(data)
    with pytest.raises(ValueError, match="columns asked for"):
        levenberg_marquardt(register(nominal, data), lambda model, columns=None: objective(model), np.arange(20))


def test_pose_table_of_readings_out_of_order_with_missing_smrs() -> None:
    pose = np.array([7, -3, 7, 2**62, -3, 7])
    smr = np.array([2, 0, 0, 1, 2, 1])
    q = np.repeat(pose[:, None].astype(float), 2, axis=1)
    xyz = np.arange(18, dtype=float).reshape(6, 3)
    ids, q_table, table = Measurements(pose, smr, q, xyz).pose_table(3)
    assert ids.tolist() == [7, -3, 2**62]                 # order of first appearance
    assert q_table[:, 0].tolist() == [7.0, -3.0, float(2**62)]
    for m in range(6):
        assert table[ids.tolist().index(pose[m]), smr[m]].tolist() == xyz[m].tolist()
    assert np.isnan(table[1, 1]).all() and np.isnan(table[2, [0, 2]]).all()


SCIPY_THREADS = r"""
import sys
from pathlib import Path
from threadpoolctl import threadpool_info
import solver.identifiability as identifiability
from drivers.sim.world import make_world
from solver.calibrate import calibrate
from solver.robotfile import load_robot
seen = []
analyse = identifiability.analyse
def recording(*args, **kwargs):
    import scipy.linalg     # as analyse does: then scipy's BLAS is loaded
    seen.extend(i["num_threads"] for i in threadpool_info() if "scipy.libs" in i["filepath"])
    return analyse(*args, **kwargs)
identifiability.analyse = recording
import solver.calibrate
solver.calibrate.analyse = recording
nominal = load_robot(Path(sys.argv[1]))
data, _ = make_world(nominal, seed=1).dataset(30, 1)
calibrate(nominal, data, "minimax")
print(max(seen, default=-1))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: BLAS runs one thread anyway")
def test_the_first_minimax_calibration_in_a_process_runs_scipy_on_one_thread() -> None:
    """threadpool_limits covers the BLAS libraries loaded when it is set, and scipy's own is loaded
    by the first ``import scipy.linalg``: a minimax fit (scipy's QP) loads it before the limit
    (solver.blas), so the recorder's import inside the limit finds it limited. (The sum fit loads
    no scipy: tests/test_import_cost.py.)"""
    out = subprocess.run([sys.executable, "-c", SCIPY_THREADS, str(ROBOT)], capture_output=True, text=True,
                         check=True, env=dict(os.environ, OPENBLAS_NUM_THREADS="", OMP_NUM_THREADS=""))
    assert out.stdout.split()[-1] == "1", out.stdout + out.stderr


# -------------------------------------------------------------------- accuracy

@pytest.mark.parametrize("seed", [21, 22])
def test_sum_fit_reaches_the_noise_floor(nominal: RobotModel, seed: int) -> None:
    world = make_world(nominal, seed=seed)
    data, true_xyz = world.dataset(100, seed)
    result = calibrate(nominal, data, "sum")
    floor = floor_mm(world, true_xyz, len(result.identified))
    assert result.solver.converged
    assert abs(result.metrics["calibrated"].rmse_mm / floor - 1) < 0.05
    assert result.metrics["nominal"].rmse_mm > 30 * floor


def test_held_out_error_against_truth_matches_cramer_rao(nominal: RobotModel) -> None:
    """Over 5 worlds: RMS error vs the noise-free truth on 300 held-out poses, against the
    Cramér–Rao bound (J^T W^-1 J)^-1 mapped to those poses; one realisation scatters ~15 %."""
    errors2, bounds2 = [], []
    for seed in range(31, 36):
        world = make_world(nominal, seed=seed)
        fit, true_fit = world.dataset(100, seed)
        held, true_held = world.dataset(300, seed + 500, first_pose=10_001)
        result = calibrate(nominal, fit, "sum")
        model = result.model
        free = np.array([model.parameter_names().index(n) for n in result.identified])
        q_pose, rows = fit.joints_by_pose()
        _, J = identification_jacobian(model, q_pose, fit.smr, rows)
        crb = covariance(J[:, :, free].reshape(-1, free.size),
                         sigma=np.repeat(world.noise.sigma_mm(true_fit), 3))
        bounds2.append(predicted_rms_mm(model, free, crb, held) ** 2)
        errors2.append(np.mean(np.sum((point_positions(model, held.q, held.smr) - true_held) ** 2, axis=1)))
    ratio = np.sqrt(np.mean(errors2) / np.mean(bounds2))
    assert 0.8 < ratio < 1.2, ratio


def test_mdh_arm_calibrates_to_the_noise_floor(nominal: RobotModel) -> None:
    """Nothing is specific to standard DH: the same table read as Craig's MDH is another arm."""
    mdh = replace(nominal, convention="mdh",
                  has_beta=np.array([False, False, True, False, False, False]))
    world = make_world(mdh, seed=8)
    data, true_xyz = world.dataset(100, 8)
    result = calibrate(mdh, data, "sum")
    floor = floor_mm(world, true_xyz, len(result.identified))
    assert abs(result.metrics["calibrated"].rmse_mm / floor - 1) < 0.06
    assert result.model.convention == "mdh"


@pytest.mark.parametrize("n_smrs", [1, 2])
def test_fewer_smrs_still_calibrate(nominal: RobotModel, n_smrs: int) -> None:
    model = nominal.with_smrs(nominal.smrs[:n_smrs])
    model = replace(model, base_given=False)
    world = make_world(model, seed=4)
    data, true_xyz = world.dataset(80, 4)
    result = calibrate(model, data, "minimax" if n_smrs == 2 else "sum")
    floor = floor_mm(world, true_xyz, len(result.identified))
    assert result.metrics["calibrated"].rmse_mm < 1.1 * floor
    assert result.metrics["calibrated"].orient_rms_rad is None


def test_reported_sigmas_are_honest(nominal: RobotModel) -> None:
    """Link lengths a2, a3 are identified directly; their errors against the truth, divided by
    the reported 1-sigma, scatter like a standard normal over several worlds."""
    z = []
    for seed in range(41, 47):
        world = make_world(nominal, seed=seed)
        data, _ = world.dataset(100, seed)
        result = calibrate(nominal, data, "sum")
        for j, name in ((1, "j2.a"), (2, "j3.a")):
            z.append((result.model.a[j] - world.true.a[j]) / result.std[name])
    z = np.asarray(z)
    assert np.all(np.abs(z) < 4.0)
    assert 0.4 < np.sqrt(np.mean(z ** 2)) < 1.8


# ------------------------------------------------------------------------ methods

@pytest.fixture(scope="module")
def campaign(nominal: RobotModel) -> tuple[SimWorld, Measurements]:
    world = make_world(nominal, seed=0)
    data, _ = world.dataset(100, 0)
    return world, data


def test_minimax_lowers_the_worst_F_with_several_active(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    total = calibrate(nominal, data, "sum")
    robust = calibrate(nominal, data, "minimax")
    F_sum = np.asarray(total.metrics["calibrated"].F_mm2)
    F_mm = np.asarray(robust.metrics["calibrated"].F_mm2)
    assert F_mm.max() < F_sum.max() * (1 - 1e-3)
    assert F_mm.sum() >= F_sum.sum() * (1 - 1e-9)          # sum is the least-squares optimum
    report = robust.solver.minimax
    assert len(report.active_set) >= 2
    active = np.asarray(report.active_set) - 1
    assert np.ptp(F_mm[active]) < 1e-6 * F_mm.max()
    assert abs(sum(report.lam) - 1) < 1e-6
    assert report.kkt_residual < 1e-5
    for c in report.distance_constraints:
        assert abs(c.deviation_mm) <= c.tolerance_mm * (1 + 1e-6)
    assert robust.solver.converged


def test_single_smr_fits_its_own_smr_best(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    total = calibrate(nominal, data, "sum").metrics["calibrated"].F_mm2
    for k in range(3):
        own = calibrate(nominal, data, f"single-{k + 1}").metrics["calibrated"].F_mm2
        assert own[k] <= total[k] * (1 + 1e-9)
        others = [own[j] for j in range(3) if j != k]
        assert min(others) > own[k] * 0.5      # the other SMRs were located, not ignored


def test_pose_method_minimises_pose_error(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    pose = calibrate(nominal, data, "pose")
    total = calibrate(nominal, data, "sum")
    fn = pose_residuals(data, 3)
    cost = lambda m: float(np.sum(fn(m)[0] ** 2))
    # not exactly: after the fit its SMRs are located on the calibrated arm, and its log-map
    # derivative is first-order; it still wins, to within that
    assert cost(pose.model) <= cost(total.model) * (1 + 1e-3)
    assert cost(pose.model) < cost(calibrate(nominal, data, "single-1").model)
    assert pose.metrics["calibrated"].orient_rms_rad <= total.metrics["calibrated"].orient_rms_rad * 1.01
    assert pose.metrics["calibrated"].rmse_mm < 1.1 * total.metrics["calibrated"].rmse_mm


def test_pose_residual_jacobian_matches_differences(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    model = calibrate(nominal, data.of_poses(np.arange(1, 21)), "sum").model
    fn = pose_residuals(data.of_poses(np.arange(1, 21)), 3)
    _, J = fn(model)
    h = 1e-6
    for c in range(J.shape[1]):
        e = np.zeros(J.shape[1])
        e[c] = h
        fd = (fn(model.retract(e))[0] - fn(model.retract(-e))[0]) / (2 * h)
        # the orientation rows use the first-order log-map derivative: exact at zero error,
        # good to the residual angle (~1e-4) otherwise
        assert np.abs(fd - J[:, c]).max() < 1e-3 * max(1.0, np.abs(J[:, c]).max())


def test_holdout_is_spread_disjoint_and_reported(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    held = holdout_poses(data, 20)
    assert len(set(held.tolist())) == 20 and set(held.tolist()) <= set(data.pose.tolist())
    result = calibrate(nominal, data, "minimax", holdout=20)
    assert result.holdout_poses == sorted(held.tolist())
    assert result.metrics["calibrated"].n_poses == 80
    assert result.metrics["validation"].n_poses == 20
    # spread: the held-out poses cover the joint ranges about as widely as the data
    q_all = np.degrees(data.pose_table(3)[1])
    q_held = np.degrees(data.of_poses(held).pose_table(3)[1])
    assert np.all(np.ptp(q_held, axis=0)[:3] > 0.6 * np.ptp(q_all, axis=0)[:3])
    assert result.metrics["validation"].rmse_mm < 2 * result.metrics["calibrated"].rmse_mm


def test_every_identified_parameter_has_a_sigma(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    for method in ("sum", "single-2", "pose", "minimax"):
        result = calibrate(nominal, data, method)
        assert set(result.std) == set(result.identified)
        assert all(np.isfinite(v) and v > 0 for v in result.std.values())


# ------------------------------------------------------------------------------ QP

def test_osqp_and_primal_dual_take_the_same_step(nominal: RobotModel, campaign) -> None:
    """On the QPs of a real SQP run — at the sum solution, along the way and at the optimum."""
    _, data = campaign
    start = register(nominal, data)
    fn = point_residuals(data)
    free = analyse(fn(start)[1], start.parameter_scale(), start.parameter_names()).identified
    warm = levenberg_marquardt(start, fn, free).model
    problem = MinimaxProblem(data, free, DistanceConstraints.from_data(data, 3))
    final = minimax_sqp(warm, data, free, problem.constraints)
    halfway = minimax_sqp(warm, data, free, problem.constraints, max_iterations=2)
    checked = 0
    for model, lam in ((warm, np.full(3, 1 / 3)), (halfway.model, halfway.lam), (final.model, final.lam)):
        qp = problem.qp(problem.linearise(model), lam)
        a, b = solve_osqp(qp), solve_primal_dual(qp)
        assert a.solved and b.solved
        scale = max(np.abs(a.step).max(), 1e-12)
        assert np.abs(a.step - b.step).max() <= 1e-5 * scale + 1e-10
        assert abs(a.t - b.t) <= 1e-6 * abs(a.t) + 1e-12
        assert np.allclose(a.lam, b.lam, atol=1e-5)
        assert kkt_residual(qp, a) < 1e-8 and kkt_residual(qp, b) < 1e-8
        checked += 1
    assert checked == 3


def test_minimax_with_primal_dual_matches_osqp(nominal: RobotModel, campaign) -> None:
    _, data = campaign
    a = calibrate(nominal, data, "minimax", qp="osqp")
    b = calibrate(nominal, data, "minimax", qp="primal-dual")
    Fa, Fb = max(a.metrics["calibrated"].F_mm2), max(b.metrics["calibrated"].F_mm2)
    assert abs(Fa - Fb) < 1e-7 * Fa
    assert a.solver.minimax.active_set == b.solver.minimax.active_set


# ------------------------------------------------------------------------- metrics

def test_metrics_of_the_truth_on_noise_free_data_are_zero(nominal: RobotModel) -> None:
    world = make_world(nominal, seed=9)
    data, true_xyz = world.dataset(30, 9)
    exact = Measurements(data.pose, data.smr, data.q, true_xyz)
    m = evaluate(world.true, exact)
    assert m.rmse_mm < 1e-9 and m.max_mm < 1e-9 and max(m.F_mm2) < 1e-15
    assert m.orient_max_rad < 1e-10 and max(m.euler_max_rad) < 1e-10


def test_orientation_error_of_a_known_rotation(nominal: RobotModel) -> None:
    """Rotating every measured triangle by 1 mrad about its centroid gives a 1 mrad log-map
    error at every pose, and a Euler-angle deviation of the same order."""
    world = make_world(nominal, seed=10)
    data, true_xyz = world.dataset(20, 10)
    ids, q, xyz = Measurements(data.pose, data.smr, data.q, true_xyz).pose_table(3)
    R = se3_exp(np.array([0.0, 0.0, 1e-3]), np.zeros(3))[:3, :3]
    centre = xyz.mean(axis=1, keepdims=True)
    turned = (xyz - centre) @ R.T + centre
    rows = np.repeat(ids, 3), np.tile(np.arange(3), len(ids))
    moved = Measurements(rows[0], rows[1], np.repeat(q, 3, axis=0), turned.reshape(-1, 3))
    m = evaluate(world.true, moved)
    assert abs(m.orient_rms_rad - 1e-3) < 1e-9 and abs(m.orient_max_rad - 1e-3) < 1e-9
    assert 0 < max(m.euler_max_rad) < 3e-3
    assert abs(m.rmse_phi_mm - np.sqrt(max(m.F_mm2) / 20)) < 1e-12


def test_rotation_conversions_match_scipy() -> None:
    """solver.orientation's numpy log map and ISO Euler angles (there to keep scipy.spatial out
    of a solve's imports) agree with scipy's Rotation, near identity, near pi and at random."""
    from scipy.spatial.transform import Rotation
    from solver.orientation import euler_xyz, rotation_vectors
    rng = np.random.default_rng(5)
    vectors = np.r_[Rotation.random(5000, random_state=2).as_rotvec(), rng.normal(size=(50, 3)) * 1e-9,
                    rng.normal(size=(50, 3)) * 1e-4, np.zeros((1, 3)), [[0.0, np.pi - 1e-7, 0.0]]]
    R = Rotation.from_rotvec(vectors).as_matrix()
    np.testing.assert_allclose(rotation_vectors(R), Rotation.from_matrix(R).as_rotvec(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(euler_xyz(R), Rotation.from_matrix(R).as_euler("xyz"), rtol=0, atol=1e-12)

"""The solver's large-campaign paths: the blocked chain walk and Jacobian assembly give the same
bits whatever the block, in any reading order; the Jacobian is built in place (its memory is its
own size); the identifiability analysis from R alone says what the tall matrix says."""
from __future__ import annotations

import tracemalloc
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg

from solver import kinematics
from solver.compliance import compliance_for
from solver.identifiability import RESOLVABLE_PIVOT, TIE_BREAK, analyse
from solver.kinematics import chain_frames, flange_poses, identification_jacobian, smr_positions
from solver.model import RobotModel, se3_exp


def perturbed(model: RobotModel, seed: int) -> RobotModel:
    rng = np.random.default_rng(seed)
    return model.retract(rng.normal(0, 1e-2, model.layout.size)) \
        .with_base(se3_exp(np.array([0.1, -0.2, 2.0]), np.array([2500.0, 1200.0, -400.0])))


@pytest.fixture(params=["rigid", "compliance"])
def model(request: pytest.FixtureRequest, nominal: RobotModel) -> RobotModel:
    m = perturbed(nominal, 5)
    if request.param == "compliance":
        q = np.random.default_rng(1).uniform(-2, 2, (50, m.n_joints))
        m = replace(m, compliance=compliance_for(m, q))
        m = m.retract(np.r_[np.zeros(m.layout.size - m.layout.compliance.stop + m.layout.compliance.start),
                            np.full(m.layout.compliance.stop - m.layout.compliance.start, 0.5)])
    return m


def test_blocks_change_no_bit(model: RobotModel, monkeypatch: pytest.MonkeyPatch) -> None:
    """Walk and Jacobian in blocks of 7 poses (a ragged last block) equal one block, bit for bit,
    with readings on the (pose, SMR) grid and off it (shuffled, some SMRs missing)."""
    rng = np.random.default_rng(2)
    q = rng.uniform(-2.5, 2.5, (45, model.n_joints))
    grid = (np.repeat(np.arange(45), 3), np.tile(np.arange(3), 45))
    keep = rng.permutation(135)[:100]
    off = (grid[0][keep], grid[1][keep])
    whole = chain_frames(model, q), [identification_jacobian(model, q, s, p) for p, s in (grid, off)]
    monkeypatch.setattr(kinematics, "BLOCK", 7)
    blocked = chain_frames(model, q), [identification_jacobian(model, q, s, p) for p, s in (grid, off)]
    for field in ("flange_R", "flange_t", "motion_axes", "motion_origins", "joint_origins", "joint_axes",
                  "joint_pivots", "joint_R"):
        assert np.array_equal(getattr(whole[0], field), getattr(blocked[0], field)), field
    for (p1, J1), (p2, J2) in zip(whole[1], blocked[1]):
        assert np.array_equal(p1, p2) and np.array_equal(J1, J2)
    # off the grid, each reading's row is the grid's row of its (pose, SMR)
    (p_grid, J_grid), (p_off, J_off) = whole[1]
    assert np.array_equal(p_off, p_grid[keep]) and np.array_equal(J_off, J_grid[keep])
    assert np.array_equal(flange_poses(model, q)[:, :3, 3], whole[0].flange_t)


@pytest.mark.parametrize("convention", ["dh", "mdh"])
def test_one_pose_walk_is_the_array_walk_to_the_bit(model: RobotModel, convention: str) -> None:
    """The cell's one-pose prediction (``_walk_one``, Python floats) equals that pose's row of
    the walk over many poses, bit for bit, rigid and with compliance (walked at the deflected
    readings), in both conventions."""
    model = replace(model, convention=convention)
    q = np.random.default_rng(3).uniform(-3.0, 3.0, (200, model.n_joints))
    many = chain_frames(model, q, full=False)
    for i in range(len(q)):
        one = chain_frames(model, q[i:i + 1], full=False)
        assert np.array_equal(one.flange_R, many.flange_R[i:i + 1]), i
        assert np.array_equal(one.flange_t, many.flange_t[i:i + 1]), i
        assert one.flange_R.flags.c_contiguous        # or what is computed from it differs
    singles = np.concatenate([smr_positions(model, q[i:i + 1]) for i in range(len(q))])
    assert np.array_equal(singles, smr_positions(model, q))


def test_jacobian_is_built_in_place(nominal: RobotModel) -> None:
    """Its (3M, P) form is a view, and building it takes its own size and one block's frames
    (a grid moved and gathered afterwards, from the whole batch's frames, took three times)."""
    model = perturbed(nominal, 3)
    q = np.random.default_rng(4).uniform(-2.5, 2.5, (8000, model.n_joints))
    rows, smr = np.repeat(np.arange(8000), 3), np.tile(np.arange(3), 8000)
    identification_jacobian(model, q[:10], smr[:30], rows[:30])             # imports, caches
    frames = chain_frames(model, q[:kinematics.BLOCK])
    block = sum(getattr(frames, f).nbytes for f in ("flange_R", "flange_t", "motion_axes", "motion_origins",
                                                    "joint_origins", "joint_axes", "joint_pivots", "joint_R"))
    del frames
    tracemalloc.start()
    try:
        p, J = identification_jacobian(model, q, smr, rows)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    flat = J.reshape(-1, J.shape[2])
    assert np.shares_memory(flat, J) and flat.flags.f_contiguous
    assert peak < J.nbytes + p.nbytes + 2 * block, (peak, J.nbytes, block)


def test_of_columns_equal_to_rounding_the_preferred_is_kept_whatever_rounding_favours(
        nominal: RobotModel) -> None:
    """j1.theta and base.rz move the readings alike, to rounding; which of the two pivoted QR
    picked followed the rounding of the LAPACK build (scipy 1.17 swapped them). The preferred
    one is kept, with the other's pivot a hair larger or smaller: the earlier column by default,
    the layout's preference (the base and the SMRs before the arm's geometry) in the solver."""
    rng = np.random.default_rng(3)
    J = rng.normal(size=(60, 4))
    for hair in (1 + 4e-16, 1 - 4e-16, 1 + 1e-13):
        twin = J.copy()
        twin[:, 2] = twin[:, 0] * hair                     # column 2 is column 0, rounding aside
        ident = analyse(twin, np.ones(4), ["a", "b", "c", "d"])
        assert list(ident.identified) == [0, 1, 3], hair
        assert {f.name: f.reason for f in ident.fixed}["c"].startswith("linearly dependent: ≈ +1·a")
        ident = analyse(twin, np.ones(4), ["a", "b", "c", "d"], preference=np.array([3, 2, 1, 0]))
        assert list(ident.identified) == [1, 2, 3], hair
    layout = nominal.layout
    ranks = {name: layout.preference[i] for i, name in enumerate(layout.names)}
    assert ranks["base.rz"] < ranks["j1.theta"] and ranks["smr1.z"] < ranks["j6.d"]
    assert sorted(layout.preference) == list(range(layout.size))


def test_identifiability_from_r_says_what_the_tall_matrix_says(nominal: RobotModel) -> None:
    """The held columns' residuals after projection on the identified ones, and the condition
    number, computed on the tall scaled Jacobian itself, agree with what ``analyse`` derives
    from R."""
    model = perturbed(nominal, 6)
    q = np.random.default_rng(8).uniform(-2.5, 2.5, (30, model.n_joints))
    _, J = identification_jacobian(model, q, np.tile(np.arange(3), 30), np.repeat(np.arange(30), 3))
    J = J.reshape(-1, J.shape[2])
    scale, names = model.parameter_scale(), model.parameter_names()
    ident = analyse(J, scale, names, preference=model.layout.preference)
    Js = J * scale * (1.0 - TIE_BREAK * model.layout.preference / J.shape[1])   # analyse's tie-break
    _, R, perm = scipy.linalg.qr(Js, mode="economic", pivoting=True)
    pivots = np.abs(np.diag(R))
    rank = int((pivots > RESOLVABLE_PIVOT * pivots[0]).sum())
    assert np.array_equal(ident.identified, np.sort(perm[:rank]))
    basis = Js[:, ident.identified]
    sv = np.linalg.svd(basis, compute_uv=False)
    assert ident.condition_number == pytest.approx(sv[0] / sv[-1], rel=1e-9)
    reasons = {f.name: f.reason for f in ident.fixed}
    assert len(reasons) == J.shape[1] - rank
    for j in np.sort(perm[rank:]):
        coef = np.linalg.lstsq(basis, Js[:, j], rcond=None)[0]
        left = np.linalg.norm(Js[:, j] - basis @ coef) / pivots[0]
        reason = reasons[names[j]]
        if np.linalg.norm(Js[:, j]) <= RESOLVABLE_PIVOT * pivots[0]:
            assert reason == "does not move the readings used"
        elif left <= 1e-9:
            assert reason.startswith("linearly dependent"), (names[j], reason)
        else:
            assert reason.startswith("not resolved") and f"{left:.2g}" in reason, (names[j], reason)


def test_reused_jacobian_memory_never_touches_a_held_jacobian(nominal: RobotModel) -> None:
    """Within ``reusing_jacobians`` a dropped Jacobian's buffer is written again, zeroed where
    the walk does not write (SMR columns of other SMRs); one still held is never touched."""
    model, other = perturbed(nominal, 1), perturbed(nominal, 2)
    q = np.random.default_rng(3).uniform(-2.5, 2.5, (20, model.n_joints))
    rows, smr = np.repeat(np.arange(20), 3), np.tile(np.arange(3), 20)
    _, expected_other = identification_jacobian(other, q, smr, rows)
    with kinematics.reusing_jacobians():
        _, held = identification_jacobian(model, q, smr, rows)
        kept = held.copy()
        _, dropped = identification_jacobian(other, q, smr, rows)
        assert not np.shares_memory(held, dropped)
        address = dropped.__array_interface__["data"][0]
        del dropped
        _, again = identification_jacobian(other, q, smr, rows)
        assert again.__array_interface__["data"][0] == address           # the dropped one's memory
        assert np.array_equal(again, expected_other)
        assert np.array_equal(held, kept)


def test_a_jacobian_of_fewer_columns_reuses_a_dropped_whole_one(nominal: RobotModel) -> None:
    """An LM trial on the free columns is written into the memory of the whole start Jacobian it
    follows (a fit holds no more memory than with whole trials), and the front of a buffer a
    held Jacobian sits in is never handed out again."""
    model, other = perturbed(nominal, 1), perturbed(nominal, 2)
    q = np.random.default_rng(3).uniform(-2.5, 2.5, (20, model.n_joints))
    rows, smr = np.repeat(np.arange(20), 3), np.tile(np.arange(3), 20)
    free = np.arange(2, model.layout.size, 2)
    _, expected = identification_jacobian(other, q, smr, rows, columns=free)
    with kinematics.reusing_jacobians():
        _, whole = identification_jacobian(model, q, smr, rows)
        address = whole.__array_interface__["data"][0]
        del whole
        _, trial = identification_jacobian(other, q, smr, rows, columns=free)
        assert trial.__array_interface__["data"][0] == address and np.array_equal(trial, expected)
        kept = trial.copy()
        _, second = identification_jacobian(model, q, smr, rows, columns=free)
        assert not np.shares_memory(trial, second)
        assert np.array_equal(trial, kept)


def test_readings_trig_kept_within_a_calibration_changes_no_bit(model: RobotModel) -> None:
    """Within ``reusing_jacobians`` the readings' cosines and sines are computed once and kept
    by value: walks and Jacobians equal those outside bit for bit, and readings changed in place
    after a walk are not served the old ones."""
    q = np.random.default_rng(9).uniform(-2.5, 2.5, (40, model.n_joints))
    rows, smr = np.repeat(np.arange(40), 3), np.tile(np.arange(3), 40)
    moved = q.copy()
    moved[7, 1] += 0.3
    outside = [chain_frames(model, x, full=False).flange_t for x in (q, moved)]
    jac_outside = [identification_jacobian(model, x, smr, rows)[1] for x in (q, moved)]
    with kinematics.reusing_jacobians():
        walked = q.copy()
        first = chain_frames(model, walked, full=False).flange_t
        jac_first = identification_jacobian(model, walked, smr, rows)[1]
        walked[7, 1] += 0.3                      # the same array, other readings
        second = chain_frames(model, walked, full=False).flange_t
        jac_second = identification_jacobian(model, walked, smr, rows)[1]
    assert np.array_equal(first, outside[0]) and np.array_equal(second, outside[1])
    assert np.array_equal(jac_first, jac_outside[0]) and np.array_equal(jac_second, jac_outside[1])
    assert not np.array_equal(first, second)

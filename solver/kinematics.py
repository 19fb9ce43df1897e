"""Forward kinematics and the analytic identification Jacobian, for all poses at once.

Each joint's transform is a chain of five elementary motions (docs/design.md):
  dh:  Rz(theta + q) · Tz(d) · Tx(a) · Rx(alpha) · Ry(beta)
  mdh: Rx(alpha) · Tx(a) · Ry(beta) · Rz(theta + q) · Tz(d)
Walking the chain once per batch of poses gives every point and, at each elementary motion, its
axis and origin in the tracker frame. The derivative of a point p with respect to the motion's
parameter is then ``axis`` for a translation and ``axis x (p - origin)`` for a rotation — exact,
no finite differences.
"""
from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from solver import joint_errors
from solver.frames import ChainFrames
from solver.model import RobotModel

# poses per block of the walk and the Jacobian: the block's working set stays in the L2 cache
BLOCK = 2048

# Jacobian buffers an iteration may reuse (``reusing_jacobians``); None outside one
_POOL: ContextVar[list[np.ndarray] | None] = ContextVar("kincell_jacobian_pool", default=None)
POOL_SIZE = 3
# the readings' cosines and sines within one (``_readings_trig``): (q, cos q^T, sin q^T), newest last
_TRIG: ContextVar[list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None] = ContextVar("kincell_trig", default=None)
TRIG_SIZE = 2


@contextmanager
def reusing_jacobians() -> Iterator[None]:
    """Within: ``identification_jacobian`` writes into the buffer of an earlier Jacobian that
    nothing references any more (a rejected trial's, the iterate's before the step) instead of
    fresh memory. At 10^5 readings a Jacobian is 300 MB, and the kernel's zeroing of fresh pages
    for each one cost a third of the fit (at 10^4, 8 of a Jacobian's 30 ms). The buffers are
    released on exit. Within one already (a calibration's start Jacobian and its LM fits), the
    outer pool is shared. The joint readings' cosines and sines are kept too
    (``_readings_trig``): every walk of a fit is at the same readings."""
    if _POOL.get() is not None:
        yield
        return
    token, trig = _POOL.set([]), _TRIG.set([])
    try:
        yield
    finally:
        _POOL.reset(token)
        _TRIG.reset(trig)


def _readings_trig(q: np.ndarray, keep: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of the readings ``q`` (N, n), transposed (n, N); within
    ``reusing_jacobians`` computed once per distinct ``q`` (compared by value: a copy is kept).
    ``keep=False``: angles no other walk will see (readings plus a fit's deflection), not kept."""
    cache = _TRIG.get() if keep else None
    for held, c, s in cache or ():
        if held.shape == q.shape and np.array_equal(held, q):
            return c, s
    qt = np.ascontiguousarray(q.T)
    c, s = np.cos(qt), np.sin(qt)
    if cache is not None:
        cache.append((q.copy(), c, s))
        del cache[:-TRIG_SIZE]
    return c, s


def _joint_trig(model: RobotModel, q: np.ndarray,
                trig: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin (n, N) of the joint angles theta + q for readings ``q`` (N, n), by the
    angle-addition formula from the readings' own (``trig``, else ``_readings_trig``) and the
    model's thetas: a fit walks the chain at the same readings for every iterate, and numpy's
    cos and sin of 6 x 10^4 angles took half a walk (3.4 ms at 10^4 poses) where the formula's
    six products and sums take a tenth. Within 2 ulp of cos(theta + q) (1e-16 rad)."""
    c, s = _readings_trig(q) if trig is None else trig
    ct, st = np.cos(model.theta)[:, None], np.sin(model.theta)[:, None]
    return ct * c - st * s, st * c + ct * s


def _jacobian_buffer(shape: tuple[int, int, int], written: set[int]) -> np.ndarray:
    """A (P, M, 3) buffer, zero in every column not in ``written`` (those the caller fills in
    every row): fresh memory is not zeroed where it is written next (np.zeros would memset all of
    it, or fault it in zeroed, first). Within ``reusing_jacobians``, the front of the smallest
    pooled buffer nothing references that is large enough: a fit's trials, on its free columns,
    are written into the memory of the full start Jacobian."""
    pool = _POOL.get()
    size = shape[0] * shape[1] * shape[2]
    # referenced only by the pool, this loop and getrefcount's argument: no view is alive (a view
    # of a view refers to the buffer itself, numpy's base)
    free = [buf for buf in pool or () if buf.size >= size and sys.getrefcount(buf) <= 3]
    if free:
        buf = min(free, key=lambda b: b.size)
        del free
        return _zero_unwritten(buf.reshape(-1)[:size].reshape(shape), written)
    buf = np.empty(shape)
    if pool is not None:
        pool.append(buf)
        del pool[:-POOL_SIZE]
    return _zero_unwritten(buf, written)


def _zero_unwritten(buf: np.ndarray, written: set[int]) -> np.ndarray:
    for c in range(buf.shape[0]):
        if c not in written:
            buf[c] = 0.0
    return buf

# (parameter, kind, local axis) in chain order; kind "R" rotation, "T" translation
CHAINS: dict[str, tuple[tuple[str, str, int], ...]] = {
    "dh": (("theta", "R", 2), ("d", "T", 2), ("a", "T", 0), ("alpha", "R", 0), ("beta", "R", 1)),
    "mdh": (("alpha", "R", 0), ("a", "T", 0), ("beta", "R", 1), ("theta", "R", 2), ("d", "T", 2)),
}


def _rotate_columns(cols: np.ndarray, axis: int, c: np.ndarray | float, s: np.ndarray | float,
                    work: np.ndarray) -> None:
    """cols (3, 3, N), the columns of R component-major (cols[c, x, n] = R_n[x, c]), become those
    of R @ Rot(axis, angle), in place: only two mix. ``c``, ``s``: cos and sin of the angle,
    scalars or (N,); ``work`` (2, 3, N) scratch. Component-major, every operation runs over the
    poses (pose-major, (N, 3) columns times (N, 1) angles ran numpy's loops three elements long:
    twice the time)."""
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    np.multiply(cols[i], s, out=work[0])
    np.multiply(cols[j], s, out=work[1])
    cols[i] *= c
    cols[i] += work[1]          # c R_i + s R_j
    cols[j] *= c
    cols[j] -= work[0]          # c R_j - s R_i


def chain_frames(model: RobotModel, q: np.ndarray, approach: np.ndarray | None = None,
                 full: bool = True, joints: bool = True) -> ChainFrames:
    """Walk the kinematic chain for joint readings ``q`` (N, n) in radians, each approached from
    ``approach`` (N, n) (None: from itself; only backlash reads it). A model with joint errors
    (``solver.joint_errors``) walks it at the readings plus their deflection dq = Phi c, and
    first at the readings alone when a term (compliance) needs those frames; ``deflection`` and
    ``error_design`` record dq and Phi. ``full=False``: only the flange frame of the (last) walk
    is filled in, what flange poses and points need. ``joints=False``: the last walk's joint
    frames (``joint_origins``, ``joint_axes``, ``joint_pivots``, ``joint_R``) are left empty, as
    the identification Jacobian, which reads the motions only, needs them (storing them was a
    fifth of its time)."""
    return _frames(model, q, approach, full, joints)


def _frames(model: RobotModel, q: np.ndarray, approach: np.ndarray | None, full: bool, joints: bool,
            by_component: bool = False, trig: tuple[np.ndarray, np.ndarray] | None = None,
            stored: tuple[frozenset[int], frozenset[int]] | None = None) -> ChainFrames:
    """``chain_frames``; ``by_component``: the motions stored component-major, ``trig``: cos and
    sin of ``q``, transposed, if known (``_walk``; the walk at q + dq of joint errors computes
    its own and keeps none); ``stored``: which motions' axes and origins (``_walk``)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[1] != model.n_joints:
        raise ValueError(f"q has {q.shape[1]} joints, model has {model.n_joints}")
    terms = model.joint_errors
    if not terms:
        return _walk(model, q, full, joints, by_component, trig, stored)
    if approach is not None:
        approach = np.atleast_2d(np.asarray(approach, dtype=float))
    phi = joint_errors.design(model, q, approach,
                              _walk(model, q, trig=trig) if any(t.needs_frames for t in terms) else None)
    dq = phi @ np.concatenate([t.coefficients for t in terms])
    deflected = q + dq
    return replace(_walk(model, deflected, full, joints, by_component, _readings_trig(deflected, keep=False), stored),
                   deflection=dq, error_design=phi)


def _walk(model: RobotModel, q: np.ndarray, full: bool = True, joints: bool = True,
          by_component: bool = False, trig: tuple[np.ndarray, np.ndarray] | None = None,
          stored: tuple[frozenset[int], frozenset[int]] | None = None) -> ChainFrames:
    """One walk down the chain, every output preallocated in its final layout, every step in
    place, BLOCK poses at a time so the running frame stays in cache (on 10^5 poses, whole-array
    steps and their temporaries ran from memory, 40x slower per pose than on 10^4). The running
    frame is held component-major (``_rotate_columns``). ``full=False`` yields only the flange
    frame (the other fields are empty); ``joints=False`` leaves out the joint frames
    (``chain_frames``); ``by_component``: ``motion_axes`` and ``motion_origins`` are stored
    (n, 5, 3, N), the layout the identification Jacobian's cross products run on, not the
    ``ChainFrames`` one. ``trig``: cos and sin (n, N) of ``q`` if known (``_joint_trig``).
    ``stored`` (with ``by_component``): the motions (joint * 5 + step) whose axis, and whose
    origin, are stored, the others' left unset: a Jacobian reads the axes of its columns' motions
    and the origins of its rotations', and storing all 60 was a third of its walk."""
    n_pose, n = q.shape
    if n_pose == 1 and not full:
        return _walk_one(model, q)
    chain = CHAINS[model.convention]
    k = n if full else 0
    kj = k if joints else 0             # joint frames
    motion_shape = (k, len(chain), 3, n_pose) if by_component else (k, len(chain), n_pose, 3)
    axes, origins = np.empty(motion_shape), np.empty(motion_shape)
    joint_origins, joint_axes, pivots = np.empty((n_pose, kj + 1, 3)), np.empty((n_pose, kj, 3)), np.empty((n_pose, kj, 3))
    rotations, flange_R, flange_t = np.empty((n_pose, kj, 3, 3)), np.empty((n_pose, 3, 3)), np.empty((n_pose, 3))
    store_joints = full and joints
    cos_q, sin_q = _joint_trig(model, q, trig)          # (n, N): each joint's angles contiguous
    steps = [(m, key, kind, ax, float(getattr(model, key)[i])) for i in range(n) for m, (key, kind, ax) in enumerate(chain)]
    block = min(BLOCK, max(n_pose, 1))
    cols_buf, t_buf, work_buf = np.empty((3, 3, block)), np.empty((3, block)), np.empty((2, 3, block))
    for b0 in range(0, n_pose, block):
        b = slice(b0, min(b0 + block, n_pose))
        size = b.stop - b0
        cols, t, work = cols_buf[..., :size], t_buf[:, :size], work_buf[..., :size]
        cols[...] = model.base[:3, :3].T[:, :, None]    # cols[c, x]: row x of column c of the rotation
        t[...] = model.base[:3, 3, None]
        if store_joints:
            joint_origins[b, 0] = t.T
        for s, (m, key, kind, ax, value) in enumerate(steps):
            i = s // len(chain)
            if full and by_component:
                if stored is None or s in stored[0]:
                    axes[i, m, :, b] = cols[ax]
                if stored is None or s in stored[1]:
                    origins[i, m, :, b] = t
            elif full:
                axes[i, m, b] = cols[ax].T
                origins[i, m, b] = t.T
            if key == "theta":
                if store_joints:
                    joint_axes[b, i] = cols[ax].T
                    pivots[b, i] = t.T
                _rotate_columns(cols, ax, cos_q[i, b], sin_q[i, b], work)
            elif value == 0.0:
                pass                # exactly the identity: skipping it changes no bit
            elif kind == "T":
                np.multiply(cols[ax], value, out=work[0])
                t += work[0]
            else:
                _rotate_columns(cols, ax, np.cos(value), np.sin(value), work)
            if store_joints and m == len(chain) - 1:
                joint_origins[b, i + 1] = t.T
                rotations[b, i] = cols.transpose(2, 1, 0)
        flange_R[b] = cols.transpose(2, 1, 0)
        flange_t[b] = t.T
    return ChainFrames(flange_R, flange_t, axes, origins, joint_origins, joint_axes, pivots, rotations)


def _walk_one(model: RobotModel, q: np.ndarray) -> ChainFrames:
    """``_walk(model, q, full=False)`` for one pose (q (1, n)), in Python floats: the cell aims
    at every configuration with one pose, where the walk's ~150 numpy calls on (1, 3) arrays
    cost 300 us and this 27. The same operations in the same order on IEEE doubles, and the
    same numpy cosines, so the result is the array walk's to the bit (tested)."""
    chain = CHAINS[model.convention]
    angles = np.concatenate((q[0], model.theta))
    cos_a, sin_a = np.cos(angles).tolist(), np.sin(angles).tolist()
    n = q.shape[1]          # theta + q by the angle-addition formula, as ``_joint_trig``
    cos_q = [cos_a[n + i] * cos_a[i] - sin_a[n + i] * sin_a[i] for i in range(n)]
    sin_q = [sin_a[n + i] * cos_a[i] + cos_a[n + i] * sin_a[i] for i in range(n)]
    base = model.base.tolist()
    cols = [[base[0][c], base[1][c], base[2][c]] for c in range(3)]   # the running rotation's columns
    t = [base[0][3], base[1][3], base[2][3]]
    for i in range(q.shape[1]):
        for key, kind, ax in chain:
            if key == "theta":
                c, s = cos_q[i], sin_q[i]
            else:
                value = float(getattr(model, key)[i])
                if value == 0.0:
                    continue            # exactly the identity, as in the array walk
                if kind == "T":
                    col = cols[ax]
                    t = [t[0] + col[0] * value, t[1] + col[1] * value, t[2] + col[2] * value]
                    continue
                c, s = float(np.cos(value)), float(np.sin(value))
            a, b = ((1, 2), (2, 0), (0, 1))[ax]        # c R_a + s R_b, c R_b - s R_a
            ca, cb = cols[a], cols[b]
            cols[a] = [ca[0] * c + cb[0] * s, ca[1] * c + cb[1] * s, ca[2] * c + cb[2] * s]
            cols[b] = [cb[0] * c - ca[0] * s, cb[1] * c - ca[1] * s, cb[2] * c - ca[2] * s]
    flange_R = np.ascontiguousarray(np.array(cols).T)[None]   # C order, as the array walk's: einsum
    # over a transposed view sums in another order (1e-14 mm off)
    empty = np.empty((0, len(chain), 1, 3))
    return ChainFrames(flange_R, np.array([t]), empty, empty.copy(), np.empty((1, 1, 3)),
                       np.empty((1, 0, 3)), np.empty((1, 0, 3)), np.empty((1, 0, 3, 3)))


def _flange(model: RobotModel, q: np.ndarray, approach: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Tracker<-flange rotation (N, 3, 3) and translation (N, 3) for readings ``q`` (N, n) rad
    approached from ``approach`` (``chain_frames``)."""
    f = chain_frames(model, q, approach, full=False)
    return f.flange_R, f.flange_t


def flange_poses(model: RobotModel, q: np.ndarray, approach: np.ndarray | None = None) -> np.ndarray:
    """Tracker<-flange transforms (N, 4, 4) for joint readings ``q`` (N, n) in radians."""
    R, t = _flange(model, q, approach)
    out = np.zeros((t.shape[0], 4, 4))
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
    return out


def smr_positions(model: RobotModel, q: np.ndarray, approach: np.ndarray | None = None) -> np.ndarray:
    """Tracker-frame position of every SMR at every pose, (N, k, 3) mm."""
    R, t = _flange(model, q, approach)
    return t[:, None, :] + np.einsum("nij,kj->nki", R, model.smrs)


def point_positions(model: RobotModel, q: np.ndarray, smr: np.ndarray,
                    approach: np.ndarray | None = None) -> np.ndarray:
    """Position (M, 3) of SMR ``smr[m]`` (0-based) at joint readings ``q[m]`` (approached from
    ``approach[m]``, see ``chain_frames``)."""
    R, t = _flange(model, q, approach)
    return t + np.einsum("mij,mj->mi", R, model.smrs[np.asarray(smr)])


def identification_jacobian(model: RobotModel, q: np.ndarray, smr: np.ndarray,
                            pose_of_row: np.ndarray | None = None,
                            approach: np.ndarray | None = None,
                            columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 3) and their Jacobian (M, 3, P), columns in ``model.layout`` order; with
    ``columns`` (distinct layout indices) only those, (M, 3, len(columns)) in that order: a fit
    needs only its free parameters' columns, and what it leaves out is neither computed nor
    stored (``solver.lm``).

    Row m is SMR ``smr[m]`` (0-based) at joint readings ``q[m]`` (radians), or at
    ``q[pose_of_row[m]]`` when given (the chain is then walked once per pose, not per reading);
    ``approach`` (like ``q``): where each configuration was approached from (backlash).
    Base columns are for the right perturbation B · [Exp(r) | t] that ``RobotModel.retract`` applies.

    The Jacobian is built in a (P, M, 3) buffer and returned as its (M, 3, P) view, so
    ``J.reshape(3M, P)`` is a column-major view, not a copy. The chain's columns are computed on
    the (pose, SMR) grid BLOCK poses at a time and written once, straight where they stay; when
    the readings are that grid in order (the usual campaign) they are computed in place.
    """
    smr = np.asarray(smr)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if approach is not None:
        approach = np.atleast_2d(np.asarray(approach, dtype=float))
    if pose_of_row is None:
        pose_of_row = np.arange(smr.shape[0])
    pose_of_row = np.asarray(pose_of_row)
    n_pose, n_smr, n_row = q.shape[0], model.n_smrs, smr.shape[0]
    cell = pose_of_row * n_smr + smr                   # each reading's place on the (pose, SMR) grid
    on_grid = n_row == n_pose * n_smr and bool((cell == np.arange(n_row)).all())
    layout = model.layout
    p, flange_R = np.empty((n_row, 3)), np.empty((n_pose, 3, 3))
    errors = layout.joint_errors
    phi = np.empty((n_pose, model.n_joints, errors.stop - errors.start)) if model.joint_errors else None
    chain = CHAINS[model.convention]
    slot = _column_slots(layout.size, columns)         # layout column -> its place in J, or -1
    chain_columns = _chain_columns(model)
    # base columns (motion -1): B · [Exp(r) | t] moves p by base_R t and (base_R r) x (p - base_t)
    base_R, base_t, base_cols = model.base[:3, :3], model.base[:3, 3], layout.base
    # the joint errors' columns are made from the theta columns (below): those are computed even
    # when not asked for, into a buffer of their own
    theta_cols = layout.joint_columns["theta"]
    errors_wanted = np.flatnonzero(slot[errors] >= 0) if phi is not None else np.zeros(0, dtype=np.intp)
    unasked = [int(c) for c in theta_cols if slot[c] < 0] if errors_wanted.size else []
    chain_columns = [col for col in chain_columns if slot[col[0]] >= 0 or col[0] in unasked]
    # in chain order: consecutive rotations with no translation between share their origin, and
    # so p - origin (alpha_i, beta_i and theta_i+1 turn about the same point)
    chain_columns.sort(key=lambda col: col[1])
    # the walk stores what these columns read: their motions' axes, their rotations' origins
    stored = (frozenset(motion for _, motion, _ in chain_columns if motion >= 0),
              frozenset(motion for _, motion, kind in chain_columns if motion >= 0 and kind == "R"))
    kinds = [kind for _ in range(model.n_joints) for _, kind, _ in chain]
    origin_of = {-1: -1, **{m: sum(k == "T" for k in kinds[:m]) for m in range(len(kinds))}}
    n_out = int((slot >= 0).sum())
    Jt = _jacobian_buffer((n_out, n_row, 3), {int(slot[c]) for c, _, _ in chain_columns if slot[c] >= 0})
    extra = np.empty((len(unasked), n_row, 3))         # the rest of Jt starts at zero
    dest = {c: Jt[slot[c]] if slot[c] >= 0 else extra[unasked.index(c)] for c, _, _ in chain_columns}
    block = min(BLOCK, max(n_pose, 1))
    grid = np.empty((block, n_smr, 3))                 # a column on the block's grid (off-grid readings)
    # component-major scratch, (3, K, B): the cross products run over the poses, the innermost axis
    p_c, d_c, w_c = np.empty((3, n_smr, block)), np.empty((3, n_smr, block)), np.empty((2, n_smr, block))
    if not on_grid:
        order = np.argsort(pose_of_row, kind="stable")     # the readings, block by block
        bounds = np.searchsorted(pose_of_row[order], np.arange(0, n_pose + block, block))
    trig = _readings_trig(q)        # every block walk reads it (with joint errors: the terms' frames walk)
    for b0 in range(0, n_pose, block):
        # the chain is walked a block at a time too: its frames are used here and dropped, so
        # they never leave the cache (whole-batch frames are ~1 kB per pose)
        b = slice(b0, min(b0 + block, n_pose))
        size = b.stop - b0
        f = _frames(model, q[b], None if approach is None else approach[b], True, False, by_component=True,
                    trig=(trig[0][:, b], trig[1][:, b]), stored=stored)
        flange_R[b] = f.flange_R
        if phi is not None:
            phi[b] = f.error_design
        # (B, K, 3); R s_k for every pose as one matrix product, the rotations' rows stacked:
        # one BLAS call (a stacked product of 3 x 3 matrices, numpy's own loop, took 4x as long)
        Rs = (f.flange_R.reshape(-1, 3) @ model.smrs.T).reshape(size, 3, n_smr)
        p_grid = f.flange_t[:, None, :] + Rs.transpose(0, 2, 1)
        axes = f.motion_axes.reshape(-1, 3, size)       # (motion, component, pose)
        origins = f.motion_origins.reshape(-1, 3, size)
        if on_grid:
            rows: slice | np.ndarray = slice(b0 * n_smr, b.stop * n_smr)
            p[rows] = p_grid.reshape(-1, 3)
        else:
            rows = order[bounds[b0 // block]:bounds[b0 // block + 1]]
            local = cell[rows] - b0 * n_smr
            p[rows] = p_grid.reshape(-1, 3)[local]
        pc, d, w = p_c[..., :size], d_c[..., :size], w_c[..., :size]
        pc[...] = p_grid.transpose(2, 1, 0)
        spread = _spread(size, n_smr)
        d_origin = None                                 # whose p - origin ``d`` holds
        for c, motion, kind in chain_columns:
            out = dest[c][rows].reshape(size, n_smr, 3) if on_grid else grid[:size]
            if kind == "T":                                                          # d p / d length
                source = axes[motion] if motion >= 0 else np.repeat(base_R[:, c - base_cols.start], size)
                np.take(source.reshape(-1), spread, out=out.reshape(-1), mode="clip")
            else:                                  # d p / d angle = axis x (p - origin), per component
                if motion >= 0:
                    a, o = axes[motion][:, None, :], origins[motion][:, None, :]
                else:                              # d p / d base rotation r: axis base_R e_r, at base_t
                    a, o = base_R[:, c - base_cols.start - 3, None, None], base_t[:, None, None]
                if origin_of[motion] != d_origin:
                    np.subtract(pc, o, out=d)
                    d_origin = origin_of[motion]
                by_x = out.transpose(2, 1, 0)      # (3, K, B) view of the column
                for x, (y, z) in enumerate(((1, 2), (2, 0), (0, 1))):
                    np.multiply(a[y], d[z], out=w[0])
                    np.multiply(a[z], d[y], out=w[1])
                    np.subtract(w[0], w[1], out=by_x[x])
            if not on_grid:
                dest[c][rows] = out.reshape(-1, 3)[local]
        del f, axes, origins                # before the next block's walk: one block's frames at a time
    for k, block in enumerate(layout.smr_blocks):                                 # d p / d s_k
        axes_k = [a for a in range(3) if slot[block.start + a] >= 0]     # s_k's coordinates asked for
        if not axes_k:
            continue
        # SMR k's readings: on the grid every n_smr-th row, one per pose, in order
        rows_k = slice(k, None, n_smr) if on_grid else smr == k
        R_k = flange_R if on_grid else flange_R[pose_of_row[rows_k]]
        for a in axes_k:
            Jt[slot[block.start + a], rows_k, :] = R_k[:, :, a]
    if phi is not None and errors_wanted.size:
        # dq_i = Phi_i(q) c: d p / d c = (d p / d q_i) Phi_i, and d p / d q_i is joint i's theta column
        theta = np.stack([dest[int(c)] for c in theta_cols])
        Jt[_as_slice(slot[errors][errors_wanted])] = np.einsum(
            "imx,mic->cmx", theta, phi[pose_of_row][:, :, _as_slice(errors_wanted)])
    return p, Jt.transpose(1, 2, 0)


@lru_cache(maxsize=8)
def _spread(size: int, n_smr: int) -> np.ndarray:
    """Where element (pose, SMR, x) of a translation column is in its axis (3, size): a gather
    with long loops (a broadcast copy runs numpy's loops three elements long). Kept: every
    Jacobian of a fit gathers with the same (half a millisecond each at 10^4 poses)."""
    index = (np.arange(3)[None, None, :] * size + np.arange(size)[:, None, None]
             + np.zeros((1, n_smr, 1), dtype=np.intp)).ravel()
    index.flags.writeable = False
    return index


def _chain_columns(model: RobotModel) -> list[tuple[int, int, str]]:
    """(layout column, motion, kind) of every column a joint's or the base's motion moves the
    points by: motion joint * steps + step of the convention's chain (-1 for the base), kind
    "R" (an angle) or "T" (a length). The one map from the layout to the chain's motions, for
    both Jacobians (``identification_jacobian``, ``grid_jacobian``)."""
    layout, chain = model.layout, CHAINS[model.convention]
    columns = [(int(c), int(motion), kind) for m, (key, kind, _) in enumerate(chain)
               for c, motion in zip(layout.joint_columns[key], layout.joint_rows[key] * len(chain) + m)]
    base = layout.base
    return columns + [(c, -1, "T" if c < layout.base_rotation.start else "R") for c in range(base.start, base.stop)]


def _column_slots(size: int, columns: np.ndarray | None) -> np.ndarray:
    """(size,) where each layout column goes in a Jacobian of ``columns`` (None: all, in layout
    order), -1 where it is left out."""
    if columns is None:
        return np.arange(size)
    columns = np.asarray(columns)
    if columns.ndim != 1 or (columns.size and (columns.dtype.kind not in "iu" or columns.min() < 0
                                                 or columns.max() >= size)):
        raise ValueError(f"columns must be layout indices 0..{size - 1}")
    slot = np.full(size, -1)
    slot[columns] = np.arange(columns.size)
    if (slot >= 0).sum() != columns.size:
        raise ValueError("columns must be distinct")
    return slot


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as a slice when it is a run of consecutive integers (a view, not a gather)."""
    if index.size and (np.diff(index) == 1).all():
        return slice(int(index[0]), int(index[-1]) + 1)
    return index


def smr_view_angles(model: RobotModel, q: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Angle (N, k) rad between each SMR's normal (``normals`` (k, 3), flange frame) and the line
    from the SMR to the tracker, which sits at the tracker-frame origin. An SMR can be measured
    only while this is within its acceptance angle."""
    f = chain_frames(model, q)
    p = f.flange_t[:, None, :] + np.einsum("nij,kj->nki", f.flange_R, model.smrs)
    n = np.einsum("nij,kj->nki", f.flange_R, normals / np.linalg.norm(normals, axis=1, keepdims=True))
    to_tracker = -p / np.linalg.norm(p, axis=2, keepdims=True)
    return np.arccos(np.clip(np.sum(n * to_tracker, axis=2), -1.0, 1.0))


def grid_jacobian(model: RobotModel, q: np.ndarray, target: np.ndarray,
                  columns: np.ndarray | None = None, products: bool = True) -> "GridJacobian":
    """Residuals r (N K 3,) of every SMR at every pose against ``target`` (N, K, 3), in the
    (pose, SMR) grid order of ``identification_jacobian``, with the normal equations J^T J and
    J^T r of that Jacobian's ``columns`` (None: all, in layout order) and products J E
    (``GridJacobian``; ``products=False``: without them, what LM's trials need), J (N K 3 x P)
    never formed.

    A pose moves its K points as one rigid body. With c the SMRs' centroid and d_k = p_k - c, a
    chain column is dp_k = v + w x d_k (a rotation about axis a at o: v = a x (c - o), w = a; a
    translation: v = a, w = 0), and as sum_k d_k = 0, a pose adds K v v'^T + (L^T R^T w)(L^T R^T w')^T
    to J^T J: L L^T = sum_k (|s_k - s|^2 I - (s_k - s)(s_k - s)^T) is the SMRs' inertia about their
    centroid s on the flange, R the flange rotation. So the Gram is two products over 3 rows a
    pose, each column laid along the poses (every operation contiguous over the poses, where
    the Jacobian writes its columns three values apart), the second over the rotations only. An
    SMR offset s_k moves p_k by R s_k: its blocks are sums over the poses (sum R^T v +
    (sum R^T w) x (s_k - s) against a chain column, sum R^T R against itself), and J^T r comes
    from each pose's sum_k r_k and sum_k d_k x r_k. Equal to J^T J and J^T r to rounding
    (tested). Joint-error models (their columns mix the theta columns per pose) are not covered:
    ValueError."""
    if model.joint_errors:
        raise ValueError("grid_jacobian: joint-error models are not covered")
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n_pose, n_smr = q.shape[0], model.n_smrs
    if target.shape != (n_pose, n_smr, 3):
        raise ValueError(f"target must be ({n_pose}, {n_smr}, 3), got {target.shape}")
    layout = model.layout
    slot = _column_slots(layout.size, columns)
    n_out = int((slot >= 0).sum())
    smr_cols = [(k, a, int(slot[blk.start + a])) for k, blk in enumerate(layout.smr_blocks)
                for a in range(3) if slot[blk.start + a] >= 0]
    base_R, base_t, base_cols = model.base[:3, :3], model.base[:3, 3], layout.base
    asked = [col for col in _chain_columns(model) if slot[col[0]] >= 0]
    # rotations first (w rows), then translations; the chain's motions before the base's
    rot = [col for col in asked if col[2] == "R"]
    tra = [col for col in asked if col[2] == "T"]
    kin = [int(slot[c]) for c, _, _ in rot + tra]              # their places in the output
    n_rot, n_kin = len(rot), len(rot) + len(tra)
    rot_m = np.array([m for _, m, _ in rot if m >= 0], dtype=np.intp)     # chain motions, then base
    tra_m = np.array([m for _, m, _ in tra if m >= 0], dtype=np.intp)
    rot_base = [c - base_cols.start - 3 for c, m, _ in rot if m < 0]
    tra_base = [c - base_cols.start for c, m, _ in tra if m < 0]
    stored = (frozenset(int(m) for m in np.concatenate([rot_m, tra_m])), frozenset(int(m) for m in rot_m))
    # the SMRs about their centroid on the flange: inertia Q diag(lam) Q^T, L = Q sqrt(lam)
    s_bar = model.smrs.mean(axis=0)
    dev = model.smrs - s_bar
    lam, Q = np.linalg.eigh((dev * dev).sum() * np.eye(3) - dev.T @ dev)
    flange_terms = np.hstack([model.smrs.T, s_bar[:, None], Q * np.sqrt(np.maximum(lam, 0.0))])   # (3, K + 4)
    # v and w per column along the poses, and R's rows by component (Rt[x, n, a] = R_n[x, a]), kept
    # whole for the products J E only; the normal equations are summed block by block, each
    # block's v, w and L^T R^T w written into memory that stays in cache (kept whole, at 10^5
    # poses their fresh pages cost as much as the rest)
    V = np.empty((n_kin, 3, n_pose)) if products else None
    W = np.empty((n_rot, 3, n_pose)) if products else None
    Rt = np.empty((3, n_pose, 3)) if products else None
    A, A_ew, g = np.zeros((n_kin, n_kin)), np.zeros((n_rot, n_rot)), np.zeros(n_kin)
    SV, SW, RtR = np.zeros((n_kin, 3)), np.zeros((n_rot, 3)), np.zeros((3, 3))
    Rr = np.zeros((n_smr, 3))                   # sum R^T r_k
    r_grid = np.empty((n_pose, n_smr, 3))
    r_c = np.empty((3, n_smr, n_pose))          # the same, component-major
    r_bar, moment = np.empty((3, n_pose)), np.empty((3, n_pose))
    target_c = target.transpose(2, 1, 0)        # (3, K, N)
    n_jr, n_jt = rot_m.size, tra_m.size
    block = min(BLOCK, max(n_pose, 1))
    D_buf, work_buf = np.empty((n_rot, 3, block)), np.empty((n_rot, block))     # c - o; scratch
    V_buf, W_buf, EW_buf = np.empty((n_kin, 3, block)), np.empty((n_rot, 3, block)), np.empty((n_rot, 3, block))
    trig = _readings_trig(q)
    for b0 in range(0, n_pose, block):
        b = slice(b0, min(b0 + block, n_pose))
        size = b.stop - b0
        f = _frames(model, q[b], None, True, False, by_component=True, trig=(trig[0][:, b], trig[1][:, b]),
                    stored=stored)
        R, t = f.flange_R, f.flange_t.T                              # (B, 3, 3), (3, B)
        Rm = np.ascontiguousarray(R.transpose(1, 0, 2)).reshape(-1, 3)   # (3 B, 3)
        if Rt is not None:
            Rt[:, b] = Rm.reshape(3, size, 3)
        # R s_k, R s, R L for every pose as one BLAS product over the stacked rotation rows
        M = np.ascontiguousarray((R.reshape(-1, 3) @ flange_terms).reshape(size, 3, n_smr + 4).transpose(1, 2, 0))  # [x, j, n]
        pc = M[:, :n_smr] + t[:, None, :]                           # (3, K, B)
        centre = M[:, n_smr] + t                                    # (3, B)
        E = M[:, n_smr + 1:]                                        # E[x, i, n] = (R L)[x, i]
        rc = r_c[:, :, b]
        np.subtract(pc, target_c[:, :, b], out=rc)
        r_grid[b] = rc.transpose(2, 1, 0)
        r_bar[:, b] = rc.sum(axis=1)
        dc = pc - centre[:, None, :]
        for x, (y, z) in enumerate(((1, 2), (2, 0), (0, 1))):       # sum_k d_k x r_k
            np.multiply(dc[y], rc[z], out=pc[x])
            pc[x] -= dc[z] * rc[y]
        np.add.reduce(pc, axis=1, out=moment[:, b])
        axes = f.motion_axes.reshape(-1, 3, size)
        origins = f.motion_origins.reshape(-1, 3, size)
        if size == block:
            Vb, Wb, EWb, D, work = V_buf, W_buf, EW_buf, D_buf, work_buf
        else:                                   # the last block: contiguous buffers of its size
            Vb, Wb, EWb = np.empty((n_kin, 3, size)), np.empty((n_rot, 3, size)), np.empty((n_rot, 3, size))
            D, work = D_buf[..., :size], work_buf[:, :size]
        for j, m in enumerate(rot_m):                               # column by column: no gather's copy
            Wb[j] = axes[m]
            np.subtract(centre, origins[m], out=D[j])
        Wb[n_jr:] = base_R.T[rot_base][:, :, None]
        D[n_jr:] = (centre - base_t[:, None])[None]
        for x, (y, z) in enumerate(((1, 2), (2, 0), (0, 1))):       # v = a x (c - o)
            np.multiply(Wb[:, y], D[:, z], out=Vb[:n_rot, x])
            np.multiply(Wb[:, z], D[:, y], out=work)
            Vb[:n_rot, x] -= work
        for j, m in enumerate(tra_m):
            Vb[n_rot + j] = axes[m]
        Vb[n_rot + n_jt:] = base_R.T[tra_base][:, :, None]
        for i in range(3):                                           # (R L)_i . w
            ew = EWb[:, i]
            np.multiply(Wb[:, 0], E[0, i], out=ew)
            np.multiply(Wb[:, 1], E[1, i], out=work)
            ew += work
            np.multiply(Wb[:, 2], E[2, i], out=work)
            ew += work
        Vm, Wm, EWm = Vb.reshape(n_kin, -1), Wb.reshape(n_rot, -1), EWb.reshape(n_rot, -1)
        A += Vm @ Vm.T
        A_ew += EWm @ EWm.T
        g += Vm @ r_bar[:, b].reshape(-1)
        g[:n_rot] += Wm @ moment[:, b].reshape(-1)
        if smr_cols:
            RtR += Rm.T @ Rm                                          # sum R^T R
            SV += Vm @ Rm                                             # (n_kin, 3): sum R^T v
            SW += Wm @ Rm                                             # (n_rot, 3): sum R^T w
            for k in range(n_smr):
                Rr[k] += Rm.T @ r_c[:, k, b].reshape(-1)
        if V is not None and W is not None:
            V[:, :, b], W[:, :, b] = Vb, Wb
        del f, axes, origins
    JtJ, Jtr = np.zeros((n_out, n_out)), np.zeros(n_out)
    A *= n_smr
    A[:n_rot, :n_rot] += A_ew
    JtJ[np.ix_(kin, kin)] = A
    Jtr[kin] = g
    if smr_cols:
        for k in {k for k, _, _ in smr_cols}:
            block = SV.copy()
            for x, (y, z) in enumerate(((1, 2), (2, 0), (0, 1))):   # + (sum R^T w) x d_k
                block[:n_rot, x] += SW[:, y] * dev[k, z] - SW[:, z] * dev[k, y]
            for k2, a, out in smr_cols:
                if k2 == k:
                    JtJ[kin, out] = JtJ[out, kin] = block[:, a]
                    Jtr[out] = Rr[k, a]
                    for k3, a3, out3 in smr_cols:
                        if k3 == k:
                            JtJ[out, out3] = RtR[a, a3]
    return GridJacobian(r_grid.reshape(-1), JtJ, Jtr, (r_grid.size, n_out), kin, n_rot, V, W, Rt, dev, smr_cols)


@dataclass(frozen=True)
class GridJacobian:
    """``grid_jacobian``'s: the residuals, J^T J (``gram``) and J^T r (``gradient``) of the
    (rows, P) Jacobian ``shape`` never formed, and what its products J E take: each chain
    column's v and w per pose (``V``, ``W``, rotations first), the flange rotations, the SMRs
    about their centroid on the flange, and the SMR coordinates' places."""

    residuals: np.ndarray
    gram: np.ndarray
    gradient: np.ndarray
    shape: tuple[int, int]
    kin: list[int]
    n_rot: int
    V: np.ndarray | None = field(repr=False)       # None: made without products
    W: np.ndarray | None = field(repr=False)
    Rt: np.ndarray | None = field(repr=False)
    dev: np.ndarray = field(repr=False)
    smr_cols: list[tuple[int, int, int]] = field(repr=False)

    def product_norms(self, E: np.ndarray) -> np.ndarray:
        """The column norms (h,) of J E for E (P, h): each reading's v_E + w_E x d_k + R sigma_k,
        the columns' combination formed per pose before any square (so an exact dependence comes
        out at rounding, ~1e-16, as from J itself)."""
        if self.V is None or self.W is None or self.Rt is None:
            raise ValueError("grid_jacobian(products=False) keeps no products")
        h, n_pose = E.shape[1], self.V.shape[2]
        n_smr = self.dev.shape[0]
        Rm = self.Rt.reshape(-1, 3)
        vE = (E[self.kin].T @ self.V.reshape(len(self.kin), -1)).reshape(h, 3, n_pose)
        wE = (E[self.kin[:self.n_rot]].T @ self.W.reshape(self.n_rot, -1)).reshape(h, 3, n_pose)
        d_all = (Rm @ self.dev.T).T.reshape(n_smr, 3, n_pose)           # R d_k
        squares = np.zeros(h)
        moved, work = np.empty((h, 3, n_pose)), np.empty((h, n_pose))
        for k in range(n_smr):
            d = d_all[k]
            sigma = np.zeros((h, 3))
            for k2, a, place in self.smr_cols:
                if k2 == k:
                    sigma[:, a] = E[place]
            np.matmul(sigma, Rm.T, out=moved.reshape(h, -1))          # R sigma_k
            moved += vE
            for x, (y, z) in enumerate(((1, 2), (2, 0), (0, 1))):
                np.multiply(wE[:, y], d[z], out=work)
                moved[:, x] += work
                np.multiply(wE[:, z], d[y], out=work)
                moved[:, x] -= work
            flat = moved.reshape(h, -1)
            squares += np.einsum("ij,ij->i", flat, flat)
        return np.sqrt(squares)

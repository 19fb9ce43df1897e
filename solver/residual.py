"""The smooth residual part of a model: what the physical parts leave, as a function of the joints.

A Gaussian process over the joint angles (rad) predicts a 3-D translation of the tool, in the
robot base frame, mm: the error the physical model (geometric, compliance, ...) still makes at a
configuration. Why these choices:

- A translation of the tool, the same for every SMR of a pose, not a flange twist: one SMR (the
  UR5 data set, most cells) cannot observe a rotation, and a translation added to the flange
  frame leaves the flange rotation, the SMR triangle and the orientation metrics as the physical
  model has them. It is trained on each pose's mean residual over its SMRs.
- In the robot base frame, so a calibration's residual does not depend on where the tracker
  stood: ``predict`` rotates it into the tracker frame with the calibrated base.
- A Gaussian process rather than kernel ridge: the same predictor, but the marginal likelihood
  finds the kernel's hyperparameters without a search over a grid, and its predictive standard
  deviation is the uncertainty ``predict`` reports. One anisotropic (ARD) RBF kernel, one length
  scale per joint (a joint the error does not depend on gets a long one), shared by the three
  axes, plus white noise (the tracker and the arm's repeatability).
- Hyperparameters fast (``find_hyperparameters``): scikit-learn's marginal-likelihood objective
  (analytic gradients, L-BFGS-B, no restarts), written here with the length-scale gradient as
  matrix products (~3x faster than scikit-learn's (P, P, n) tensor: ``--model auto`` makes one
  such fit per fold and physical part), on a seeded random subset of at most ``HYPER_SUBSET``
  poses: O(n^3) per step, so 400 poses cost ~0.5-1 s where 1,000 took ~20 s, and on the UR5 data
  the length scales found are the full set's within a few percent. The final
  model conditions on every pose with them fixed (one Cholesky factorisation).
- At most ``MAX_TRAINING_POSES`` training poses: the final model conditions on a seeded random
  subset beyond that. Its cost is O(P^3) to load and O(P) per predicted configuration, so the
  cap bounds what a calibration file can make ``predict`` and ``compensate`` spend (16,000 poses
  took 48 s and 6 GB); 1,000 is ten times a campaign and 2.5 times the hyperparameter subset,
  and reading its file (pure-Python YAML, ~150 KB) stays at seconds.
  Predictions are made in blocks of ``PREDICT_BLOCK`` configurations, so memory does not grow
  with the number of configurations asked for.
- Every hyperparameter is bounded by what the fit can return (``HYPER_BOUNDS``): a calibration
  file is read back under the same bounds (``solver.calibfile``), so no file can hold a length
  scale of 1e-300 or an amplitude of 1e308 that the fit would never give.
- Prediction, its standard deviation and its Jacobian (which compensation's IK needs) are
  computed here with numpy from the stored hyperparameters, training inputs and targets:
  scikit-learn has no predictive gradient, and a calibration file holds everything needed to
  predict (``solver.calibfile``'s ``residual`` block). The weights K^-1 y are not stored: they are
  derived from the rest at load time (one factorisation), and a targets list in mm can be read.

Joint angles are used as they are (not wrapped): a joint beyond +-180 deg is another input, as the
data set a residual was trained on saw it.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from solver.kinematics import point_positions
from solver.measurements import Measurements
from solver.model import RobotModel

KERNEL = "rbf-ard"                 # k(q, q') = s^2 exp(-1/2 sum_j ((q_j - q'_j) / l_j)^2)
HYPER_SUBSET = 400                 # poses the hyperparameters are fitted on (see the docstring)
HYPER_SEED = 0                     # the subset is random but reproducible
HYPER_FTOL = 2.220446049250313e-09  # L-BFGS-B's default, every fit's

LENGTH_BOUNDS_RAD = (1e-2, 1e2)    # 0.6 deg .. far beyond a joint's travel (irrelevant joint)
START_LENGTHS_RAD = (0.1, 0.3, 1.0, 3.0)   # a cold fit starts from the best of these (``cold_start``)
NOISE_BOUNDS_MM2 = (1e-8, 1.0)
AMPLITUDE_BOUNDS_MM2 = (1e-8, 1e2)
# A "signal" whose length scales are so short that most training poses correlate with no other
# (median over poses of the largest kernel correlation with another pose below this) is white:
# on the training poses it is indistinguishable from noise, the likelihood cannot tell the two
# apart, and taken as signal it would interpolate the readings (calibrated RMSE ~0) while
# predicting nothing anywhere else. It is counted as noise. A smooth error measured 0.95 on the
# UR5 grid, white noise on 130 random poses 0.08.
WHITE_BELOW = 0.5
MAX_TRAINING_POSES = 1000          # poses the final model conditions on (see the docstring)
PREDICT_BLOCK = 4096               # configurations per block of a prediction: (block, P) kernel
# (low, high) of each hyperparameter as the fit can return it, in the file's units' base (rad,
# mm^2): the noise can also take the amplitude of a signal found white (``find_hyperparameters``)
HYPER_BOUNDS: dict[str, tuple[float, float]] = {
    "amplitude_mm2": AMPLITUDE_BOUNDS_MM2,
    "noise_mm2": (NOISE_BOUNDS_MM2[0], NOISE_BOUNDS_MM2[1] + AMPLITUDE_BOUNDS_MM2[1]),
    "length_scales_rad": LENGTH_BOUNDS_RAD,
}
BOUND_SLACK = 1e-6                 # relative: the optimiser's exp(log(bound)) and deg <-> rad
# training inputs and targets a physical residual can have: a joint within ten turns, an error
# within 10 m (readings are bounded far below; see solver.measurements)
MAX_INPUT_RAD = 20 * np.pi
MAX_TARGET_MM = 1e4


def outside_bounds(name: str, value: float) -> str | None:
    """Why ``value`` of hyperparameter ``name`` (a key of ``HYPER_BOUNDS``) is not one the fit can
    return, or None when it is."""
    lo, hi = HYPER_BOUNDS[name]
    if lo * (1 - BOUND_SLACK) <= value <= hi * (1 + BOUND_SLACK):
        return None
    return f"{value:g} is outside the fit's bounds [{lo:g}, {hi:g}]"


@dataclass(frozen=True)
class Hyperparameters:
    """The kernel's hyperparameters: signal variance, one length scale per joint, noise variance."""

    amplitude_mm2: float
    length_scales_rad: np.ndarray      # (n,)
    noise_mm2: float

    @property
    def count(self) -> int:
        return int(self.length_scales_rad.size) + 2


@dataclass(frozen=True, eq=False)
class ResidualModel:
    """A fitted residual: hyperparameters and the poses it conditions on (base-frame targets)."""

    hyper: Hyperparameters
    inputs_rad: np.ndarray             # (P, n) joint angles of the training poses
    targets_mm: np.ndarray             # (P, 3) the physical model's residual there, base frame
    kernel: str = KERNEL

    @property
    def n_joints(self) -> int:
        return int(self.inputs_rad.shape[1])

    def _k(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Kernel matrix (len(a), len(b)) without noise."""
        return self.hyper.amplitude_mm2 * unit_kernel(a, b, self.hyper.length_scales_rad)

    @cached_property
    def _factor(self) -> tuple[np.ndarray, bool]:
        return self._factor_of(unit_kernel(self.inputs_rad, self.inputs_rad, self.hyper.length_scales_rad))

    def _factor_of(self, unit: np.ndarray) -> tuple[np.ndarray, bool]:
        from scipy.linalg import cho_factor    # scipy in the functions: solver.blas says why
        K = self.hyper.amplitude_mm2 * unit
        K[np.diag_indices_from(K)] += self.hyper.noise_mm2
        return cho_factor(K.T, lower=True, overwrite_a=True)    # symmetric: its transpose is Fortran-ordered, no copy

    def factored_with(self, unit: np.ndarray) -> "ResidualModel":
        """This model, its kernel matrix factored from ``unit``, ``unit_kernel`` of its inputs at its
        length scales (the same result, bit for bit): residuals of one fold share inputs and length
        scales (``solver.selection``), so their unit kernel is built once."""
        self.__dict__["_factor"] = self._factor_of(unit)
        return self

    def check(self) -> None:
        """Factor the kernel matrix now (what loading needs anyway): ``ValueError`` with the reason
        when it cannot be (not positive definite, or not finite)."""
        try:
            factor = self._factor[0]
            weights = self.weights
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"the kernel matrix of the training poses cannot be factored ({exc})") from None
        if not (np.isfinite(factor).all() and np.isfinite(weights).all()):
            raise ValueError("the kernel matrix of the training poses is numerically singular")

    def _blocks(self, q: np.ndarray) -> list[np.ndarray]:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        return [q[i:i + PREDICT_BLOCK] for i in range(0, max(q.shape[0], 1), PREDICT_BLOCK)]

    @cached_property
    def weights(self) -> np.ndarray:
        """(P, 3) K^-1 y: the prediction is k(q, inputs) @ weights."""
        from scipy.linalg import cho_solve
        return cho_solve(self._factor, self.targets_mm)

    @cached_property
    def effective_parameters(self) -> float:
        """Degrees of freedom the residual uses, trace of its smoother K_f (K_f + s_n^2 I)^-1 =
        P - s_n^2 tr((K_f + s_n^2 I)^-1): 0 when it predicts nothing, P when it interpolates."""
        from scipy.linalg import lapack
        L = self._factor[0]
        inverse, info = lapack.dpotri(L, lower=1)       # K^-1 from its factor; only the diagonal counts
        if info != 0:
            raise np.linalg.LinAlgError("the kernel matrix's factor is singular")
        return float(L.shape[0] - self.hyper.noise_mm2 * np.trace(inverse))

    def mean(self, q: np.ndarray) -> np.ndarray:
        """Mean correction (N, 3) mm, base frame, at joints ``q`` (N, n) rad."""
        return np.concatenate([self._k(b, self.inputs_rad) @ self.weights for b in self._blocks(q)])

    def predict(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean correction (N, 3) mm, base frame, and its 1-sigma per axis (N,) mm at joints ``q``
        (N, n) rad: the uncertainty of the correction itself, without the noise of a reading."""
        from scipy.linalg import solve_triangular
        means, stds = [], []
        for q_block in self._blocks(q):
            ks = self._k(q_block, self.inputs_rad)
            means.append(ks @ self.weights)
            v = solve_triangular(self._factor[0], ks.T, lower=True)
            stds.append(np.sqrt(np.maximum(self.hyper.amplitude_mm2 - (v * v).sum(axis=0), 0.0)))
        return np.concatenate(means), np.concatenate(stds)

    def reading_std(self, q: np.ndarray) -> np.ndarray:
        """(N,) 1-sigma per axis of a new reading's error about the prediction: the correction's
        uncertainty and the noise the kernel found, what held-out residuals should scatter by."""
        return np.sqrt(self.predict(q)[1] ** 2 + self.hyper.noise_mm2)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """d mean / d q (N, 3, n) mm/rad at ``q`` (N, n) rad, analytic: d k(q, q_i) / d q_j =
        -k(q, q_i) (q_j - q_ij) / l_j^2."""
        inv_l2 = 1.0 / self.hyper.length_scales_rad ** 2
        n = self.n_joints
        out = []
        for q_block in self._blocks(q):
            ks = self._k(q_block, self.inputs_rad)                            # (N, P)
            # sum_p k[n,p] w[p,c] (X[p,j] - q[n,j]) / l_j^2, as two matrix products (BLAS) rather
            # than an (N, P, 3) intermediate: 10x faster at a thousand training poses
            term = (ks @ self._weighted_inputs).reshape(-1, 3, n) - (ks @ self.weights)[:, :, None] * q_block[:, None, :]
            out.append(term * inv_l2[None, None, :])
        return np.concatenate(out)

    @cached_property
    def _weighted_inputs(self) -> np.ndarray:
        """(P, 3 n): w[p, c] X[p, j], flattened c-major, for ``jacobian``."""
        return (self.weights[:, :, None] * self.inputs_rad[:, None, :]).reshape(self.inputs_rad.shape[0], -1)


def pose_residuals(model: RobotModel, data: Measurements,
                   points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per pose: joints (P, n) rad and the mean over its SMRs of measured - ``model`` (P, 3) mm,
    rotated into the robot base frame (the residual's training data). ``points``: ``model``'s
    point positions of ``data``'s readings, where the caller has them (a compliance model's
    cost tens of milliseconds at 800 poses)."""
    q, rows = data.joints_by_pose()
    if points is None:
        points = point_positions(model, data.q, data.smr, data.approach)
    err = (data.xyz - points) @ model.base[:3, :3]
    total = np.zeros((q.shape[0], 3))
    np.add.at(total, rows, err)
    return q, total / np.bincount(rows, minlength=q.shape[0])[:, None]


def find_hyperparameters(q: np.ndarray, residual_mm: np.ndarray, subset: int = HYPER_SUBSET,
                         seed: int = HYPER_SEED, start: Hyperparameters | None = None) -> Hyperparameters:
    """Maximum marginal likelihood hyperparameters for ``residual_mm`` (P, 3) at ``q`` (P, n), on a
    seeded random subset of at most ``subset`` poses (see the module docstring for why). The
    optimiser starts from ``start`` (clipped into the bounds) when given, e.g. a fit on the same
    poses of a similar residual, else from ``cold_start``'s."""
    q_all = q = np.asarray(q, dtype=float)
    rows = subset_rows(q.shape[0], subset, seed)
    q, residual_mm = q[rows], residual_mm[rows]
    var = float(np.mean(residual_mm ** 2)) or 1e-6
    y = np.asarray(residual_mm, dtype=float)
    work = _Work(q.shape[0])
    bounds = np.log([AMPLITUDE_BOUNDS_MM2, *[LENGTH_BOUNDS_RAD] * q.shape[1], NOISE_BOUNDS_MM2])
    # a start found white (amplitude at its floor) would hold the optimiser there: start afresh
    if start is not None and start.length_scales_rad.shape == (q.shape[1],) and start.amplitude_mm2 > 10 * AMPLITUDE_BOUNDS_MM2[0]:
        theta0 = np.log(np.concatenate([[np.clip(start.amplitude_mm2, *AMPLITUDE_BOUNDS_MM2)],
                                        np.clip(start.length_scales_rad, *LENGTH_BOUNDS_RAD),
                                        [np.clip(start.noise_mm2, *NOISE_BOUNDS_MM2)]]))
    else:
        theta0 = cold_start(q, y, var, work)
    from scipy.optimize import minimize
    out = minimize(_negative_log_likelihood, theta0, args=(q, y, work), method="L-BFGS-B", jac=True, bounds=bounds,
                   options={"ftol": HYPER_FTOL})
    theta = out.x
    # a hyperparameter at its bound (an irrelevant joint's length scale) is an answer here
    hyper = Hyperparameters(amplitude_mm2=float(np.exp(theta[0])), length_scales_rad=np.exp(theta[1:-1]),
                            noise_mm2=float(np.exp(theta[-1])))
    if neighbour_correlation(hyper, q_all) < WHITE_BELOW:
        hyper = Hyperparameters(amplitude_mm2=AMPLITUDE_BOUNDS_MM2[0], length_scales_rad=hyper.length_scales_rad,
                                noise_mm2=hyper.noise_mm2 + hyper.amplitude_mm2)
    return hyper


def unit_kernel(a: np.ndarray, b: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The unit-amplitude kernel (len(a), len(b)) between joint configurations ``a`` and ``b``
    with ``lengths`` (rad)."""
    x, y = a / lengths, b / lengths
    d2 = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * x @ y.T
    return np.exp(-0.5 * np.maximum(d2, 0.0))


def cold_start(q: np.ndarray, y: np.ndarray, var: float, work: "_Work | None" = None) -> np.ndarray:
    """The cold fit's start, log(amplitude, lengths, noise): half the residual's variance each and
    the one of ``START_LENGTHS_RAD`` (the same for every joint) with the best likelihood. The
    likelihood has several maxima (a white one, smooth ones with a joint's scale short or long),
    and where L-BFGS-B ends depends on the start: on the UR5 folds (4 subset seeds x 5 folds) a
    start at 1 rad ended 23-82 nats below the best maximum in 2 of 20 fits and 3 rad in 5, while
    0.1 and 0.3 rad reached it in all 20, 0.3 in the fewest evaluations (34 on average against 47
    from 1 rad); the screen picked 0.3 rad in all 20. Four evaluations choose it, so an arm whose
    errors vary on another scale is not held to UR5's. A screen is no guarantee (a restart from
    a second start would double the fit): on a simulated short-scale error it found a maximum
    339 nats better than unit lengths, and with another noise draw 231 nats worse."""
    n = q.shape[1]
    starts = [np.log(np.concatenate([[var / 2], np.full(n, length), [var / 2]])) for length in START_LENGTHS_RAD]
    # the screen compares values only: no gradient (the inverse and its products, half an evaluation)
    return min(starts, key=lambda theta: _negative_log_likelihood(theta, q, y, work, gradient=False)[0])


def subset_rows(n_poses: int, subset: int = HYPER_SUBSET, seed: int = HYPER_SEED) -> np.ndarray:
    """The rows of ``n_poses`` poses a hyperparameter fit uses: all of them, or a seeded random
    ``subset`` (the same rows for every residual of the same poses)."""
    if n_poses <= subset:
        return np.arange(n_poses)
    return np.random.default_rng(seed).choice(n_poses, subset, replace=False)


@dataclass(frozen=True, eq=False)
class LengthScaleBasis:
    """Given length scales on given poses, the eigendecomposition of the unit-amplitude kernel on
    a hyperparameter subset: with it the likelihood of any residual of those poses in the other
    two hyperparameters (amplitude, noise) costs O(P) per evaluation instead of a Cholesky
    factorisation, since s^2 K_1 + s_n^2 I = V diag(s^2 lambda + s_n^2) V^T.

    What ``--model auto``'s folds use (``solver.selection``): within a fold every residual
    candidate keeps the length scales of the fold's geometric residual (where in joint space the
    arm's unmodelled error varies; a physical part changes how much of it is left) and gets its
    own maximum-likelihood amplitude and noise, exactly, for the price of one decomposition per
    fold."""

    lengths: np.ndarray                # (n,) rad
    n_poses: int                       # poses the residuals given to ``fit`` have
    rows: np.ndarray                   # the subset's rows among them
    q: np.ndarray                      # (P, n) all the poses (the white rule looks at them)
    values: np.ndarray                 # (S,) eigenvalues of the unit kernel on the subset, >= 0
    vectors: np.ndarray                # (S, S) its eigenvectors

    @classmethod
    def of(cls, q: np.ndarray, lengths: np.ndarray, subset: int = HYPER_SUBSET,
           seed: int = HYPER_SEED) -> "LengthScaleBasis":
        q = np.asarray(q, dtype=float)
        rows = subset_rows(q.shape[0], subset, seed)
        values, vectors = np.linalg.eigh(unit_kernel(q[rows], q[rows], lengths))
        return cls(np.asarray(lengths, dtype=float), q.shape[0], rows, q, np.maximum(values, 0.0), vectors)

    @cached_property
    def neighbour_correlation(self) -> float:
        """``neighbour_correlation`` of these length scales on these poses (the white rule's test,
        the same for every residual of them)."""
        return neighbour_correlation(Hyperparameters(1.0, self.lengths, 0.0), self.q)

    def fit(self, residual_mm: np.ndarray, start: Hyperparameters | None = None) -> Hyperparameters:
        """Maximum-likelihood amplitude and noise for ``residual_mm`` (P, 3) of the basis's poses,
        with its length scales (the same objective as ``find_hyperparameters``, restricted), and
        the white rule."""
        y = np.asarray(residual_mm, dtype=float)
        if y.shape[0] != self.n_poses:
            raise ValueError(f"the basis is of {self.n_poses} poses, the residual has {y.shape[0]}")
        z2 = ((self.vectors.T @ y[self.rows]) ** 2).sum(axis=1)          # (S,) energy per eigenvector
        var = float(np.mean(y[self.rows] ** 2)) or 1e-6
        theta0 = np.log([var / 2, var / 2])
        if start is not None:
            theta0 = np.log([np.clip(start.amplitude_mm2, *AMPLITUDE_BOUNDS_MM2),
                             np.clip(start.noise_mm2, *NOISE_BOUNDS_MM2)])
        from scipy.optimize import minimize
        out = minimize(_scale_negative_log_likelihood, theta0, args=(self.values, z2, y.shape[1]),
                       method="L-BFGS-B", jac=True, bounds=np.log([AMPLITUDE_BOUNDS_MM2, NOISE_BOUNDS_MM2]),
                       options={"ftol": HYPER_FTOL})
        amplitude, noise = (float(v) for v in np.exp(out.x))
        if self.neighbour_correlation < WHITE_BELOW:
            amplitude, noise = AMPLITUDE_BOUNDS_MM2[0], noise + amplitude
        return Hyperparameters(amplitude_mm2=amplitude, length_scales_rad=self.lengths, noise_mm2=noise)


def _scale_negative_log_likelihood(theta: np.ndarray, values: np.ndarray, z2: np.ndarray,
                                   m: int) -> tuple[float, np.ndarray]:
    """``_negative_log_likelihood`` in log(amplitude, noise) alone, from the unit kernel's
    eigenvalues ``values`` and the residual's energy ``z2`` along each eigenvector (``m`` axes)."""
    s2, sn2 = np.exp(theta)
    d = s2 * values + sn2 + 1e-10
    inv = 1.0 / d
    nll = 0.5 * float(z2 @ inv) + 0.5 * m * float(np.log(d).sum()) + 0.5 * values.size * m * np.log(2 * np.pi)
    g = 0.5 * (m * inv - z2 * inv * inv)        # d nll / d d_i
    return nll, np.array([s2 * float(g @ values), sn2 * float(g.sum())])


class _Work:
    """The (n, n) buffers one hyperparameter fit's likelihood evaluations reuse, rather than
    fresh arrays (and their page faults) on every evaluation. One per fit, not shared between
    threads."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.kf = np.empty((n, n))          # the kernel without noise
        self.k = np.empty((n, n))           # K, factored in place into L, then K^-1's lower triangle


def _negative_log_likelihood(theta: np.ndarray, q: np.ndarray, y: np.ndarray,
                             work: _Work | None = None, gradient: bool = True) -> tuple[float, np.ndarray]:
    """-log marginal likelihood of ``y`` (P, 3) at ``q`` (P, n), the three axes independent with one
    kernel, and its gradient, in ``theta`` = log(amplitude, length scales, noise): scikit-learn's
    objective (its 1e-10 jitter included), with the length-scale gradient as matrix products
    instead of its (P, P, n) kernel-gradient tensor, ~3x faster at 400 poses; the folds of
    ``--model auto`` each make this fit (``solver.selection``). ``work``: the fit's buffers.

    The gradient is 1/2 sum_pq W_pq dK_pq with W = alpha alpha^T - m K^-1. The alpha alpha^T
    part is taken through products with the kernel (``kf @ alpha``: no (P, P) matrix), the
    K^-1 part from the lower triangle LAPACK's potri leaves (K^-1 = T + T^T - diag T, every
    dK symmetric), so no (P, P) matrix is built beside the kernel and its factor: the same
    objective to rounding, ~5 % less time in a fit at 400 poses (the factorisation, the inverse
    and the kernel's exponentials are the rest, ~5 ms an evaluation). ``gradient=False``: the
    value alone (the same bits), the gradient returned empty: no inverse, ~45 % of an evaluation
    (``cold_start``'s screen)."""
    from scipy.linalg import lapack
    n, m = y.shape
    if work is None or work.n != n:
        work = _Work(n)
    s2, inv_l, sn2 = np.exp(theta[0]), np.exp(-theta[1:-1]), np.exp(theta[-1])
    x = q * inv_l
    x2 = x * x
    sq = x2.sum(1)
    kf = work.kf
    np.matmul(x, x.T, out=kf)
    kf *= -2.0
    kf += sq[:, None]
    kf += sq[None, :]
    np.maximum(kf, 0.0, out=kf)
    kf *= -0.5
    np.exp(kf, out=kf)
    kf *= s2
    np.copyto(work.k, kf)
    work.k.flat[::n + 1] += sn2 + 1e-10
    # LAPACK directly: the Cholesky factor (the other triangle zeroed), then K^-1's lower triangle
    # from it (potri, half the work of solving against the identity). K is symmetric, so its
    # transpose is the Fortran-ordered matrix LAPACK factors in place
    L, info = lapack.dpotrf(work.k.T, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        return np.inf, np.zeros_like(theta)
    alpha = lapack.dpotrs(L, y, lower=1)[0]
    log_likelihood = (-0.5 * float((y * alpha).sum()) - m * float(np.log(np.diag(L)).sum())
                      - 0.5 * n * m * np.log(2 * np.pi))
    if not gradient:
        return -log_likelihood, np.empty(0)
    lower = lapack.dpotri(L, lower=1, overwrite_c=1)[0]      # T: K^-1 on and below the diagonal, 0 above
    trace = float(np.trace(lower))
    lower *= kf.T                               # T o kf (kf symmetric: its transpose has T's order)
    # alpha alpha^T o kf, through kf: its sum, row sums, and its product with x
    z = np.concatenate([alpha, (alpha[:, :, None] * x[:, None, :]).reshape(n, -1)], axis=1)
    kz = kf @ z
    ka = kz[:, :m]
    a_rows = (alpha * ka).sum(1)
    a_x = (alpha[:, :, None] * kz[:, m:].reshape(n, m, -1)).sum(1)
    t_rows = lower.sum(1) + lower.sum(0)         # row sums of T o kf + its transpose
    t_diag = np.diag(lower)
    grad = np.empty_like(theta)
    grad[0] = 0.5 * (a_rows.sum() - m * (t_rows.sum() - t_diag.sum()))
    # 0.5 sum_pq M_pq (x_pj - x_qj)^2 = sum_p x_pj^2 rowsum(M)_p - x_j^T M x_j, M symmetric; the
    # diagonal of T + T^T - diag T adds nothing to it
    grad[1:-1] = (a_rows @ x2 - (x * a_x).sum(0)) - m * (t_rows @ x2 - 2.0 * (x * (lower @ x)).sum(0))
    grad[-1] = 0.5 * sn2 * (float((alpha * alpha).sum()) - m * trace)
    return -log_likelihood, -grad


def neighbour_correlation(hyper: Hyperparameters, q: np.ndarray) -> float:
    """Median over the poses ``q`` (P, n) of the kernel's largest correlation with another pose:
    near 1 when the signal links neighbours (smooth), near 0 when it is white (``WHITE_BELOW``)."""
    if q.shape[0] < 2:
        return 0.0
    x = q / hyper.length_scales_rad
    d2 = (x * x).sum(1)[:, None] + (x * x).sum(1)[None, :] - 2.0 * x @ x.T
    np.fill_diagonal(d2, np.inf)
    return float(np.median(np.exp(-0.5 * np.maximum(d2.min(axis=1), 0.0))))


def fit_residual(model: RobotModel, data: Measurements, hyper: Hyperparameters | None = None,
                 residuals: tuple[np.ndarray, np.ndarray] | None = None) -> ResidualModel:
    """The residual of the physical ``model`` on ``data`` (its fit readings), with ``hyper`` or
    hyperparameters found on it; ``residuals``: ``pose_residuals(model, data)``, where the caller
    has them already."""
    q, r = pose_residuals(model, data) if residuals is None else residuals
    if hyper is None:
        hyper = find_hyperparameters(q, r)
    if q.shape[0] > MAX_TRAINING_POSES:
        rows = np.sort(np.random.default_rng(HYPER_SEED).choice(q.shape[0], MAX_TRAINING_POSES, replace=False))
        q, r = q[rows], r[rows]
    return ResidualModel(hyper=hyper, inputs_rad=q, targets_mm=r)


def corrected_positions(model: RobotModel, residual: ResidualModel | None, q: np.ndarray,
                        smr: np.ndarray, approach: np.ndarray | None = None,
                        points: np.ndarray | None = None) -> np.ndarray:
    """Point positions (N, 3) mm, tracker frame: the physical model (approached from
    ``approach``, for a backlash term) plus the residual's mean. ``points``: the physical
    model's positions of these readings, where the caller has them (``pose_residuals``)."""
    out = point_positions(model, q, smr, approach) if points is None else points
    if residual is None:
        return out
    return out + residual.mean(q) @ model.base[:3, :3].T


def corrected_readings(model: RobotModel, residual: ResidualModel, data: Measurements) -> Measurements:
    """``data`` with the residual's correction taken off the measured positions: every position
    error of ``model`` on the result is that of model + residual on ``data`` (the correction is
    one translation per pose, so the SMR triangle and orientation errors are unchanged), which
    lets ``solver.metrics.evaluate`` score the whole model."""
    shift = residual.mean(data.q) @ model.base[:3, :3].T
    return replace(data, xyz=data.xyz - shift)

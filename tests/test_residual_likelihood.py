"""The residual's hyperparameter objective (solver.residual) is scikit-learn's marginal likelihood,
value and gradient, with its length-scale gradient computed as matrix products: checked against
scikit-learn's own on random data, and the optimum against scikit-learn's fit."""
from __future__ import annotations

import warnings

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from solver.residual import (AMPLITUDE_BOUNDS_MM2, LENGTH_BOUNDS_RAD, NOISE_BOUNDS_MM2, START_LENGTHS_RAD, Hyperparameters,
                             LengthScaleBasis,
                             _negative_log_likelihood, _scale_negative_log_likelihood, cold_start,
                             find_hyperparameters, subset_rows)


def smooth_sample(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2, 2, (n, 6))
    y = 0.05 * np.stack([np.sin(2 * q[:, 0]), np.cos(q[:, 1] - q[:, 2]), np.sin(q[:, 3] + q[:, 4])], axis=1)
    return q, y + rng.normal(0, 0.01, y.shape)


def kernel(amplitude: float, lengths: np.ndarray, noise: float):
    return (ConstantKernel(amplitude, AMPLITUDE_BOUNDS_MM2) * RBF(lengths, LENGTH_BOUNDS_RAD)
            + WhiteKernel(noise, NOISE_BOUNDS_MM2))


def test_the_objective_and_its_gradient_are_scikit_learns() -> None:
    q, y = smooth_sample(120, 1)
    for amplitude, lengths, noise in ((1e-3, np.full(6, 0.7), 1e-4),
                                      (0.2, np.array([0.05, 0.3, 1.0, 5.0, 20.0, 90.0]), 1e-6)):
        k = kernel(amplitude, lengths, noise)
        gp = GaussianProcessRegressor(k, optimizer=None).fit(q, y)
        value, grad = gp.log_marginal_likelihood(k.theta, eval_gradient=True)
        ours, our_grad = _negative_log_likelihood(k.theta, q, y)
        np.testing.assert_allclose(-ours, value, rtol=1e-10)
        np.testing.assert_allclose(-our_grad, grad, rtol=1e-7, atol=1e-8 * np.abs(grad).max())


def test_the_fit_reaches_scikit_learns_optimum() -> None:
    q, y = smooth_sample(150, 2)
    ours = find_hyperparameters(q, y)
    start = np.exp(cold_start(q, y, float(np.mean(y ** 2))))          # scikit-learn from the same start
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = GaussianProcessRegressor(kernel(start[0], start[1:-1], start[-1]),
                                          n_restarts_optimizer=0).fit(q, y).kernel_
    np.testing.assert_allclose(ours.amplitude_mm2, theirs.k1.k1.constant_value, rtol=1e-3)
    np.testing.assert_allclose(ours.noise_mm2, theirs.k2.noise_level, rtol=1e-3)
    np.testing.assert_allclose(ours.length_scales_rad, theirs.k1.k2.length_scale, rtol=1e-3)


def test_the_length_scale_basis_is_the_same_objective_in_amplitude_and_noise() -> None:
    """``LengthScaleBasis`` (the folds' other residual candidates): with the length scales fixed,
    its objective is ``_negative_log_likelihood`` to rounding, and its fit is the optimum of
    that objective over amplitude and noise (scikit-learn's, its length scales held fixed)."""
    q, y = smooth_sample(150, 3)
    lengths = find_hyperparameters(q, y).length_scales_rad
    basis = LengthScaleBasis.of(q, lengths, subset=100, seed=4)
    rows = subset_rows(q.shape[0], 100, 4)
    z2 = ((basis.vectors.T @ y[rows]) ** 2).sum(axis=1)
    for amplitude, noise in ((1e-3, 1e-4), (0.05, 2e-5), (2.0, 0.3)):
        full, full_grad = _negative_log_likelihood(np.log([amplitude, *lengths, noise]), q[rows], y[rows])
        ours, our_grad = _scale_negative_log_likelihood(np.log([amplitude, noise]), basis.values, z2, 3)
        np.testing.assert_allclose(ours, full, rtol=1e-9)
        np.testing.assert_allclose(our_grad, full_grad[[0, -1]], rtol=1e-6, atol=1e-8 * np.abs(full_grad).max())
    fitted = basis.fit(0.5 * y)            # another residual of the same poses
    fixed = RBF(lengths, "fixed")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = GaussianProcessRegressor(ConstantKernel(1e-3, AMPLITUDE_BOUNDS_MM2) * fixed
                                          + WhiteKernel(1e-3, NOISE_BOUNDS_MM2)).fit(q[rows], 0.5 * y[rows]).kernel_
    np.testing.assert_allclose(fitted.length_scales_rad, lengths)
    np.testing.assert_allclose(fitted.amplitude_mm2, theirs.k1.k1.constant_value, rtol=1e-3)
    np.testing.assert_allclose(fitted.noise_mm2, theirs.k2.noise_level, rtol=1e-3)


def test_a_cold_fit_starts_where_the_likelihood_is_best_among_the_screened_lengths() -> None:
    """``cold_start`` takes the best of ``START_LENGTHS_RAD``; on a residual whose error varies on
    a short scale (0.15 rad) the fit from it reaches a far better maximum than from unit lengths
    (a screen is no guarantee: with another noise draw, seed 10, unit lengths end higher)."""
    rng = np.random.default_rng(5)
    q = rng.uniform(-1.5, 1.5, (200, 6))
    y = 0.05 * np.stack([np.sin(q[:, 0] / 0.15), np.cos(q[:, 1] / 0.2), np.sin(q[:, 0] / 0.15 + q[:, 2])], axis=1)
    y += rng.normal(0, 0.005, y.shape)
    var = float(np.mean(y ** 2))
    screened = {length: _negative_log_likelihood(np.log([var / 2, *np.full(6, length), var / 2]), q, y)[0]
                for length in START_LENGTHS_RAD}
    start = cold_start(q, y, var)
    np.testing.assert_allclose(np.exp(start[1:-1]), min(screened, key=screened.get))
    ours = find_hyperparameters(q, y)
    theta = np.log([ours.amplitude_mm2, *ours.length_scales_rad, ours.noise_mm2])
    unit = find_hyperparameters(q, y, start=Hyperparameters(var / 2, np.ones(6), var / 2))
    theta_unit = np.log([unit.amplitude_mm2, *unit.length_scales_rad, unit.noise_mm2])
    assert _negative_log_likelihood(theta, q, y)[0] < _negative_log_likelihood(theta_unit, q, y)[0] - 100.0


def test_evaluations_that_reuse_one_fits_buffers_are_independent_of_each_other() -> None:
    """A fit's evaluations share their (P, P) buffers (``_Work``): each one's value and gradient
    are what a fresh evaluation gives, whatever came before it (a failed factorisation included),
    and buffers of another size are not used."""
    from solver.residual import _Work
    q, y = smooth_sample(90, 4)
    work = _Work(90)
    thetas = [np.log([1e-3, *np.full(6, 0.7), 1e-4]), np.log([0.2, 0.05, 0.3, 1.0, 5.0, 20.0, 90.0, 1e-6]),
              np.log([1e2, *np.full(6, 100.0), 1e-8]), np.log([1e-3, *np.full(6, 0.7), 1e-4])]
    for theta in thetas:
        fresh = _negative_log_likelihood(theta, q, y)
        shared = _negative_log_likelihood(theta, q, y, work)
        assert shared[0] == fresh[0]
        np.testing.assert_array_equal(shared[1], fresh[1])
    other = _negative_log_likelihood(thetas[0], q[:50], y[:50], work)
    np.testing.assert_allclose(other[0], _negative_log_likelihood(thetas[0], q[:50], y[:50])[0], rtol=0)


def test_the_cold_starts_screen_takes_values_alone_the_same_bits_and_the_same_start() -> None:
    """``cold_start`` compares likelihood values only, so its evaluations skip the gradient
    (``gradient=False``): each value is the full evaluation's bit for bit, on a fit's shared
    buffers too, and the screen picks the start the full evaluations pick."""
    from solver.residual import START_LENGTHS_RAD, _Work
    q, y = smooth_sample(90, 4)
    work = _Work(90)
    var = float(np.mean(y ** 2))
    full = []
    for length in START_LENGTHS_RAD:
        theta = np.log([var / 2, *np.full(6, length), var / 2])
        value = _negative_log_likelihood(theta, q, y)[0]
        assert _negative_log_likelihood(theta, q, y, work, gradient=False)[0] == value
        assert _negative_log_likelihood(theta, q, y, gradient=False)[0] == value
        full.append((value, length))
    np.testing.assert_array_equal(cold_start(q, y, var, work), np.log([var / 2, *np.full(6, min(full)[1]), var / 2]))

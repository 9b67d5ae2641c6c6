"""Noise model: fit, calibration, coverage, online estimator.

The ``pcbf noise`` command on top of it: tests/sb3_ext/test_cli_noise.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import ndtri
from scipy.stats import chi2

from pcbf_filter import (
    InvalidArgumentError,
    InvalidShapeError,
    NoiseModel,
    NonFiniteError,
    OnlineNoiseEstimator,
    calibrate_noise_model,
    coverage_check,
    fit_noise_model,
    noise_residuals,
    residual_coverage,
)
from pcbf_filter.noise import DEFAULT_DIRECTIONS

DT = 0.1
MU = np.array([0.08, -0.03])
SIGMA = np.array([[0.04, 0.012], [0.012, 0.02]])


def simulate(rng, eps, dt=DT, accel=None, v0=None):
    """Integrate ``p_{t+1} = p_t + (v_pred_t + eps_t) dt`` for one vehicle.

    Velocities wander randomly (constant-velocity predictor) or change at the
    constant rate ``accel`` (then the constant-acceleration predictor's
    ``v_t + (v_t - v_{t-1}) / 2`` equals the step's mean velocity ``v_t + a dt / 2``).
    """
    t_len = eps.shape[0] + 1
    v0 = rng.normal(size=2) * 5 if v0 is None else np.asarray(v0, float)
    if accel is None:
        v = v0 + np.cumsum(rng.normal(scale=0.3, size=(t_len, 2)), axis=0)
        v_pred = v[:-1]
    else:
        v = v0 + np.arange(t_len)[:, None] * accel * dt
        v_pred = v[:-1] + 0.5 * accel * dt
    p = np.zeros((t_len, 2))
    p[1:] = np.cumsum((v_pred + eps) * dt, axis=0)
    return p + rng.normal(size=2) * 100, v


def gaussian_fleet(rng, n_vehicles=5, steps=800, mean=MU, cov=SIGMA):
    ps, vs = [], []
    for _ in range(n_vehicles):
        p, v = simulate(rng, rng.multivariate_normal(mean, cov, size=steps))
        ps.append(p)
        vs.append(v)
    return ps, vs


def assert_within_sampling_error(model, mean, cov, n, efficiency=1.0):
    """Mean: Hotelling chi^2(2) at 99.9 %; each Sigma entry: 4 Wishart SDs."""
    n_eff = n * efficiency
    d = model.mean - mean
    stat = n_eff * d @ np.linalg.solve(cov, d)
    assert stat < chi2.ppf(0.999, 2), stat
    var = (cov**2 + np.outer(np.diag(cov), np.diag(cov))) / (n_eff - 1)
    assert np.all(np.abs(model.cov - cov) < 4 * np.sqrt(var)), (model.cov, cov)


# --------------------------------------------------------------------------- fit


def test_fit_recovers_mean_and_cov_of_many_vehicles():
    rng = np.random.default_rng(1)
    ps, vs = gaussian_fleet(rng)
    model = fit_noise_model(ps, vs, DT)
    assert model.n_samples == 5 * 800
    assert_within_sampling_error(model, MU, SIGMA, model.n_samples)
    # Residuals are exactly the simulated eps (up to float round-off).
    assert noise_residuals(ps, vs, DT).shape == (4000, 2)


def test_constant_acceleration_predictor_removes_the_half_step_bias():
    rng = np.random.default_rng(2)
    accel = np.array([0.0, 1.5])  # m/s^2
    eps = rng.multivariate_normal(MU, SIGMA, size=3000)
    p, v = simulate(rng, eps, accel=accel)
    ca = fit_noise_model(p, v, DT, predictor="constant_acceleration")
    cv = fit_noise_model(p, v, DT, predictor="constant_velocity")
    assert ca.n_samples == 2999 and cv.n_samples == 3000
    assert_within_sampling_error(ca, MU, SIGMA, ca.n_samples)
    # Constant velocity sees the mean velocity change over half a step as noise.
    assert_within_sampling_error(cv, MU + accel * DT / 2, SIGMA, cv.n_samples)
    assert abs(cv.mean[1] - ca.mean[1] - 0.075) < 0.02


def test_robust_fit_ignores_gross_outliers_and_is_consistent():
    rng = np.random.default_rng(3)
    eps = rng.multivariate_normal(MU, SIGMA, size=6000)
    clean = fit_noise_model(*simulate(rng, eps, v0=(10, 0)), DT, robust=True)
    # Reweighted MCD is less efficient than the sample covariance; ~50 % is a
    # safe lower bound for 2-D Gaussian data.
    assert_within_sampling_error(clean, MU, SIGMA, 6000, efficiency=0.5)
    dirty = eps.copy()
    idx = rng.choice(6000, size=300, replace=False)
    dirty[idx] = rng.normal(size=(300, 2)) * 3.0 + [4.0, -4.0]
    p, v = simulate(rng, dirty, v0=(10, 0))
    plain = fit_noise_model(p, v, DT)
    robust = fit_noise_model(p, v, DT, robust="mcd")
    assert plain.cov[0, 0] > 5 * SIGMA[0, 0]  # the outliers wreck the plain fit
    assert_within_sampling_error(robust, MU, SIGMA, 5700, efficiency=0.5)


# --------------------------------------------------------------------------- coverage


def test_coverage_on_gaussian_data_matches_eta_within_3_se():
    rng = np.random.default_rng(4)
    model = NoiseModel(MU, SIGMA)
    p, v = simulate(rng, model.sample(rng, 20000), v0=(12, 0))
    toward_leader = np.tile([0.3, 1.0], (p.shape[0], 1))
    for directions in (toward_leader, None):
        rep = coverage_check(model, p, v, DT, directions=directions)
        np.testing.assert_array_equal(rep.eta, [0.9, 0.95, 0.99])
        assert rep.n == 20000
        np.testing.assert_allclose(
            rep.standard_error, np.sqrt(rep.eta * (1 - rep.eta) / rep.n)
        )
        assert np.all(np.abs(rep.coverage - rep.eta) < 3 * rep.standard_error), rep
        assert rep.holds().all()
    assert rep.n_directions == len(DEFAULT_DIRECTIONS)


def test_coverage_matches_the_closed_form_for_a_wrong_model():
    # Model sd half the true one along c: the promise holds with prob Phi(z / 2).
    from scipy.special import ndtr

    rng = np.random.default_rng(5)
    x = rng.normal(size=(40000, 2))
    rep = residual_coverage(NoiseModel.isotropic(0.5), x, directions=[1.0, 0.0])
    expected = ndtr(ndtri(rep.eta) / 2)
    assert np.all(np.abs(rep.coverage - expected) < 4 * np.sqrt(0.25 / 40000))
    assert not rep.holds().any()


def student_t(rng, dof, size):
    """Bivariate Student-t with covariance SIGMA (scale matrix scaled to match)."""
    g = rng.multivariate_normal(np.zeros(2), SIGMA * (dof - 2) / dof, size=size)
    return MU + g / np.sqrt(rng.chisquare(dof, size=size) / dof)[:, None]


def test_heavy_tails_under_cover_and_calibration_restores_coverage():
    rng = np.random.default_rng(6)
    p, v = simulate(rng, student_t(rng, 3.0, 20000), v0=(10, 0))
    model = fit_noise_model(p, v, DT)
    rep = coverage_check(model, p, v, DT)
    # The moment fit is inflated by the tails, yet at 0.99 it under-covers.
    assert rep.coverage[2] < rep.eta[2] - 3 * rep.standard_error[2]
    assert not rep.holds()[2]
    assert rep.z_scores()[2] < -3

    x = noise_residuals(p, v, DT)
    cal = fit_noise_model(p, v, DT, calibrate=(0.9, 0.95, 0.99))
    assert cal.inflation > 1.0
    np.testing.assert_allclose(cal.cov, model.cov * cal.inflation)
    np.testing.assert_allclose(cal.mean, model.mean)
    rep_cal = residual_coverage(cal, x)
    # Every direction reaches every eta in-sample ...
    assert np.all(rep_cal.per_direction >= rep_cal.eta[:, None])
    # ... and the inflation is the smallest that does so.
    less = model.scaled(cal.inflation / (1 + 1e-6))
    assert np.any(residual_coverage(less, x).per_direction < rep_cal.eta[:, None])
    # Out of sample (fresh draws) the calibrated promise holds within 3 SE.
    p2, v2 = simulate(rng, student_t(rng, 3.0, 20000), v0=(10, 0))
    assert coverage_check(cal, p2, v2, DT).holds().all()


def test_calibration_with_car_following_directions_and_gaussian_data():
    rng = np.random.default_rng(7)
    x = rng.multivariate_normal(MU, SIGMA, size=5000)
    model = NoiseModel(MU, SIGMA)
    dirs = np.tile([0.0, 1.0], (5000, 1))
    cal = calibrate_noise_model(model, x, 0.99, directions=dirs)
    # Gaussian data needs at most a little inflation (sampling error only).
    assert 1.0 <= cal.inflation < 1.15
    assert residual_coverage(cal, x, dirs, 0.99).coverage[0] >= 0.99
    # Sigma is never shrunk, even when the model is too wide.
    wide = NoiseModel(MU, SIGMA * 4)
    assert calibrate_noise_model(wide, x, 0.99).inflation == 1.0


# --------------------------------------------------------------------------- errors


def test_bad_inputs_raise_typed_errors():
    rng = np.random.default_rng(8)
    p, v = simulate(rng, rng.normal(size=(50, 2)) * 0.1)
    with pytest.raises(InvalidArgumentError, match="positions: need at least"):
        fit_noise_model(p[:3], v[:3], DT)  # 2 residuals
    with pytest.raises(InvalidArgumentError, match="at least 10"):
        fit_noise_model(p[:8], v[:8], DT, robust=True)
    bad = p.copy()
    bad[7, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"positions: 1 row\(s\).*row 7"):
        fit_noise_model(bad, v, DT)
    with pytest.raises(NonFiniteError, match=r"velocities\[1\]"):
        fit_noise_model([p, p], [v, np.where(bad, np.inf, v)], DT)
    with pytest.raises(InvalidShapeError, match="velocities"):
        fit_noise_model(p, v[:-1], DT)
    with pytest.raises(InvalidShapeError, match="positions"):
        fit_noise_model(p[:, :1], v[:, :1], DT)
    with pytest.raises(InvalidShapeError, match="velocities"):
        fit_noise_model([p, p], [v], DT)
    for dt in (0.0, -0.1, np.nan):
        with pytest.raises(InvalidArgumentError, match="dt"):
            fit_noise_model(p, v, dt)
    with pytest.raises(InvalidArgumentError, match="predictor"):
        fit_noise_model(p, v, DT, predictor="kalman")  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="robust"):
        fit_noise_model(p, v, DT, robust="huber")
    model = NoiseModel(MU, SIGMA)
    with pytest.raises(InvalidArgumentError, match="eta"):
        coverage_check(model, p, v, DT, eta=(0.9, 1.0))
    with pytest.raises(InvalidArgumentError, match="directions"):
        coverage_check(model, p, v, DT, directions=np.zeros_like(p))
    with pytest.raises(InvalidShapeError, match="directions"):
        coverage_check(model, p, v, DT, directions=p[:-1])
    with pytest.raises(InvalidArgumentError, match="model"):
        residual_coverage("gauss", np.zeros((3, 2)))  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="inflation"):
        NoiseModel(MU, SIGMA, inflation=0.0)


# --------------------------------------------------------------------------- properties


traj = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=30, deadline=None)
@given(
    seed=traj,
    shift=st.tuples(
        st.floats(-1e4, 1e4, allow_nan=False), st.floats(-1e4, 1e4, allow_nan=False)
    ),
    angle=st.floats(0, 2 * np.pi),
    robust=st.booleans(),
)
def test_fit_is_translation_invariant_rotation_equivariant_and_psd(
    seed, shift, angle, robust
):
    rng = np.random.default_rng(seed)
    p, v = simulate(rng, rng.standard_t(3, size=(60, 2)) * rng.uniform(0.01, 1.0))
    base = fit_noise_model(p, v, DT, robust=robust)
    assert np.linalg.eigvalsh(base.cov).min() >= -1e-12
    moved = fit_noise_model(p + np.asarray(shift), v, DT, robust=robust)
    # Only round-off of p + shift may differ: ~1e-16 of |p| per coordinate, /dt.
    err = 1e-13 * (np.abs(p).max() + np.abs(np.asarray(shift)).max()) / DT
    np.testing.assert_allclose(moved.mean, base.mean, rtol=0, atol=err)
    cov_err = 2 * np.sqrt(np.abs(base.cov).max()) * err + err**2
    np.testing.assert_allclose(moved.cov, base.cov, rtol=0, atol=cov_err)
    if not robust:  # the MCD's median/MAD start is not rotation equivariant
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        turned = fit_noise_model(p @ rot.T, v @ rot.T, DT)
        np.testing.assert_allclose(turned.mean, rot @ base.mean, atol=1e-8)
        np.testing.assert_allclose(turned.cov, rot @ base.cov @ rot.T, atol=1e-8)


@settings(max_examples=25, deadline=None)
@given(seed=traj, k=st.floats(1.0, 10.0))
def test_coverage_is_monotone_in_inflation(seed, k):
    rng = np.random.default_rng(seed)
    x = rng.standard_t(3, size=(200, 2))
    model = NoiseModel(np.zeros(2), np.eye(2))
    lo = residual_coverage(model, x).coverage
    hi = residual_coverage(model.scaled(k), x).coverage
    assert np.all(hi >= lo)


# --------------------------------------------------------------------------- online


def test_online_estimator_starts_at_prior_and_blends_exactly():
    prior = NoiseModel(np.array([0.5, 0.5]), np.eye(2) * 0.3)
    est = OnlineNoiseEstimator(prior, n_vehicles=2, window=50, min_samples=10)
    np.testing.assert_array_equal(est.means(), [prior.mean, prior.mean])
    np.testing.assert_array_equal(est.covs(), [prior.cov, prior.cov])
    rng = np.random.default_rng(9)
    p = rng.normal(size=(2, 2))
    v = np.ones((2, 2))
    residuals = []
    est.update(p, v, DT)
    for _ in range(4):
        eps = rng.normal(size=(2, 2))
        p_new = p + (v + eps) * DT
        est.update(p_new, v, DT)
        residuals.append(eps)
        p = p_new
    r = np.asarray(residuals)[:, 0]
    w = 4 / 10
    np.testing.assert_allclose(est.means()[0], (1 - w) * prior.mean + w * r.mean(0))
    np.testing.assert_allclose(
        est.covs()[0], (1 - w) * prior.cov + w * np.cov(r, rowvar=False)
    )
    np.testing.assert_array_equal(est.n_samples(), [4, 4])
    est.reset()
    np.testing.assert_array_equal(est.means(), [prior.mean, prior.mean])


def run_stream(est, rng, mean, cov, steps, state):
    """Consecutive observations whose residual (p' - p)/dt - v is N(mean, cov)."""
    p, v = state
    k = p.shape[0]
    for _ in range(steps):
        eps = rng.multivariate_normal(mean, cov, size=k)
        p = p + (v + eps) * DT
        v = v + rng.normal(scale=0.2, size=(k, 2))
        est.update(p, v, DT)
    return p, v


def test_online_estimator_converges_on_stationary_stream_and_tracks_a_step():
    rng = np.random.default_rng(10)
    lam = 0.995
    prior = NoiseModel.isotropic(1.0)
    est = OnlineNoiseEstimator(prior, n_vehicles=3, forgetting=lam, min_samples=50)
    state = (rng.normal(size=(3, 2)) * 50, rng.normal(size=(3, 2)) * 10)
    est.update(*state, DT)
    state = run_stream(est, rng, MU, SIGMA, 3000, state)
    # Exponentially weighted mean: variance sigma^2 (1 - lam) / (1 + lam).
    se = np.sqrt(np.diag(SIGMA) * (1 - lam) / (1 + lam))
    assert np.all(np.abs(est.means() - MU) < 4 * se)
    # Effective sample size ~ (1 + lam) / (1 - lam) = 399 for the covariance.
    n_eff = (1 + lam) / (1 - lam)
    sd = np.sqrt((SIGMA**2 + np.outer(np.diag(SIGMA), np.diag(SIGMA))) / n_eff)
    assert np.all(np.abs(est.covs() - SIGMA) < 4 * sd)
    np.testing.assert_allclose(est.n_samples(), (1 - lam**3000) / (1 - lam))

    new_mu = MU + np.array([0.5, -0.4])  # ~ 3 sigma step
    state = run_stream(est, rng, new_mu, SIGMA, 1, state)
    assert np.all(np.abs(est.means() - MU) < 4 * se + 0.01)  # one step: barely moved
    state = run_stream(est, rng, new_mu, SIGMA, 2000, state)
    assert np.all(np.abs(est.means() - new_mu) < 4 * se)


def test_online_window_equals_batch_fit_of_last_residuals():
    rng = np.random.default_rng(11)
    prior = NoiseModel.isotropic(0.2)
    est = OnlineNoiseEstimator(prior, n_vehicles=1, window=40, min_samples=40)
    p, v = simulate(rng, rng.multivariate_normal(MU, SIGMA, size=300))
    for t in range(p.shape[0]):
        est.update(p[t : t + 1], v[t : t + 1], DT)
    last = fit_noise_model(p[-41:], v[-41:], DT)
    np.testing.assert_allclose(est.means()[0], last.mean, atol=1e-12)
    np.testing.assert_allclose(est.covs()[0], last.cov, atol=1e-12)


def test_online_forgetting_equals_weighted_batch_statistics():
    rng = np.random.default_rng(14)
    lam = 0.97
    est = OnlineNoiseEstimator(NoiseModel.isotropic(0.2), 1, forgetting=lam)
    p, v = simulate(rng, rng.standard_t(4, size=(150, 2)) * 0.1)
    for t in range(p.shape[0]):
        est.update(p[t : t + 1], v[t : t + 1], DT)
    x = noise_residuals(p, v, DT)
    w = lam ** np.arange(x.shape[0])[::-1]
    big_w, w2 = w.sum(), (w**2).sum()
    mean = w @ x / big_w
    d = x - mean
    cov = (w[:, None] * d).T @ d / (big_w - w2 / big_w)
    np.testing.assert_allclose(est.n_samples(), [big_w])
    np.testing.assert_allclose(est.means()[0], mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(est.covs()[0], cov, rtol=1e-10, atol=1e-12)


def test_online_estimator_keyed_vehicles_come_and_go():
    prior = NoiseModel.isotropic(0.1)
    est = OnlineNoiseEstimator(prior, forgetting=0.9, min_samples=2)
    z = np.zeros((2, 2))
    est.update(z, z, DT, keys=["a", "b"])
    est.update(z + 0.1, z, DT, keys=["a", "b"])  # residual 1.0 per axis
    assert est.keys == ("a", "b")
    np.testing.assert_allclose(est.means(), 0.5 * prior.mean + 0.5 * np.ones((2, 2)))
    est.update(np.array([[5.0, 5.0]]), np.zeros((1, 2)), DT, keys=["c"])
    assert est.keys == ("c",)
    np.testing.assert_array_equal(est.means(), [prior.mean])
    # "a" was absent for a step: its stale observation must not give a residual.
    est.update(np.array([[9.0, 9.0]]), np.zeros((1, 2)), DT, keys=["a"])
    np.testing.assert_allclose(est.n_samples(), [1.0])
    assert isinstance(est.models()[0], NoiseModel)


def test_online_estimator_constant_acceleration_predictor():
    rng = np.random.default_rng(12)
    accel = np.array([1.0, -2.0])
    p, v = simulate(rng, np.tile(MU, (60, 1)), accel=accel)
    est = OnlineNoiseEstimator(
        NoiseModel.isotropic(1.0), 1, window=20, predictor="constant_acceleration"
    )
    for t in range(p.shape[0]):
        est.update(p[t : t + 1], v[t : t + 1], DT)
    np.testing.assert_allclose(est.means()[0], MU, atol=1e-9)


@pytest.mark.parametrize("predictor", ["constant_velocity", "constant_acceleration"])
def test_online_estimator_sees_the_batch_residuals(predictor):
    """The online estimator and noise_residuals share one predictor: over a
    window covering the whole run, its mean and covariance are the batch
    residuals' (random velocities, so the two predictors differ)."""
    rng = np.random.default_rng(3)
    v = rng.normal(size=(30, 2))
    p = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    res = noise_residuals(p, v, DT, predictor=predictor)
    est = OnlineNoiseEstimator(
        NoiseModel.isotropic(1.0), 1, window=40, min_samples=2, predictor=predictor
    )
    for t in range(p.shape[0]):
        est.update(p[t : t + 1], v[t : t + 1], DT)
    assert est.n_samples()[0] == len(res)
    np.testing.assert_allclose(est.means()[0], res.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(est.covs()[0], np.cov(res, rowvar=False), rtol=1e-12)


def test_online_estimator_rejects_bad_arguments():
    prior = NoiseModel.isotropic(0.1)
    with pytest.raises(InvalidArgumentError, match="window"):
        OnlineNoiseEstimator(prior, forgetting=0.9, window=10)
    with pytest.raises(InvalidArgumentError, match="forgetting"):
        OnlineNoiseEstimator(prior, forgetting=1.5)
    with pytest.raises(InvalidArgumentError, match="min_samples"):
        OnlineNoiseEstimator(prior, forgetting=0.9, min_samples=50)  # memory 10
    with pytest.raises(InvalidArgumentError, match="prior"):
        OnlineNoiseEstimator(None)  # type: ignore[arg-type]
    est = OnlineNoiseEstimator(prior, n_vehicles=2)
    with pytest.raises(InvalidShapeError, match="p_others"):
        est.update(np.zeros((3, 2)), np.zeros((3, 2)), DT)
    with pytest.raises(InvalidShapeError, match="v_others"):
        est.update(np.zeros((2, 2)), np.zeros((2, 3)), DT)
    with pytest.raises(InvalidArgumentError, match="dt"):
        est.update(np.zeros((2, 2)), np.zeros((2, 2)), 0.0)
    with pytest.raises(NonFiniteError, match="p_others"):
        est.update(np.full((2, 2), np.nan), np.zeros((2, 2)), DT)
    keyed = OnlineNoiseEstimator(prior)
    with pytest.raises(InvalidArgumentError, match="duplicate"):
        keyed.update(np.zeros((2, 2)), np.zeros((2, 2)), DT, keys=[1, 1])


# --------------------------------------------------------------------------- JSON


def test_model_json_round_trip(tmp_path):
    model = NoiseModel(MU, SIGMA, n_samples=12)
    cal = model.scaled(2.0)
    data = {
        **model.to_dict(),
        "calibrated": {"cov": cal.to_dict()["cov"], "inflation": 2.0},
    }
    path = tmp_path / "m.json"
    path.write_text(json.dumps(data))
    back = NoiseModel.from_json(path)
    np.testing.assert_array_equal(back.mean, MU)
    np.testing.assert_array_equal(back.cov, SIGMA)
    assert back.n_samples == 12
    back_cal = NoiseModel.from_json(path, calibrated=True)
    np.testing.assert_allclose(back_cal.cov, 2 * SIGMA)
    assert back_cal.inflation == 2.0
    path.write_text(json.dumps(model.to_dict()))
    with pytest.raises(InvalidArgumentError, match="calibrated"):
        NoiseModel.from_json(path, calibrated=True)

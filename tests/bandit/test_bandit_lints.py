"""Linear Thompson sampling core (thesis 4.3.3, eqs. 4.24–4.31)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from teleonudge.bandit.lints import LinearTS, LinTSParams, PriorMismatchError, ridge_statistics
from teleonudge.models.config import ParameterError


def _model(K=4, d=3, seed=0, **params) -> LinearTS:
    return LinearTS([f"a{i}" for i in range(K)], [f"f{i}" for i in range(d)], LinTSParams(**params),
                    np.random.default_rng(seed))


def _closed_form(X, r, lam):
    """Independent ridge solution: mean (A^-1 b), A^-1, by a dense solve from scratch."""
    A = lam * np.eye(X.shape[1]) + X.T @ X
    return np.linalg.solve(A, X.T @ r), np.linalg.inv(A), A


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(0, 300),
    lam=st.floats(0.05, 20.0),
    noise=st.floats(0.01, 3.0),
    scale=st.floats(0.01, 10.0),
    n_prior=st.sampled_from([0, 0, 40]),
)
def test_posterior_equals_closed_form_ridge(seed, n, lam, noise, scale, n_prior):
    rng = np.random.default_rng(seed)
    K, d = 3, 5
    m = _model(K, d, seed, regularization=lam, noise_scale=noise)
    X = scale * rng.standard_normal((n + n_prior, d)) * rng.uniform(0.1, 2.0, (n + n_prior, 1))
    a = rng.integers(0, K, n + n_prior)
    r = 3.0 * rng.standard_normal(n + n_prior) + X @ rng.standard_normal(d)
    if n_prior:  # start from a prior (eq. 4.32) of the first rows, then update with the rest
        m.set_statistics(*ridge_statistics(X[:n_prior], a[:n_prior], r[:n_prior], K, lam))
    m.update_batch(a[n_prior:], X[n_prior:], r[n_prior:])
    for k in range(K):
        mu, inv, _ = _closed_form(X[a == k], r[a == k], lam)
        # tolerance 1e-10 relative to the magnitudes involved: both sides are O(eps * cond)
        assert np.allclose(m.mean(k), mu, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(mu).max()))
        cov = m.covariance(k)
        assert np.allclose(cov, noise**2 * inv, rtol=1e-10, atol=1e-10 * noise**2 * np.abs(inv).max())
    assert m.counts.tolist() == np.bincount(a, minlength=K).tolist()  # prior counts carried over


def test_cholesky_factor_stays_consistent_over_1e4_rank_one_updates():
    rng = np.random.default_rng(3)
    d, n = 6, 10_000
    m = _model(1, d, 0, regularization=0.5)
    X = rng.standard_normal((n, d)) * rng.uniform(0.05, 5.0, (n, 1))
    r = rng.standard_normal(n) * 4.0
    for i in range(n):
        m.update(0, X[i], r[i])
    mu, inv, A = _closed_form(X, r, 0.5)
    R = m.inverse_factor(0)
    assert np.array_equal(R, np.tril(R))  # exactly lower triangular, no fill above
    assert (np.diag(R) > 0).all()
    L = np.linalg.cholesky(A)  # a fresh factorisation of the closed-form A
    # R = L^-1: R L = I to round-off; cond(A) ~ 1e5 here, so 1e-9 leaves two orders of margin
    assert np.abs(R @ L - np.eye(d)).max() < 1e-9
    assert np.allclose(m.cholesky_factor(0), L, rtol=1e-9, atol=1e-9 * np.abs(L).max())
    assert np.allclose(m.mean(0), mu, rtol=1e-10, atol=1e-12)
    # the augmented factor reproduces b = sum r x as well (eq. 4.27)
    A_rec, b_rec = m.statistics()
    assert np.allclose(A_rec[0], A, rtol=1e-10)
    assert np.allclose(b_rec[0], X.T @ r, rtol=1e-9, atol=1e-9)


def test_thompson_draws_have_the_posterior_distribution():
    rng = np.random.default_rng(11)
    m = _model(2, 3, 5, noise_scale=0.7)
    X = rng.standard_normal((20, 3))
    m.update_batch(np.zeros(20, int), X, X @ [1.0, -2.0, 0.5] + 0.1 * rng.standard_normal(20))
    draws = np.stack([m.sample_theta()[0] for _ in range(20_000)])
    cov = m.covariance(0)
    se = np.sqrt(np.diag(cov) / len(draws))
    assert (np.abs(draws.mean(0) - m.mean(0)) < 5 * se).all()  # 5 sigma: no flaky failure
    assert np.allclose(np.cov(draws.T), cov, rtol=0.05, atol=0.05 * np.abs(cov).max())


def _argmax_probabilities(mean, std):
    """P(argmax = a) for independent Gaussians by 1-D quadrature (independent reference)."""
    out = []
    for a in range(len(mean)):
        def f(q, a=a):
            others = [stats.norm.cdf((q - mean[b]) / std[b]) for b in range(len(mean)) if b != a]
            return stats.norm.pdf(q, mean[a], std[a]) * np.prod(others)
        lo, hi = mean[a] - 10 * std[a], mean[a] + 10 * std[a]
        out.append(integrate.quad(f, lo, hi, limit=200, epsabs=1e-12)[0])
    return np.array(out)


def test_decision_frequencies_and_mc_propensities_match_quadrature():
    rng = np.random.default_rng(2)
    K, d = 4, 3
    m = _model(K, d, 9, noise_scale=1.0, propensity_samples=40_000)
    for k in range(K):
        X = rng.standard_normal((5 + 3 * k, d))
        m.update_batch(np.full(len(X), k), X, X @ rng.standard_normal(d))
    x = np.array([0.3, -0.8, 1.1])
    mean, std = m.value_distribution(x)
    exact = _argmax_probabilities(mean, std)
    assert exact.sum() == pytest.approx(1.0, abs=1e-8)
    n = 20_000
    freq = np.bincount([m.decide(x) for _ in range(n)], minlength=K) / n
    p_mc = m.propensities(x)
    for p, M in ((freq, n), (p_mc, 40_000)):
        se = np.sqrt(exact * (1 - exact) / M)
        assert (np.abs(p - exact) < 5 * se + 1e-4).all(), (p, exact)
    # restricted to an allowed subset: the excluded action has propensity 0
    allowed = np.array([True, False, True, True])
    p_sub = m.propensities(x, allowed, chosen=2)
    assert p_sub[1] == 0 and p_sub.sum() == pytest.approx(1.0)
    assert p_sub[2] >= 1 / (40_001)


def test_exploit_only_is_the_greedy_posterior_mean_with_propensity_one():
    m = _model(3, 2, 0, exploit_only=True)
    m.update(0, [1.0, 0.0], 1.0)
    m.update(1, [1.0, 0.0], 2.0)
    m.update(2, [0.0, 1.0], 5.0)
    x = np.array([1.0, 0.1])
    assert {m.decide(x) for _ in range(50)} == {1}
    assert m.propensities(x).tolist() == [0.0, 1.0, 0.0]
    assert m.decide(x, [True, False, True]) == 0 if m.mean(0) @ x > m.mean(2) @ x else 2


def test_same_seed_same_decisions():
    def run(seed):
        m = _model(5, 4, seed)
        rng = np.random.default_rng(99)
        out = []
        for _ in range(600):  # crosses a block of pre-drawn normals
            x = rng.standard_normal(4)
            a = m.decide(x)
            m.update(a, x, float(x[a % 4]))
            out.append(a)
        return out

    assert run(1) == run(1)
    assert run(1) != run(2)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_bad_input_is_refused_without_changing_state():
    m = _model(3, 3)
    m.update(0, [1.0, 2.0, 3.0], 1.0)
    before = m.augmented_inverse_factor(0)
    with pytest.raises(ParameterError, match=r"non-finite feature\(s\) \['f1'\]"):
        m.update(0, [1.0, np.nan, 3.0], 1.0)
    with pytest.raises(ParameterError, match="reward must be finite"):
        m.update(0, [1.0, 2.0, 3.0], math.inf)
    assert np.array_equal(m.augmented_inverse_factor(0), before)
    with pytest.raises(ParameterError, match=r"non-finite feature\(s\) \['f2'\]"):
        m.decide([0.0, 1.0, np.inf])
    with pytest.raises(ParameterError, match=r"shape \(3,\)"):
        m.decide([0.0, 1.0])
    with pytest.raises(ParameterError, match="excludes every action"):
        m.decide([0.0, 1.0, 2.0], [False, False, False])
    with pytest.raises(ParameterError, match="unknown action 'zz'"):
        m.update("zz", [0.0, 1.0, 2.0], 0.0)
    with pytest.raises(ParameterError, match="regularization"):
        LinTSParams(regularization=0.0)
    with pytest.raises(ParameterError, match="noise_scale"):
        LinTSParams(noise_scale=-1.0)
    with pytest.raises(ParameterError, match="rng must be a numpy.random.Generator"):
        LinearTS(["a"], ["f"], LinTSParams(), 0)  # type: ignore[arg-type]


def test_statistics_from_data_equal_sequential_updates_and_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    K, d = 3, 4
    X = rng.standard_normal((90, d))
    a = rng.integers(0, K, 90)
    r = rng.standard_normal(90)
    seq = _model(K, d, regularization=2.0)
    seq.update_batch(a, X, r)
    batch = _model(K, d, regularization=2.0)
    A, b, counts = ridge_statistics(X, a, r, K, 2.0)
    batch.set_statistics(A, b, counts)
    assert np.allclose(batch.mean(), seq.mean(), rtol=1e-12, atol=1e-13)
    assert np.allclose(batch.covariance(1), seq.covariance(1), rtol=1e-12, atol=1e-14)
    path = tmp_path / "stats.npz"
    seq.save(path)
    loaded = _model(K, d, regularization=2.0)
    loaded.load(path)
    assert np.allclose(loaded.mean(), seq.mean(), rtol=1e-11, atol=1e-12)
    assert loaded.counts.tolist() == seq.counts.tolist()
    # refusals name what differs
    other = LinearTS(["a0", "a1", "a2"], ["f0", "f2", "f1", "f3"], LinTSParams(regularization=2.0),
                     np.random.default_rng(0))
    with pytest.raises(PriorMismatchError, match=r"features order differs at #1 saved 'f1' vs configured 'f2'"):
        other.load(path)
    wider = _model(K, d + 1, regularization=2.0)
    with pytest.raises(PriorMismatchError, match="features: dimension 4 saved vs 5 configured"):
        wider.load(path)
    lam = _model(K, d, regularization=1.0)
    with pytest.raises(PriorMismatchError, match="regularization: saved 2.0 vs configured 1.0"):
        lam.load(path)


def test_thompson_values_use_the_pre_drawn_block_in_stream_order():
    """Each decision's draw is the next row of one block of standard normals drawn from the
    model's Generator at the first decision (and again after NORMAL_BLOCK decisions): the value
    of every action is x^T mu_a + v (R_a x)^T z_a with z_a that row (eq. 4.30)."""
    K, d = 3, 4
    m = _model(K, d, 5)
    rng_copy = np.random.default_rng(5)
    rng_copy.bit_generator.state = m.rng.bit_generator.state
    x = np.array([0.3, -0.2, 0.5, 1.0])
    for _ in range(7):
        m.update(1, x * 0.5, 0.4)
    z = rng_copy.standard_normal((m.NORMAL_BLOCK, K, d))
    v = m.params.noise_scale
    R = m._Rt[:, :d, :d]
    for j in range(m.NORMAL_BLOCK + 3):
        q = m.sample_values(x)
        if j == m.NORMAL_BLOCK:  # a second block, drawn after the first was used up
            z = rng_copy.standard_normal((m.NORMAL_BLOCK, K, d))
        row = z[j % m.NORMAL_BLOCK]
        expected = m.mean() @ x + np.array([(v * row[a]) @ (R[a] @ x) for a in range(K)])
        np.testing.assert_allclose(q, expected, rtol=1e-12, atol=1e-12)  # float reassociation only


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_model_continues_exactly_as_the_original(how):
    """A copy or pickle taken mid-stream (after updates and some pre-drawn normals were used)
    decides, samples and updates exactly as the original from the same generator state: the
    work arrays' views are rebuilt in the copy, not copied apart from their arrays."""
    import copy
    import pickle

    a = _model(3, 4, seed=5)
    rng = np.random.default_rng(9)
    for _ in range(7):
        x = rng.standard_normal(4)
        a.update(a.decide(x), x, float(rng.standard_normal()))
    b = copy.deepcopy(a) if how == "deepcopy" else pickle.loads(pickle.dumps(a))
    b.rng = copy.deepcopy(a.rng)  # the same stream state for both
    for _ in range(20):
        x = rng.standard_normal(4)
        assert np.array_equal(a.sample_values(x), b.sample_values(x))
        act = a.decide(x)
        assert b.decide(x) == act
        r = float(rng.standard_normal())
        a.update(act, x, r)
        b.update(act, x, r)
    assert np.array_equal(a.mean(), b.mean()) and np.array_equal(a.inverse_factor(1), b.inverse_factor(1))

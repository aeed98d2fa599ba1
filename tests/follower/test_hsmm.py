"""HSMM phase inference (thesis 4.1.2): filtering, smoothing and training checked against
independent references — a plain HMM forward filter (geometric durations), brute-force
enumeration of phase paths, scipy's distributions — and recovery of known models."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize, stats

from teleonudge.models.config import ConfigError, ParameterError, build
from teleonudge.follower import hsmm as H
from teleonudge.follower.hsmm import (
    HSMM,
    Demonstration,
    GaussianDuration,
    GeometricDuration,
    HSMMFilter,
    HSMMSpec,
    HSMMTrainingConfig,
    NegativeBinomialDuration,
    NonparametricDuration,
    PoissonDuration,
)

CYCLE3 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def three_phase_model(durations, d_max=80, covariance_type="full", spread=1.5, var=0.6) -> HSMM:
    """A cyclic 3-phase task (a -> b -> c -> a) with overlapping 2-D Gaussian features."""
    means = np.array([[0.0, 0.0], [spread, 0.0], [0.0, spread]])
    cov = np.stack([np.eye(2) * var] * 3) if covariance_type == "full" else np.full((3, 2), var)
    return HSMM(("a", "b", "c"), np.full(3, 1 / 3), CYCLE3, means, cov, tuple(durations), d_max, covariance_type)


def random_model(rng, k, dim, durations, d_max, covariance_type="full") -> HSMM:
    a = rng.random((k, k)) + 0.1
    np.fill_diagonal(a, 0.0)
    a /= a.sum(axis=1, keepdims=True)
    init = rng.random(k) + 0.1
    means = rng.normal(size=(k, dim)) * 1.2
    if covariance_type == "full":
        m = rng.normal(size=(k, dim, dim)) * 0.5
        cov = m @ np.swapaxes(m, 1, 2) + 0.4 * np.eye(dim)
    else:
        cov = rng.random((k, dim)) + 0.3
    return HSMM(tuple(f"p{i}" for i in range(k)), init / init.sum(), a, means, cov, tuple(durations), d_max, covariance_type)


def filter_accuracy(model: HSMM, demos) -> float:
    hits = total = 0
    for d in demos:
        post, _ = H.forward(model, d.features)
        hits += int((post.argmax(axis=1) == d.labels).sum())
        total += d.labels.size
    return hits / total


# --------------------------------------------------------------------------------------------
# geometric durations: the HSMM is an HMM
# --------------------------------------------------------------------------------------------


def plain_hmm_forward(initial, trans, means, covs, ys):
    """Textbook normalised HMM forward filter (Rabiner), emissions from scipy."""
    k = len(initial)
    dens = np.array([[stats.multivariate_normal(means[j], covs[j]).pdf(y) for j in range(k)] for y in ys])
    alpha = initial * dens[0]
    ll = math.log(alpha.sum())
    out = [alpha / alpha.sum()]
    for t in range(1, len(ys)):
        alpha = (out[-1] @ trans) * dens[t]
        ll += math.log(alpha.sum())
        out.append(alpha / alpha.sum())
    return np.array(out), ll


@pytest.mark.parametrize("d_max", [1, 4, 25])
def test_geometric_hsmm_filter_equals_plain_hmm_forward(d_max):
    rng = np.random.default_rng(11)
    q = rng.uniform(0.05, 0.4, size=4)
    model = random_model(rng, 4, 3, [GeometricDuration(float(x)) for x in q], d_max)
    ys = model.sample(300, np.random.default_rng(5)).features
    # the equivalent HMM, built independently from the parameters: stay w.p. 1 - q_k,
    # else jump according to the (zero-diagonal) semi-Markov transition matrix
    trans = np.diag(1 - q) + q[:, None] * np.asarray(model.transition)
    ref, ref_ll = plain_hmm_forward(model.initial, trans, model.means, model.covariances, ys)
    f = HSMMFilter(model)
    online = np.array([f.update(y).posterior for y in ys])
    batch, ll = H.forward(model, ys)
    # both are the same recursion up to the order of floating-point operations: 1e-10 absolute
    # on probabilities leaves room for ~1e6 ulp of accumulated rounding over 300 steps
    np.testing.assert_allclose(online, ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(batch, ref, rtol=0, atol=1e-10)
    assert ll == pytest.approx(ref_ll, rel=1e-10)
    assert f.log_likelihood == pytest.approx(ref_ll, rel=1e-10)
    np.testing.assert_allclose(model.hmm_transition(), trans, atol=1e-15)


# --------------------------------------------------------------------------------------------
# brute force over all phase paths (tiny model)
# --------------------------------------------------------------------------------------------


def path_probability(model: HSMM, pmfs, surv, path, dens) -> float:
    """P(path, y) of a semi-Markov path from its segments; the last segment is censored."""
    segs = [(k, len(list(g))) for k, g in itertools.groupby(path)]
    p = model.initial[segs[0][0]]
    for (k, length), (j, _) in zip(segs[:-1], segs[1:]):
        p *= pmfs[k](length) * model.transition[k, j]
    k, length = segs[-1]
    p *= surv[k](length)
    return p * np.prod([dens[t, path[t]] for t in range(len(path))])


@pytest.mark.parametrize("case", ["truncated", "geometric"])
def test_filter_and_smoother_match_brute_force_enumeration(case):
    rng = np.random.default_rng(3)
    d_max, steps = 3, 7
    if case == "truncated":
        pmf0 = np.array([0.2, 0.5, 0.3])
        lam = 1.3
        pois = stats.poisson(lam).pmf(np.arange(d_max))
        pois /= pois.sum()
        durs = [NonparametricDuration(tuple(pmf0)), PoissonDuration(lam), NonparametricDuration((0.0, 0.0, 1.0))]

        def make(pmf):
            return (lambda d: pmf[d - 1] if d <= d_max else 0.0), (lambda d: pmf[d - 1 :].sum() if d <= d_max else 0.0)

        pm = [make(pmf0), make(pois), make(np.array([0.0, 0.0, 1.0]))]
    else:
        qs = [0.3, 0.6, 0.45]
        durs = [GeometricDuration(q) for q in qs]
        pm = [((lambda d, q=q: q * (1 - q) ** (d - 1)), (lambda d, q=q: (1 - q) ** (d - 1))) for q in qs]
    model = random_model(rng, 3, 2, durs, d_max)
    ys = rng.normal(size=(steps, 2))
    dens = np.array([[stats.multivariate_normal(model.means[j], model.covariances[j]).pdf(y) for j in range(3)] for y in ys])
    pmfs = [p[0] for p in pm]
    survs = [p[1] for p in pm]
    # smoothed marginals and evidence over all 3^7 paths
    total = 0.0
    marg = np.zeros((steps, 3))
    filt = np.zeros((steps, 3))  # unnormalised filtering marginals via prefixes
    for path in itertools.product(range(3), repeat=steps):
        p = path_probability(model, pmfs, survs, path, dens)
        total += p
        marg[np.arange(steps), path] += p
    for t in range(steps):
        for prefix in itertools.product(range(3), repeat=t + 1):
            filt[t, prefix[-1]] += path_probability(model, pmfs, survs, prefix, dens[: t + 1])
    smoothed, ll = H.smooth(model, ys)
    filtered, ll_f = H.forward(model, ys)
    # exact enumeration vs recursion: agreement to rounding (1e-12)
    np.testing.assert_allclose(smoothed, marg / total, atol=1e-12)
    np.testing.assert_allclose(filtered, filt / filt.sum(axis=1, keepdims=True), atol=1e-12)
    assert ll == pytest.approx(math.log(total), rel=1e-12)
    assert ll_f == pytest.approx(math.log(total), rel=1e-12)

    # EM sufficient statistics vs enumeration: expected switches, ends and survivals per age
    fp = H._forward_pass(model, model.log_emission(ys)[None], np.array([steps]))
    beta = H._backward_pass(model, fp)
    switches, ends, surv = H._pair_statistics(model, fp, beta)
    ref_sw = np.zeros((3, 3))
    ref_end = np.zeros((3, d_max))
    ref_surv = np.zeros((3, d_max))
    for path in itertools.product(range(3), repeat=steps):
        p = path_probability(model, pmfs, survs, path, dens) / total
        if p == 0:
            continue
        segs = [(k, len(list(g))) for k, g in itertools.groupby(path)]
        for i, (k, length) in enumerate(segs):
            for age in range(1, length):
                ref_surv[k, min(age, d_max) - 1] += p
            if i < len(segs) - 1:
                ref_end[k, min(length, d_max) - 1] += p
                ref_sw[k, segs[i + 1][0]] += p
    np.testing.assert_allclose(switches, ref_sw, atol=1e-12)
    np.testing.assert_allclose(ends, ref_end, atol=1e-12)
    np.testing.assert_allclose(surv, ref_surv, atol=1e-12)


# --------------------------------------------------------------------------------------------
# accuracy on sequences from a known HSMM
# --------------------------------------------------------------------------------------------

KNOWN_DURATIONS = (GaussianDuration(20.0, 4.0), PoissonDuration(30.0), NegativeBinomialDuration(5.0, 5.0 / 19.0))


def test_filtered_phase_accuracy_on_known_hsmm_and_durations_matter():
    model = three_phase_model(KNOWN_DURATIONS)
    demos = [model.sample(1500, np.random.default_rng(100 + i)) for i in range(4)]
    acc = filter_accuracy(model, demos)
    # measured 0.953 with this seed; the requirement is 0.90
    assert acc >= 0.90
    # an HMM with the same emissions and the same mean durations (geometric) does worse:
    # the dwell-time model is what the HSMM adds (measured 0.937 vs 0.955)
    geo = three_phase_model([GeometricDuration(1.0 / d.mean(80)) for d in KNOWN_DURATIONS])
    assert filter_accuracy(geo, demos) < acc - 0.01


def test_online_filter_equals_batch_forward_and_predict_propagates():
    model = three_phase_model(KNOWN_DURATIONS)
    demo = model.sample(400, np.random.default_rng(8))
    f = HSMMFilter(model)
    est = [f.update(y) for y in demo.features]
    batch, ll = H.forward(model, demo.features)
    np.testing.assert_allclose(np.array([e.posterior for e in est]), batch, atol=1e-13)
    assert f.log_likelihood == pytest.approx(ll, rel=1e-12)
    last = est[-1]
    assert last.phase == model.phases[int(np.argmax(last.posterior))]
    assert last.confidence == pytest.approx(last.posterior.max())
    assert last.posterior.sum() == pytest.approx(1.0, abs=1e-12)
    joint = f.joint
    f.predict()
    np.testing.assert_allclose(f.joint, H.predict_joint(joint, model.hazards, model.transition), atol=1e-15)
    assert f.joint.sum() == pytest.approx(1.0, abs=1e-12)
    # truncation: no mass beyond d_max for truncated families
    assert 0.0 <= f.phase_end_probability() <= 1.0
    el = f.elapsed_mean()
    assert np.all((el >= 1) & (el <= model.d_max))


# --------------------------------------------------------------------------------------------
# supervised fitting (closed-form MLE; parametric durations by numerical MLE)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "true, checks",
    [
        (GaussianDuration(20.0, 4.0), ("mean_steps", "std_steps")),
        (PoissonDuration(30.0), ("rate",)),
        (NegativeBinomialDuration(5.0, 5.0 / 19.0), ("shape", "success_probability", "mean", "std")),
        (GeometricDuration(0.05), ("end_probability",)),
        (NonparametricDuration(tuple(GaussianDuration(25.0, 8.0).pmf(80))), ("mean", "std")),
    ],
    ids=lambda x: x.family if isinstance(x, H.DurationModel) else "",
)
def test_supervised_fit_recovers_durations_within_10_percent(true, checks):
    d_max = 80
    model = three_phase_model([true] * 3, d_max=d_max)
    # 60 000 steps: ~1000 segments per phase for mean durations ~20 steps. Sampling sd of the
    # estimates is then ~3% (a std or a geometric rate: ~1/sqrt(n) to 1/sqrt(2n)), so 10% is a
    # >3-sigma bound. Fitted: the family's own parameters by (censored, truncated) MLE.
    demos = [model.sample(4000, np.random.default_rng(200 + i)) for i in range(15)]
    spec = HSMMSpec(model.phases, d_max, "full", true.family)
    fit = H.fit_supervised(demos, spec)
    for dm in fit.durations:
        assert type(dm) is type(true)
        for name in checks:
            if name in ("mean", "std"):
                got, want = getattr(dm, name)(d_max), getattr(true, name)(d_max)
            else:
                got, want = getattr(dm, name), getattr(true, name)
            assert abs(got - want) <= 0.10 * abs(want), (true.family, name, got, want)
    np.testing.assert_allclose(fit.transition, CYCLE3, atol=1e-12)  # a deterministic cycle
    np.testing.assert_allclose(fit.means, model.means, atol=0.05)
    np.testing.assert_allclose(fit.covariances, model.covariances, atol=0.05)


def test_supervised_is_the_closed_form_mle_and_handles_censoring():
    # two demonstrations with hand-counted segments; nonparametric durations (Kaplan-Meier)
    labels1 = np.array([0] * 3 + [1] * 2 + [0] * 2 + [1] * 4)  # last segment (1, 4) censored
    labels2 = np.array([1] * 2 + [0] * 3 + [1] * 1)  # last (1, 1) censored
    rng = np.random.default_rng(0)
    demos = [Demonstration(rng.normal(size=(lab.size, 1)) + lab[:, None], lab) for lab in (labels1, labels2)]
    spec = HSMMSpec(("x", "y"), 5, "diagonal", "nonparametric")
    fit = H.fit_supervised(demos, spec)
    np.testing.assert_allclose(fit.initial, [0.5, 0.5])
    # phase x: completed durations 3, 2, 3 -> pmf (0, 1/3, 2/3, 0, 0)
    np.testing.assert_allclose(fit.durations[0].probabilities, [0, 1 / 3, 2 / 3, 0, 0], atol=1e-12)
    # phase y: completed 2, 2; censored >= 4, >= 1. Kaplan-Meier: age 1: 4 at risk, none end;
    # age 2: 3 at risk, 2 end -> h = 2/3; age 3: 1 at risk, survives -> h = 0; age 4: nobody
    # observed at risk (the censored one stops there) -> the remaining 1/3 ends at age 4 (an MLE:
    # no mass beyond the longest observed duration). pmf = (0, 2/3, 0, 1/3, 0)
    np.testing.assert_allclose(fit.durations[1].probabilities, [0, 2 / 3, 0, 1 / 3, 0], atol=1e-12)
    y = np.concatenate([d.features for d in demos])[:, 0]
    lab = np.concatenate([labels1, labels2])
    assert fit.means[0, 0] == pytest.approx(y[lab == 0].mean())
    assert fit.covariances[1, 0] == pytest.approx(y[lab == 1].var() + HSMMTrainingConfig().covariance_floor)
    # the parametric fit is the maximiser of the censored likelihood: compare with a brute-force
    # scalar search on the same data using scipy's Poisson
    pspec = HSMMSpec(("x", "y"), 5, "diagonal", "poisson")
    pfit = H.fit_supervised(demos, pspec)

    def negll(lam):
        pmf = stats.poisson(lam).pmf(np.arange(5))
        pmf /= pmf.sum()
        sf = lambda d: pmf[d - 1 :].sum()  # noqa: E731
        return -(np.log(pmf[[1, 1]]).sum() + np.log(sf(4)) + np.log(sf(1)))

    ref = optimize.minimize_scalar(negll, bounds=(1e-3, 20), method="bounded", options={"xatol": 1e-10})
    assert pfit.durations[1].rate == pytest.approx(ref.x, rel=1e-4)


# --------------------------------------------------------------------------------------------
# unsupervised EM
# --------------------------------------------------------------------------------------------


def match_phases(true_means, fit_means):
    cost = ((true_means[:, None, :] - fit_means[None]) ** 2).sum(-1)
    _, col = optimize.linear_sum_assignment(cost)
    return col  # fitted index of each true phase


EM_TRUE_DURATIONS = (GaussianDuration(20.0, 4.0), PoissonDuration(30.0), GaussianDuration(15.0, 6.0))


def _em_fit(n_demos, n_steps):
    true = three_phase_model(EM_TRUE_DURATIONS)
    demos = [true.sample(n_steps, np.random.default_rng(300 + i)) for i in range(n_demos)]
    spec = HSMMSpec(true.phases, 80, "full", "gaussian")
    init = H.initial_model([Demonstration(d.features) for d in demos], spec, np.random.default_rng(1))
    res = H.fit_em([d.features for d in demos], init, HSMMTrainingConfig(max_iterations=60, tolerance=1e-6))
    return true, res, match_phases(true.means, res.model.means)


def test_em_from_kmeans_start_recovers_the_model():
    # fitted family: discretised Gaussian for all three phases (the middle one is generated as a
    # shifted Poisson, so only its mean is comparable); 6000 steps ~ 100 segments per phase
    true, res, perm = _em_fit(3, 2000)
    lls = np.array(res.log_likelihoods)
    # EM never decreases the likelihood (up to rounding of a ~1e4-nat sum)
    assert np.all(np.diff(lls) >= -1e-8 * abs(lls[-1]))
    assert res.converged
    fit = res.model
    # duration means within 10% of the truth (measured: 20.39 / 30.51 / 14.56 vs 20.0 / 31.0 /
    # 15.13, the last being the mean of N(15, 6) truncated to 1..80);
    # the stds need more data for 10% (see the slow test below)
    for i, t in enumerate(true.durations):
        got, want = fit.durations[perm[i]].mean(80), t.mean(80)
        assert abs(got - want) <= 0.10 * want, (i, got, want)
    np.testing.assert_allclose(fit.transition[np.ix_(perm, perm)], CYCLE3, atol=0.02)
    np.testing.assert_allclose(fit.means[perm], true.means, atol=0.1)
    # and the learned model filters fresh sequences (phases relabelled) as well as required
    fresh = [true.sample(1500, np.random.default_rng(400 + i)) for i in range(2)]
    relabelled = [Demonstration(d.features, perm[d.labels]) for d in fresh]
    assert filter_accuracy(fit, relabelled) >= 0.90


@pytest.mark.slow
def test_em_recovers_both_gaussian_duration_parameters_with_more_data():
    # 30 000 steps ~ 500 segments per phase: sampling sd of a std estimate ~ 3%, so 10% is a
    # 3-sigma bound (measured: std 4.00 / 6.09 vs 4 / 6; means 19.8 / 14.1 vs 20 / 15)
    true, res, perm = _em_fit(5, 6000)
    for i in (0, 2):
        g, t = res.model.durations[perm[i]], true.durations[i]
        assert abs(g.mean_steps - t.mean_steps) <= 0.10 * t.mean_steps
        assert abs(g.std_steps - t.std_steps) <= 0.10 * t.std_steps
    assert abs(res.model.durations[perm[1]].mean(80) - 31.0) <= 3.1


def test_em_keeps_structural_zeros_and_is_deterministic():
    true = three_phase_model(KNOWN_DURATIONS)
    demos = [true.sample(600, np.random.default_rng(i)) for i in range(2)]
    spec = HSMMSpec(true.phases, 80, "diagonal", "poisson")
    a = H.initial_model(demos, spec, np.random.default_rng(7))
    b = H.initial_model(demos, spec, np.random.default_rng(7))
    np.testing.assert_array_equal(a.means, b.means)
    # impose the cycle as structure
    start = HSMM(a.phases, a.initial, CYCLE3, a.means, a.covariances, a.durations, a.d_max, "diagonal")
    cfg = HSMMTrainingConfig(max_iterations=5, transition_pseudocount=0.5)
    r1 = H.fit_em(demos, start, cfg)
    r2 = H.fit_em(demos, start, cfg)
    assert r1.log_likelihoods == r2.log_likelihoods
    np.testing.assert_array_equal(r1.model.means, r2.model.means)
    assert np.all(r1.model.transition[CYCLE3 == 0] == 0)


def test_sampling_is_deterministic_with_a_seed():
    model = three_phase_model(KNOWN_DURATIONS)
    a = model.sample(500, np.random.default_rng(42))
    b = model.sample(500, np.random.default_rng(42))
    c = model.sample(500, np.random.default_rng(43))
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert not np.array_equal(a.features, c.features)
    # segments never exceed d_max for truncated families
    for _, g in itertools.groupby(a.labels):
        assert len(list(g)) <= model.d_max


# --------------------------------------------------------------------------------------------
# duration families against scipy
# --------------------------------------------------------------------------------------------


def test_duration_pmfs_match_scipy():
    d_max = 60
    d = np.arange(1, d_max + 1)
    ref = stats.poisson(12.5).pmf(d - 1)
    np.testing.assert_allclose(PoissonDuration(12.5).pmf(d_max), ref / ref.sum(), rtol=1e-10)
    ref = stats.nbinom(3.5, 0.2).pmf(d - 1)
    np.testing.assert_allclose(NegativeBinomialDuration(3.5, 0.2).pmf(d_max), ref / ref.sum(), rtol=1e-10)
    g = stats.norm(20, 6)
    # differences of the cdf below the mean, of the survival function above (no cancellation)
    ref = np.where(d < 20, g.cdf(d + 0.5) - g.cdf(d - 0.5), g.sf(d - 0.5) - g.sf(d + 0.5))
    np.testing.assert_allclose(GaussianDuration(20, 6).pmf(d_max), ref / ref.sum(), rtol=1e-9)
    ref = stats.geom(0.1).pmf(d)
    np.testing.assert_allclose(GeometricDuration(0.1).pmf(d_max), ref, rtol=1e-12)
    assert GeometricDuration(0.1).mean(d_max) == pytest.approx(stats.geom(0.1).mean())
    # what truncation removes: the untruncated tail beyond d_max (computed as 1 - sum, so
    # accurate to ~1e-15 absolute)
    assert PoissonDuration(12.5).mass_beyond(d_max) == pytest.approx(stats.poisson(12.5).sf(d_max - 1), abs=1e-14)
    assert PoissonDuration(80.0).mass_beyond(d_max) == pytest.approx(stats.poisson(80.0).sf(d_max - 1), rel=1e-9)
    assert GeometricDuration(0.1).mass_beyond(d_max) == pytest.approx(0.9**d_max, rel=1e-9)
    # far tail of the discretised Gaussian stays finite in log space
    assert np.isfinite(GaussianDuration(5, 0.5).log_pmf(200)[-1])


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(0.0, 1.0), min_size=1, max_size=30).filter(lambda v: sum(v) > 0.01),
)
def test_hazard_pmf_round_trip(values):
    pmf = np.asarray(values) / sum(values)
    dm = NonparametricDuration(tuple(pmf))
    h = dm.hazard(len(pmf))
    assert np.all((h >= 0) & (h <= 1)) and h[-1] == 1.0
    np.testing.assert_allclose(dm.pmf(len(pmf)), pmf, atol=1e-12)


# --------------------------------------------------------------------------------------------
# emissions, persistence, configuration
# --------------------------------------------------------------------------------------------


def test_log_emission_matches_scipy_and_diagonal_equals_full():
    rng = np.random.default_rng(4)
    full = random_model(rng, 3, 4, [PoissonDuration(5.0)] * 3, 20)
    ys = rng.normal(size=(10, 4))
    ref = np.array([[stats.multivariate_normal(full.means[k], full.covariances[k]).logpdf(y) for k in range(3)] for y in ys])
    np.testing.assert_allclose(full.log_emission(ys), ref, rtol=1e-12)
    np.testing.assert_allclose(full.log_emission(ys[0]), ref[0], rtol=1e-12)
    var = rng.random((3, 4)) + 0.5
    diag = HSMM(full.phases, full.initial, full.transition, full.means, var, full.durations, 20, "diagonal")
    as_full = HSMM(full.phases, full.initial, full.transition, full.means, np.stack([np.diag(v) for v in var]), full.durations, 20)
    np.testing.assert_allclose(diag.log_emission(ys), as_full.log_emission(ys), rtol=1e-12)


def test_save_load_and_mapping_round_trip(tmp_path):
    model = three_phase_model(KNOWN_DURATIONS)
    path = model.save(tmp_path / "phases.json")
    back = HSMM.load(path)
    ys = model.sample(50, np.random.default_rng(0)).features
    np.testing.assert_array_equal(H.forward(back, ys)[0], H.forward(model, ys)[0])
    assert back.durations == model.durations
    # TOML-style: durations as a table keyed by phase
    data = model.to_mapping()
    data["durations"] = {p: d.to_mapping() for p, d in zip(model.phases, model.durations)}
    assert HSMM.from_mapping(data).durations == model.durations
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ConfigError, match="format"):
        HSMM.load(tmp_path / "bad.json")


def test_packaged_config_loads():
    spec, training = H.load_hsmm_config()
    assert spec.phases[0] == "approach" and spec.d_max >= 1
    assert training.max_iterations >= 1


# --------------------------------------------------------------------------------------------
# errors name the field
# --------------------------------------------------------------------------------------------


def _kwargs(**over):
    base = dict(
        phases=("a", "b", "c"),
        initial=np.full(3, 1 / 3),
        transition=CYCLE3,
        means=np.zeros((3, 2)),
        covariances=np.stack([np.eye(2)] * 3),
        durations=(PoissonDuration(3.0),) * 3,
        d_max=10,
    )
    base.update(over)
    return base


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(transition=np.array([[0, 0.5, 0.4], [0, 0, 1], [1, 0, 0]])), r"transition\[0\].*sum to 1"),
        (dict(transition=np.array([[0.2, 0.8, 0], [0, 0, 1], [1, 0, 0]])), r"transition\[0\]\[0\].*self-transitions"),
        (dict(transition=np.array([[0, 1.5, -0.5], [0, 0, 1], [1, 0, 0]])), r"transition\[0\].*negative"),
        (dict(initial=np.array([0.5, 0.5, 0.5])), "initial"),
        (dict(d_max=0), "d_max"),
        (dict(d_max=2.5), "d_max"),
        (dict(means=np.array([[0, np.nan], [0, 0], [0, 0]])), "means"),
        (dict(covariances=np.stack([np.eye(2), -np.eye(2), np.eye(2)])), r"covariances\[1\].*positive definite"),
        (dict(durations=(PoissonDuration(3.0),) * 2), "durations"),
        (dict(durations=(NonparametricDuration((0.5, 0.5)),) + (PoissonDuration(3.0),) * 2), r"durations\[0\].*d_max"),
        (dict(phases=("a", "a", "c")), "phases"),
        (dict(covariance_type="spherical"), "covariance_type"),
    ],
)
def test_model_validation_errors_name_the_field(over, match):
    with pytest.raises(ParameterError, match=match):
        HSMM(**_kwargs(**over))


def test_duration_and_input_errors():
    with pytest.raises(ParameterError, match=r"non-negative; probabilities\[1\]"):
        NonparametricDuration((0.6, -0.1, 0.5))
    with pytest.raises(ParameterError, match="sum to 1"):
        NonparametricDuration((0.6, 0.1))
    with pytest.raises(ParameterError, match="end_probability"):
        GeometricDuration(0.0)
    with pytest.raises(ParameterError, match="rate"):
        PoissonDuration(-1.0)
    with pytest.raises(ParameterError, match="std_steps"):
        GaussianDuration(10.0, 0.0)
    with pytest.raises(ConfigError, match="family"):
        H.duration_from_mapping({"family": "weibull", "shape": 2})
    with pytest.raises(ConfigError, match="unknown key"):
        H.duration_from_mapping({"family": "poisson", "lambda": 2})
    model = HSMM(**_kwargs())
    f = HSMMFilter(model)
    with pytest.raises(ParameterError, match="features.*NaN|features.*finite"):
        f.update([0.0, np.nan])
    with pytest.raises(ParameterError, match=r"features must have shape \(2,\)"):
        f.update([0.0, 1.0, 2.0])
    with pytest.raises(ParameterError, match=r"features\[3, 1\]"):
        Demonstration(np.vstack([np.zeros((3, 2)), [[0.0, np.inf]]]))
    with pytest.raises(ParameterError, match="labels"):
        Demonstration(np.zeros((3, 2)), np.array([0, 1]))
    spec = HSMMSpec(("a", "b", "c"), 3, "full", "poisson")
    with pytest.raises(ParameterError, match=r"segment of phase 'a' lasts 4 steps > d_max = 3"):
        H.fit_supervised([Demonstration(np.zeros((6, 2)), np.array([0, 0, 0, 0, 1, 2]))], spec)
    with pytest.raises(ParameterError, match="labels"):
        H.fit_supervised([Demonstration(np.zeros((6, 2)))], spec)
    with pytest.raises(ParameterError, match="labels must be phase indices"):
        H.fit_supervised([Demonstration(np.zeros((2, 2)), np.array([0, 5]))], spec)
    with pytest.raises(ParameterError, match="n_steps"):
        model.sample(0, np.random.default_rng(0))
    with pytest.raises(ParameterError, match="rng"):
        model.sample(5, 0)
    with pytest.raises(ParameterError, match="d_max"):
        HSMMSpec(("a", "b"), 0)
    with pytest.raises(ParameterError, match="covariance_floor"):
        HSMMTrainingConfig(covariance_floor=0.0)
    with pytest.raises(ConfigError, match="unknown key"):
        build(HSMMTrainingConfig, {"max_iter": 3})


# --------------------------------------------------------------------------------------------
# numerical robustness
# --------------------------------------------------------------------------------------------


def test_filter_survives_outliers_and_impossible_looking_observations():
    # durations of exactly 3 steps, a fixed cycle, start in phase a: the first observations sit
    # 100 sigma from a's mean at b's mean, where the predicted mass is 0 -> the scaled step
    # must fall back to the shift over occupiable phases instead of dividing 0 by 0
    exact3 = NonparametricDuration((0.0, 0.0, 1.0))
    model = HSMM(("a", "b", "c"), np.array([1.0, 0.0, 0.0]), CYCLE3, np.array([[0.0], [100.0], [-100.0]]),
                 np.ones((3, 1)), (exact3,) * 3, 3, "diagonal")
    f = HSMMFilter(model)
    for t, y in enumerate([100.0, 100.0, 100.0, 0.0, 1e4, 0.0]):
        est = f.update([y])
        # the phase is fully determined by the clock: a a a b b b
        assert est.phase == "ab"[t // 3] and est.confidence == 1.0
        assert math.isfinite(f.log_likelihood)
    post, ll = H.forward(model, np.array([[100.0], [100.0], [100.0], [0.0], [1e4], [0.0]]))
    assert ll == pytest.approx(f.log_likelihood, rel=1e-12)
    np.testing.assert_array_equal(post.argmax(axis=1), [0, 0, 0, 1, 1, 1])


def test_long_sequence_stays_normalised_and_labels_by_name_fit_alike():
    model = three_phase_model(KNOWN_DURATIONS)
    demo = model.sample(20000, np.random.default_rng(9))
    post, ll = H.forward(model, demo.features)
    np.testing.assert_allclose(post.sum(axis=1), 1.0, atol=1e-12)
    assert math.isfinite(ll) and ll < 0
    spec = HSMMSpec(model.phases, 80, "full", "poisson")
    by_index = H.fit_supervised([demo], spec)
    by_name = H.fit_supervised([Demonstration(demo.features, np.array(model.phases)[demo.labels])], spec)
    np.testing.assert_array_equal(by_index.means, by_name.means)
    assert by_index.durations == by_name.durations

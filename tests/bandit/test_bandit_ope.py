"""Off-policy evaluation (IPS, SNIPS, DR with bootstrap intervals) on a synthetic problem with
known policy values."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.bandit.config import OPEParams
from teleonudge.bandit.lints import LinearTS, LinTSParams
from teleonudge.bandit.ope import LoggedData, NoOverlapError, evaluate, logged_from_records, policy_probabilities
from teleonudge.bandit.records import BanditRecord

# A finite context set, so the true value of a policy is an exact sum.
CONTEXTS = np.array([[1.0, 0.2, -0.5], [1.0, -1.0, 0.3], [1.0, 0.8, 0.9], [1.0, 0.0, -1.2], [1.0, 1.5, 0.1]])
THETA = np.array([[0.2, 0.5, -0.3], [0.0, -0.4, 0.6], [0.4, 0.1, 0.1], [-0.2, 0.8, 0.4]])  # (K, d)
MU = CONTEXTS @ THETA.T  # expected rewards (n_contexts, K)
NOISE = 0.5


def _softmax(z, beta):
    e = np.exp(beta * (z - z.max(axis=1, keepdims=True)))
    return e / e.sum(axis=1, keepdims=True)


LOGGING = _softmax(MU + np.array([0.3, -0.2, 0.0, 0.1]), 1.0)  # a stochastic, mediocre logger
TARGET = 0.85 * np.eye(4)[MU.argmax(axis=1)] + 0.15 / 4  # a near-greedy target policy
TRUE_VALUE = float((TARGET * MU).sum(axis=1).mean())  # contexts uniform


def _log(rng, n, logging=LOGGING):
    c = rng.integers(0, len(CONTEXTS), n)
    u = rng.random(n)
    a = (u[:, None] > np.cumsum(logging[c], axis=1)).sum(axis=1)
    a = np.minimum(a, logging.shape[1] - 1)
    r = MU[c, a] + NOISE * rng.standard_normal(n)
    return c, LoggedData(CONTEXTS[c], a, r, logging[c, a], 4, logging_probabilities=logging[c])


def test_estimators_are_unbiased_and_cover_the_true_value_over_200_seeds():
    params = OPEParams(n_bootstrap=300, confidence=0.95)
    est = {k: [] for k in ("ips", "snips", "dr")}
    cover = {k: 0 for k in est}
    for seed in range(200):
        rng = np.random.default_rng(seed)
        c, data = _log(rng, 300)
        out = evaluate(data, TARGET[c], params, rng)
        for k, e in out.items():
            est[k].append(e.value)
            cover[k] += e.contains(TRUE_VALUE)
            assert e.lower <= e.value <= e.upper
    for k, vals in est.items():
        vals = np.array(vals)
        se = vals.std(ddof=1) / np.sqrt(len(vals))
        # unbiased: the mean over 200 independent logs is within 3 standard errors of the truth
        assert abs(vals.mean() - TRUE_VALUE) < 3 * se, (k, vals.mean(), TRUE_VALUE, se)
        # 95 % intervals: 200 trials give a binomial sd of 1.5 %; 0.88 allows percentile-
        # bootstrap undercoverage at n = 300 plus 4 sd of chance
        assert cover[k] / 200 >= 0.88, (k, cover[k])
    # DR uses the reward model: it should be the least variable of the three here
    assert np.std(est["dr"]) < np.std(est["ips"])


def test_deterministic_logging_policy_is_refused():
    rng = np.random.default_rng(0)
    greedy = np.eye(4)[(MU + [0.0, 0.0, 0.5, 0.0]).argmax(axis=1)]  # deterministic, not the target's choice
    c, data = _log(rng, 200, logging=greedy)
    with pytest.raises(NoOverlapError, match=r"no overlap: at \d+ of 200 logged rows"):
        evaluate(data, TARGET[c], OPEParams(n_bootstrap=50), rng)
    # only the logged propensities (no full distributions): refused the same way
    bare = LoggedData(data.contexts, data.actions, data.rewards, data.propensities, 4)
    with pytest.raises(NoOverlapError, match="deterministic logged choice"):
        evaluate(bare, TARGET[c], OPEParams(n_bootstrap=50), rng)
    # evaluating the logging policy itself on its own logs is fine (full overlap)
    out = evaluate(data, greedy[c], OPEParams(n_bootstrap=50), rng)
    assert out["ips"].value == pytest.approx(data.rewards.mean())


def test_bad_inputs_are_refused():
    rng = np.random.default_rng(1)
    c, data = _log(rng, 50)
    with pytest.raises(ValueError, match="rows must sum to 1"):
        evaluate(data, np.full((50, 4), 0.3), OPEParams(n_bootstrap=20), rng)
    with pytest.raises(ValueError, match=r"propensities must lie in \(0, 1\]"):
        LoggedData(data.contexts, data.actions, data.rewards, np.zeros(50), 4)
    with pytest.raises(ValueError, match="shape"):
        evaluate(data, TARGET[c][:10], OPEParams(n_bootstrap=20), rng)


def _thompson_log(seed: int, n: int):
    rng = np.random.default_rng(seed)
    K = 4
    logger = LinearTS([f"a{i}" for i in range(K)], ["b", "x1", "x2"],
                      LinTSParams(noise_scale=1.0, propensity_samples=1000), rng)
    recs, ctx = [], []
    for t in range(n):
        ci = int(rng.integers(len(CONTEXTS)))
        x = CONTEXTS[ci]
        a = logger.decide(x)
        p = logger.propensities(x, chosen=a)  # what the bandit channels log
        r = float(MU[ci, a] + NOISE * rng.standard_normal())
        recs.append(BanditRecord(policy="bandit", channel="dynamic", phase="p", t=float(t), t_end=t + 1.0,
                                 features=("b", "x1", "x2"), x=tuple(x), actions=tuple(logger.actions),
                                 action=logger.actions[a], allowed=(True,) * K, propensity=float(p[a]),
                                 propensities=tuple(p), reward=r))
        ctx.append(ci)
        if t % 3 == 0:  # learn slowly, so the logger stays stochastic
            logger.update(a, x, r)
    return logger, recs, np.array(ctx), rng


def test_thompson_logs_with_monte_carlo_propensities_evaluate_a_new_policy():
    """End to end: a Thompson-sampling logger records MC propensities (as the bandit channels
    do); IPS/SNIPS/DR on those logs estimate the value of a greedy target policy without bias
    (mean over independent logs within 3 standard errors)."""
    K = 4
    # a deterministic greedy target: its actions are ones the logger takes often, so MC
    # propensities are positive wherever the target acts (a target spreading mass on actions
    # the logger's MC estimate never drew is refused as no-overlap, see ope.check_overlap)
    target = np.eye(K)[MU.argmax(axis=1)]
    truth = float((target * MU).sum(axis=1).mean())  # contexts are drawn uniformly
    vals = {k: [] for k in ("ips", "snips", "dr")}
    for seed in range(8):
        logger, recs, ctx, rng = _thompson_log(seed, 600)
        data = logged_from_records(recs)
        out = evaluate(data, target[ctx], OPEParams(n_bootstrap=200), rng)
        for k, e in out.items():
            vals[k].append(e.value)
    for k, v in vals.items():
        v = np.array(v)
        assert abs(v.mean() - truth) < 3 * v.std(ddof=1) / np.sqrt(len(v)) + 1e-3, (k, v.mean(), truth)
    # the target probabilities of a LinearTS policy come from the same MC machinery
    P = policy_probabilities(logger, CONTEXTS, n_samples=500, rng=np.random.default_rng(0))
    assert np.allclose(P.sum(axis=1), 1.0)
    assert (P >= 0).all()

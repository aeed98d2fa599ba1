"""Learning on a synthetic linear-payoff problem (d = 6, K = 12, Gaussian noise), and the
warm start from a deterministic policy's logs (thesis 4.3.3, eq. 4.32)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from teleonudge.bandit.lints import LinearTS, LinTSParams, ridge_statistics
from teleonudge.bandit.records import BanditRecord, JsonlRecordWriter, read_records
from teleonudge.bandit.synthetic import LinearPayoffProblem

D, K, NOISE = 6, 12, 0.5
ACTIONS = [f"a{i}" for i in range(K)]
FEATURES = [f"x{i}" for i in range(D)]


def _run(seed: int, policy: str, rounds: int, prior=None) -> np.ndarray:
    """Cumulative pseudo-regret sum_t max_a mu(x_t, a) - mu(x_t, a_t) of one run."""
    env = LinearPayoffProblem(D, K, NOISE, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 10_000)
    model = LinearTS(ACTIONS, FEATURES, LinTSParams(regularization=1.0, noise_scale=NOISE,
                                                     exploit_only=(policy == "epsilon_greedy")), rng)
    if prior is not None:
        model.set_statistics(*prior)
    regret = np.empty(rounds)
    for t in range(rounds):
        x = env.context()
        mu = env.expected(x)
        if policy == "uniform":
            a = int(rng.integers(K))
        elif policy == "epsilon_greedy" and rng.random() < 0.1:  # epsilon = 0.1 on ridge means
            a = int(rng.integers(K))
        else:
            a = model.decide(x)
        r = env.reward(x, a)
        if policy != "uniform":
            model.update(a, x, r)
        regret[t] = mu.max() - mu[a]
    return np.cumsum(regret)


def _check_learning(n_seeds: int) -> None:
    curves = {p: np.mean([_run(s, p, 5000) for s in range(n_seeds)], axis=0)
              for p in ("thompson", "epsilon_greedy", "uniform")}
    ts = curves["thompson"]
    ratio = ts[4999] / ts[999]
    # linear regret would give 5; ~sqrt(5) = 2.2 is the sqrt(T) rate; measured ~1.3
    assert ratio < 2.5, ratio
    for base in ("epsilon_greedy", "uniform"):
        assert ts[999] < curves[base][999] and ts[4999] < curves[base][4999], (base, ts[4999], curves[base][4999])
    assert curves["uniform"][4999] / curves["uniform"][999] == pytest.approx(5.0, rel=0.1)  # sanity of the meter


def test_regret_is_sublinear_and_beats_baselines_fast():
    _check_learning(n_seeds=4)


@pytest.mark.slow
def test_regret_is_sublinear_and_beats_baselines_20_seeds():
    _check_learning(n_seeds=20)


def _expert_logs(seed: int, n: int) -> list[BanditRecord]:
    """A hand-crafted deterministic policy: argmax of a coarse, biased guess of the payoffs
    (the true parameters plus a large error), logged with propensity 1."""
    env = LinearPayoffProblem(D, K, NOISE, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 20_000)
    guess = env.theta + 0.6 * rng.standard_normal(env.theta.shape) / np.sqrt(D)
    out = []
    for t in range(n):
        x = env.context()
        a = int(np.argmax(guess @ x))
        out.append(BanditRecord(policy="heuristic", channel="dynamic", phase="synthetic", t=float(t), t_end=t + 1.0,
                                features=tuple(FEATURES), x=tuple(x), actions=tuple(ACTIONS), action=ACTIONS[a],
                                allowed=(True,) * K, propensity=1.0, reward=env.reward(x, a)))
    return out


def test_warm_start_from_heuristic_logs_beats_cold_start_over_200_rounds(tmp_path):
    cold, warm = [], []
    for seed in range(20):
        buf = io.StringIO()
        writer = JsonlRecordWriter(buf)
        for rec in _expert_logs(seed, 300):
            writer(rec)
        # round trip through the JSONL format the CLI reads
        path = tmp_path / f"warm_{seed}.jsonl"
        with open(path, "w") as fh:
            fh.write(buf.getvalue())
        recs = list(read_records(path))
        X = np.array([r.x for r in recs])
        a = np.array([r.action_index for r in recs])
        r = np.array([r.reward for r in recs])
        prior = ridge_statistics(X, a, r, K, 1.0)  # eq. 4.32
        cold.append(_run(seed, "thompson", 200)[-1])
        warm.append(_run(seed, "thompson", 200, prior=prior)[-1])
    cold, warm = np.array(cold), np.array(warm)
    assert warm.mean() < 0.8 * cold.mean(), (warm.mean(), cold.mean())
    assert (warm < cold).mean() >= 0.7  # better on most problems, not just on average

"""Benchmark: one linear-Thompson-sampling decision and one update at d = 15, K = 12 —
teleonudge.bandit.lints.LinearTS vs MABWiser's LinTS, on the same data in the same run.

Both models are fitted to the same warm-up data, then receive the same stream of (action,
context, reward) updates; after the stream their posterior means (ridge estimates
A^-1 b) are compared. Times are the best over repeats of the mean per-call time.

    python benchmarks/bandit.py [--quick]

The last line printed is one JSON object with the figures decide_us, update_us,
mabwiser_decide_us, mabwiser_update_us, decide_speedup, update_speedup, max_mean_diff, and
recommender_decide_us / recommender_observe_us: the whole BanditRecommender (features, cool-downs,
budgets, both channels' Thompson draws and Monte-Carlo propensities, records) per call, as the
nudge manager calls it at f_nudge (observe the last decision's outcome, then decide on its
snapshot), on snapshots of the synthetic reaching world (no peer: MABWiser has no such layer).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from importlib import metadata

import numpy as np

from teleonudge.bandit.config import BanditConfig
from teleonudge.bandit.lints import LinearTS, LinTSParams
from teleonudge.bandit.recommender import BanditRecommender
from teleonudge.bandit.synthetic import ReachingWorld

D_FEATURES = 15
K_ACTIONS = 12
LAMBDA = 1.0
NOISE = 0.5


def _per_call_us(fn, n: int, repeats: int) -> float:
    """Best over ``repeats`` blocks of the mean wall time of ``n`` calls [us] (the best block
    is the one least disturbed by other processes on a shared machine)."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        out.append((time.perf_counter() - t0) / n * 1e6)
    return min(out)


def recommender_costs(n_trials: int, repeats: int) -> tuple[float, float, int]:
    """(decide us, observe us, calls) of BanditRecommender per call: snapshots recorded from
    closed-loop trials in the reaching world, replayed on fresh recommenders with the same seeds
    (the same decisions); best over ``repeats`` passes."""
    config = BanditConfig.load()
    trials = []
    for k in range(n_trials):
        world = ReachingWorld(np.random.default_rng(500 + k))
        rec = BanditRecommender(config, np.random.default_rng(k))
        snap, outcomes = world.snapshot(), []
        for _ in range(60):
            outcome = world.step(rec.decide(snap))
            rec.observe(outcome)
            outcomes.append(outcome)
            snap = outcome.snapshot
            if outcome.trial_done:
                break
        trials.append(outcomes)
    best_d = best_o = float("inf")
    n = sum(len(o) for o in trials)
    for _ in range(repeats):
        td = to = 0.0
        for k, outcomes in enumerate(trials):
            rec = BanditRecommender(config, np.random.default_rng(k))
            for outcome in outcomes:
                t0 = time.perf_counter()
                rec.observe(outcome)
                t1 = time.perf_counter()
                rec.decide(outcome.snapshot)
                t2 = time.perf_counter()
                to += t1 - t0
                td += t2 - t1
        best_d, best_o = min(best_d, td / n * 1e6), min(best_o, to / n * 1e6)
    return best_d, best_o, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls (smoke test)")
    args = ap.parse_args(argv)
    # many short blocks, best block kept: on a shared machine some blocks run undisturbed
    n_ours, n_peer, repeats = (400, 40, 5) if args.quick else (400, 40, 60)

    try:
        from mabwiser.mab import MAB, LearningPolicy
    except ImportError:  # pragma: no cover
        print("benchmarks/bandit.py needs MABWiser: pip install 'teleonudge[bench]'", file=sys.stderr)
        return 2

    rng = np.random.default_rng(20261213)
    d, K = D_FEATURES, K_ACTIONS
    theta = rng.standard_normal((K, d)) / np.sqrt(d)
    n_warm = 600
    X_warm = rng.standard_normal((n_warm, d))
    a_warm = rng.integers(0, K, n_warm)
    r_warm = np.einsum("nd,nd->n", X_warm, theta[a_warm]) + NOISE * rng.standard_normal(n_warm)
    n_stream = max(n_ours, n_peer) * repeats
    X = rng.standard_normal((n_stream, d))
    a_stream = rng.integers(0, K, n_stream)
    r_stream = np.einsum("nd,nd->n", X, theta[a_stream]) + NOISE * rng.standard_normal(n_stream)

    ours = LinearTS([f"arm{k}" for k in range(K)], [f"x{i}" for i in range(d)],
                    LinTSParams(regularization=LAMBDA, noise_scale=NOISE), np.random.default_rng(1))
    ours.update_batch(a_warm, X_warm, r_warm)
    peer = MAB(arms=list(range(K)), learning_policy=LearningPolicy.LinTS(alpha=NOISE, l2_lambda=LAMBDA), seed=1)
    peer.fit(decisions=a_warm, rewards=r_warm, contexts=X_warm)

    # --- decisions (no state change) ---
    def ours_decide(n: int) -> None:
        dec = ours.decide
        for i in range(n):
            dec(X[i])

    def peer_decide(n: int) -> None:
        for i in range(n):
            peer.predict(X[i : i + 1])

    decide_us = _per_call_us(ours_decide, n_ours, repeats)
    peer_decide_us = _per_call_us(peer_decide, n_peer, repeats)
    allowed = np.ones(K, dtype=bool)
    allowed[::3] = False

    def ours_decide_masked(n: int) -> None:
        dec = ours.decide
        for i in range(n):
            dec(X[i], allowed)

    decide_masked_us = _per_call_us(ours_decide_masked, n_ours, repeats)

    # --- updates: both consume the same stream, in the same order ---
    pos = {"ours": 0, "peer": 0}

    def ours_update(n: int) -> None:
        upd = ours.update
        i0 = pos["ours"]
        for i in range(i0, i0 + n):
            upd(int(a_stream[i]), X[i], float(r_stream[i]))
        pos["ours"] = i0 + n

    def peer_update(n: int) -> None:
        i0 = pos["peer"]
        for i in range(i0, i0 + n):
            peer.partial_fit(decisions=a_stream[i : i + 1], rewards=r_stream[i : i + 1], contexts=X[i : i + 1])
        pos["peer"] = i0 + n

    update_us = _per_call_us(ours_update, n_ours, repeats)
    peer_update_us = _per_call_us(peer_update, n_peer, repeats)
    # bring both to the same data: the peer saw fewer stream rows while being timed
    n_seen = max(pos.values())
    for who, i0 in list(pos.items()):
        if who == "ours":
            ours.update_batch(a_stream[i0:n_seen], X[i0:n_seen], r_stream[i0:n_seen])
        elif i0 < n_seen:
            peer.partial_fit(decisions=a_stream[i0:n_seen], rewards=r_stream[i0:n_seen], contexts=X[i0:n_seen])
    peer_means = np.stack([peer._imp.arm_to_model[k].beta for k in range(K)])
    max_mean_diff = float(np.abs(ours.mean() - peer_means).max())

    rec_decide_us, rec_observe_us, rec_calls = recommender_costs(2 if args.quick else 6, 2 if args.quick else 5)

    figures = {
        "recommender_decide_us": round(rec_decide_us, 1),
        "recommender_observe_us": round(rec_observe_us, 1),
        "recommender_calls": rec_calls,
        "decide_us": round(decide_us, 2),
        "update_us": round(update_us, 2),
        "mabwiser_decide_us": round(peer_decide_us, 2),
        "mabwiser_update_us": round(peer_update_us, 2),
        "decide_speedup": round(peer_decide_us / decide_us, 1),
        "update_speedup": round(peer_update_us / update_us, 1),
        "max_mean_diff": max_mean_diff,
        "decide_masked_us": round(decide_masked_us, 2),
        "observations": int(n_warm + n_seen),
    }
    print(f"d={d} K={K}: ours decide {decide_us:.1f} us (masked {decide_masked_us:.1f}), update {update_us:.1f} us; "
          f"MABWiser decide {peer_decide_us:.1f} us, update {peer_update_us:.1f} us; "
          f"max |mu_ours - beta_mabwiser| = {max_mean_diff:.2e} after {n_warm + n_seen} observations; "
          f"BanditRecommender decide {rec_decide_us:.0f} us, observe {rec_observe_us:.0f} us per call ({rec_calls} calls)")
    versions = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "mabwiser": metadata.version("mabwiser"),
        "teleonudge": metadata.version("teleonudge"),
    }
    print(json.dumps({"benchmark": "bandit", "figures": figures, "peer": "mabwiser LinTS", "versions": versions}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""HSMM phase inference and intent inference: cost per step, and the HSMM against hmmlearn.

Ours vs hmmlearn's GaussianHMM on the same HMM (an HSMM with geometric durations is exactly an
HMM, see follower/hsmm.py): log-likelihood (forward) and smoothed posteriors (forward-backward)
must agree, and both are timed on the same sequence. Then the explicit-duration costs that
hmmlearn cannot do: the online filter step and a forward pass at K = 5 phases, d_max = 200,
d = 6 features (full covariance), one EM iteration, and an intent update over 8 parts.

    python benchmarks/hsmm_intent.py [--quick]

Last line: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from teleonudge.follower import hsmm as H
from teleonudge.follower.intent import IntentConfig, IntentFilter


def _best(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` calls [s] (best-of to drop scheduler noise)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _model(rng, k, dim, durations, d_max) -> H.HSMM:
    a = rng.random((k, k)) + 0.1
    np.fill_diagonal(a, 0.0)
    a /= a.sum(axis=1, keepdims=True)
    means = rng.normal(size=(k, dim)) * 1.5
    m = rng.normal(size=(k, dim, dim)) * 0.4
    cov = m @ np.swapaxes(m, 1, 2) + 0.5 * np.eye(dim)
    return H.HSMM(tuple(f"p{i}" for i in range(k)), np.full(k, 1.0 / k), a, means, cov, tuple(durations), d_max)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes for a smoke test")
    args = parser.parse_args()
    quick = args.quick
    rng = np.random.default_rng(0)
    figures: dict[str, float] = {}

    # ---- peer: the same HMM in hmmlearn --------------------------------------------------
    import hmmlearn
    from hmmlearn.hmm import GaussianHMM

    k, dim = 5, 6
    q = rng.uniform(0.02, 0.2, size=k)
    geo = _model(rng, k, dim, [H.GeometricDuration(float(x)) for x in q], 1)
    steps = 2000 if quick else 20000
    ys = geo.sample(steps, np.random.default_rng(1)).features
    peer = GaussianHMM(n_components=k, covariance_type="full", init_params="", params="", implementation="scaling")
    peer.startprob_ = np.asarray(geo.initial)
    peer.transmat_ = geo.hmm_transition()
    peer.means_ = np.asarray(geo.means)
    peer.covars_ = np.asarray(geo.covariances)
    ll_ours = H.forward(geo, ys)[1]
    ll_peer = float(peer.score(ys))
    figures["hmm_loglik_rel_diff"] = abs(ll_ours - ll_peer) / abs(ll_peer)
    post_ours = H.smooth(geo, ys)[0]
    post_peer = peer.predict_proba(ys)
    figures["hmm_smoothed_max_abs_diff"] = float(np.abs(post_ours - post_peer).max())
    rep = 2 if quick else 3
    figures["hmm_forward_us_per_step"] = _best(lambda: H.forward(geo, ys), rep) / steps * 1e6
    figures["hmmlearn_forward_us_per_step"] = _best(lambda: peer.score(ys), rep) / steps * 1e6

    # ---- explicit durations: online filter, forward pass, EM iteration -------------------
    d_max = 200
    durs = [H.NegativeBinomialDuration(4.0, 4.0 / (4.0 + m)) for m in (30, 50, 20, 60, 40)]
    model = _model(rng, k, dim, durs, d_max)
    n_online = 500 if quick else 5000
    demo = model.sample(n_online, np.random.default_rng(2))
    filt = H.HSMMFilter(model)

    def online() -> None:
        filt.reset()
        for y in demo.features:
            filt.update(y)

    figures["hsmm_filter_step_us"] = _best(online, rep) / n_online * 1e6
    figures["hsmm_forward_us_per_step"] = _best(lambda: H.forward(model, demo.features), rep) / n_online * 1e6
    figures["hsmm_filter_accuracy"] = float((H.forward(model, demo.features)[0].argmax(1) == demo.labels).mean())

    em_model = _model(rng, 3, 2, [H.GaussianDuration(20, 4), H.GaussianDuration(30, 5), H.GaussianDuration(15, 6)], 80)
    em_demos = [em_model.sample(1000 if quick else 2000, np.random.default_rng(10 + i)) for i in range(3)]
    cfg = H.HSMMTrainingConfig(max_iterations=2, tolerance=0.0)
    figures["hsmm_em_iteration_ms"] = _best(lambda: H.fit_em(em_demos, em_model, cfg), 1) / 2 * 1e3

    # ---- intent ----------------------------------------------------------------------------
    parts = {f"part{i}": rng.uniform(-0.4, 0.4, 3) for i in range(8)}
    intent = IntentFilter(IntentConfig(), order=list(parts))
    n_int = 500 if quick else 5000
    xs = rng.uniform(-0.4, 0.4, (n_int, 3))
    vs = rng.normal(0, 0.1, (n_int, 3))

    def run_intent() -> None:
        intent.reset()
        for x, v in zip(xs, vs):
            intent.update(x, v, parts)

    figures["intent_update_us"] = _best(run_intent, rep) / n_int * 1e6

    figures = {key: float(f"{val:.6g}") for key, val in figures.items()}
    for key, val in figures.items():
        print(f"{key:32s} {val}")
    print(
        json.dumps(
            {
                "benchmark": "hsmm_intent",
                "figures": figures,
                "peer": f"hmmlearn {hmmlearn.__version__} GaussianHMM (scaling) on the HSMM's equivalent HMM",
                "versions": {
                    "python": platform.python_version(),
                    "numpy": np.__version__,
                    "hmmlearn": hmmlearn.__version__,
                },
                "sizes": {"K": k, "d": dim, "d_max": d_max, "hmm_steps": steps, "online_steps": n_online},
            }
        )
    )


if __name__ == "__main__":
    main()

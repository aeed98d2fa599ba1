"""The bandits' compiled Monte-Carlo counting and memoised candidate outcomes against the numpy
formulas they replace: equal exactly (same float operations in the same order, no tolerance)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from teleonudge.bandit import _kernels as K
from teleonudge.bandit.config import BanditConfig
from teleonudge.bandit.dynamic import _OUTCOMES, DynamicChannel
from teleonudge.bandit.heuristic import HeuristicDynamicChooser
from teleonudge.bandit.lints import LinearTS, LinTSParams
from teleonudge.models.vocabulary import AssistParams, AssistRanges

CONFIG = BanditConfig.load()


def _cases(rng, n=200):
    for _ in range(n):
        k = int(rng.integers(1, 14))
        m = int(rng.integers(1, 400))
        mean = rng.normal(0.0, 1.0, k)
        scale = np.abs(rng.normal(0.0, 0.5, k))
        if rng.random() < 0.2:
            scale[rng.integers(0, k)] = 0.0  # exact ties between rows and actions
        z = rng.standard_normal((m, k))
        if rng.random() < 0.2:
            z = np.round(z, 1)  # many ties
        allowed = rng.random(k) < 0.7
        if rng.random() < 0.1:
            allowed[:] = False
        yield mean, scale, z, allowed


def test_argmax_counts_equal_numpys_bincount_of_argmax():
    rng = np.random.default_rng(0)
    for mean, scale, z, allowed in _cases(rng):
        ref = K._argmax_counts_numpy(mean, scale, z, allowed)
        assert np.array_equal(K.argmax_counts(mean, scale, z, allowed), ref)


def test_issue_counts_equal_the_numpy_selection_rule():
    rng = np.random.default_rng(1)
    for mean, scale, z, allowed in _cases(rng):
        k = mean.size
        priority = rng.uniform(0.2, 2.0, k)
        cost_term = 0.1 * rng.uniform(0.0, 1.0, k)
        threshold = float(rng.normal(0.0, 0.5))
        ref = K._issue_counts_numpy(mean, scale, z, allowed, priority, cost_term, threshold)
        got = K.issue_counts(mean, scale, z, allowed, priority, cost_term, threshold)
        assert np.array_equal(got[0], ref[0]) and got[1] == ref[1]


def test_nan_counts_like_numpys_argmax():
    """numpy's argmax picks the first NaN; a NaN best score is never issued."""
    mean, scale = np.array([0.0, np.nan, 1.0]), np.ones(3)
    z = np.zeros((4, 3))
    allowed = np.ones(3, bool)
    assert np.array_equal(K.argmax_counts(mean, scale, z, allowed), K._argmax_counts_numpy(mean, scale, z, allowed))
    got = K.issue_counts(mean, scale, z, allowed, np.ones(3), np.zeros(3), 0.0)
    ref = K._issue_counts_numpy(mean, scale, z, allowed, np.ones(3), np.zeros(3), 0.0)
    assert np.array_equal(got[0], ref[0]) and got[1] == ref[1]


def test_pre_drawn_normals_are_the_documented_stream():
    """Block refills draw v * N(0, 1) as standard_normal((B, K, d)) would, 1 on the mean rows."""
    ts = LinearTS(["a", "b", "c"], ["x0", "x1"], LinTSParams(noise_scale=0.3), np.random.default_rng(5))
    shadow = np.random.default_rng(5)
    for _block in range(3):
        want = 0.3 * shadow.standard_normal((ts.NORMAL_BLOCK, 3, 2))
        for j in range(ts.NORMAL_BLOCK):
            row = ts._normals().reshape(3, 3)
            assert np.array_equal(row[:, :2], want[j]) and np.array_equal(row[:, 2], np.ones(3))


def test_memoised_candidate_outcomes_equal_a_fresh_clamping():
    """DynamicChannel._outcomes (shared across channels) == AssistParams.clamped per action."""
    ranges = AssistRanges.default()
    rng = np.random.default_rng(3)
    channels = [DynamicChannel(CONFIG, HeuristicDynamicChooser(CONFIG, np.random.default_rng(0)),
                               AssistParams.base(), ranges) for _ in range(2)]
    _OUTCOMES.clear()
    for i in range(300):
        values = {}
        for name in ("guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain"):
            lo, hi = getattr(ranges, name)
            values[name] = float(rng.choice([lo, hi, rng.uniform(lo, hi), round(rng.uniform(lo, hi), 2)]))
        current = AssistParams(**values, ranges=ranges)
        for phase, spec in CONFIG.dynamic.phases.items():
            got = channels[i % 2]._outcomes(spec, current)
            for act, (params, clamped, groups, saturated) in zip(spec.actions, got):
                raw = {n: getattr(current, n) for n in values}
                for k, dv in act.delta.items():
                    raw[k] = raw[k] + dv
                want, want_clamped = AssistParams.clamped(raw, ranges)
                assert params == want and clamped == want_clamped
                assert dict(groups) == {g: CONFIG.dynamic.cooldown(g) for g in act.groups}
                assert saturated == (bool(act.groups) and all(getattr(want, g) == getattr(current, g) for g in act.groups))
    assert len(_OUTCOMES) <= 300 * len(CONFIG.dynamic.phases)


def test_config_digest_is_computed_once_and_unchanged():
    cfg = BanditConfig.load()
    first = cfg.digest()
    assert cfg.digest() is first and BanditConfig.load().digest() == first


def test_mean_std_equal_the_norm_of_the_factor_rows():
    """x^T mu_a and v ||R_a x|| (np.linalg.norm) from the scaled mat-vec, bit for bit, for
    d < 8 (in-order sums) and d >= 8 (numpy's pairwise sums)."""
    rng = np.random.default_rng(4)
    for _ in range(300):
        k, d = int(rng.integers(1, 13)), int(rng.integers(1, 40))
        w = rng.normal(0.0, 1.0, k * (d + 1)) * 10.0 ** rng.uniform(-3, 3, k * (d + 1))
        v = float(rng.uniform(0.1, 2.0))
        rows = w.reshape(k, d + 1)
        mean, std = K.mean_std(w, k, d, v)
        assert np.array_equal(mean, rows[:, d])
        assert np.array_equal(std, v * np.linalg.norm(rows[:, :d], axis=1))


# run in a fresh process: in this one earlier tests may have loaded the kernels already
_TRIAL_SCRIPT = textwrap.dedent("""
    import json
    import numpy as np
    from teleonudge.bandit import _kernels as K
    from teleonudge.bandit.config import BanditConfig
    from teleonudge.bandit.recommender import BanditRecommender
    from teleonudge.bandit.synthetic import ReachingWorld

    def signatures():
        return sorted(str(s) for f in (K._argmax_counts_kernel, K._issue_counts_kernel, K._mean_std_kernel)
                      for s in f.nopython_signatures)

    fresh = signatures()
    rec = BanditRecommender(BanditConfig.load(), np.random.default_rng(0))
    loaded = signatures()
    world = ReachingWorld(np.random.default_rng(100))
    s = world.snapshot()
    dynamic = info = 0
    for _ in range(300):
        n = rec.decide(s)
        dynamic += "propensity" in n.diagnostics["dynamic"]
        info += "propensity" in n.diagnostics["info"] or "propensity_none" in n.diagnostics["info"]
        out = world.step(n)
        rec.observe(out)
        s = out.snapshot
        if out.trial_done:
            break
    print(json.dumps({"fresh": fresh, "loaded": loaded, "after": signatures(), "dynamic": dynamic, "info": info}))
""")


@pytest.mark.skipif(not K.COMPILED, reason="needs numba")
def test_recommender_creation_loads_every_kernel_signature_a_trial_uses():
    """BanditRecommender loads the Monte-Carlo kernels when it is created (load_kernels), with
    the argument types its decisions pass: a trial afterwards adds no signature (it would
    otherwise load or compile one at its first decision, inside the running plant loop)."""
    out = subprocess.run([sys.executable, "-c", _TRIAL_SCRIPT], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["fresh"] == []
    assert len(got["loaded"]) == 3  # one signature per kernel
    assert got["dynamic"] > 0 and got["info"] > 0  # both Monte-Carlo paths ran in the trial
    assert got["after"] == got["loaded"]

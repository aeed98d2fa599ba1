"""The per-decision shortcuts of the bandit compute exactly what the plain numpy / functional
forms compute (bit for bit: a study's logs must not change)."""

from __future__ import annotations

import numpy as np

from teleonudge.bandit.dynamic import _mean
from teleonudge.bandit.features import ExponentialFilterBank, ema_step


def test_episode_mean_is_numpys_mean_bit_for_bit():
    rng = np.random.default_rng(4)
    for n in list(range(1, 40)) + [128, 129, 1000]:  # 8+: numpy's pairwise blocks
        for scale in (1e-3, 1.0, 1e6):
            values = (rng.standard_normal(n) * scale).tolist()
            assert _mean(values).hex() == float(np.mean(values)).hex()
    assert _mean([-0.0]).hex() == float(np.mean([-0.0])).hex()


def test_filter_bank_step_is_the_functional_ema_step():
    """Against ema_step per feature: tau > 0 filters, tau = 0 (or negative, or unknown) passes
    the raw value, a first sample and a gap longer than stale_after start afresh."""
    taus = {"a": 0.2, "b": 0.0, "c": 1.5, "d": -1.0}
    bank = ExponentialFilterBank(taus, stale_after=1.0)
    rng = np.random.default_rng(2)
    state: dict[str, float] = {}
    t_prev = None
    t = 0.0
    for step in range(60):
        t += 2.0 if step % 9 == 8 else float(rng.uniform(0.01, 0.4))
        raw = {k: float(rng.standard_normal()) for k in ("a", "b", "c", "d", "e")}
        if t_prev is not None and t - t_prev > 1.0:
            state = {}
        dt = 0.0 if t_prev is None or not state else t - t_prev
        expected = {k: v if k not in state else ema_step(state[k], v, dt, taus.get(k, 0.0)) for k, v in raw.items()}
        out = bank.step(raw, t)
        assert {k: v.hex() for k, v in out.items()} == {k: v.hex() for k, v in expected.items()}
        state.update(expected)
        t_prev = t

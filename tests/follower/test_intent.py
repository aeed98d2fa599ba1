"""Intent inference (thesis 4.3.2, eq. 4.21): the filter against an independent loop-by-loop
evaluation of the stated likelihood and eq. 4.21, convergence when moving straight at a part,
high entropy under ambiguity, changing candidate sets, invariances over random geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from teleonudge.models.config import ConfigError, ParameterError, build
from teleonudge.follower.intent import (
    IntentConfig,
    IntentFilter,
    bayes_filter_step,
    intent_log_likelihood,
    shannon_entropy,
    transition_matrix,
)

UNIFORM = IntentConfig(transition="uniform")
ROW = {f"p{i}": np.array([0.4, y, 0.0]) for i, y in enumerate([-0.15, -0.05, 0.05, 0.15])}


def reference_likelihood(x, v, part, cfg):
    """The documented formula, evaluated with scalar math (independent of the vectorised code)."""
    rel = [p - q for p, q in zip(part, x)]
    d = math.sqrt(sum(r * r for r in rel))
    s = math.sqrt(sum(u * u for u in v))
    val = -d / cfg.distance_scale
    if s > 0 and d > 0:
        cos = sum(r * u for r, u in zip(rel, v)) / (d * s)
        val += cfg.alignment_concentration * s**2 / (s**2 + cfg.speed_threshold**2) * d**2 / (d**2 + cfg.near_radius**2) * cos
    return math.exp(val)


def reference_transition(ids, cfg, order):
    k = len(ids)
    t = [[0.0] * k for _ in range(k)]
    present = [p for p in order if p in ids]
    for i, a in enumerate(ids):
        if cfg.transition == "uniform":
            for j in range(k):
                t[i][j] = 1 - cfg.switch_probability if i == j else cfg.switch_probability / (k - 1)
            continue
        nxt = present[present.index(a) + 1] if a in present and present.index(a) + 1 < len(present) else None
        for j, b in enumerate(ids):
            if j == i:
                t[i][j] = cfg.stay_probability
            elif nxt is None:
                t[i][j] = (1 - cfg.stay_probability) / (k - 1)
            elif b == nxt:
                t[i][j] = cfg.next_probability + (0.0 if k > 2 else 1 - cfg.stay_probability - cfg.next_probability)
            else:
                t[i][j] = (1 - cfg.stay_probability - cfg.next_probability) / (k - 2)
    return t


@pytest.mark.parametrize("cfg", [UNIFORM, IntentConfig()], ids=["uniform", "sequential"])
def test_filter_equals_loop_evaluation_of_eq_4_21(cfg):
    rng = np.random.default_rng(0)
    ids = ["a", "b", "c", "d", "e"]
    parts = {p: rng.uniform(-0.5, 0.5, 3) for p in ids}
    order = ["c", "a", "e", "b"]  # "d" is not in the order
    f = IntentFilter(cfg, order=order)
    pi = [1 / 5] * 5
    for _ in range(40):
        x, v = rng.uniform(-0.5, 0.5, 3), rng.normal(0, 0.1, 3)
        est = f.update(x, v, parts)
        lik = [reference_likelihood(x, v, parts[p], cfg) for p in ids]
        t = reference_transition(ids, cfg, order)
        pred = [sum(t[i][j] * pi[i] for i in range(5)) for j in range(5)]
        un = [lik[j] * pred[j] for j in range(5)]  # eq. 4.21
        pi = [u / sum(un) for u in un]
        # same arithmetic in a different order (log space vs products): 1e-12
        np.testing.assert_allclose(est.probabilities, pi, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(f.prior, pred, rtol=1e-12)
        np.testing.assert_allclose(transition_matrix(ids, cfg, order), t, atol=1e-15)
        assert est.part_ids == tuple(ids)
        assert est.target == ids[int(np.argmax(pi))]
        assert est.confidence == pytest.approx(max(pi))
        assert est.entropy == pytest.approx(-sum(p * math.log(p) for p in pi if p > 0), abs=1e-12)


# --------------------------------------------------------------------------------------------
# moving straight at a part
# --------------------------------------------------------------------------------------------


def approach(cfg, parts, target, steps, speed=0.1, dt=0.1, order=None):
    """Move from the origin straight at ``target`` at ``speed`` [m/s], updating every ``dt`` [s];
    return the posterior of the target after each update."""
    f = IntentFilter(cfg, order=order)
    x = np.zeros(3)
    out = []
    for _ in range(steps):
        v = speed * (parts[target] - x) / np.linalg.norm(parts[target] - x)
        out.append(f.update(x, v, parts).posterior[target])
        x = x + v * dt
    return np.array(out)


@pytest.mark.parametrize("cfg", [UNIFORM, IntentConfig.from_config()], ids=["uniform", "sequential"])
@pytest.mark.parametrize("target", list(ROW))
def test_moving_straight_at_a_part_in_a_row_commits_within_32_steps(cfg, target):
    # geometry: four parts 10 cm apart on the line x = 0.4 m (y = -0.15 .. 0.15 m), the
    # end-effector starts at the origin and moves straight at the target at 0.1 m/s, updates at
    # 10 Hz (1 cm per update); the parts are 0.40-0.43 m away. Measured first step with
    # pi(target) > 0.9: uniform 19 (inner) / 29 (outer), sequential (order p0..p3) 25-31.
    post = approach(cfg, ROW, target, 38, order=list(ROW))
    first = int(np.argmax(post > 0.9)) + 1
    assert post.max() > 0.9 and first <= 32
    assert np.all(post[first - 1 :] > 0.9)  # and it stays committed until the part is reached


def test_well_separated_parts_commit_within_2_steps():
    # four parts on a circle of radius 0.3 m around the start, 90 degrees apart; 0.1 m/s, 10 Hz
    parts = {f"q{i}": 0.3 * np.array([math.cos(a), math.sin(a), 0.0]) for i, a in enumerate(np.arange(4) * math.pi / 2)}
    for target in parts:
        post = approach(UNIFORM, parts, target, 10)
        # measured pi(target) after 1, 2, 3 updates: 0.896, 0.993, 0.998
        assert post[1] > 0.9 and np.all(post[1:] > 0.99)


# --------------------------------------------------------------------------------------------
# ambiguity
# --------------------------------------------------------------------------------------------


def test_entropy_is_maximal_when_motion_is_ambiguous():
    two = {"left": np.array([0.3, 0.1, 0.0]), "right": np.array([0.3, -0.1, 0.0])}
    # (a) zero velocity at a point equidistant from two parts: the belief stays uniform
    f = IntentFilter(UNIFORM)
    for _ in range(50):
        est = f.update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], two)
    assert est.entropy == pytest.approx(math.log(2), abs=1e-12)
    # (b) moving at 0.1 m/s towards the midpoint between them: symmetric, still log 2
    f = IntentFilter(UNIFORM)
    x = np.zeros(3)
    for _ in range(25):
        est = f.update(x, [0.1, 0.0, 0.0], two)
        x = x + [0.01, 0, 0]
    assert est.entropy == pytest.approx(math.log(2), abs=1e-12)
    # (c) four parts on a circle, standing still at its centre: log 4
    ring = {i: 0.25 * np.array([math.cos(a), math.sin(a), 0.0]) for i, a in enumerate(np.arange(4) * math.pi / 2)}
    f = IntentFilter(IntentConfig())
    for _ in range(30):
        est = f.update(np.zeros(3), np.zeros(3), ring)
    assert est.entropy == pytest.approx(math.log(4), abs=1e-12)
    # contrast: committed motion gives low entropy (< 0.2 nats of the 1.39 maximum)
    f = IntentFilter(UNIFORM)
    x = np.zeros(3)
    for _ in range(20):
        v = 0.1 * (ring[0] - x) / np.linalg.norm(ring[0] - x)
        est = f.update(x, v, ring)
        x = x + 0.1 * v
    assert est.entropy < 0.2 and est.target == 0


def test_slow_motion_carries_little_alignment_evidence():
    # at 2 mm/s (a tenth of speed_threshold) the alignment term is gated down to 1%: moving at
    # a part barely moves the belief away from uniform
    two = {"left": np.array([0.3, 0.1, 0.0]), "right": np.array([0.3, -0.1, 0.0])}
    f = IntentFilter(UNIFORM)
    v = 0.002 * two["left"] / np.linalg.norm(two["left"])
    est = f.update(np.zeros(3), v, two)
    assert est.entropy > 0.99 * math.log(2)


# --------------------------------------------------------------------------------------------
# parts appearing and disappearing
# --------------------------------------------------------------------------------------------


def test_parts_disappearing_and_appearing():
    f = IntentFilter(UNIFORM)
    x = np.zeros(3)
    parts = dict(ROW)
    for _ in range(25):
        v = 0.1 * (parts["p1"] - x) / np.linalg.norm(parts["p1"] - x)
        est = f.update(x, v, parts)
        x = x + 0.1 * v
    assert est.target == "p1"
    before = est.posterior
    # p1 is placed: removed from the candidates; the rest is renormalised before the update
    del parts["p1"]
    f._reconcile(tuple(parts))
    rest = {k: before[k] for k in parts}
    np.testing.assert_allclose(f.belief, np.array(list(rest.values())) / sum(rest.values()), rtol=1e-12)
    est = f.update(x, np.zeros(3), parts)
    assert "p1" not in est.posterior and sum(est.posterior.values()) == pytest.approx(1.0, abs=1e-12)
    # a new part appears: it enters with the uniform share 1/K of the belief
    parts["p9"] = np.array([0.1, 0.3, 0.0])
    old = f.belief
    f._reconcile(tuple(parts))
    assert f.belief[-1] == pytest.approx(1 / 4)
    np.testing.assert_allclose(f.belief[:-1], old * (1 - 1 / 4), rtol=1e-12)
    est = f.update(x, np.zeros(3), parts)
    assert set(est.posterior) == set(parts)
    # every part gone: no target, empty belief, zero entropy; then parts come back uniform
    est = f.update(x, np.zeros(3), {})
    assert est.target is None and est.confidence == 0.0 and est.entropy == 0.0 and not est.posterior
    est = f.update(np.zeros(3), np.zeros(3), {"a": [0.1, 0, 0], "b": [-0.1, 0, 0]})
    assert est.entropy == pytest.approx(math.log(2))
    # a single candidate is certain
    est = f.update(np.zeros(3), np.zeros(3), {"a": [0.1, 0, 0]})
    assert est.target == "a" and est.confidence == 1.0 and est.entropy == 0.0


def test_sequential_transition_favours_next_present_part():
    cfg = IntentConfig(stay_probability=0.8, next_probability=0.15)
    ids = ["a", "b", "c", "d"]
    t = transition_matrix(ids, cfg, order=["a", "b", "c", "d"])
    np.testing.assert_allclose(t.sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.diag(t), 0.8)
    assert t[0, 1] == pytest.approx(0.15) and t[0, 2] == pytest.approx(0.025)
    assert t[3, 0] == pytest.approx(0.2 / 3)  # the last part has no successor
    # "b" already placed (absent): the successor of "a" is "c"
    t2 = transition_matrix(["a", "c", "d"], cfg, order=["a", "b", "c", "d"])
    assert t2[0, 1] == pytest.approx(0.15) and t2[0, 2] == pytest.approx(0.05)
    # two parts: what is neither staying nor next goes to next
    t3 = transition_matrix(["a", "b"], cfg, order=["a", "b"])
    np.testing.assert_allclose(t3, [[0.8, 0.2], [0.2, 0.8]])


# --------------------------------------------------------------------------------------------
# properties over random geometry
# --------------------------------------------------------------------------------------------

coord = st.floats(-1.0, 1.0, allow_nan=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)


@settings(max_examples=60, deadline=None)
@given(
    ee=vec3,
    vel=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)).map(np.array),
    parts=st.lists(vec3, min_size=1, max_size=8),
    steps=st.integers(1, 6),
    transition=st.sampled_from(["uniform", "sequential"]),
    seed=st.integers(0, 2**31 - 1),
)
def test_posterior_is_a_distribution_and_invariant_to_rigid_motions(ee, vel, parts, steps, transition, seed):
    cfg = IntentConfig(transition=transition)
    ids = [f"k{i}" for i in range(len(parts))]
    rng = np.random.default_rng(seed)
    # a random rotation (QR of a Gaussian matrix, det +1) and translation
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    shift = rng.uniform(-1, 1, 3)
    perm = rng.permutation(len(ids))
    f1, f2, f3 = IntentFilter(cfg, order=ids), IntentFilter(cfg, order=ids), IntentFilter(cfg, order=ids)
    for s in range(steps):
        x = ee + 0.01 * s * vel
        e1 = f1.update(x, vel, dict(zip(ids, parts)))
        e2 = f2.update(q @ x + shift, q @ vel, {p: q @ y + shift for p, y in zip(ids, parts)})
        e3 = f3.update(x, vel, {ids[i]: parts[i] for i in perm})  # same parts, listed in another order
        p = e1.probabilities
        assert np.all(p >= 0) and p.sum() == pytest.approx(1.0, abs=1e-12)
        assert 0.0 <= e1.entropy <= math.log(len(ids)) + 1e-12
        assert e1.confidence == pytest.approx(p.max())
        np.testing.assert_allclose(e2.probabilities, p, rtol=1e-7, atol=1e-12)
        for pid in ids:
            assert e3.posterior[pid] == pytest.approx(e1.posterior[pid], rel=1e-9, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    dist=st.floats(0.05, 1.0),
    angle=st.floats(0.05, math.pi),
    speed=st.floats(0.001, 0.5),
)
def test_the_part_in_the_motion_direction_is_the_most_likely_at_equal_distance(dist, angle, speed):
    cfg = IntentConfig()
    x = np.zeros(3)
    v = np.array([speed, 0.0, 0.0])
    ahead = np.array([dist, 0.0, 0.0])
    other = dist * np.array([math.cos(angle), math.sin(angle), 0.0])
    ll = intent_log_likelihood(x, v, np.stack([ahead, other]), cfg)
    assert ll[0] > ll[1]
    # and closer is more likely when the velocity says nothing
    ll0 = intent_log_likelihood(x, np.zeros(3), np.stack([ahead, 1.5 * ahead]), cfg)
    assert ll0[0] - ll0[1] == pytest.approx(0.5 * dist / cfg.distance_scale)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=10).filter(lambda p: sum(p) > 0))
def test_entropy_bounds_and_bayes_step_normalises(p):
    p = np.asarray(p) / sum(p)
    h = shannon_entropy(p)
    assert -1e-12 <= h <= math.log(p.size) + 1e-12
    out = bayes_filter_step(p, np.eye(p.size), np.zeros(p.size))
    np.testing.assert_allclose(out, p, atol=1e-12)  # flat likelihood, identity transition


# --------------------------------------------------------------------------------------------
# errors and configuration
# --------------------------------------------------------------------------------------------


def test_bad_inputs_name_the_field():
    f = IntentFilter()
    parts = {"gear": [0.3, 0.0, 0.0], "shaft": [0.0, 0.3, 0.0]}
    with pytest.raises(ParameterError, match="ee_position.*NaN"):
        f.update([np.nan, 0, 0], [0, 0, 0], parts)
    with pytest.raises(ParameterError, match="ee_velocity.*NaN"):
        f.update([0, 0, 0], [0, np.nan, 0], parts)
    with pytest.raises(ParameterError, match=r"part_positions\['gear'\].*NaN"):
        f.update([0, 0, 0], [0, 0, 0], {"gear": [np.nan, 0, 0]})
    with pytest.raises(ParameterError, match=r"ee_velocity must have shape \(3,\)"):
        f.update([0, 0, 0], [0, 0], parts)
    with pytest.raises(ParameterError, match=r"part_positions\['shaft'\] must have shape \(3,\)"):
        f.update([0, 0, 0], [0, 0, 0], {"gear": [0.3, 0, 0], "shaft": [0.3, 0, 0, 1, 0, 0, 0]})
    with pytest.raises(ParameterError, match="part_positions must be a mapping"):
        f.update([0, 0, 0], [0, 0, 0], [[0.3, 0, 0]])
    with pytest.raises(ParameterError, match="order lists a part more than once"):
        f.set_order(["gear", "gear"])
    assert f.n_updates == 0  # rejected inputs leave the belief untouched
    with pytest.raises(ParameterError, match="stay_probability \\+ next_probability"):
        IntentConfig(stay_probability=0.9, next_probability=0.2)
    with pytest.raises(ParameterError, match="distance_scale"):
        IntentConfig(distance_scale=0.0)
    with pytest.raises(ParameterError, match="transition"):
        IntentConfig(transition="markov")
    with pytest.raises(ConfigError, match="unknown key"):
        build(IntentConfig, {"distance_scale_m": 0.1})


def test_packaged_config_loads():
    cfg = IntentConfig.from_config()
    assert cfg.transition in ("uniform", "sequential") and cfg.distance_scale > 0


def test_estimate_feeds_the_task_snapshot():
    from teleonudge.models.vocabulary import TaskSnapshot

    f = IntentFilter(UNIFORM)
    est = f.update([0.0, 0.0, 0.0], [0.1, 0.0, 0.0], {"gear": [0.3, 0.0, 0.0], "shaft": [0.0, 0.3, 0.0]})
    snap = TaskSnapshot(t=0.0, task="gearbox", phase="approach", ee_position=np.zeros(3),
                        intent=est.posterior, intent_entropy=est.entropy, target=est.target)
    assert snap.target == "gear" and snap.intent["gear"] == pytest.approx(est.confidence)


# --------------------------------------------------------------------------------------------
# the compiled update (follower/intent.py "compiled step") against the numpy functional core
# --------------------------------------------------------------------------------------------


def _general_update(f, x, v, parts, order=None):
    """The same step through the numpy path (lists take it: the kernel needs ndarrays)."""
    return f._update_general(x, v, parts, order)


@pytest.mark.parametrize("transition", ["uniform", "sequential"])
@pytest.mark.parametrize("dim", [3, 9])  # 9: the (rel * rel).sum(axis=1) rows use pairwise sums
def test_compiled_update_equals_the_numpy_path_bit_for_bit(transition, dim):
    """Same float operations: posterior, prior, likelihood, MAP, confidence and entropy equal
    exactly (no tolerance) over random geometry, candidate sets of 1..40 parts (8+ parts: numpy's
    pairwise sums), parts vanishing and appearing, zero velocity, and a part at the tool point."""
    import teleonudge.follower.intent as intent_module

    if not intent_module._kernel_available():
        pytest.skip("no compiled kernel here (numba missing, or exp/log differ from numpy's)")
    cfg = IntentConfig(transition=transition)
    rng = np.random.default_rng(7)
    for trial in range(30):
        n_parts = int(rng.integers(1, 41))
        names = [f"q{i}" for i in range(n_parts)]
        fast, ref = IntentFilter(cfg, order=names[::-1]), IntentFilter(cfg, order=names[::-1])
        fast._update_general = lambda *a: pytest.fail("the compiled path fell back to numpy")
        for step in range(12):
            present = [p for p in names if rng.random() < 0.85] or names[:1]
            parts = {p: rng.uniform(-0.5, 0.5, dim) for p in present}
            x = rng.uniform(-0.5, 0.5, dim)
            v = rng.normal(0.0, 0.1, dim) * (0.0 if step % 5 == 0 else 1.0)
            if step % 7 == 3:
                x = parts[present[0]].copy()  # at a part: distance 0
            e1 = fast.update(x, v, parts)
            e2 = _general_update(ref, x, v, parts)
            assert e1.part_ids == e2.part_ids and e1.target == e2.target
            assert e1.probabilities.tobytes() == e2.probabilities.tobytes()
            assert e1.confidence == e2.confidence and e1.entropy == e2.entropy
            assert fast.prior.tobytes() == ref.prior.tobytes()
            assert fast.likelihood.tobytes() == ref.likelihood.tobytes()
            assert dict(e1.posterior) == dict(e2.posterior)
        assert fast.n_updates == ref.n_updates


def test_compiled_update_rejects_non_finite_input_like_the_numpy_path():
    f = IntentFilter()
    parts = {"gear": np.array([0.3, 0.0, 0.0]), "shaft": np.array([0.0, 0.3, 0.0])}
    f.update(np.zeros(3), np.array([0.1, 0.0, 0.0]), parts)
    before = f.belief
    with pytest.raises(ParameterError, match="ee_position.*NaN"):
        f.update(np.array([np.nan, 0.0, 0.0]), np.zeros(3), parts)
    with pytest.raises(ParameterError, match="ee_velocity.*NaN"):
        f.update(np.zeros(3), np.array([0.0, np.inf, 0.0]), parts)
    with pytest.raises(ParameterError, match=r"part_positions\['shaft'\].*NaN"):
        f.update(np.zeros(3), np.zeros(3), {"gear": parts["gear"], "shaft": np.array([0.0, np.nan, 0.0])},
                 order=["shaft", "gear"])
    with pytest.raises(ParameterError, match=r"part_positions\['gear'\] must have shape \(3,\)"):
        f.update(np.zeros(3), np.zeros(3), {"gear": np.zeros(2), "shaft": parts["shaft"]})
    assert f.n_updates == 1 and f.order == () and f.part_ids == ("gear", "shaft")
    assert np.array_equal(f.belief, before)  # rejected inputs leave the belief untouched

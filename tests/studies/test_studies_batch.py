"""The batched model-level engine: compiled evaluation equal to CasADi's, per-trial noise
streams (a trial's logs do not depend on its batch companions), resumable studies, and its
agreement with the exact engine."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.studies import cache
from teleonudge.studies.batch import counter_normals, run_batch
from teleonudge.models.symbolic import find_compiler
from teleonudge.studies.compiled import BatchObservation, BatchOutputs, BatchStep
from teleonudge.studies.executors import LocalExecutor
from teleonudge.studies.metrics import trial_metrics
from teleonudge.studies.participants import draw_participants
from teleonudge.studies.protocol import TrialSpec
from teleonudge.studies.study import run_study
from teleonudge.studies.trial import TrialJob, run_model_trial
from teleonudge.studies.world import ModelLevelConfig, task_world


def test_compiled_functions_equal_casadi_to_the_last_bit():
    if find_compiler() is None:
        pytest.skip("no C compiler: the numpy fallback is used")
    w = task_world("insertion", ModelLevelConfig.load(), "peg_medium")
    m = cache.teleop_model(w.params)
    rng = np.random.default_rng(0)
    th = np.tile(m.theta(target=w.to_model(w.mouth_w())), (50, 1))
    th[:, 0] = rng.uniform(0, 2, 50)
    x = np.tile(m.rest_state(th[0]), (50, 1)) + 0.01 * rng.standard_normal((50, m.nx))
    x[:, m.layout["robot_position"]][:, 2] -= 0.07  # some rows in contact with the receptacle
    u = rng.standard_normal((50, 3))
    step, out = BatchStep(m), BatchOutputs(m)
    assert step.compiled and out.compiled
    got = step(x, u, th)
    cmd, rendered, contact, _, _ = out(x, th)
    for i in range(50):
        assert np.array_equal(got[i], m.step(x[i], u[i], th[i]))
        assert np.array_equal(contact[i], m.contact_force(x[i], th[i]))
        assert np.array_equal(rendered[i], m.rendered_force(x[i], th[i]))
    obs = cache.observation_model(w.params, __import__("teleonudge.models.observation", fromlist=["x"]).ObservationParams())
    bo = BatchObservation(obs)
    phi = np.zeros(5)
    assert np.array_equal(bo.observe(x, th)[3], obs.observe(x[3], th[3]))
    assert np.array_equal(bo.noise_var(x, th, phi)[7], obs.noise_var(x[7], th[7], phi))


def test_counter_streams_are_standard_normal_and_independent():
    keys = np.random.default_rng(1).integers(0, 2**63, 4000, dtype=np.int64).astype(np.uint64)
    z = counter_normals(keys, np.zeros(4000, dtype=np.uint64), 30)
    z2 = counter_normals(keys, np.ones(4000, dtype=np.uint64), 30)
    flat = z.ravel()
    # 120000 draws: the sample mean has sd 0.0029 and the variance sd 0.0041; 5 sd bounds
    assert abs(flat.mean()) < 0.015 and abs(flat.var() - 1.0) < 0.021
    # correlations between lanes, rows and counters: sd 1/sqrt(4000) = 0.016; 5 sd
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 0.08
    assert abs(np.corrcoef(z[:, 0], z2[:, 0])[0, 1]) < 0.08
    assert abs(np.corrcoef(z[:-1, 5], z[1:, 5])[0, 1]) < 0.08
    from scipy import stats

    assert stats.kstest(flat[:20000], "norm").pvalue > 1e-4


def test_a_trial_does_not_depend_on_its_batch_companions(tmp_path):
    people = draw_participants(3, np.random.default_rng(4), mismatch=1.0)
    jobs = [TrialJob(TrialSpec(p.participant_id, 2, "insertion", "base", 180.0, 900 + i, peg="peg_small"), p, "none", "")
            for i, p in enumerate(people)]
    together = [dataclasses.replace(j, out=str(tmp_path / "b" / str(i))) for i, j in enumerate(jobs)]
    res = run_batch(together)
    alone = dataclasses.replace(jobs[1], out=str(tmp_path / "a"))
    res1 = run_batch([alone], capacity=1)
    for name in ("arm.csv", "haptic.csv", "recommender.jsonl", "summary.json"):
        assert (tmp_path / "b" / "1" / name).read_bytes() == (tmp_path / "a" / name).read_bytes()
    assert res[1]["completion_time"] == res1[0]["completion_time"] and all(r["engine"] == "batched" for r in res)
    m = trial_metrics(tmp_path / "a")
    assert m["trial_id"] == jobs[1].spec.trial_id and np.isfinite(m["workload_proxy"])
    # refilled slots: 3 trials through a batch of 2
    refill = [dataclasses.replace(j, out=str(tmp_path / "r" / str(i))) for i, j in enumerate(jobs)]
    run_batch(refill, capacity=2)
    assert (tmp_path / "r" / "2" / "arm.csv").read_bytes() == (tmp_path / "b" / "2" / "arm.csv").read_bytes()


@pytest.fixture
def tiny():
    from teleonudge.studies.protocol import ProtocolConfig
    from teleonudge.studies.study import StudyConfig

    base = ProtocolConfig.load()
    proto = dataclasses.replace(base, participants=2, tasks=("gearbox",), modes=("base", "full"),
                                training=dataclasses.replace(base.training, enabled=False),
                                gearbox=dataclasses.replace(base.gearbox, repetitions=1))
    return StudyConfig(name="tinyb", seed=8, participants=2, arms=("heuristic",), mismatch=0.5, protocol=proto,
                       engine="batched")


def _digest(root):
    import hashlib
    import json

    out = {}
    for p in sorted((root / "logs").rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    for p in sorted((root / "results").rglob("*.json")):
        body = json.loads(p.read_text())
        body.pop("wall_time", None)
        out[str(p.relative_to(root))] = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return out


@pytest.mark.parametrize("task", ["insertion", "gearbox"])
def test_batched_study_resumes_and_matches(tmp_path, tiny, task):
    """Stopped after two trials and resumed == uninterrupted (about 3 s each with the fused loop)."""
    if task == "insertion":
        proto = dataclasses.replace(tiny.protocol, tasks=("insertion",),
                                    insertion=dataclasses.replace(tiny.protocol.insertion, pegs=("peg_medium",)))
        tiny = dataclasses.replace(tiny, protocol=proto)
    ex = LocalExecutor(workers=0, progress=False)
    run_study(tiny, tmp_path / "a", ex, analyze=False, max_trials=2)
    run_study(tiny, tmp_path / "a", ex, analyze=False)
    run_study(tiny, tmp_path / "b", ex, analyze=False)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")


@pytest.mark.slow
def test_batched_agrees_with_the_exact_engine(tmp_path):
    """Same participants and seeds (mismatch 1): the gearbox agrees closely (free space, where
    the steady-state belief differs from the EKF only in its transients); in the insertion the
    batched participant does not fuse the felt contact force, and is slower in contact.
    Measured on 8 participants each (seed 2): gearbox completion 13.2 vs 13.1 s, path 2.99 vs
    2.97 m; insertion completion 5.6 vs 4.1 s, success 1.0 both."""
    people = draw_participants(8, np.random.default_rng(2), mismatch=1.0)
    for task, peg, limit in (("gearbox", "", 300.0), ("insertion", "peg_medium", 180.0)):
        jobs = [TrialJob(TrialSpec(p.participant_id, 1, task, "base", limit, 100 + i, peg=peg), p, "none",
                         str(tmp_path / task / "b" / str(i))) for i, p in enumerate(people)]
        batched = run_batch(jobs)
        exact = [run_model_trial(dataclasses.replace(j, out=str(tmp_path / task / "e" / str(i)))) for i, j in enumerate(jobs)]
        tb = np.mean([r["completion_time"] for r in batched])
        te = np.mean([r["completion_time"] for r in exact])
        assert np.mean([r["success"] for r in batched]) == np.mean([r["success"] for r in exact]) == 1.0
        if task == "gearbox":
            assert tb == pytest.approx(te, rel=0.15)
            pb = np.mean([trial_metrics(tmp_path / task / "b" / str(i))["path_length"] for i in range(8)])
            pe = np.mean([trial_metrics(tmp_path / task / "e" / str(i))["path_length"] for i in range(8)])
            assert pb == pytest.approx(pe, rel=0.15)
        else:
            assert te / 2 < tb < 2 * te


def _rows(path):
    lines = path.read_text().splitlines()
    return lines[0], np.array([[float(v) for v in ln.split(";")] for ln in lines[1:]])


@pytest.mark.parametrize("task,mode,rec", [("insertion", "base", "none"), ("insertion", "full", "heuristic")])
def test_fused_c_loop_equals_the_numpy_steps(tmp_path, task, mode, rec):
    """The compiled per-trial loop (studies/compiled.py FusedTrials) and the numpy fallback are
    two implementations of the same step: same events, rows and completion times; the logged
    numbers (12 significant digits) differ by round-off (the gain products are summed in another
    order), at most 1e-11 of each column's magnitude (measured 4.7e-12)."""
    if find_compiler() is None:
        pytest.skip("no C compiler: only the numpy steps exist")
    people = draw_participants(2, np.random.default_rng(5), mismatch=1.0)
    jobs = [TrialJob(TrialSpec(p.participant_id, 1, task, mode, 180.0, 700 + i, peg="peg_medium"), p, rec, "")
            for i, p in enumerate(people)]
    out = {}
    for name, compiled in (("c", True), ("np", False)):
        js = [dataclasses.replace(j, out=str(tmp_path / name / str(i))) for i, j in enumerate(jobs)]
        out[name] = run_batch(js, compiled=compiled)
    # a compiler is present: the C loop must actually have run (a failed build falls back to numpy,
    # which would make this comparison numpy against numpy)
    assert all(r["kernel"] == "compiled" for r in out["c"]) and all(r["kernel"] == "numpy" for r in out["np"])
    for i in range(len(jobs)):
        assert out["c"][i]["completion_time"] == out["np"][i]["completion_time"]
        assert out["c"][i]["success"] == out["np"][i]["success"]
        for name in ("arm.csv", "haptic.csv"):
            hc, c = _rows(tmp_path / "c" / str(i) / name)
            hn, n = _rows(tmp_path / "np" / str(i) / name)
            assert hc == hn and c.shape == n.shape
            assert np.array_equal(np.isnan(c), np.isnan(n))
            # relative to each column's magnitude (its largest |value| over the trial): round-off
            # of a position of ~0.5 m is the same absolute size when the velocity column crosses
            # zero, so an element-wise rtol is meaningless there (measured up to 9e-10 at crossings)
            # while 1e-11 of the column's scale is a unit in the 11th-12th significant digit
            # (measured worst 4.7e-12); a column that is 0 throughout must be 0 in both
            scale = np.nanmax(np.abs(n), axis=0, initial=0.0)
            assert np.all(np.nan_to_num(np.abs(c - n)) <= 1e-11 * scale), name


def test_a_failed_fused_build_warns_and_reports_the_numpy_kernel(monkeypatch, tmp_path):
    """A compiler that fails does not silently slow the batched engine down: a warning names the
    cause and the batch says it steps with numpy."""
    import subprocess

    from teleonudge.studies import batch, compiled
    from teleonudge.studies.trial import StudyContext

    def broken(*args, **kwargs):
        raise subprocess.CalledProcessError(1, ["cc"], stderr=b"fused.c:1: error: boom")

    monkeypatch.setattr(batch, "_FUNCS", {})  # no cached loop from an earlier test
    monkeypatch.setattr(compiled, "compile_library", broken)
    p = draw_participants(1, np.random.default_rng(5), mismatch=1.0)[0]
    job = TrialJob(TrialSpec(p.participant_id, 1, "insertion", "base", 180.0, 700, peg="peg_medium"), p, "none",
                   str(tmp_path / "t"))
    with pytest.warns(RuntimeWarning, match="fused trial loop.*CalledProcessError.*boom"):
        b = batch._Batch([job], StudyContext(), 1)
    assert b.fused is None and b.kernel == "numpy"


@pytest.mark.parametrize("compiled", [True, False])
def test_full_row_buffers_are_written_out_mid_chunk(tmp_path, monkeypatch, compiled):
    """The loop never writes past its sensor-row buffers: with 3 rows per trial (a chunk logs up
    to 64) it stops at a full buffer, the rows are written out and it goes on from the same step;
    the logs are byte for byte those of the normal capacity."""
    from teleonudge.studies import batch

    if compiled and find_compiler() is None:
        pytest.skip("no C compiler: only the numpy steps exist")
    p = draw_participants(1, np.random.default_rng(5), mismatch=1.0)[0]
    job = TrialJob(TrialSpec(p.participant_id, 1, "insertion", "full", 180.0, 701, peg="peg_medium"), p, "heuristic", "")
    normal = run_batch([dataclasses.replace(job, out=str(tmp_path / "n"))], compiled=compiled)
    monkeypatch.setattr(batch, "_ROW_CAPACITY", 3)
    tiny = run_batch([dataclasses.replace(job, out=str(tmp_path / "t"))], compiled=compiled)
    assert tiny[0]["kernel"] == normal[0]["kernel"] == ("compiled" if compiled else "numpy")
    assert tiny[0]["completion_time"] == normal[0]["completion_time"]
    for name in ("arm.csv", "haptic.csv", "recommender.jsonl"):
        assert (tmp_path / "t" / name).read_bytes() == (tmp_path / "n" / name).read_bytes(), name


def test_belief_regimes_saved_offline_are_reused_bit_for_bit(tmp_path):
    """The batched engine's steady-state regimes (derived offline by prepare_trial) load back
    exactly as computed, and a file derived for other inputs or a torn file is refused."""
    from teleonudge.models.observation import ObservationParams
    from teleonudge.models.vocabulary import AssistParams
    from teleonudge.studies.batch import SteadyStateBelief
    from teleonudge.studies.trial import _gain_grid

    cfg = ModelLevelConfig.load()
    w = task_world("insertion", cfg, "peg_medium")
    model = cache.teleop_model(w.params)
    gains = cache.gains_for(w.params, "insertion", _gain_grid(cfg))
    obs = cache.observation_model(w.params, ObservationParams.from_config(cfg.teleop))
    made = SteadyStateBelief(model, obs, gains)
    wanted = [(0, False, 0), (3, True, 2), (gains.grid.shape[0] - 1, False, 3)]
    for key in wanted:
        made.regime(*key)
    path = made.save(tmp_path / "regimes.npz")
    loaded = SteadyStateBelief(model, obs, gains)
    assert loaded.load(path)
    assert sorted(loaded._cache) == sorted(wanted)
    for key in wanted:
        for a, b in zip(made.regime(*key), loaded.regime(*key)):
            assert np.array_equal(a, b)  # bit for bit: the file holds the derived values
    # the stored posterior is the fixed point of the Kalman recursion it was solved from:
    # predict P = A P+ A^T + Q, update P+ = P - P C^T (C P C^T + R)^-1 C P (free space, band 0,
    # no alignment cue: the rows of regime()); relative tolerance 1e-6 (DARE solver residual)
    k, post, _, _ = loaded.regime(0, False, 0)
    th = model.theta(AssistParams.from_vector(gains.grid[0]), model.params.axis_offset())
    x0 = model.rest_state(th)
    a = model.state_jacobian(x0, model.holding_force(x0, th), th)
    xb = x0.copy()
    off = np.array([0.0, 0.0, 0.005])
    xb[loaded.rp] += off
    xb[loaded.seen_idx] += off
    rows = [i for i in loaded.rows_all if i not in loaded.align_rows]
    c = obs.jacobian(xb, th)[rows]
    r = np.diag(obs.noise_var(xb, th, obs.phi([]))[rows])
    prior = a @ post @ a.T + model.process_noise_cov(th)
    again = prior - prior @ c.T @ np.linalg.solve(c @ prior @ c.T + r, c @ prior)
    assert np.allclose(again, post, rtol=1e-6, atol=1e-6 * np.abs(post).max())
    assert np.allclose(k[:, rows], prior @ c.T @ np.linalg.inv(c @ prior @ c.T + r), rtol=1e-6, atol=1e-6 * np.abs(k).max())
    other = SteadyStateBelief(model, cache.observation_model(w.params, dataclasses.replace(
        ObservationParams.from_config(cfg.teleop), proprioception_std=0.004)), gains)
    assert other.cache_key() != loaded.cache_key()
    assert not other.load(path) and not other._cache  # derived for another observation model
    torn = tmp_path / "torn.npz"
    torn.write_bytes(path.read_bytes()[:1000])
    assert not SteadyStateBelief(model, obs, gains).load(torn)
    assert not SteadyStateBelief(model, obs, gains).load(tmp_path / "missing.npz")


def test_trials_are_the_same_with_regimes_computed_on_use_or_loaded_from_prepare(tmp_path, monkeypatch):
    """The batched engine gives byte-identical logs whether its belief regimes are computed when
    a trial first needs them (no regime file) or loaded from the file prepare_beliefs derived."""
    from teleonudge.studies import batch

    monkeypatch.setattr(batch, "_regime_file", lambda task, belief: tmp_path / f"regimes-{task}.npz")
    monkeypatch.setattr(batch, "_BELIEFS", {})
    people = draw_participants(2, np.random.default_rng(6), mismatch=1.0)
    jobs = [TrialJob(TrialSpec(p.participant_id, 1, "insertion", "full", 4.0, 700 + i, peg="peg_medium"), p,
                     "heuristic", "") for i, p in enumerate(people)]

    def run(tag):
        run_batch([dataclasses.replace(j, out=str(tmp_path / tag / str(i))) for i, j in enumerate(jobs)])
        return {p.relative_to(tmp_path / tag): p.read_bytes() for p in sorted((tmp_path / tag).rglob("*.*"))}

    on_use = run("on_use")
    assert not (tmp_path / "regimes-insertion.npz").exists()  # nothing was prepared: computed in the run
    first = next(iter(batch._BELIEFS.values()))
    monkeypatch.setattr(batch, "_BELIEFS", {})
    batch.prepare_beliefs(first.model, first.obs, first.gains, "insertion")
    assert (tmp_path / "regimes-insertion.npz").is_file()
    monkeypatch.setattr(batch, "_BELIEFS", {})  # a fresh process: the regimes come from the file
    loaded = run("loaded")
    belief = next(iter(batch._BELIEFS.values()))
    assert len(belief._cache) == first.gains.grid.shape[0] * 2 * len(batch.DISTANCE_BANDS)  # all of them, from the file
    assert loaded.keys() == on_use.keys() and all(loaded[k] == on_use[k] for k in on_use)

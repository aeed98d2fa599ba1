"""BanditRecommender and HeuristicPolicy: protocol, features, episodes and rewards, fallbacks,
records, priors and the ``teleonudge bandit prior`` command."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from teleonudge.bandit.config import BanditConfig, from_mapping
from teleonudge.bandit.dynamic import dynamic_reward
from teleonudge.bandit.features import DynamicFeatures, FeatureError, InfoFeatures
from teleonudge.bandit.lints import PriorMismatchError, ridge_statistics
from teleonudge.bandit.prior import Prior
from teleonudge.bandit.records import SCHEMA, JsonlRecordWriter, read_records
from teleonudge.bandit.recommender import BanditRecommender, HeuristicPolicy
from teleonudge.bandit.synthetic import ReachingWorld
from teleonudge.models.config import ConfigError, ParameterError, load_toml, packaged_config_path
from teleonudge.models.vocabulary import AssistParams, Cue, Outcome, Recommender, TaskEvent, TaskSnapshot
from teleonudge.studies.cli import main as cli_main

CONFIG = BanditConfig.load()


def snap(t=0.0, phase="approach", ee=(0.4, 0.0, 0.2), target=(0.6, 0.0, 0.2), v=(0.0, 0.0, 0.0), **kw):
    base = dict(t=t, task="gearbox", phase=phase, ee_position=list(ee), ee_twist=[*v, 0.0, 0.0, 0.0],
                target="gear_large")
    if "target_pose" not in kw:
        base["target_pose"] = [*target, 1.0, 0.0, 0.0, 0.0]
    base.update(kw)
    return TaskSnapshot(**base)


def test_both_satisfy_the_recommender_protocol():
    assert isinstance(BanditRecommender(CONFIG, np.random.default_rng(0)), Recommender)
    assert isinstance(HeuristicPolicy(CONFIG, np.random.default_rng(0)), Recommender)


def test_dynamic_features_match_hand_computation():
    f = DynamicFeatures(CONFIG.dynamic, 2.0)
    sc = CONFIG.dynamic.scales
    s = snap(v=(0.1, 0.05, 0.0), handle_workspace_margin=0.5, handle_wrench=[3.0, 4.0, 0.0, 0, 0, 0])
    fv = f.update(s, workspace_scale=1.5)
    dist = 0.2
    assert fv["dist_n"] == pytest.approx(dist / sc.saturation_distance)
    assert fv["prog_n"] == pytest.approx(0.1 / sc.speed_scale)  # velocity along +x towards the target
    assert fv["reachability"] == pytest.approx(min(1.0, 0.5 * sc.handle_radius * 1.5 / dist))
    assert fv["room_handle"] == 0.5
    assert fv["effort_n"] == pytest.approx(5.0 / sc.effort_saturation)
    assert fv["prog_dot_n"] == 0.0 and fv["bias"] == 1.0
    # second sample 0.5 s later: exponential filter with tau = 0.5 s for prog_n
    s2 = snap(t=0.5, v=(0.0, 0.0, 0.0), handle_workspace_margin=0.5)
    fv2 = f.update(s2, 1.5)
    alpha = 1 - math.exp(-0.5 / CONFIG.dynamic.filters["prog_n"])
    assert fv2["prog_n"] == pytest.approx(fv["prog_n"] * (1 - alpha))
    assert f.update(s2, 1.5) is fv2  # the same snapshot time is not filtered twice
    with pytest.raises(FeatureError, match="went backwards"):
        f.update(snap(t=0.1), 1.5)


def test_info_features_match_hand_computation():
    f = InfoFeatures(CONFIG.info, 2.0)
    sc = CONFIG.info.scales
    half = math.radians(30) / 2  # target rotated 30 degrees about z
    s = snap(v=(0.0, 0.15, 0.0), contact_wrench=[6.0, 0.0, 8.0, 0.0, 1.0, 0.0],
             target_pose=[0.6, 0.0, 0.2, math.cos(half), 0.0, 0.0, math.sin(half)],
             intent={"gear_large": 0.8, "gear_small": 0.2}, intent_entropy=0.5004, planner_next="gear_large",
             suboptimality=0.06, handle_workspace_margin=1.3)
    fv = f.update(s, {"visual": 0.5, "audio": 1.0}, cue_load=0.3, c_max=1.2)
    assert fv["speed_n"] == pytest.approx(0.15 / sc.speed)
    assert fv["force_n"] == pytest.approx(10.0 / sc.force)
    assert fv["torque_n"] == pytest.approx(1.0 / sc.torque)
    assert fv["orient_err_n"] == pytest.approx(30 / 180)
    assert fv["intent_conf"] == 0.8 and fv["intent_is_planner"] == 1.0
    assert fv["intent_entropy_n"] == pytest.approx(0.5004 / math.log(2))
    assert fv["suboptimality_n"] == pytest.approx(0.06 / sc.suboptimality)
    assert fv["budget_visual_n"] == 0.5 and fv["cue_load_n"] == pytest.approx(0.25)
    assert fv["handle_margin"] == 1.0 and "handle_margin" in fv.clipped  # 1.3 clipped and reported
    with pytest.raises(FeatureError, match=r"TaskSnapshot.contact_wrench has non-finite"):
        InfoFeatures(CONFIG.info, 2.0).update(snap(contact_wrench=[np.nan, 0, 0, 0, 0, 0]), {}, 0.0, 1.0)


def test_no_target_uses_the_documented_fallback():
    f = DynamicFeatures(CONFIG.dynamic, 2.0)
    fv = f.update(snap(target_pose=None, target=None, v=(0.2, 0, 0)), 1.5)
    assert fv["dist_n"] == 1.0 and fv["prog_n"] == 0.0 and fv["reachability"] == 1.0
    assert any("no target" in n for n in fv.notes)


def test_episode_reward_is_the_mean_of_eq_4_33_and_updates_the_model():
    cfg = dataclasses.replace(CONFIG, dynamic=dataclasses.replace(CONFIG.dynamic, filters={}))  # unfiltered
    rec = BanditRecommender(cfg, np.random.default_rng(3))
    n0 = rec.decide(snap(t=0.0, v=(0.1, 0, 0)))
    first = n0.diagnostics["dynamic"]
    assert first["considered"] == list(cfg.dynamic.phases["approach"].names)
    x0 = np.array(list(first["features"].values()))
    for k, (vx, fx) in enumerate([(0.1, 3.0), (0.05, 6.0), (0.2, 0.0), (0.15, 1.5)]):
        rec.decide(snap(t=0.5 * (k + 1), v=(vx, 0, 0), handle_wrench=[fx, 0, 0, 0, 0, 0]))
    recs = [r for r in rec.drain_records() if r.channel == "dynamic"]
    assert len(recs) == 1
    r = recs[0]
    # ticks at t = 0.5 ... 2.0 after the decision at t = 0; progress changes -> prog_dot_n
    sc = cfg.dynamic.scales
    progs = [0.1 / sc.speed_scale, 0.1 / sc.speed_scale, 0.05 / sc.speed_scale, 0.2 / sc.speed_scale, 0.15 / sc.speed_scale]
    efforts = [0.0, 3.0, 6.0, 0.0, 1.5]
    expected = []
    for i in range(1, 5):
        dot = max(-1.0, min(1.0, (progs[i] - progs[i - 1]) / 0.5 / sc.progress_rate_scale))
        expected.append(dynamic_reward(min(1.0, progs[i]), dot, efforts[i] / sc.effort_saturation, cfg))
    assert r.reward == pytest.approx(np.mean(expected), abs=1e-12)
    assert r.action == first["action"] and r.t == 0.0 and r.t_end == 2.0
    assert np.allclose(r.x, x0)
    # the phase model learned exactly this one observation: ridge with one row
    A, b, _ = ridge_statistics(np.array([r.x]), np.array([r.action_index]), np.array([r.reward]),
                               len(r.actions), cfg.lints.regularization)
    model = rec.dynamic_chooser.models["approach"]
    assert np.allclose(model.mean(r.action), np.linalg.solve(A[r.action_index], b[r.action_index]), atol=1e-12)


def test_cooldown_and_saturation_are_reported_in_diagnostics():
    cfg = dataclasses.replace(CONFIG, dynamic=dataclasses.replace(CONFIG.dynamic, episode_duration=0.5))
    rec = HeuristicPolicy(cfg, np.random.default_rng(0))
    # near the target: the heuristic raises guidance; then guidance is in cool-down
    n1 = rec.decide(snap(t=0.0, ee=(0.55, 0, 0.2)))
    assert n1.diagnostics["dynamic"]["action"] == "guidance_up"
    assert n1.assist.guidance_scale == pytest.approx(0.25)
    n2 = rec.decide(snap(t=0.5, ee=(0.56, 0, 0.2)))
    rej = n2.diagnostics["dynamic"]["rejected"]
    assert any("cooldown.guidance_scale" in x for x in rej["guidance_up"])
    assert n2.assist.guidance_scale == pytest.approx(0.25)
    # workspace at its upper bound: raising it is 'saturated'
    top = AssistParams.base().replace(workspace_scale=3.0)
    n3 = rec.decide(snap(t=1.0, ee=(0.1, 0, 0.2), assist=top))
    assert any("saturated" in x for x in n3.diagnostics["dynamic"]["rejected"]["workspace_up"])


def test_fallbacks_return_base_parameters_and_no_cues():
    rec = BanditRecommender(CONFIG, np.random.default_rng(0))
    base = AssistParams.base()
    n = rec.decide(snap(global_state="paused"))
    assert n.assist == base and not n.cues and "not 'engaged'" in n.diagnostics["fallback"]
    n = rec.decide(snap(t=1.0, phase="calibration"))
    assert n.assist == base and "phase 'calibration' is not configured" in n.diagnostics["fallback"]
    n = rec.decide(snap(t=2.0, ee_twist=[np.nan, 0, 0, 0, 0, 0]))
    assert n.assist == base and not n.cues and "ee_twist" in n.diagnostics["fallback"]
    n = rec.decide(snap(t=3.0, handle_workspace_margin=math.inf))
    assert n.assist == base and "handle_workspace_margin" in n.diagnostics["fallback"]
    n = rec.decide(snap(t=4.0, target_pose=[0.6, 0, 0.2, 0, 0, 0, 0]))  # zero quaternion
    assert n.assist == base and "unit quaternion" in n.diagnostics["fallback"]
    n = rec.decide(snap(t=5.0))  # recovers
    assert "fallback" not in n.diagnostics and "dynamic" in n.diagnostics


def _warning_run(events):
    pol = HeuristicPolicy(CONFIG, np.random.default_rng(0))
    s = dict(intent={"gear_small": 0.95, "gear_large": 0.05}, intent_entropy=0.2, intent_admissible=False,
             planner_next="shaft_small")
    n = pol.decide(snap(t=0.0, **s))
    assert n.diagnostics["info"]["issued"] == "admissible_warning"
    assert Cue.admissible_warning in n.cues
    for k in range(1, 8):
        t = 0.5 * k
        sk = snap(t=t, **s)
        pol.observe(Outcome(decision_time=t - 0.5, nudge=n, snapshot=sk, events=events if k == 2 else ()))
        n = pol.decide(sk)
    return [r for r in pol.drain_records() if r.channel == "info" and r.action == "admissible_warning"][0]


def test_informational_event_rewards():
    heeded = _warning_run(())
    assert heeded.reward == CONFIG.info.reward.prevented and "prevented" in heeded.reward_terms
    ignored = _warning_run((TaskEvent.inadmissible_attempt,))
    assert ignored.reward == CONFIG.info.reward.attempted_anyway
    assert heeded.t_end >= heeded.t + CONFIG.info.reward.window - 1e-9
    assert heeded.propensity == 1.0 and heeded.policy == "heuristic"


def _collect_logs(tmp_path, n_trials=3, seed=0):
    path = tmp_path / "logs" / "heuristic.jsonl"
    with JsonlRecordWriter(path) as sink:
        pol = HeuristicPolicy(CONFIG, np.random.default_rng(seed), record_sink=sink)
        for trial in range(n_trials):
            world = ReachingWorld(np.random.default_rng(100 + trial))
            s = world.snapshot()
            for _ in range(300):
                n = pol.decide(s)
                out = world.step(n)
                pol.observe(out)
                s = out.snapshot
                if out.trial_done:
                    break
    # the plant's recommender log mixes other lines in: they must be skipped
    with path.open("a") as fh:
        fh.write(json.dumps({"kind": "trial_mark", "t": 1.0}) + "\n")
    return path


def test_prior_command_builds_eq_4_32_from_logs_and_the_bandit_loads_it(tmp_path, capsys):
    path = _collect_logs(tmp_path)
    out = tmp_path / "prior.npz"
    assert cli_main(["bandit", "prior", "--logs", str(tmp_path / "logs"), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    recs = list(read_records(path))
    assert recs and {r.channel for r in recs} == {"dynamic", "info"}
    rec = BanditRecommender(CONFIG, np.random.default_rng(0), prior=out)
    # independent eq. 4.32 per model from the JSONL lines
    for key, model in rec.models().items():
        ch, phase = key.split("/")
        sel = [r for r in recs if r.channel == ch and r.phase == phase]
        if not sel:
            continue
        A, b, counts = ridge_statistics(np.array([r.x for r in sel]), np.array([r.action_index for r in sel]),
                                        np.array([r.reward for r in sel]), model.n_actions, CONFIG.lints.regularization)
        A_m, b_m = model.statistics()
        assert np.allclose(A_m, A, rtol=1e-10, atol=1e-10) and np.allclose(b_m, b, rtol=1e-10, atol=1e-10)
        assert model.counts.tolist() == counts.tolist()
    assert cli_main(["bandit", "show", str(out)]) == 0


def test_a_prior_for_another_feature_order_is_refused(tmp_path, capsys):
    _collect_logs(tmp_path, n_trials=1)
    out = tmp_path / "prior.npz"
    assert cli_main(["bandit", "prior", "--logs", str(tmp_path / "logs"), "--out", str(out)]) == 0
    data = load_toml("bandit")
    feats = list(data["dynamic"]["features"])
    feats[1], feats[2] = feats[2], feats[1]
    data["dynamic"]["features"] = feats
    other = from_mapping(data, "swapped")
    with pytest.raises(PriorMismatchError, match=r"dynamic/approach: features order differs at #1 saved 'dist_n' vs configured 'prog_n'"):
        BanditRecommender(other, np.random.default_rng(0), prior=out)
    data["dynamic"]["features"] = feats[:-1]
    shorter = from_mapping(data, "shorter")
    with pytest.raises(PriorMismatchError, match="features: dimension 7 saved vs 6 configured"):
        Prior.load(out).check(shorter)
    # the command refuses logs written for another layout, with a clear message and exit 2
    toml = tmp_path / "swapped.toml"
    text = packaged_config_path("bandit").read_text()
    swapped = text.replace('features = ["bias", "dist_n", "prog_n"', 'features = ["bias", "prog_n", "dist_n"')
    assert swapped != text
    toml.write_text(swapped)
    assert cli_main(["bandit", "prior", "--logs", str(tmp_path / "logs"), "--out", str(tmp_path / "p2.npz"),
                     "--config", str(toml)]) == 2
    assert "features order differs" in capsys.readouterr().err


def test_malformed_record_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.jsonl"
    p.write_text(json.dumps({"kind": "other"}) + "\n" + json.dumps({"schema": SCHEMA, "policy": "x"}) + "\n")
    with pytest.raises(ConfigError, match=r"bad.jsonl:2: missing key"):
        list(read_records(p))


def test_same_seed_same_nudges_and_save_load_round_trip(tmp_path):
    def run(seed):
        rec = BanditRecommender(CONFIG, np.random.default_rng(seed))
        world = ReachingWorld(np.random.default_rng(7))
        s, out = world.snapshot(), []
        for _ in range(60):
            n = rec.decide(s)
            out.append((n.assist, tuple(sorted(c.value for c in n.cues))))
            o = world.step(n)
            rec.observe(o)
            s = o.snapshot
            if o.trial_done:
                break
        return rec, out

    rec1, a = run(1)
    _, b = run(1)
    assert a == b
    rec1.save(tmp_path / "state.npz")
    rec2 = BanditRecommender(CONFIG, np.random.default_rng(9), prior=tmp_path / "state.npz")
    for key, m in rec1.models().items():
        assert np.allclose(rec2.models()[key].mean(), m.mean(), atol=1e-10)


def test_config_errors_name_the_field():
    data = load_toml("bandit")
    bad = json.loads(json.dumps(data))
    bad["dynamic"]["features"] = ["bias", "distance"]
    with pytest.raises(ParameterError, match=r"dynamic.features: unknown feature\(s\) \['distance'\]"):
        from_mapping(bad)
    bad = json.loads(json.dumps(data))
    bad["info"]["budgets"]["visual"]["cooldown"] = -1.0
    with pytest.raises(ParameterError, match="info.budgets.cooldown"):
        from_mapping(bad)
    bad = json.loads(json.dumps(data))
    bad["info"]["phases"]["approach"]["priority"]["hologram"] = 1.0
    with pytest.raises(ParameterError, match=r"unknown cue\(s\) \['hologram'\]"):
        from_mapping(bad)
    bad = json.loads(json.dumps(data))
    bad["dynamic"]["phases"]["approach"]["actions"]["spin"] = {"rotation_scale": 1.0}
    with pytest.raises(ParameterError, match=r"unknown parameter\(s\) \['rotation_scale'\]"):
        from_mapping(bad)
    bad = json.loads(json.dumps(data))
    bad["lints"]["noise"] = 1.0
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['noise'\]"):
        from_mapping(bad)
    assert BanditConfig.load().digest() == CONFIG.digest()


def test_a_new_trial_may_restart_the_clock():
    """After trial_done the next trial's snapshots start at t = 0 again: budgets, cool-downs
    and filters start afresh instead of blocking or failing."""
    pol = HeuristicPolicy(CONFIG, np.random.default_rng(0))
    for trial in range(2):
        world = ReachingWorld(np.random.default_rng(trial))
        s = world.snapshot()
        assert s.t == 0.0
        issued = 0
        for _ in range(200):
            n = pol.decide(s)
            assert "fallback" not in n.diagnostics or s.global_state != "engaged", n.diagnostics
            issued += n.diagnostics["info"].get("issued") is not None if "info" in n.diagnostics else 0
            o = world.step(n)
            pol.observe(o)
            s = o.snapshot
            if o.trial_done:
                break
        assert issued > 0
    assert any(r.channel == "dynamic" for r in pol.drain_records())


def test_ope_command_evaluates_a_saved_model_and_refuses_deterministic_logs(tmp_path, capsys):
    # stochastic heuristic logs (exploration 0.5) support OPE; deterministic ones do not
    cfg_text = packaged_config_path("bandit").read_text()
    explore = tmp_path / "explore.toml"
    explore.write_text(cfg_text.replace("exploration = 0.0 ", "exploration = 0.5 "))
    assert "exploration = 0.5" in explore.read_text()
    cfg = BanditConfig.load(str(explore))
    path = tmp_path / "logs" / "h.jsonl"
    with JsonlRecordWriter(path) as sink:
        pol = HeuristicPolicy(cfg, np.random.default_rng(1), record_sink=sink)
        for trial in range(6):
            world = ReachingWorld(np.random.default_rng(trial))
            s = world.snapshot()
            for _ in range(300):
                o = world.step(pol.decide(s))
                pol.observe(o)
                s = o.snapshot
                if o.trial_done:
                    break
    prior = tmp_path / "prior.npz"
    assert cli_main(["bandit", "prior", "--logs", str(path), "--out", str(prior), "--config", str(explore)]) == 0
    capsys.readouterr()
    assert cli_main(["bandit", "ope", "--logs", str(path), "--model", str(prior), "--channel", "dynamic",
                     "--phase", "approach", "--config", str(explore)]) == 0
    report = json.loads(capsys.readouterr().out)
    for k in ("ips", "snips", "dr"):
        e = report["estimates"][k]
        assert e["lower"] <= e["value"] <= e["upper"]
    det = _collect_logs(tmp_path / "det", n_trials=2)
    assert cli_main(["bandit", "ope", "--logs", str(det), "--model", str(prior), "--channel", "dynamic",
                     "--phase", "approach", "--config", str(explore)]) == 2
    assert "no overlap" in capsys.readouterr().err

"""Phase-dependent LQG gains (eqs. 4.11–4.12): three DARE solvers, a closed form, bad input."""

from __future__ import annotations

import dataclasses
import math
import subprocess

import numpy as np
import pytest

from teleonudge.follower.lqg import (
    GainMismatchError,
    GainSet,
    LqgError,
    PhaseSpec,
    TaskPhases,
    derive_gains,
    design_model,
    design_phase,
    riccati_residual,
    solve_dlqr,
)
from teleonudge.models.params import TeleopParams
from teleonudge.models.vocabulary import AssistParams

BASE = TeleopParams.from_config()


@pytest.fixture(scope="module")
def designs():
    model = design_model(BASE)
    out = []
    for task in ("insertion", "gearbox", "training"):
        phases = TaskPhases.from_config(task)
        for assist in (AssistParams.base(), AssistParams(guidance_scale=1.5, workspace_scale=2.0, haptic_resistance_scale=1.0)):
            for ph in phases.phases:
                out.append((f"{task}/{ph.name}", design_phase(model, model.theta(assist), ph)))
    return out


@pytest.mark.parametrize("backend", ["control", pytest.param("drake", marks=pytest.mark.drake)])
def test_gains_equal_peer_libraries(designs, backend):
    """Our gains (scipy DARE + Newton refinement) equal python-control's dlqr and Drake's
    DiscreteTimeLinearQuadraticRegulator to 1e-9 relative, for every phase of every task at two
    assistance settings; Riccati residuals of all three are <= 1e-9."""
    for name, d in designs:
        ours = d.solution
        peer = solve_dlqr(d.a, d.b, d.q, d.r, where=name, backend=backend)
        rel = np.max(np.abs(ours.gain - peer.gain)) / np.max(np.abs(ours.gain))
        assert rel <= 1e-9, (name, rel)
        assert ours.residual <= 1e-9 and peer.residual <= 1e-9, name
        assert ours.closed_loop_radius < 1.0


def test_scalar_closed_form():
    """x+ = a x + b u, cost q x^2 + r u^2: the DARE p = a^2 p - (a b p)^2 / (r + b^2 p) + q is the
    quadratic b^2 p^2 + (r - a^2 r - q b^2) p - q r = 0 with its positive root."""
    for a, b, q, r in [(1.2, 0.5, 1.0, 2.0), (0.9, 1.0, 3.0, 0.1), (1.0, 0.01, 1e4, 0.04)]:
        c1 = b * b
        c2 = r - a * a * r - q * b * b
        c3 = -q * r
        p = (-c2 + math.sqrt(c2 * c2 - 4 * c1 * c3)) / (2 * c1)
        k = a * b * p / (r + b * b * p)
        sol = solve_dlqr([[a]], [[b]], [[q]], [[r]])
        assert sol.cost[0, 0] == pytest.approx(p, rel=1e-12)
        assert sol.gain[0, 0] == pytest.approx(k, rel=1e-12)
        assert abs(a - b * k) < 1.0


def test_residual_is_a_real_check():
    """The residual of a perturbed P is large: the check is not vacuous."""
    d = design_phase(design_model(BASE), design_model(BASE).theta(), TaskPhases.from_config("insertion")["align"])
    p = d.solution.cost * (1 + 1e-6)
    assert riccati_residual(d.a, d.b, d.q, d.r, p) > 1e-9


def test_bad_problems_name_the_phase():
    model = design_model(BASE)
    theta = model.theta()
    spec = TaskPhases.from_config("insertion")["align"]
    d = design_phase(model, theta, spec)
    q_bad = d.q.copy()
    i = model.layout["robot_velocity"].start
    q_bad[i, i] = -1.0
    with pytest.raises(LqgError, match=r"phase 'align': Q is not positive semi-definite"):
        solve_dlqr(d.a, d.b, q_bad, d.r, where="phase 'align'")
    with pytest.raises(LqgError, match=r"phase 'insert': R is singular"):
        design_phase(model, theta, dataclasses.replace(spec, name="insert", effort_weight=0.0))
    # an input that cannot reach the drifting mode: B = 0
    with pytest.raises(LqgError, match=r"phase 'approach': \(A, B\) is not stabilisable"):
        solve_dlqr(d.a, np.zeros_like(d.b), d.q, d.r, where="phase 'approach'")
    # nothing penalises the robot position: the neutral drift mode is undetectable
    q_blind = d.q.copy()
    pos = model.layout["robot_position"]
    q_blind[pos, pos] = 0.0
    with pytest.raises(LqgError, match=r"phase 'retract': \(A, Q\) is not detectable"):
        solve_dlqr(d.a, d.b, q_blind, d.r, where="phase 'retract'")
    with pytest.raises(ValueError, match=r"phase 'x': tolerance = 0\.0"):
        PhaseSpec(name="x", tolerance=0.0)


def test_gain_file_round_trip_and_refusal(tmp_path):
    phases = TaskPhases.from_config("insertion")
    gains = derive_gains(BASE, phases, [AssistParams.base(), AssistParams(guidance_scale=1.0, workspace_scale=1.5)])
    path = gains.save(tmp_path / "g.npz")
    back = GainSet.load(path, BASE)
    assert np.array_equal(back.gains, gains.gains)
    assert back.phases == phases
    assert np.array_equal(back.gain("align", AssistParams(guidance_scale=0.9, workspace_scale=1.5)), gains.gains[1, 1])
    other = dataclasses.replace(BASE, delay=0.03, robot=dataclasses.replace(BASE.robot, stiffness=800.0))
    with pytest.raises(GainMismatchError, match=r"delay: 0\.02 != 0\.03; robot\.stiffness: 1000\.0 != 800\.0"):
        GainSet.load(path, other)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="is not a teleonudge gain file"):
        GainSet.load(tmp_path / "junk.npz")


def test_gains_cli(tmp_path, teleonudge_cmd):
    exe, *pre = teleonudge_cmd
    out = tmp_path / "g.npz"
    r = subprocess.run([exe, *pre, "gains", "derive", "--task", "insertion", "--grid", "guidance_scale=0,1", "--out", str(out)],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "max Riccati residual" in r.stdout
    r = subprocess.run([exe, *pre, "gains", "show", str(out), "--config", "teleop"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0 and "align" in r.stdout
    bad = tmp_path / "other.toml"
    bad.write_text("[teleop]\ndelay = 0.03\n")
    r = subprocess.run([exe, *pre, "gains", "show", str(out), "--config", str(bad)], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode != 0 and "delay: 0.02 != 0.03" in r.stderr
    r = subprocess.run([exe, *pre, "gains", "derive", "--task", "insertion", "--grid", "speed=1", "--out", str(out)],
                       cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 2 and "FIELD one of" in r.stderr


def test_derive_gains_is_memoised_per_process_and_read_only() -> None:
    """derive_gains is a pure function of frozen inputs: the second call returns the very set
    the first derived (the plant builds one per trial), and its arrays cannot be altered."""
    from teleonudge.follower.lqg import TaskPhases, derive_gains
    from teleonudge.models.params import TeleopParams

    params, phases = TeleopParams(), TaskPhases.from_config("insertion")
    first = derive_gains(params, phases)
    assert derive_gains(params, phases) is first
    with pytest.raises(ValueError, match="read-only"):
        first.gains[0, 0, 0, 0] = 1.0
    other = derive_gains(dataclasses.replace(params, delay=0.03), phases)
    assert other is not first and not np.array_equal(other.gains, first.gains)


def test_phase_reference_is_the_models_rest_state_bit_for_bit() -> None:
    """phase_reference computes TeleopModel.rest_state's arithmetic itself with the model's
    constants looked up once: it must give the very bits of the model's own functions (the
    reference the follower's law and the plant's logs are built on), for every phase and dof,
    with workspace scales and targets off the defaults. The independent reference here is the
    formula spelt out with the model's public methods."""
    import dataclasses as dc

    from teleonudge.follower.lqg import phase_reference

    rng = np.random.default_rng(4)
    for dof in (1, 3, 6):
        params = dc.replace(BASE, dof=dof)
        model = design_model(params)
        n = model.n
        for task in ("insertion", "gearbox"):
            for ph in TaskPhases.from_config(task).phases:
                for _ in range(5):
                    theta = model.theta(AssistParams(workspace_scale=float(rng.uniform(0.5, 3.0))), rng.uniform(-0.5, 0.5, n))
                    target = theta[4:]
                    offset = np.zeros(n)
                    k = min(len(ph.reference_offset), n)
                    offset[:k] = ph.reference_offset[:k]
                    scale = np.array([float(theta[1])] * min(n, 3) + [1.0] * (n - min(n, 3)))
                    handle = params.axis_rotation().T @ (target + offset - params.axis_offset()) / scale
                    x_expected = model.rest_state(theta, handle)
                    x_ref, u_ref = phase_reference(model, theta, ph, target)
                    assert np.array_equal(x_ref, x_expected)
                    assert np.array_equal(u_ref, model.holding_force(x_expected, theta))

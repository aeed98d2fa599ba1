"""``teleonudge model ...``: inspect the teleoperation model of a configuration."""

from __future__ import annotations

import argparse
import json

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="inspect the teleoperation model (thesis 4.1.2)")
    msub = p.add_subparsers(dest="model_command", metavar="SUBCOMMAND")
    msub.required = True
    d = msub.add_parser(
        "describe",
        help="state layout, eigenvalues of the coupled loop and the largest stable delay",
        description=(
            "Print the state layout of the teleoperation model, the eigenvalues of the discrete "
            "coupled loop with no human force (at the base assistance parameters, linearised at "
            "rest with the handle at its origin), and the largest communication delay for which "
            "that loop stays stable, found by sweeping the delay in steps of dt."
        ),
    )
    d.add_argument("--config", default="teleop", help="TOML file with a [teleop] table (default: packaged)")
    d.add_argument("--assist", default="assist", help="TOML file with [safe_ranges] and [base] (default: packaged)")
    d.add_argument("--max-delay-steps", type=int, default=40, help="sweep the delay up to this many steps")
    d.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    d.set_defaults(func=_describe)


def describe(config: str = "teleop", assist: str = "assist", max_delay_steps: int = 40) -> dict:
    """The facts ``teleonudge model describe`` prints, as a dictionary."""
    from .params import TeleopParams
    from .teleop import TeleopModel
    from .vocabulary import AssistParams

    params = TeleopParams.from_config(config)
    model = TeleopModel(params)
    base = AssistParams.base(assist)
    theta = model.theta(base)
    rest = model.rest_state(theta)
    theta = model.theta(base, target=rest[model.layout["robot_position"]])  # guidance centred at rest
    eig = model.free_loop_eigenvalues(theta)
    rho = float(np.max(np.abs(eig)))
    stable_steps, radii = model.max_stable_delay(theta, max_steps=max_delay_steps)
    return {
        "dof": params.dof,
        "dt_s": params.dt,
        "delay_s": params.delay,
        "delay_steps": params.delay_steps,
        "discretization": model.method,
        "state_size": model.nx,
        "state_blocks": {k: [v.start, v.stop] for k, v in model.layout.blocks.items()},
        "theta_fields": ["guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain", "target"],
        "base_assist": base.as_vector().tolist(),
        "eigenvalues": [[float(e.real), float(e.imag)] for e in sorted(eig, key=lambda z: -abs(z))],
        "spectral_radius": rho,
        "stable_at_configured_delay": rho <= 1.0 + 1e-9,
        "max_stable_delay_steps": stable_steps,
        "max_stable_delay_s": None if stable_steps is None else stable_steps * params.dt,
        "delay_sweep_limit_steps": max_delay_steps,
        "spectral_radius_by_delay_steps": radii,
        "fingerprint": params.fingerprint(),
    }


def _describe(args: argparse.Namespace) -> int:
    facts = describe(args.config, args.assist, args.max_delay_steps)
    if args.json:
        print(json.dumps(facts))
        return 0
    print(f"teleoperation model: {facts['dof']}-DoF, dt = {facts['dt_s']} s, delay = {facts['delay_s']} s "
          f"({facts['delay_steps']} steps each way), discretisation: {facts['discretization']}")
    print(f"state: {facts['state_size']} components")
    for name, (a, b) in facts["state_blocks"].items():
        print(f"  [{a:3d}:{b:3d}) {name}")
    print(f"parameters theta: {', '.join(facts['theta_fields'])}; base assist = {facts['base_assist']}")
    print("eigenvalues of the coupled loop (u_h = 0, at rest), by modulus:")
    for re, im in facts["eigenvalues"]:
        print(f"  {re:+.6f} {im:+.6f}j   |z| = {abs(complex(re, im)):.6f}")
    verdict = "stable" if facts["stable_at_configured_delay"] else "UNSTABLE"
    print(f"spectral radius {facts['spectral_radius']:.9f}: {verdict} at the configured delay")
    if facts["max_stable_delay_steps"] is None:
        print("no stable delay found (unstable even without delay)")
    elif facts["max_stable_delay_steps"] == facts["delay_sweep_limit_steps"]:
        print(f"stable for every delay swept, up to {facts['max_stable_delay_s']:.3f} s "
              f"({facts['max_stable_delay_steps']} steps); raise --max-delay-steps to look further")
    else:
        print(f"largest stable delay: {facts['max_stable_delay_s']:.3f} s ({facts['max_stable_delay_steps']} steps); "
              f"unstable at {(facts['max_stable_delay_steps'] + 1) * facts['dt_s']:.3f} s")
    print(f"model fingerprint: {facts['fingerprint'][:16]}")
    return 0

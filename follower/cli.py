"""``teleonudge gains ...``: derive the follower's phase gains offline, and inspect gain files."""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gains", help="derive and inspect the follower's phase-dependent LQG gains")
    gsub = p.add_subparsers(dest="gains_command", metavar="SUBCOMMAND")
    gsub.required = True
    d = gsub.add_parser(
        "derive",
        help="derive K_p for every phase of a task (optionally over a grid of AssistParams)",
        description=(
            "Derive the LQG gain of every phase of a task from the DARE of the delay-augmented "
            "linearised teleoperation model, check each closed loop is stable, and save the gains "
            "with the parameters, a model hash and the Riccati residuals."
        ),
    )
    d.add_argument("--task", required=True, help="task whose phases to use (insertion, gearbox, training)")
    d.add_argument("--config", default="teleop", help="TOML file with the [teleop] model (default: packaged)")
    d.add_argument("--phases", default="follower/phases", help="TOML file with the task phases (default: packaged)")
    d.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,...",
        help="grid values of one assist parameter (repeatable; the grid is their product, other "
        "fields at the base values), e.g. --grid guidance_scale=0,0.5,1",
    )
    d.add_argument("--backend", default="scipy", choices=("scipy", "control", "drake"), help="DARE solver")
    d.add_argument("--out", required=True, help="output .npz file")
    d.set_defaults(func=_derive)
    s = gsub.add_parser("show", help="print a gain file")
    s.add_argument("file")
    s.add_argument("--config", default=None, help="also check the file against this [teleop] model")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_show)


def parse_grid(items: list[str]):
    """AssistParams for the product of ``FIELD=v1,v2`` items (others at the base values)."""
    from teleonudge.models.config import ParameterError
    from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams

    base = AssistParams.base()
    axes: dict[str, list[float]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip()
        if not sep or name not in ASSIST_FIELDS:
            raise ParameterError(f"--grid {item!r}: expected FIELD=V1,V2,... with FIELD one of {list(ASSIST_FIELDS)}")
        try:
            axes[name] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError as exc:
            raise ParameterError(f"--grid {item!r}: values must be numbers") from exc
        if not axes[name]:
            raise ParameterError(f"--grid {item!r}: no values")
    if not axes:
        return [base]
    names = list(axes)
    return [base.replace(**dict(zip(names, combo))) for combo in itertools.product(*(axes[n] for n in names))]


def _derive(args: argparse.Namespace) -> int:
    from teleonudge.models.params import TeleopParams

    from .lqg import TaskPhases, derive_gains

    params = TeleopParams.from_config(args.config)
    phases = TaskPhases.from_config(args.task, args.phases)
    grid = parse_grid(args.grid)
    gains = derive_gains(params, phases, grid, backend=args.backend)
    path = gains.save(args.out)
    print(gains.describe())
    print(f"max Riccati residual {np.max(gains.residuals):.2e}; max closed-loop spectral radius "
          f"{np.max(gains.closed_loop_radii):.6f}; saved {path}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from teleonudge.models.params import TeleopParams

    from .lqg import GainSet

    expected = TeleopParams.from_config(args.config) if args.config else None
    gains = GainSet.load(args.file, expected)
    if args.json:
        print(json.dumps({
            "task": gains.task,
            "phases": list(gains.phases.names),
            "grid": gains.grid.tolist(),
            "gain_norms": np.linalg.norm(gains.gains, axis=(2, 3)).tolist(),
            "residuals": gains.residuals.tolist(),
            "closed_loop_radii": gains.closed_loop_radii.tolist(),
            "fingerprint": gains.params.fingerprint(),
        }))
    else:
        print(gains.describe())
    return 0

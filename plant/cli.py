"""``teleonudge plant run``: one lockstep trial, headless, logs in a directory, a summary.

The recommender is built by :func:`teleonudge.studies.recommenders.make_recommender`, imported
inside the command function: the plant room itself never imports the bandit or leader rooms
(the studies room may use every room); see that module.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="run the common plant (MuJoCo, lockstep)")
    psub = p.add_subparsers(dest="plant_command", metavar="SUBCOMMAND")
    psub.required = True
    r = psub.add_parser(
        "run",
        help="run one trial headless and write its logs",
        description="Run one lockstep trial: MuJoCo task scene, impedance + haptic control, virtual "
        "sigma.7, a simulated operator, the nudge manager hosting a recommender; writes arm/head/haptic "
        "sensor logs, the JSONL recommender log and summary.json into --out, prints the summary.",
    )
    r.add_argument("--task", default="insertion", choices=("insertion", "gearbox", "training"),
                   help="task scene: insertion (peg in hand), gearbox or training (pick and place; follower operator)")
    r.add_argument("--recommender", default="none", choices=("none", "bandit", "heuristic", "stackelberg"))
    r.add_argument("--operator", default="follower", choices=("follower", "scripted"))
    r.add_argument("--duration", type=float, default=60.0, help="longest trial duration [s] (simulated)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", required=True, help="log directory (created)")
    r.add_argument("--overwrite", action="store_true", help="replace logs in --out")
    r.add_argument("--video", action="store_true", help="also render the head camera offscreen (MUJOCO_GL=egl)")
    r.add_argument("--event", action="append", default=[], metavar="T:NAME",
                   help="scripted action at simulated time T [s]: pause, resume, home, stop, reset, clutch_on, "
                   "clutch_off, ... (repeatable)")
    r.add_argument("--layout-seed", action="store_true", help="gearbox/training: random part layout from --seed")
    r.add_argument("--config", default=None, help="TOML with [runtime]/[nudge]/... sections overriding the packaged ones")
    r.add_argument("--prior", default=None, help="bandit prior file (teleonudge bandit prior)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.set_defaults(func=_run)


def recommender_for(rt: Any, name: str, rng: Any, prior: str | None = None) -> Any:
    """The recommender ``name`` for the runtime ``rt`` (:func:`teleonudge.studies.recommenders.make_recommender`);
    a Stackelberg leader gets ``rt``'s follower model and frames as its
    :class:`~teleonudge.studies.recommenders.RecommenderContext`."""
    from teleonudge.studies.recommenders import RecommenderContext, make_recommender

    if not name.startswith("stackelberg"):
        return make_recommender(name, rng, prior=prior)
    fm = rt.follower_model()
    ctx = RecommenderContext(task=rt.spec.task, follower_params=fm["params"], observation_params=fm["observation_params"],
                             gains=fm["gains"], operator_params=fm["operator_params"], decision_period=fm["decision_period"],
                             base_position=fm["base_position"], tool_offset=fm["tool_offset"], target_offset=fm["target_offset"])
    return make_recommender(name, rng, prior=prior, context=ctx, base=rt.base)


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from teleonudge.plant.runtime import TrialSpec, run_trial
    from teleonudge.studies.recommenders import make_recommender

    from teleonudge.models.config import ParameterError

    events = []
    for item in args.event:
        t, sep, name = item.partition(":")
        try:
            events.append((float(t), name))
        except ValueError as exc:
            raise ParameterError(f"--event {item!r} must be T:NAME with T in seconds") from exc
        if not sep:
            raise ParameterError(f"--event {item!r} must be T:NAME with T in seconds")
    rng = np.random.default_rng([args.seed, 1])  # the recommender's own stream
    spec = TrialSpec(task=args.task, recommender_name=args.recommender, operator=args.operator,
                     duration=args.duration, seed=args.seed, out=args.out, video=args.video,
                     overwrite=args.overwrite, config_path=args.config, events=tuple(events),
                     layout_seed=args.layout_seed)
    if args.recommender.startswith("stackelberg"):
        from teleonudge.plant.runtime import LockstepRuntime

        rt = LockstepRuntime(spec)  # the leader reasons through this trial's follower model
        rt.host(recommender_for(rt, args.recommender, rng, prior=args.prior), args.recommender)
        summary = rt.run()
    else:
        spec.recommender = make_recommender(args.recommender, rng, prior=args.prior)
        summary = run_trial(spec)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        for k in ("task", "recommender", "operator", "seed", "success", "completion_time", "simulated_time", "wall_time",
                  "realtime_factor", "max_contact_force", "max_peg_contact_force", "operator_effort", "decisions",
                  "fallbacks", "clamps", "end_reason"):
            print(f"{k:24s} {summary[k]}")
        print(f"{'logs':24s} {args.out}")
    return 0

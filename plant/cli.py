"""``teleonudge plant run``: one lockstep trial, headless, logs in a directory, a summary.

The recommender is built by :func:`teleonudge.studies.recommenders.make_recommender`, imported
inside the command function: the plant room itself never imports the bandit or leader rooms
(the studies room may use every room); see that module.
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="run the common plant (MuJoCo, lockstep)")
    psub = p.add_subparsers(dest="plant_command", metavar="SUBCOMMAND")
    psub.required = True
    r = psub.add_parser(
        "run",
        help="run one trial headless and write its logs",
        description="Run one lockstep trial: MuJoCo insertion scene, impedance + haptic control, virtual "
        "sigma.7, a simulated operator, the nudge manager hosting a recommender; writes arm/head/haptic "
        "sensor logs, the JSONL recommender log and summary.json into --out, prints the summary.",
    )
    r.add_argument("--task", default="insertion", choices=("insertion",), help="task scene (insertion)")
    r.add_argument("--recommender", default="none", choices=("none", "bandit", "heuristic", "stackelberg"))
    r.add_argument("--operator", default="follower", choices=("follower", "scripted"))
    r.add_argument("--duration", type=float, default=60.0, help="longest trial duration [s] (simulated)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", required=True, help="log directory (created)")
    r.add_argument("--overwrite", action="store_true", help="replace logs in --out")
    r.add_argument("--video", action="store_true", help="also render the head camera offscreen (MUJOCO_GL=egl)")
    r.add_argument("--config", default=None, help="TOML with [runtime]/[nudge]/... sections overriding the packaged ones")
    r.add_argument("--prior", default=None, help="bandit prior file (teleonudge bandit prior)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from teleonudge.plant.runtime import TrialSpec, run_trial
    from teleonudge.studies.recommenders import make_recommender

    rng = np.random.default_rng([args.seed, 1])  # the recommender's own stream
    rec = make_recommender(args.recommender, rng, prior=args.prior)
    summary = run_trial(TrialSpec(task=args.task, recommender=rec, recommender_name=args.recommender, operator=args.operator,
                                  duration=args.duration, seed=args.seed, out=args.out, video=args.video,
                                  overwrite=args.overwrite, config_path=args.config))
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        for k in ("task", "recommender", "operator", "seed", "success", "completion_time", "simulated_time", "wall_time",
                  "realtime_factor", "max_contact_force", "max_peg_contact_force", "operator_effort", "decisions",
                  "fallbacks", "clamps", "end_reason"):
            print(f"{k:24s} {summary[k]}")
        print(f"{'logs':24s} {args.out}")
    return 0

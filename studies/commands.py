"""``teleonudge study ...`` and ``teleonudge compare``: simulated user studies, their analysis
and the Stackelberg-vs-bandit mismatch sweep (heavy imports stay inside the commands).

    teleonudge study --quick                       # the main job: a small complete comparison
    teleonudge study --config my_study.toml --out runs/s1 [--executor ray --address ADDR]
    teleonudge study analyze LOGDIR [--out DIR]    # any logs in the plant's formats
    teleonudge study schedule --seed 3 [--participants 10] [--csv schedule.csv]
    teleonudge compare [--quick] --out runs/cmp    # mismatch sweep, both tasks, every arm
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _floats(value: str) -> list[float]:
    try:
        return [float(v) for v in _csv(value)]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {value!r}") from exc


def _executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--executor", default="local", choices=("local", "ray"), help="local process pool (default) or Ray")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--workers", type=int, default=None, help="worker processes / Ray CPUs (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="simulated user studies (thesis 5-6): run, analyse, schedule",
                       description="Run a simulated user study (participants, protocol, every mode and recommender "
                       "arm at model level plus a plant-level sample) and write its logs, tables, figures and "
                       "report; or analyse logs; or print a protocol schedule.")
    p.add_argument("--quick", action="store_true", help="the quick study (configs/studies/quick.toml)")
    p.add_argument("--config", default=None, help="study TOML (default: configs/studies/study.toml)")
    p.add_argument("--out", default=None, help="study directory (default: ./teleonudge-study[-quick]); resumes if it exists")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--participants", type=int, default=None)
    p.add_argument("--arms", type=_csv, default=None, help="recommenders compared, e.g. bandit,stackelberg_discrete")
    p.add_argument("--mismatch", type=float, default=None, help="population mismatch level (0 = model-matched)")
    p.add_argument("--engine", choices=("exact", "batched"), default=None)
    p.add_argument("--no-analyze", action="store_true", help="run the trials only")
    _executor_args(p)
    p.set_defaults(func=_study)
    ssub = p.add_subparsers(dest="study_command", metavar="SUBCOMMAND")
    ssub.required = False
    a = ssub.add_parser("analyze", help="analyse trial logs (simulated or real) into tables, figures and a report")
    a.add_argument("logdir", help="directory holding trial logs (recommender.jsonl + arm.csv per trial; *tlx*.csv if any)")
    a.add_argument("--out", default=None, help="output directory (default: LOGDIR/analysis)")
    a.set_defaults(func=_analyze)
    s = ssub.add_parser("schedule", help="print the protocol's seeded schedule (for a lab to run the same)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--participants", type=int, default=None)
    s.add_argument("--protocol", default="studies/protocol", help="protocol TOML (default: packaged)")
    s.add_argument("--csv", default=None, help="also write the schedule as CSV to this file")
    s.set_defaults(func=_schedule)
    c = sub.add_parser("compare", help="Stackelberg vs bandit: sweep the leader-model mismatch of the participants",
                       description="Run the recommenders on participants from model-matched to increasingly bounded-"
                       "rational (mismatch levels), on both tasks, and report each recommender's metrics with "
                       "confidence intervals per level.")
    c.add_argument("--quick", action="store_true", help="a small sweep (configs/studies/compare_quick.toml)")
    c.add_argument("--config", default=None, help="compare TOML (default: configs/studies/compare.toml)")
    c.add_argument("--out", default=None, help="output directory (default: ./teleonudge-compare[-quick])")
    c.add_argument("--levels", type=_floats, default=None, help="mismatch levels, e.g. 0,0.5,1,2")
    c.add_argument("--participants", type=int, default=None, help="participants per level")
    c.add_argument("--arms", type=_csv, default=None)
    c.add_argument("--seed", type=int, default=None)
    c.add_argument("--engine", choices=("exact", "batched"), default=None)
    _executor_args(c)
    c.set_defaults(func=_compare)


def _executor(args: argparse.Namespace):
    from .executors import make_executor

    return make_executor(args.executor, args.workers, args.address, progress=not args.no_progress)


def _study(args: argparse.Namespace) -> int:
    from .study import load_study_config, run_study

    source = args.config or ("studies/quick" if args.quick else "studies/study")
    cfg = load_study_config(source, seed=args.seed, participants=args.participants,
                            arms=tuple(args.arms) if args.arms else None, mismatch=args.mismatch, engine=args.engine)
    out = Path(args.out or ("teleonudge-study-quick" if args.quick else "teleonudge-study"))
    ex = _executor(args)
    try:
        res = run_study(cfg, out, ex, analyze=not args.no_analyze)
    finally:
        if hasattr(ex, "shutdown"):
            ex.shutdown()
    print(f"study {cfg.name!r}: {res['trials']} trials ({res['run_now']} run now) in {out}")
    if "plant" in res:
        p = res["plant"]
        print(f"plant-level sample: {p['trials']} trials in {p['root']}")
    if "analysis" in res:
        a = res["analysis"]
        print(f"report: {a['report']}  ({len(a['figures'])} figures, workload = {a['workload']})")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from .analysis import analyze

    out = Path(args.out) if args.out else Path(args.logdir) / "analysis"
    meta = None
    study_json = Path(args.logdir).parent / "study.json"
    if study_json.is_file():
        meta = json.loads(study_json.read_text())
    res = analyze(args.logdir, out, meta)
    print(f"analysed {res['trials']} trials; report: {res['report']} ({len(res['figures'])} figures, workload = {res['workload']})")
    return 0


def _schedule(args: argparse.Namespace) -> int:
    import dataclasses

    from .protocol import ProtocolConfig, make_schedule, validate_schedule

    proto = ProtocolConfig.load(args.protocol)
    if args.participants is not None:
        proto = dataclasses.replace(proto, participants=args.participants)
    sched = make_schedule(proto, args.seed)
    problems = validate_schedule(sched)
    sys.stdout.write(sched.to_text())
    if args.csv:
        sched.to_csv(args.csv)
        print(f"schedule written to {args.csv}")
    if problems:  # pragma: no cover - make_schedule meets its protocol
        print("schedule violates its protocol: " + "; ".join(problems), file=sys.stderr)
        return 1
    return 0


def _compare(args: argparse.Namespace) -> int:
    from .compare import load_compare_config, run_compare

    source = args.config or ("studies/compare_quick" if args.quick else "studies/compare")
    cfg = load_compare_config(source, levels=tuple(args.levels) if args.levels else None, participants=args.participants,
                              arms=tuple(args.arms) if args.arms else None, seed=args.seed, engine=args.engine)
    out = Path(args.out or ("teleonudge-compare-quick" if args.quick else "teleonudge-compare"))
    ex = _executor(args)
    try:
        res = run_compare(cfg, out, ex)
    finally:
        if hasattr(ex, "shutdown"):
            ex.shutdown()
    print(f"compare: {res['trials']} trials at mismatch levels {list(cfg.levels)}; report: {res['report']}")
    return 0

"""``teleonudge bandit ...`` commands.

* ``teleonudge bandit prior --logs DIR --out prior.npz [--config bandit.toml] [--weight W]``
  turns the JSONL records under DIR (heuristic-policy or bandit logs, or the plant's
  recommender logs that carry them) into initial statistics (eq. 4.32), saved with the feature
  order, action sets, lambda and config digest they were derived for.
* ``teleonudge bandit show PRIOR [--config bandit.toml]`` prints a prior's metadata and
  checks it against a configuration.
* ``teleonudge bandit ope --logs DIR --model MODEL.npz --channel dynamic --phase approach``
  estimates, from logged records, the value of the Thompson-sampling (or, with
  ``--exploit-only``, greedy) policy of a saved model: IPS, SNIPS and DR with bootstrap
  intervals, printed as JSON. Refuses logs without overlap (a deterministic logger).
"""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bandit", help="contextual-bandit recommender: priors from logs")
    sub = p.add_subparsers(dest="bandit_command", metavar="SUBCOMMAND")
    sub.required = True

    q = sub.add_parser("prior", help="initial bandit statistics (eq. 4.32) from JSONL decision logs")
    q.add_argument("--logs", required=True, help="directory (searched recursively) or file of *.jsonl logs")
    q.add_argument("--out", required=True, help="output prior file (.npz)")
    q.add_argument("--config", default="bandit", help="bandit config: packaged name or path (default: bandit)")
    q.add_argument("--weight", type=float, default=1.0, help="weight of each logged record (default 1, the thesis)")
    q.set_defaults(func=_prior)

    s = sub.add_parser("show", help="print a prior's metadata and check it against a config")
    s.add_argument("prior", help="prior file (.npz)")
    s.add_argument("--config", default="bandit", help="bandit config: packaged name or path (default: bandit)")
    s.set_defaults(func=_show)

    o = sub.add_parser("ope", help="off-policy value of a saved bandit model on logged records")
    o.add_argument("--logs", required=True, help="directory (searched recursively) or file of *.jsonl logs")
    o.add_argument("--model", required=True, help="prior/state file (.npz) holding the policy to evaluate")
    o.add_argument("--channel", choices=("dynamic", "info"), required=True)
    o.add_argument("--phase", required=True)
    o.add_argument("--config", default="bandit", help="bandit config: packaged name or path (default: bandit)")
    o.add_argument("--exploit-only", action="store_true", help="evaluate the greedy posterior-mean policy")
    o.add_argument("--seed", type=int, default=0, help="seed of the bootstrap and Monte-Carlo draws")
    o.set_defaults(func=_ope)


def _prior(args: argparse.Namespace) -> int:
    from .config import BanditConfig
    from .prior import build_prior_from_logs

    config = BanditConfig.load(args.config)
    prior = build_prior_from_logs(args.logs, config, weight=args.weight)
    prior.save(args.out)
    for key, m in sorted(prior.meta["models"].items()):
        print(f"{key}: {m['records']} records, per action {dict(zip(m['actions'], m['counts']))}")
    print(f"wrote {args.out} ({prior.meta['records']} records, config digest {prior.meta['config_digest']})")
    return 0


def _show(args: argparse.Namespace) -> int:
    from .config import BanditConfig
    from .prior import Prior

    prior = Prior.load(args.prior)
    meta = {k: v for k, v in prior.meta.items() if k != "models"}
    print(json.dumps(meta, indent=2))
    for key, m in sorted(prior.meta["models"].items()):
        print(f"{key}: {m['records']} records; features {m['features']}; actions {m['actions']}")
    prior.check(BanditConfig.load(args.config))
    print(f"fits config {args.config!r}")
    return 0


def _ope(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from teleonudge.models.config import ConfigError

    from .config import BanditConfig
    from .lints import LinearTS
    from .ope import evaluate, logged_from_records, summary
    from .prior import Prior, configured_models
    from .records import read_records

    config = BanditConfig.load(args.config)
    key = f"{args.channel}/{args.phase}"
    want = configured_models(config)
    if key not in want:
        raise ConfigError(f"model {key!r} is not configured; configured: {sorted(want)}")
    prior = Prior.load(args.model)
    prior.check(config)
    if key not in prior.models:
        raise ConfigError(f"{args.model!r} holds no model {key!r}; it has {sorted(prior.models)}")
    recs = [r for r in read_records(args.logs) if f"{r.channel}/{r.phase}" == key]
    if not recs:
        raise ConfigError(f"no records for {key!r} under {args.logs!r}")
    rng = np.random.default_rng(args.seed)
    params = dataclasses.replace(config.lints, exploit_only=args.exploit_only or config.lints.exploit_only)
    model = LinearTS(want[key]["actions"], want[key]["features"], params, rng)
    model.set_statistics(*prior.models[key])
    data = logged_from_records(recs)
    target = np.stack([model.propensities(r.x, r.allowed) for r in recs])
    out = evaluate(data, target, config.ope, rng)
    print(json.dumps({"model": key, "records": len(recs), "logged_value": float(data.rewards.mean()),
                      "estimates": summary(out)}, indent=2))
    return 0

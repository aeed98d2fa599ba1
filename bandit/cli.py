"""``teleonudge bandit ...`` commands.

* ``teleonudge bandit prior --logs DIR --out prior.npz [--config bandit.toml] [--weight W]``
  turns the JSONL records under DIR (heuristic-policy or bandit logs, or the plant's
  recommender logs that carry them) into initial statistics (eq. 4.32), saved with the feature
  order, action sets, lambda and config digest they were derived for.
* ``teleonudge bandit show PRIOR [--config bandit.toml]`` prints a prior's metadata and
  checks it against a configuration.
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

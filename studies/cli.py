"""The ``teleonudge`` command line.

Each room contributes its subcommands through a ``register(subparsers)`` function in its own
``cli`` module, listed in :data:`COMMAND_MODULES`; this file only assembles them, so adding a
command never means editing another room's code. Command modules must import lightly (heavy
engines are imported inside the command functions).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from importlib import metadata

from teleonudge.models.config import ConfigError, ParameterError

#: Modules providing ``register(subparsers)``; the order is the order of ``teleonudge --help``.
COMMAND_MODULES: tuple[str, ...] = (
    "teleonudge.models.cli",
    "teleonudge.follower.cli",
    "teleonudge.bandit.cli",
    "teleonudge.plant.cli",
    "teleonudge.plant.live_cli",
    "teleonudge.studies.commands",
)


def _version(args: argparse.Namespace) -> int:
    print(f"teleonudge {metadata.version('teleonudge')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="teleonudge",
        description="Nudging human operators in haptic teleoperation: models, recommenders, plant, studies.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("version", help="print the installed version")
    p.set_defaults(func=_version)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ParameterError, FileNotFoundError) as exc:
        print(f"teleonudge: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

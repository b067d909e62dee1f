"""The ``dnmpc-gym`` command line.

Subcommands are registered by the modules that implement them, so each stays
small: ``reproduce`` and ``simulate`` (:mod:`dnmpc_gym.reproduce`), ``train``,
``evaluate`` and ``demos`` (:mod:`dnmpc_gym.training.commands`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from dnmpc_gym.outputs import OutputExistsError

#: modules that define ``add_subcommands(subparsers)``; each subcommand sets ``func``.
COMMAND_MODULES = ("dnmpc_gym.reproduce", "dnmpc_gym.training.commands")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dnmpc-gym", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # not written yet
                continue
            raise
        module.add_subcommands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except OutputExistsError as exc:  # refused before anything was written
        parser.exit(2, f"dnmpc-gym: error: {exc}\n")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

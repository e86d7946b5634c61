"""``vl-sitl``: command-line entry point with pluggable subcommands.

Each subcommand lives in its own module, registered in :data:`SUBCOMMANDS` (name ->
module path). A module provides ``add_arguments(parser)`` and ``main(args) -> int`` and
an optional ``HELP`` string. A registered module that does not exist yet, or lacks those
two functions (``sim`` and ``demo`` are added later by their own modules), is simply not
offered. Flag errors print a
single line naming the flag and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from protocol.shared.cliargs import OneLineParser

SUBCOMMANDS: dict[str, str] = {
    "vehicles": "sitl.cli_vehicles",
    "sim": "sitl.cli_sim",
    "demo": "sitl.cli_demo",
}


def build_parser() -> argparse.ArgumentParser:
    """The parser with every available subcommand."""
    parser = OneLineParser(prog="vl-sitl", description="vlswarm simulation tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name, modpath in SUBCOMMANDS.items():
        try:
            mod = importlib.import_module(modpath)
        except ModuleNotFoundError as e:
            if e.name == modpath:  # not written yet: do not offer it
                continue
            raise
        if not (hasattr(mod, "add_arguments") and hasattr(mod, "main")):
            continue  # a library module, not (yet) a subcommand
        p = sub.add_parser(name, help=getattr(mod, "HELP", None),
                           description=getattr(mod, "HELP", None))
        mod.add_arguments(p)
        p.set_defaults(_main=mod.main)
    return parser


def run(argv: list[str] | None = None) -> None:
    """Console-script entry point (``vl-sitl``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args._main(args)
    except KeyboardInterrupt:
        code = 130
    sys.exit(code)


if __name__ == "__main__":
    run()

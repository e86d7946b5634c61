"""``vl-sitl``: command-line entry point with pluggable subcommands.

Each subcommand lives in its own module, registered in :data:`SUBCOMMANDS`; a module provides
``add_arguments(parser)``, ``main(args) -> int`` and ``HELP``. Flag errors print a single line
naming the flag and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from types import ModuleType

from protocol.shared.cliargs import OneLineParser
from sitl import cli_demo, cli_sim, cli_vehicles

SUBCOMMANDS: dict[str, ModuleType] = {"vehicles": cli_vehicles, "sim": cli_sim, "demo": cli_demo}


def build_parser() -> argparse.ArgumentParser:
    """The parser with every available subcommand."""
    parser = OneLineParser(prog="vl-sitl", description="vlswarm simulation tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name, mod in SUBCOMMANDS.items():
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

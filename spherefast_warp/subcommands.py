"""Sub-command tables of the two command lines, ``spherefast`` and ``spherefast-service``.

A command is a name, a one-line help text and the module that implements it, with two
functions there: ``add_arguments(parser)`` and ``run(args) -> exit status`` (other names
may be given). A command line builds a sub-parser for every command of its table but
imports only the chosen command's module: the others would load Warp, Zenoh or matplotlib
for nothing. A module that is not installed (an optional extra) hides its command.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Subcommand:
    """Where a sub-command lives.

    Attributes:
        help: one line, shown in the command list and as the sub-command's description.
        module: the module that implements it (imported when the command is chosen).
        add: name of its ``(parser) -> None`` function that adds the flags.
        run: name of its ``(args) -> int`` function that runs it and returns the exit status.
    """

    help: str
    module: str
    add: str = "add_arguments"
    run: str = "run"

    def available(self) -> bool:
        """Whether the module is installed (found without importing it)."""
        try:
            return importlib.util.find_spec(self.module) is not None
        except ModuleNotFoundError:  # its parent package is missing
            return False

    def function(self, name: str) -> Callable[..., Any]:
        """``module.<name>``, importing the module."""
        return getattr(importlib.import_module(self.module), name)


def add_subcommands(
    parser: argparse.ArgumentParser,
    commands: Mapping[str, Subcommand],
    argv: Sequence[str],
) -> argparse._SubParsersAction:
    """Add one sub-parser per available command to ``parser``; returns the sub-parsers.

    Only the command named in ``argv`` gets its flags (and its module imported); the
    others appear in ``--help`` with their one-line help.
    """
    chosen = next((a for a in argv if a in commands), None)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, cmd in commands.items():
        if not cmd.available():
            continue
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        if name == chosen:
            cmd.function(cmd.add)(p)
    return sub


def parse_args(
    parser: argparse.ArgumentParser,
    commands: Mapping[str, Subcommand],
    argv: Sequence[str] | None = None,
) -> argparse.Namespace:
    """:func:`add_subcommands`, then parse ``argv`` (default: ``sys.argv[1:]``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    add_subcommands(parser, commands, args)
    return parser.parse_args(args)


def run(commands: Mapping[str, Subcommand], args: argparse.Namespace) -> int:
    """Run the parsed command; returns its exit status."""
    cmd = commands[args.command]
    return int(cmd.function(cmd.run)(args))

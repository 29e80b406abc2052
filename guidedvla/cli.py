"""`guidedvla` command line. Subcommands are registered through the `guidedvla.commands` entry-point group
(pyproject.toml), so packages above the core (sessions, probes) add theirs without the core importing them.

A subcommand module exposes `register(subparsers) -> None`; the parser it adds sets `func(args) -> int`.
Errors meant for the user are raised as `UserError` and printed as one sentence, never as a traceback.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from guidedvla.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="guidedvla", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for ep in sorted(entry_points(group="guidedvla.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except ImportError as err:  # one broken plugin must not take the whole command line down
            print(f"warning: subcommand {ep.name!r} is unavailable ({err})", file=sys.stderr)
            continue
        register(sub)
    return parser


def run(func, args) -> int:
    """Run a command function, turning UserError (and bad-input errors it wraps) into one line on stderr."""
    try:
        return int(func(args) or 0)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and closed: not an error of ours
        sys.stderr.close()
        return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    return run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())

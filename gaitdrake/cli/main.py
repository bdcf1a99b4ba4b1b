"""The `gaitdrake` command. Each subcommand lives in gaitdrake/cli/<name>.py and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int`.

Errors meant for the user (GaitdrakeError, missing files, bad values) print one line to stderr and
exit 2 without a traceback; Ctrl-C exits 130.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from gaitdrake.errors import GaitdrakeError

COMMAND_MODULES = (
    "gaitdrake.cli.model",
    "gaitdrake.cli.track",
    "gaitdrake.cli.view",
    "gaitdrake.cli.audit",
    "gaitdrake.cli.data",
    "gaitdrake.cli.train",
    "gaitdrake.cli.calibrate",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaitdrake", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("gaitdrake: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `gaitdrake ... | head`: the reader left; silence the flush at interpreter exit too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except (GaitdrakeError, FileNotFoundError, IsADirectoryError, PermissionError, ValueError) as e:
        print(f"gaitdrake: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""Flag helpers shared by the ``wamcore`` commands (so one word means one thing across them)."""

from __future__ import annotations

import argparse
import sys


class Deprecated(argparse.Action):
    """An old spelling of ``new_flag``: works as before, with a note on stderr naming the new one."""

    def __init__(self, option_strings, dest, new_flag: str, **kwargs):
        self.new_flag = new_flag
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: {option_string} is deprecated, use {self.new_flag}", file=sys.stderr)
        setattr(namespace, self.dest, True if self.nargs == 0 else values)


def add_no_progress(p: argparse.ArgumentParser, what: str = "no progress bars") -> None:
    """``--no-progress``, and ``--quiet`` as its deprecated spelling: ``-q/--quiet`` before
    the command sets the log level."""
    p.add_argument("--no-progress", action="store_true", help=what)
    p.add_argument("--quiet", dest="no_progress", nargs=0, action=Deprecated, new_flag="--no-progress",
                   help="deprecated spelling of --no-progress")


def add_trust_remote_code(p: argparse.ArgumentParser) -> None:
    """``--trust-remote-code``: the only way to build a checkpoint's or export's backbone with the
    remote code its saved config allows; without it every folder and hub id loads with it off."""
    p.add_argument("--trust-remote-code", action="store_true",
                   help="build the backbone with the model code its saved config points to (off by default for "
                        "every checkpoint, export and hub id, whatever the saved config says)")
